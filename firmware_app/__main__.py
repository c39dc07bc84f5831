"""skyline-gimbal command line.

    python -m firmware_app run --board sim --scenario demo --log runs/demo.mcap
    python -m firmware_app evaluate runs/demo.mcap --json [--plot runs/demo.png]
    python -m firmware_app replay runs/demo.mcap --log runs/replay.mcap
    python -m firmware_app params --markdown
    python -m firmware_app faults --table

Errors print one line and exit non-zero (2 for bad configuration or usage); --debug
shows the traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

EXIT_CONFIG = 2


class CliError(Exception):
    def __init__(self, msg: str, code: int = 1) -> None:
        super().__init__(msg)
        self.code = code


def _params(path: str | None):
    from firmware_app.app import build_param_table

    table = build_param_table()
    if path:
        table.load_toml(path)
    return table


def cmd_params(a: argparse.Namespace) -> int:
    table = _params(a.params)
    if a.markdown:
        sys.stdout.write(table.to_markdown())
    else:
        for n in table.names():
            print(f"{table.index(n):3d} {n:<16} = {table.get(n)}")
    return 0


def _mavlink_settings(a: argparse.Namespace) -> tuple[str | None, bytes | None]:
    """Link URL and signing key: the command line wins over the config's [mavlink] table."""
    from firmware_app.params import ConfigError, read_settings
    from firmware_app.telemetry.mavlink_gimbal import signing_key_from_config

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


def _open_mavlink(url: str | None):
    if url is None:
        return None
    from firmware_app.telemetry.links import LinkError, open_link

    try:
        return open_link(url)
    except LinkError as e:
        raise CliError(str(e), EXIT_CONFIG) from None


def cmd_run(a: argparse.Namespace) -> int:
    table = _params(a.params)
    url, key = _mavlink_settings(a)
    for p in (a.log, a.report, a.plot):
        if p:
            Path(p).parent.mkdir(parents=True, exist_ok=True)
    if a.board in ("hw", "hwsim"):
        return _run_realtime(a, table, url, key)
    if a.board != "sim":
        raise CliError(f"unknown board {a.board!r}", EXIT_CONFIG)
    if not a.scenario:
        raise CliError(
            "--board sim needs --scenario FILE (or a name from sim/scenarios)", EXIT_CONFIG
        )
    import os

    if not os.environ.get("DISPLAY"):  # headless: MuJoCo renders through EGL (Mesa)
        os.environ.setdefault("MUJOCO_GL", "egl")
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from sim.scenario import load_scenario

    sc = load_scenario(a.scenario)
    log = a.log or f"runs/{sc.name}.mcap"
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    progress = None
    if not a.quiet and sys.stderr.isatty():

        def progress(i: int, n: int) -> None:
            sys.stderr.write(f"\r{sc.name}: {100 * i / max(n, 1):5.1f} %")

    import signal

    stop = {"flag": False}

    def _stop(signum, frame) -> None:
        stop["flag"] = True

    # SIGTERM and Ctrl-C end the run cleanly: log finalised, torque off, exit 0.
    old = {s: signal.signal(s, _stop) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        summ = _run_sim(sc, table, log, a, progress, url, key, lambda: stop["flag"])
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if stop["flag"]:
        print(f"{sc.name}: stopped by a signal", file=sys.stderr)
    if progress:
        sys.stderr.write("\n")
    print(
        f"{summ.scenario}: {summ.sim_s:.1f} s simulated in {summ.wall_s:.1f} s "
        f"({summ.realtime_factor:.2f}x real time), log {summ.log_path}",
        file=sys.stderr,
    )
    if a.report or a.plot:
        from firmware_app.evaluate import dumps, evaluate_log, plot_log

        if a.report:
            rep = evaluate_log(log)
            rep["realtime_factor"] = round(summ.realtime_factor, 3)
            if "loop" in rep:
                rep["loop"]["timing"] = SIM_TIMING_NOTE
            Path(a.report).write_text(dumps(rep) + "\n")
            print(f"report {a.report}", file=sys.stderr)
        if a.plot:
            plot_log(log, a.plot)
            print(f"plot {a.plot}", file=sys.stderr)
    return 0


# What the loop statistics of a `--board sim` report mean: the emulators run inside the
# tasks that poll them, so their cost lands in those tasks' run times.
SIM_TIMING_NOTE = (
    "lockstep simulation: each task's run time includes the emulated devices it polls "
    "(the camera task: MuJoCo's render, then the vision inline), so these overruns are the "
    "simulator's cost on this machine, not the firmware's; the loop's own timing is "
    "measured by `run --board hwsim` and bench/soak.py"
)


def _run_realtime(a: argparse.Namespace, table, url, key) -> int:
    """`--board hw` (the gimbal) or `--board hwsim` (the same loop on emulated devices)."""
    from firmware_app.board import BoardConfig
    from firmware_app.runner import run_hw
    from firmware_app.telemetry.links import DEFAULT_URL

    cfg = BoardConfig(seed=a.seed or 0)
    if a.board == "hw":
        _apply_board_settings(cfg, a.params)
    srv = table.snapshot("SRV_")
    cfg.servo_ids = (srv.roll_id, srv.pit_id)
    cfg.servo_center = (srv.roll_ctr, srv.pit_ctr)
    cfg.servo_direction = (srv.roll_dir, srv.pit_dir)
    cfg.servo_profile_velocity = srv.prof_vel
    if a.board == "hwsim":
        import os

        if not a.scenario:
            raise CliError("--board hwsim needs --scenario", EXIT_CONFIG)
        if not os.environ.get("DISPLAY"):
            os.environ.setdefault("MUJOCO_GL", "egl")
        from sim.hwsim import not_emulated, scenario_file
        from sim.scenario import load_scenario

        sc = load_scenario(a.scenario)  # refuse a bad scenario before any process starts
        for line in not_emulated(sc):
            print(f"warning: {line}", file=sys.stderr)
        cfg.scenario_path = scenario_file(a.scenario)
        cfg.camera = False if a.no_camera else sc.camera.enabled
        if a.duration is None:
            a.duration = sc.duration_s
        link_url = url
    else:
        link_url = url if a.mavlink is not None or url else DEFAULT_URL
    log = _log_path(a, a.board)
    res = run_hw(
        table,
        cfg,
        log,
        a.duration,
        mavlink=_open_mavlink(link_url),
        signing_key=key,
        config_path=a.params,
        kind=a.board,
        cpu=a.cpu,
        rt_priority=a.rt_priority,
    )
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
}


def _apply_board_settings(cfg, path: str | None) -> None:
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
        setattr(cfg, "camera_source" if k == "camera" else k, v)


def _log_path(a: argparse.Namespace, board: str) -> str | None:
    """--log FILE, or --log-dir DIR: DIR/gimbal-YYYYmmdd-HHMMSS.mcap (the systemd unit)."""
    if a.log:
        return a.log
    if getattr(a, "log_dir", None):
        import datetime

        d = Path(a.log_dir)
        d.mkdir(parents=True, exist_ok=True)
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        return str(d / f"{board}-{stamp}.mcap")
    return None


def _run_sim(sc, table, log, a, progress, url, key, should_stop):
    from sim.hil import run_scenario

    return run_scenario(
        sc,
        table,
        log,
        seed=a.seed,
        duration_s=a.duration,
        camera=False if a.no_camera else None,
        sim_bus=a.sim_bus,
        imu_bus=a.imu_bus,
        progress=progress,
        mavlink=_open_mavlink(url),
        signing_key=key,
        realtime=a.realtime,
        config_path=a.params,
        should_stop=should_stop,
        oracle_masks=a.oracle_masks,
    )


def cmd_evaluate(a: argparse.Namespace) -> int:
    from firmware_app.evaluate import dumps, evaluate_log, plot_log

    if not Path(a.log).exists():
        raise CliError(f"no such log: {a.log}")
    rep = evaluate_log(a.log)
    if a.plot:
        plot_log(a.log, a.plot)
    if a.video:
        from firmware_app.overlay import write_video

        n = write_video(a.log, a.video)
        print(f"video {a.video}: {n} frames", file=sys.stderr)
    if a.json or not (a.plot or a.video):
        print(dumps(rep) if a.json else _table(rep))
    return 0


def _table(rep: dict) -> str:
    lines = [f"{rep['scenario']} ({rep['duration_s']:.1f} s)"]
    for cue, v in rep["estimation"].items():
        if v is None:
            lines.append(f"  {cue:<8} (did not run)")
        else:
            lines.append(
                f"  {cue:<8} roll {v['roll_rmse_rad']:.4f}  pitch {v['pitch_rmse_rad']:.4f} rad"
                + ("  FAILED" if v["failed"] else "")
            )
    s = rep["stabilization"]
    lines.append(
        f"  stabilization roll {s['roll_rms_rad']:.4f}  pitch {s['pitch_rms_rad']:.4f} rad RMS"
    )
    return "\n".join(lines)


def cmd_protocol(a: argparse.Namespace) -> int:
    import os

    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from firmware_app.protocol import run_protocol

    res = run_protocol(
        a.out, short=a.short, only=a.only, progress=lambda s: print(s, file=sys.stderr)
    )
    print((Path(a.out) / "protocol.md").read_text())
    _ = res
    return 0


def cmd_faults(a: argparse.Namespace) -> int:
    """Inject every fault in HIL, check the documented response, measure the recovery."""
    import dataclasses
    import os

    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    try:
        from sim.fault_suite import markdown_table, run_suite
    except ImportError as e:
        raise CliError(f"the simulator is not installed ({e}); pip install -e .[sim]") from None

    def progress(r) -> None:
        state = "ok" if r.passed else "FAIL " + "; ".join(r.problems)
        print(f"{r.name}: {state} ({r.wall_s:.1f} s)", file=sys.stderr)

    try:
        results = run_suite(a.only, progress=progress)
    except ValueError as e:
        raise CliError(str(e), EXIT_CONFIG) from None
    if a.json:
        Path(a.json).write_text(json.dumps([dataclasses.asdict(r) for r in results], indent=1))
    if a.table or not a.json:
        sys.stdout.write(markdown_table(results))
    return 0 if all(r.passed for r in results) else 1


def cmd_replay(a: argparse.Namespace) -> int:
    from firmware_app.runner import run_replay

    if not Path(a.log_in).exists():
        raise CliError(f"no such log: {a.log_in}")
    res = run_replay(_params(a.params), a.log_in, a.log)
    print(json.dumps(res))
    return 0


def _seconds(text: str) -> float:
    """argparse type: a finite duration > 0 (s)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be > 0 s, not {text}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m firmware_app", description="skyline-gimbal firmware"
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("run", help="run the loop on a board (sim: a HIL scenario)")
    r.add_argument("--board", choices=("sim", "hw", "hwsim"), default="sim")
    r.add_argument("--scenario", help="scenario TOML path or name in sim/scenarios")
    r.add_argument("--log", help="flight log (MCAP) to write")
    r.add_argument("--seed", type=int, help="override the scenario seed")
    r.add_argument("--params", help="parameter overrides (TOML)")
    r.add_argument("--duration", type=_seconds, help="override the duration (s, > 0)")
    r.add_argument("--no-camera", action="store_true", help="do not render the camera")
    r.add_argument(
        "--sim-bus",
        choices=("inproc", "pty"),
        default="inproc",
        help="Dynamixel transport in sim: in-process or a real pty",
    )
    r.add_argument("--imu-bus", choices=("i2c", "uart", "pty"), default="i2c")
    r.add_argument("--report", help="write the evaluate JSON here")
    r.add_argument("--log-dir", help="hw/hwsim: log to DIR/<board>-<date>-<time>.mcap")
    r.add_argument("--cpu", type=int, help="hw/hwsim: pin the loop's process to this CPU")
    r.add_argument(
        "--rt-priority", type=int, help="hw/hwsim: SCHED_FIFO priority (needs CAP_SYS_NICE)"
    )
    r.add_argument("--plot", help="write the evaluate plot (PNG) here")
    r.add_argument("--quiet", action="store_true")
    r.add_argument(
        "--mavlink",
        nargs="?",
        const="udpout:127.0.0.1:14550",
        metavar="URL",
        help="MAVLink link: udpout:HOST:PORT (default udpout:127.0.0.1:14550, where QGC "
        "listens), udpin:HOST:PORT, /dev/NAME:BAUD, or none. Sim: off unless given; "
        "hw: on by default",
    )
    r.add_argument(
        "--mavlink-key",
        metavar="KEY",
        help="MAVLink 2 signing key: 64 hex digits, a passphrase (SHA-256), or @FILE; "
        "overrides [mavlink] signing_key in --params",
    )
    r.add_argument(
        "--realtime",
        action="store_true",
        help="sim: pace lockstep to the wall clock (true telemetry rates for a GCS)",
    )
    r.add_argument(
        "--oracle-masks",
        action="store_true",
        help="sim diagnosis: the cues run on the simulator's ground-truth sky masks",
    )
    r.set_defaults(func=cmd_run)

    e = sub.add_parser("evaluate", help="score a sim log against truth")
    e.add_argument("log")
    e.add_argument("--json", action="store_true", help="one JSON object on stdout")
    e.add_argument("--plot", help="PNG of truth against estimates and servo commands")
    e.add_argument(
        "--video",
        help="MP4 overlay: frame, mask contour, fitted skyline, estimated vs true horizon",
    )
    e.set_defaults(func=cmd_evaluate)

    rp = sub.add_parser("replay", help="re-run the estimators over a log")
    rp.add_argument("log_in")
    rp.add_argument("--log", required=True, help="output log")
    rp.add_argument("--params", help="parameter overrides (TOML)")
    rp.set_defaults(func=cmd_replay)

    pr = sub.add_parser("protocol", help="run the thesis's Chapter 3 protocol in the sim")
    pr.add_argument("--out", required=True, help="directory for logs, reports and the table")
    pr.add_argument("--short", action="store_true", help="short runs (CI smoke test)")
    pr.add_argument("--only", nargs="+", help="run only these (e.g. roll_test01 turning)")
    pr.set_defaults(func=cmd_protocol)

    fa = sub.add_parser("faults", help="inject every fault in HIL and measure the recovery")
    fa.add_argument("--table", action="store_true", help="print the markdown table")
    fa.add_argument("--only", nargs="+", help="run only these cases (e.g. imu_silent disk_full)")
    fa.add_argument("--json", help="write the results here as JSON")
    fa.set_defaults(func=cmd_faults)

    pa = sub.add_parser("params", help="list the parameters")
    pa.add_argument("--markdown", action="store_true", help="print the parameter table")
    pa.add_argument("--params", help="check and apply this TOML first")
    pa.set_defaults(func=cmd_params)
    return p


def main(argv: list[str] | None = None) -> int:
    from firmware_app.params import ConfigError, ParamError

    parser = build_parser()
    a = parser.parse_args(argv)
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
    return type(e).__name__ in ("ScenarioError", "SchedulerError")


if __name__ == "__main__":
    sys.exit(main())
