"""The firmware's command line: `run --board hw`, `replay`, `params`, and the machinery
the simulator's commands plug into (`skyline_sim/cli.py`; the `skyline-gimbal` console script
composes both).

Errors print one line and exit non-zero (2 for bad configuration or usage); --debug
shows the traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

EXIT_CONFIG = 2

# A board's run command: (args, parameter table, MAVLink URL, signing key) -> exit code.
BoardRunner = Callable[[argparse.Namespace, object, "str | None", "bytes | None"], int]


class CliError(Exception):
    def __init__(self, msg: str, code: int = 1) -> None:
        super().__init__(msg)
        self.code = code


def load_params(path: str | None):
    from firmware_app.param_table import build_param_table

    table = build_param_table()
    if path:
        table.load_toml(path)
    return table


def cmd_params(a: argparse.Namespace) -> int:
    table = load_params(a.params)
    if a.markdown:
        sys.stdout.write(table.to_markdown())
    else:
        for n in table.names():
            print(f"{table.index(n):3d} {n:<16} = {table.get(n)}")
    return 0


def mavlink_settings(a: argparse.Namespace) -> tuple[str | None, bytes | None]:
    """Link URL and signing key: the command line wins over the config's [mavlink] table."""
    from firmware_app.params import ConfigError, read_settings
    from firmware_app.telemetry.endpoint import signing_key_from_config

    cfg = read_settings(a.params).get("mavlink", {}) if a.params else {}
    unknown = sorted(set(cfg) - {"url", "signing_key"})
    if unknown:
        raise ConfigError(a.params, [f"[mavlink]: unknown setting {k!r}" for k in unknown])
    url = a.mavlink if a.mavlink is not None else cfg.get("url")
    key = None
    raw = a.mavlink_key if a.mavlink_key is not None else cfg.get("signing_key")
    if raw is not None:
        if not isinstance(raw, str):
            raise CliError("[mavlink] signing_key must be a string", EXIT_CONFIG)
        if raw.startswith("@"):
            try:
                raw = Path(raw[1:]).read_text(encoding="utf-8")
            except OSError as e:
                raise CliError(f"signing key file: {e}", EXIT_CONFIG) from None
        try:
            key = signing_key_from_config(raw)
        except ValueError as e:
            raise CliError(str(e), EXIT_CONFIG) from None
        if url is None:
            raise CliError("a signing key was given but no MAVLink link", EXIT_CONFIG)
    if url is not None and url.lower() == "none":
        url = None
    return url, key


def open_mavlink(url: str | None):
    if url is None:
        return None
    from firmware_app.telemetry.links import LinkError, open_link

    try:
        return open_link(url)
    except LinkError as e:
        raise CliError(str(e), EXIT_CONFIG) from None


def cmd_run(a: argparse.Namespace) -> int:
    table = load_params(a.params)
    url, key = mavlink_settings(a)
    for p in (a.log, getattr(a, "report", None), getattr(a, "plot", None)):
        if p:
            Path(p).parent.mkdir(parents=True, exist_ok=True)
    runner = a.boards.get(a.board)
    if runner is None:
        raise CliError(f"unknown board {a.board!r}", EXIT_CONFIG)
    return runner(a, table, url, key)


def run_hw_board(a: argparse.Namespace, table, url, key) -> int:
    """`--board hw`: the gimbal on its hardware; MAVLink on by default."""
    from firmware_app.board import BoardConfig
    from firmware_app.telemetry.links import DEFAULT_URL

    cfg = BoardConfig(seed=a.seed or 0)
    apply_board_settings(cfg, a.params)
    link_url = url if a.mavlink is not None or url else DEFAULT_URL
    return run_realtime(a, table, cfg, link_url, key)


DEFAULT_FOXGLOVE_PORT = 8765


@contextlib.contextmanager
def live_view(a):
    """The `--foxglove` server for one run (None without the option): started before the
    loop, its summary on stderr and the server stopped after it."""
    if getattr(a, "foxglove", None) is None:
        yield None
        return
    from firmware_app.telemetry.foxglove_live import FoxgloveUnavailable, LiveView

    try:
        lv = LiveView(a.foxglove, a.foxglove_host)
    except FoxgloveUnavailable as e:
        raise CliError(str(e), EXIT_CONFIG) from None
    print(f"foxglove: live view on {lv.url}", file=sys.stderr)
    try:
        yield lv
    finally:
        lv.close()
        print(lv.summary(), file=sys.stderr)


def run_realtime(a, table, cfg, url, key, board_factory=None) -> int:
    """The wall-clock loop (hw, or the simulator's hwsim board) and its one-line summary.
    Status events go to stderr as they happen (the journal, under systemd)."""
    from firmware_app.events import stderr_logging
    from firmware_app.runner import run_hw

    if not a.quiet:
        stderr_logging()
    cfg.set_servo_mapping(table.snapshot("SRV_"))
    log = log_path(a, a.board)
    with live_view(a) as live:
        res = run_hw(
            table,
            cfg,
            log,
            a.duration,
            mavlink=open_mavlink(url),
            signing_key=key,
            config_path=a.params,
            kind=a.board,
            cpu=a.cpu,
            rt_priority=a.rt_priority,
            board_factory=board_factory,
            procedure=getattr(a, "procedure", None),
            live=live,
        )
    a.procedure_results = res["procedures"]
    st = res["stats"]
    loop = next((t for t in st.tasks if t.name == "control"), None)
    out = {
        "board": a.board,
        "ticks": st.ticks,
        "tick_overruns": st.overruns,
        "overruns": {t.name: t.overruns for t in st.tasks},
        "jitter_us": (
            {"p50": loop.jitter_us_p50, "p99": loop.jitter_us_p99, "max": loop.jitter_us_max}
            if loop
            else None
        ),
        "log": log,
        "stopped_by_signal": res["stopped_by_signal"],
    }
    print(json.dumps(out))
    return 0


BOARD_SETTINGS = {  # [board] table of the config file: where the hardware is
    "i2c_bus": int,  # /dev/i2c-N (Jetson Nano pins 3/5: 1; Orin Nano pins 3/5: 7)
    "imu_address": int,  # 0x28 (0x29 with COM3 high)
    "baro_address": int,  # 0x76 (0x77 with SDO high)
    "imu_uart": str,  # e.g. "/dev/ttyTHS1": the BNO055 in UART mode (PS1 high)
    "dxl_port": str,  # "/dev/opencr" (udev rule) or "/dev/ttyACM0"
    "dxl_baudrate": int,
    "camera": (int, str),  # a V4L2 index, or a GStreamer pipeline (CSI: docs/jetson.md)
    "camera_width": int,  # the capture size to ask the driver for
    "camera_height": int,
    # the lens's intrinsics and distortion: OpenCV or ROS YAML (relative to this file)
    "camera_calibration": str,
}


def apply_board_settings(cfg, path: str | None) -> None:
    from firmware_app.params import ConfigError, read_settings

    if not path:
        return
    tbl = read_settings(path).get("board", {})
    problems = []
    for k, v in tbl.items():
        want = BOARD_SETTINGS.get(k)
        if want is None:
            problems.append(f"[board]: unknown setting {k!r} (known: {', '.join(BOARD_SETTINGS)})")
        elif not isinstance(v, want) or isinstance(v, bool):
            problems.append(f"[board]: {k} has the wrong type ({type(v).__name__})")
    if problems:
        raise ConfigError(path, problems)
    for k, v in tbl.items():
        if k == "camera_calibration":
            v = str(Path(path).parent / v)
        setattr(cfg, "camera_source" if k == "camera" else k, v)
    if cfg.camera_calibration:
        from firmware_app.board import board_calibration

        board_calibration(cfg)  # checked now: a bad file is a configuration error


def log_path(a: argparse.Namespace, board: str) -> str | None:
    """--log FILE, or --log-dir DIR: DIR/<board>-YYYYmmdd-HHMMSS.mcap (the systemd unit)."""
    if a.log:
        return a.log
    if getattr(a, "log_dir", None):
        import datetime

        d = Path(a.log_dir)
        d.mkdir(parents=True, exist_ok=True)
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        return str(d / f"{board}-{stamp}.mcap")
    return None


def cmd_replay(a: argparse.Namespace) -> int:
    from firmware_app.runner import run_replay

    if not Path(a.log_in).exists():
        raise CliError(f"no such log: {a.log_in}")
    res = run_replay(load_params(a.params), a.log_in, a.log)
    print(json.dumps(res))
    return 0


def cmd_calibrate_camera(a: argparse.Namespace) -> int:
    """`calibrate camera FILE [--size WxH]`: the file as the cues will use it, or why
    not (exit 2)."""
    from firmware_app.camera_calibration import load_calibration

    size = None
    if a.size:
        try:
            w, h = (int(x) for x in a.size.lower().split("x"))
        except ValueError:
            raise CliError(f"--size {a.size!r}: expected WIDTHxHEIGHT", EXIT_CONFIG) from None
        size = (w, h)
    cal = load_calibration(a.file, size)
    print(cal.summary())
    if size is not None and size != (cal.width, cal.height):
        print(f"used at {size[0]}x{size[1]}: {cal.camera(*size)}")
    return 0


# calibrate PROCEDURE: the simulator's bench scenario for it, the run's default length
_BENCH = {"level": ("calibration", 30.0), "imu": ("calibration_imu", 200.0)}


def cmd_calibrate_procedure(a: argparse.Namespace) -> int:
    """`calibrate level|imu`: a run that ends with the procedure (calibration.py); prints
    its result as JSON, exit 0 when it succeeded, 1 when not."""
    a.procedure = a.what
    scenario, duration = _BENCH[a.what]
    if a.board in ("sim", "hwsim") and not getattr(a, "scenario", None):
        a.scenario = scenario  # skyline_sim/scenarios/<scenario>.toml: the bench it needs
        duration = None  # the bench scenario's own length
    if a.duration is None:
        a.duration = duration  # the procedures give up by themselves before this
    if not a.params:
        print("warning: no --params file: the result is printed, not saved", file=sys.stderr)
    elif not Path(a.params).exists():
        Path(a.params).touch()  # the parameter file the result is saved to starts here
    cmd_run(a)
    results = getattr(a, "procedure_results", None) or []
    if not results:
        raise CliError(f"the {a.what} calibration did not finish within the run")
    print(json.dumps(results[-1]))
    return 0 if results[-1]["ok"] else 1


def seconds(text: str) -> float:
    """argparse type: a finite duration > 0 (s)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be > 0 s, not {text}")
    return v


def _add_run_options(r, all_boards, extend_run) -> None:
    """The options of `run`, which the `calibrate` procedures (a run) share."""
    default = "sim" if "sim" in all_boards else "hw"
    r.add_argument("--board", choices=tuple(all_boards), default=default)
    r.add_argument("--log", help="flight log (MCAP) to write")
    r.add_argument("--seed", type=int, help="seed of the run's random generators")
    r.add_argument("--params", help="parameter overrides (TOML)")
    r.add_argument("--duration", type=seconds, help="run this long (s, > 0)")
    r.add_argument("--log-dir", help="hw/hwsim: log to DIR/<board>-<date>-<time>.mcap")
    r.add_argument("--cpu", type=int, help="hw/hwsim: pin the loop's process to this CPU")
    r.add_argument(
        "--rt-priority", type=int, help="hw/hwsim: SCHED_FIFO priority (needs CAP_SYS_NICE)"
    )
    r.add_argument("--quiet", action="store_true")
    r.add_argument(
        "--mavlink",
        nargs="?",
        const="udpout:127.0.0.1:14550",
        metavar="URL",
        help="MAVLink link: udpout:HOST:PORT (default udpout:127.0.0.1:14550, where QGC "
        "listens), udpin:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, /dev/NAME:BAUD "
        "(or /dev/NAME,BAUD), or none. Sim: off unless given; hw: on by default",
    )
    r.add_argument(
        "--foxglove",
        nargs="?",
        const=DEFAULT_FOXGLOVE_PORT,
        type=int,
        metavar="PORT",
        help="a live Foxglove WebSocket view of the log's channels on PORT (default "
        f"{DEFAULT_FOXGLOVE_PORT}); open ws://HOST:PORT in Foxglove (docs/foxglove.md)",
    )
    r.add_argument(
        "--foxglove-host",
        default="127.0.0.1",
        help="address the live view listens on (0.0.0.0: every interface, for a ground "
        "station on the network; default 127.0.0.1)",
    )
    r.add_argument(
        "--mavlink-key",
        metavar="KEY",
        help="MAVLink 2 signing key: 64 hex digits, a passphrase (SHA-256), or @FILE; "
        "overrides [mavlink] signing_key in --params",
    )
    if extend_run is not None:
        extend_run(r)


def build_parser(
    boards: dict[str, BoardRunner] | None = None,
    extend_run: Callable[[argparse.ArgumentParser], None] | None = None,
    add_commands: Callable[[argparse._SubParsersAction], None] | None = None,
    prog: str = "python -m firmware_app",
) -> argparse.ArgumentParser:
    """The firmware's parser; `boards` adds boards to `run` (the simulator's sim and
    hwsim), `extend_run` their options, `add_commands` more commands."""
    all_boards: dict[str, BoardRunner] = {"hw": run_hw_board, **(boards or {})}
    from skyline_common.version import add_version_argument

    p = argparse.ArgumentParser(prog=prog, description="skyline-gimbal firmware")
    add_version_argument(p, "skyline-gimbal")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("run", help="run the loop on a board")
    _add_run_options(r, all_boards, extend_run)
    r.set_defaults(func=cmd_run, boards=all_boards)

    rp = sub.add_parser("replay", help="re-run the estimators over a log")
    rp.add_argument("log_in")
    rp.add_argument("--log", required=True, help="output log")
    rp.add_argument("--params", help="parameter overrides (TOML)")
    rp.set_defaults(func=cmd_replay)

    ca = sub.add_parser("calibrate", help="calibration procedures and files")
    csub = ca.add_subparsers(dest="what", required=True)
    cc = csub.add_parser(
        "camera", help="check a camera calibration file (OpenCV or ROS YAML) and print it"
    )
    cc.add_argument("file")
    cc.add_argument("--size", metavar="WxH", help="the camera's capture size, checked too")
    cc.set_defaults(func=cmd_calibrate_camera)
    cl = csub.add_parser(
        "level",
        help="level trim (AHRS_TRIM_X/Y): hold the camera level and still; the trim is "
        "saved to --params",
    )
    _add_run_options(cl, all_boards, extend_run)
    cl.set_defaults(func=cmd_calibrate_procedure, boards=all_boards)
    ci = csub.add_parser(
        "imu",
        help="BNO055 calibration profile (BNO_*) and six-position accelerometer offsets and "
        "scales (INS_ACCOFFS/ACCSCAL): hold the gimbal still in six positions; saved to "
        "--params",
    )
    _add_run_options(ci, all_boards, extend_run)
    ci.set_defaults(func=cmd_calibrate_procedure, boards=all_boards)

    pa = sub.add_parser("params", help="list the parameters")
    pa.add_argument("--markdown", action="store_true", help="print the parameter table")
    pa.add_argument("--params", help="check and apply this TOML first")
    pa.set_defaults(func=cmd_params)
    if add_commands is not None:
        add_commands(sub)
    return p


def main(argv: list[str] | None = None, parser: argparse.ArgumentParser | None = None) -> int:
    from firmware_app.params import ConfigError, ParamError

    a = (parser or build_parser()).parse_args(argv)
    a.argv = list(sys.argv[1:] if argv is None else argv)  # the command line, as typed
    try:
        return a.func(a)
    except ConfigError as e:
        if a.debug:
            raise
        for prob in e.problems:
            print(f"error: {e.path}: {prob}", file=sys.stderr)
        return EXIT_CONFIG
    except CliError as e:
        if a.debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        return e.code
    except KeyboardInterrupt:
        return 130
    except Exception as e:  # one line, never a traceback, unless --debug
        if a.debug:
            raise
        code = EXIT_CONFIG if _is_config_error(e) or isinstance(e, ParamError) else 1
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return code


def _is_config_error(e: Exception) -> bool:
    return type(e).__name__ in ("ScenarioError", "SchedulerError", "CalibrationError")
