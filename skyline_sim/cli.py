"""The simulator's commands: `run --board sim|hwsim` (HIL), `evaluate`, `protocol` and
`faults`, on top of the firmware's command line (`firmware_app/cli.py`).

    skyline-gimbal run --board sim --scenario demo --log runs/demo.mcap
    skyline-gimbal evaluate runs/demo.mcap --json [--plot runs/demo.png]
    skyline-gimbal protocol --out runs/protocol [--short]
    skyline-gimbal faults --table
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

from firmware_app.cli import (
    EXIT_CONFIG,
    CliError,
    build_parser,
    live_view,
    open_mavlink,
    run_realtime,
)
from firmware_app.cli import main as firmware_main
from skyline_sim.headless import headless_gl

# What the loop statistics of a `--board sim` report mean: the emulators run inside the
# tasks that poll them, so their cost lands in those tasks' run times.
SIM_TIMING_NOTE = (
    "lockstep simulation: each task's run time includes the emulated devices it polls "
    "(the camera task: MuJoCo's render, then the vision inline), so these overruns are the "
    "simulator's cost on this machine, not the firmware's; the loop's own timing is "
    "measured by `run --board hwsim` and bench/soak.py"
)


def run_sim_board(a: argparse.Namespace, table, url, key) -> int:
    """`--board sim`: a HIL scenario in lockstep; MAVLink only when asked for."""
    from firmware_app.runner import stop_on_signals
    from skyline_sim.hil import run_scenario
    from skyline_sim.scenario import load_scenario

    if not a.scenario:
        raise CliError(
            "--board sim needs --scenario FILE (or a name from skyline_sim/scenarios)", EXIT_CONFIG
        )
    headless_gl()
    sc = load_scenario(a.scenario)
    log = a.log or f"runs/{sc.name}.mcap"
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    progress = None
    if not a.quiet and sys.stderr.isatty():

        def progress(i: int, n: int) -> None:
            sys.stderr.write(f"\r{sc.name}: {100 * i / max(n, 1):5.1f} %")

    # SIGTERM and Ctrl-C end the run cleanly: log finalised, torque off, exit 0.
    with stop_on_signals() as stop, live_view(a) as live:
        summ = run_scenario(
            sc,
            table,
            log,
            seed=a.seed,
            duration_s=a.duration,
            camera=False if a.no_camera else None,
            sim_bus=a.sim_bus,
            imu_bus=a.imu_bus,
            progress=progress,
            mavlink=open_mavlink(url),
            signing_key=key,
            realtime=a.realtime,
            config_path=a.params,
            should_stop=lambda: stop["flag"],
            oracle_masks=a.oracle_masks,
            procedure=getattr(a, "procedure", None),
            live=live,
        )
    a.procedure_results = summ.procedures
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
        from skyline_sim.evaluate import dumps, evaluate_log, plot_log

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


def run_hwsim_board(a: argparse.Namespace, table, url, key) -> int:
    """`--board hwsim`: the hardware loop, drivers and wall clock on emulated devices."""
    from skyline_sim.boards import SimBoardConfig, make_hwsim_board
    from skyline_sim.hwsim import not_emulated, scenario_file
    from skyline_sim.scenario import load_scenario

    if not a.scenario:
        raise CliError("--board hwsim needs --scenario", EXIT_CONFIG)
    headless_gl()
    sc = load_scenario(a.scenario)  # refuse a bad scenario before any process starts
    for line in not_emulated(sc):
        print(f"warning: {line}", file=sys.stderr)
    cfg = SimBoardConfig(seed=a.seed or 0, scenario_path=scenario_file(a.scenario))
    cfg.camera = False if a.no_camera else sc.camera.enabled
    if a.duration is None:
        a.duration = sc.duration_s
    return run_realtime(a, table, cfg, url, key, board_factory=make_hwsim_board)


def extend_run(r: argparse.ArgumentParser) -> None:
    r.add_argument(
        "--scenario", help="sim/hwsim: scenario TOML path or name in skyline_sim/scenarios"
    )
    r.add_argument("--no-camera", action="store_true", help="do not render the camera")
    r.add_argument(
        "--sim-bus",
        choices=("inproc", "pty"),
        default="inproc",
        help="Dynamixel transport in sim: in-process or a real pty",
    )
    r.add_argument("--imu-bus", choices=("i2c", "uart", "pty"), default="i2c")
    r.add_argument("--report", help="sim: write the evaluate JSON here")
    r.add_argument("--plot", help="sim: write the evaluate plot (PNG) here")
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


def cmd_evaluate(a: argparse.Namespace) -> int:
    from skyline_sim.evaluate import dumps, evaluate_log, plot_log

    if not Path(a.log).exists():
        raise CliError(f"no such log: {a.log}")
    from skyline_sim.evaluate import EvaluateError

    try:
        rep = evaluate_log(a.log)
    except EvaluateError as e:
        if not a.plot:
            raise
        rep = None  # a hardware log has no truth to score: the plot is all there is
        print(f"no report: {e}", file=sys.stderr)
    if a.plot:
        plot_log(a.log, a.plot)
    if a.video:
        from skyline_sim.overlay import write_video

        n = write_video(a.log, a.video)
        print(f"video {a.video}: {n} frames", file=sys.stderr)
    if rep is not None and (a.json or not (a.plot or a.video)):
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
    headless_gl()
    from skyline_sim.protocol import run_protocol

    run_protocol(a.out, short=a.short, only=a.only, progress=lambda s: print(s, file=sys.stderr))
    print((Path(a.out) / "protocol.md").read_text())
    return 0


def cmd_faults(a: argparse.Namespace) -> int:
    """Inject every fault in HIL, check the documented response, measure the recovery."""
    headless_gl()
    from skyline_sim.fault_suite import markdown_table, run_suite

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


def _keep_runs(runs: list, field: str, names: list[str] | None, flag: str) -> list:
    """The runs whose `field` (scenario or variant) is one of `names` (all if none); a
    name the campaign lacks is a configuration error."""
    if not names:
        return runs
    known = sorted({getattr(r, field) for r in runs})
    unknown = [n for n in names if n not in known]
    if unknown:
        raise CliError(f"{flag}: unknown {unknown} (the campaign has {known})", EXIT_CONFIG)
    return [r for r in runs if getattr(r, field) in names]


def cmd_campaign(a: argparse.Namespace) -> int:
    """A grid of runs on Ray; the table and the goals (docs/campaigns.md)."""
    import datetime
    import platform
    import shutil

    from skyline_sim.campaign.engine import run_campaign, stderr_progress
    from skyline_sim.campaign.report import write_outputs
    from skyline_sim.campaign.spec import CampaignError, load_campaign

    out = Path(a.out)
    saved = out / "campaign.toml"
    if a.campaign is None:
        if not (a.resume and saved.exists()):
            raise CliError("name a CAMPAIGN file (or --resume a campaign in --out)", EXIT_CONFIG)
        src = saved
    else:
        src = a.campaign
    try:
        camp = load_campaign(src)
    except CampaignError as e:
        raise CliError(str(e), EXIT_CONFIG) from None
    camp.runs = _keep_runs(camp.runs, "scenario", a.only, "--only")
    camp.runs = _keep_runs(camp.runs, "variant", a.variants, "--variants")
    if a.seeds is not None:
        keep = sorted({r.seed for r in camp.runs})[: a.seeds]
        camp.runs = [r for r in camp.runs if r.seed in keep]
    if a.duration is not None:  # a quick look at a campaign: every run shorter
        from skyline_sim.campaign.spec import RunSpec

        for i, r in enumerate(camp.runs):
            if r.fault_case is None:
                d = json.loads(json.dumps(r.scenario_data))
                d.setdefault("scenario", {})["duration_s"] = a.duration
                camp.runs[i] = RunSpec(r.scenario, d, r.source, r.seed, r.variant, r.params)
    out.mkdir(parents=True, exist_ok=True)
    if Path(src).resolve() != saved.resolve():
        shutil.copyfile(camp.source, saved)
    headless_gl()
    records = run_campaign(
        camp,
        out,
        address=a.address,
        num_cpus=a.cpus,
        progress=None if a.quiet else stderr_progress(),
        retry_failed=a.retry_failed,
        keep_logs=a.keep_logs,
    )
    machine = f"{platform.machine()}, {os.cpu_count()} CPUs" + (
        f", Ray cluster {a.address}" if a.address else ", local Ray cluster"
    )
    cmd = "skyline-gimbal " + " ".join(a.argv)
    date = datetime.date.today().isoformat()
    summary = write_outputs(camp, records, out, cmd, machine, date)
    print((out / "campaign.md").read_text())
    failed_runs = sum(not r.get("ok") for r in records)
    failed_goals = sum(not g["passed"] for g in summary["goals"])
    if failed_runs or failed_goals:
        print(f"{failed_runs} run(s) failed, {failed_goals} goal(s) missed", file=sys.stderr)
        return 1
    return 0


def add_commands(sub) -> None:
    e = sub.add_parser("evaluate", help="score a sim log against truth")
    e.add_argument("log")
    e.add_argument("--json", action="store_true", help="one JSON object on stdout")
    e.add_argument(
        "--plot",
        help="PNG of the estimates, setpoint, servos and health (and the truth, sim logs)",
    )
    e.add_argument(
        "--video",
        help="overlay video, .webm (VP9) or .mp4 (H.264 where OpenCV has it): frame, mask "
        "contour, fitted skyline, estimated vs true horizon",
    )
    e.set_defaults(func=cmd_evaluate)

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

    ca = sub.add_parser("campaign", help="many seeded runs on Ray: medians, CIs, goals")
    ca.add_argument(
        "campaign", nargs="?", help="campaign TOML, or a name in skyline_sim/campaigns/"
    )
    ca.add_argument("--out", required=True, help="results, cache and plots go here")
    ca.add_argument("--address", help="join a Ray cluster: auto or HOST:PORT (default: local)")
    ca.add_argument("--cpus", type=int, help="local cluster: workers (default: one a core)")
    ca.add_argument("--resume", action="store_true", help="go on with the campaign in --out")
    ca.add_argument("--retry-failed", action="store_true", help="run failed runs again")
    ca.add_argument("--keep-logs", action="store_true", help="local: keep each run's log")
    ca.add_argument("--only", nargs="+", help="run only these scenarios (or fault cases)")
    ca.add_argument("--variants", nargs="+", help="run only these variants (by name)")
    ca.add_argument("--seeds", type=int, help="run only the campaign's first N seeds")
    ca.add_argument("--duration", type=float, help="every scenario run this long (a quick look)")
    ca.add_argument("--quiet", action="store_true")
    ca.set_defaults(func=cmd_campaign)


def parser(prog: str = "skyline-gimbal") -> argparse.ArgumentParser:
    return build_parser(
        {"sim": run_sim_board, "hwsim": run_hwsim_board}, extend_run, add_commands, prog
    )


def main(argv: list[str] | None = None) -> int:
    return firmware_main(argv, parser())
