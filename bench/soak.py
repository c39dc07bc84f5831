"""Soak of the real-time loop: `--board hwsim` (the hardware board's loop, drivers and wall
clock on emulated devices behind real ptys; skyline_sim/hwsim.py) for N minutes.

    python bench/soak.py --minutes 10            # vision on (the 10-minute target run)
    python bench/soak.py --minutes 10 --scenario turning_nofc  # flow-aided S-turns
    python bench/soak.py --minutes 0.5 --variants  # attribution: what costs the jitter
    python bench/soak.py --minutes 2 --foxglove    # a flight log, then the same with the
                                                   # live view and a client on every channel

Prints, for the 200 Hz tick: jitter p50 / p99 / max, overruns per task, the firmware
process's RSS at the start and the end, and the ratio of each figure to its target
(p99 jitter <= 1 ms, 0 control overruns, RSS growth <= 2 %), the hypervisor's steal, and
the canary's figures (bench/canary.py: the control law alone in a process one SCHED_FIFO
level above the loop, the machine's floor for a 200 Hz job). Each soak writes a flight log,
as the deployed service does (`--log PATH` keeps it, `--no-log` soaks without one; the
MCAP writer holds its chunk index until the file closes, about 10 KB/s of the RSS growth
with this loop's channels). `--variants` runs short soaks
with the camera off, with the camera on but vision off, and with both on, so the note can
say where the time goes. `--foxglove` runs two soaks that both write a flight log, the
second with `--foxglove`'s live view and a WebSocket client subscribed to every channel
(skyline_tools/foxglove_client.py, in this process), and prints the second's jitter
against the first's.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

from canary import report as canary_report  # noqa: E402

TARGET_P99_US = 1000.0
TARGET_RSS_GROWTH = 0.02
TARGET_IMU_OVERRUN = 0.005  # the imu task over its 1.5 ms budget on at most 0.5 % of runs


def cpu_steal_s() -> float:
    """Time the hypervisor ran something else on this VM's CPUs (/proc/stat, all CPUs).
    The guest sees it as time its running thread used: a control run stretched by it has
    its thread CPU time equal to its wall time."""
    try:
        f = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        return int(f[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def soak(
    minutes: float,
    camera: bool,
    vision: bool,
    seg_threads: int,
    cpu: int | None,
    sim_rt: int = 0,
    rt: int = 0,
    sim_cpus: tuple[int, ...] = (),
    spin_us: int | None = None,
    rt_io: int | None = None,
    canary: bool = True,
    log_path: str | None = None,
    foxglove: bool = False,
    scenario: str = "soak",
) -> dict:
    from canary import Canary

    from firmware_app.app import build_param_table
    from firmware_app.runner import run_hw
    from skyline_sim.boards import SimBoardConfig, make_hwsim_board
    from skyline_sim.hwsim import scenario_file

    table = build_param_table()
    over = {"FUS_VISION": int(vision), "SEG_THREADS": seg_threads}
    if spin_us is not None:
        over["SYS_SPIN_US"] = spin_us
    if rt_io is not None:
        over["SYS_RT_IO"] = rt_io
    table.apply_mapping(over, "soak", "soak")
    scenario_path = scenario_lasting(scenario_file(scenario), minutes * 60.0)
    cfg = SimBoardConfig(
        seed=0,
        scenario_path=scenario_path,
        camera=camera,
        sim_rt_priority=sim_rt,
        sim_cpus=sim_cpus,
    )
    samples: list[tuple[int, float]] = []
    seen: dict = {}

    def on_stats(tick: int, app) -> None:
        samples.append((tick, rss_mb()))
        seen["frames"] = app.camera.frames
        seen["vision_dropped"] = getattr(app.vision.backend, "dropped", 0) if app.vision else 0
        seen["vision_errors"] = getattr(app.vision.backend, "errors", 0) if app.vision else 0
        seen["control_source"] = app.status.control_source

    live = client = None
    if foxglove:
        live, client = attach_foxglove()
    steal0 = cpu_steal_s()
    # one level above the loop: the priority a control process of its own would get
    can = Canary(rt + 1 if rt else 0) if canary else None
    try:
        res = run_hw(
            table,
            cfg,
            log_path,
            minutes * 60.0,
            kind="hwsim",
            board_factory=make_hwsim_board,
            cpu=cpu,
            rt_priority=rt or None,
            on_stats=on_stats,
            live=live,
        )
    finally:
        if live is not None:
            live.close()  # the server closes the viewer's connection: it reports and exits
        viewer = client.stop() if client is not None else None
        if scenario_path != scenario_file(scenario):
            os.unlink(scenario_path)
    steal = cpu_steal_s() - steal0
    can_res = can.stop() if can is not None else None
    st = res["stats"]
    ctl = next(t for t in st.tasks if t.name == "control")
    # RSS after the first 30 s (start-up allocations, first frames) against the end
    ref = next((r for t, r in samples if t >= 30 * 200), samples[0][1] if samples else 0.0)
    end = samples[-1][1] if samples else float("nan")
    return {
        "scenario": scenario,
        "minutes": minutes,
        "camera": camera,
        "vision": vision,
        "seg_threads": seg_threads,
        "sim_rt": sim_rt,
        "rt": rt,
        "cpu": cpu,
        "spin_us": table.get("SYS_SPIN_US"),
        "rt_io": table.get("SYS_RT_IO"),
        "sim_cpus": list(sim_cpus),
        "ticks": st.ticks,
        # whole-run percentiles (10 µs resolution), not the scheduler's last-8192 window
        "jitter_us": {
            "p50": res["jitter_p50_us"],
            "p99": res["jitter_p99_us"],
            "max": ctl.jitter_us_max,
        },
        "overruns": {t.name: t.overruns for t in st.tasks},
        "calls": {t.name: t.calls for t in st.tasks},
        "overruns_on_cpu": {t.name: t.overruns_on_cpu for t in st.tasks},
        "run_us_median": {t.name: round(t.run_us_median, 1) for t in st.tasks},
        "tick_overruns": st.overruns,
        "rss_mb": {"start": samples[0][1] if samples else None, "after_30s": ref, "end": end},
        "rss_growth": (end - ref) / ref if ref else None,
        "steal_s": steal,
        "canary": can_res,
        "frames": seen.get("frames"),
        "vision_dropped": seen.get("vision_dropped"),
        "vision_errors": seen.get("vision_errors"),
        "control_source": seen.get("control_source"),
        "gc_us": res.get("gc_us"),
        "gc_collected": res.get("gc_collected"),
        "log": log_path,
        "foxglove": (
            None
            if live is None
            else {
                "sent": live.sent,
                "decimated": live.decimated,
                "dropped": live.dropped,
                "errors": live.errors,
                **viewer,
            }
        ),
        "log_figures": log_figures(log_path) if log_path else None,
        "messages": res["messages"][-8:],
        "notes": [m for m in res["messages"] if "SCHED_FIFO" in m or "vision" in m][:4],
    }


class _Viewer:
    """A Foxglove client in a process of its own (as a ground station is: not in the
    loop's process), subscribed to every advertised channel until the server closes."""

    def __init__(self, url: str) -> None:
        import subprocess

        cmd = [sys.executable, "-m", "skyline_tools.foxglove_client", url, "--seconds", "0"]
        self.proc = subprocess.Popen(
            cmd + ["--json"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )

    def stop(self) -> dict:
        try:
            out, err = self.proc.communicate(timeout=20)
            d = json.loads(out.strip().splitlines()[-1])
        except Exception as e:  # the viewer died or said nothing: say so, keep the soak
            self.proc.kill()
            return {"received": None, "topics": None, "viewer_error": str(e)}
        return {"received": sum(d["counts"].values()), "topics": len(d["counts"])}


def attach_foxglove():
    from firmware_app.telemetry.foxglove_live import LiveView

    live = LiveView(port=0)
    return live, _Viewer(live.url)


def log_figures(path: str) -> dict:
    """From a soak's flight log: how old each vision result was when the loop took it
    (its `/vision/line` log time against its frame's capture time), and the gaps in the
    fused estimate (`/estimate/fusion` is logged only while it is valid: a gap over 0.5 s
    is time the control spent on the IMU), and the flight time the optical flow aided the
    level (`/estimate/flow_scale`: one record per 0.5 s block of flow-aided samples)."""
    import numpy as np

    from firmware_app.logread import read_log

    res = read_log(path, topics=("/vision/line", "/estimate/fusion", "/estimate/flow_scale"))
    lines = [m for m in res.messages if m.topic == "/vision/line"]
    # a frame stamped 0 (a torn stamp: skyline_sim/hwsim.py's FrameRing) is counted apart
    age = np.array([m.log_time_ns - m.data["t_ns"] for m in lines if m.data["t_ns"]], float)
    age *= 1e-9
    stamped_0 = sum(1 for m in lines if not m.data["t_ns"])
    fused = np.array([m.log_time_ns for m in res.messages if m.topic == "/estimate/fusion"])
    gaps = np.diff(np.sort(fused)) * 1e-9 if len(fused) > 1 else np.zeros(0)
    big = gaps[gaps > 0.5]
    return {
        "results": int(len(age)),
        "age_s": {
            "p50": float(np.median(age)) if len(age) else None,
            "p99": float(np.percentile(age, 99)) if len(age) else None,
            "max": float(age.max()) if len(age) else None,
        },
        "frames_stamped_0": stamped_0,
        "fusion_gaps_s": [round(float(g), 2) for g in big],
        "flow_aided_s": 0.5 * sum(1 for m in res.messages if m.topic == "/estimate/flow_scale"),
    }


def scenario_lasting(path: str, seconds: float) -> str:
    """The scenario's file, or a temporary copy of it whose `duration_s` covers the soak
    (the caller removes it): the physics precomputes the vehicle's motion for
    `duration_s` and holds it still after, so a 90 s turning scenario soaked for ten
    minutes would hover for the last 8.5 of them."""
    import tempfile

    import tomli_w

    from skyline_sim.scenario import tomllib

    data = tomllib.loads(Path(path).read_text())
    sc = data.setdefault("scenario", {})
    if float(sc.get("duration_s", 0.0)) >= seconds:
        return path
    sc["duration_s"] = float(seconds) + 10.0
    fd, out = tempfile.mkstemp(suffix=".toml", prefix="soak_")
    with os.fdopen(fd, "wb") as f:
        tomli_w.dump(data, f)
    return out


def _log_path(a, k: int, tmp: str) -> str | None:
    """Soak k's flight log: `--log` for the first, none with `--no-log` (unless the
    Foxglove pair, which compares two logged soaks), else a temporary file."""
    if a.log and k == 0:
        return a.log
    if a.no_log and not a.foxglove:
        return None
    return str(Path(tmp) / f"soak{k}.mcap")


def report(r: dict) -> None:
    j = r["jitter_us"]
    print(
        f"camera={r['camera']} vision={r['vision']} seg_threads={r['seg_threads']} "
        f"sim_rt={r['sim_rt']} rt={r['rt']} cpu={r['cpu']} sim_cpus={r['sim_cpus']} "
        f"spin_us={r['spin_us']} rt_io={r.get('rt_io')} "
        f"{r['minutes']} min, {r['ticks']} ticks, scenario {r.get('scenario', 'soak')}"
    )
    print(
        f"  tick jitter p50 {j['p50']:.1f} us, p99 {j['p99']:.1f} us, max {j['max']:.1f} us; "
        f"p99 / target (1000 us) = {j['p99'] / TARGET_P99_US:.2f}"
    )
    print(f"  overruns per task {r['overruns']} (target: control 0)")
    calls = r.get("calls", {})
    for name in ("imu", "fusion"):
        if calls.get(name):
            frac = r["overruns"][name] / calls[name]
            print(
                f"  {name} task over its budget on {r['overruns'][name]} of {calls[name]} runs "
                f"({100 * frac:.2f} %); / target (0.5 %) = {frac / TARGET_IMU_OVERRUN:.2f}"
            )
    print(
        f"    of which the thread was on the CPU throughout {r['overruns_on_cpu']} "
        "(the rest waited: GIL, a lock, preemption)"
    )
    print(f"  median run per task (us) {r['run_us_median']}")
    gcu = r.get("gc_us")
    if gcu:
        print(
            f"  loop's own GC passes: {gcu['n']}, p50 {gcu['p50']:.0f} us, max "
            f"{gcu['max']:.0f} us, {r['gc_collected']} objects freed"
        )
    if r.get("frames") is not None:
        fps = r["frames"] / (r["minutes"] * 60.0)
        print(
            f"  camera frames {r['frames']} ({fps:.1f}/s), vision skipped {r['vision_dropped']}"
            f" (busy), vision errors {r['vision_errors']}, control on {r['control_source']}"
        )
    lf = r.get("log_figures")
    if lf and lf["results"]:
        a = lf["age_s"]
        print(
            f"  vision results: {lf['results']}, their frames' age when taken p50 "
            f"{a['p50']:.3f} s, p99 {a['p99']:.3f} s, max {a['max']:.3f} s; stamped 0: "
            f"{lf['frames_stamped_0']}; fused estimate gaps over 0.5 s: {lf['fusion_gaps_s']}"
        )
        print(f"  level aided by the optical flow for {lf.get('flow_aided_s', 0.0):.1f} s")
    print(f"  hypervisor steal during the run: {r['steal_s']:.2f} s (both CPUs)")
    if r.get("canary"):
        print(canary_report(r["canary"]))
    fx = r.get("foxglove")
    if fx:
        print(
            f"  foxglove live view: {fx['sent']} sent, {fx['decimated']} decimated, "
            f"{fx['dropped']} dropped (queue full), "
            f"{fx['errors']} errors; the client received {fx['received']} on {fx['topics']} topics"
        )
    for m in r.get("notes", []):
        print(f"  note: {m}")
    g = r["rss_growth"]
    rs = r["rss_mb"]
    print(
        f"  RSS start {rs['start']:.1f} MB, after 30 s {rs['after_30s']:.1f} MB, end "
        f"{rs['end']:.1f} MB; growth {100 * g:.2f} % / target 2 % = {g / TARGET_RSS_GROWTH:.2f}"
    )


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--variants", action="store_true", help="camera off / vision off / both")
    ap.add_argument("--seg-threads", type=int, default=1)
    ap.add_argument("--cpu", type=int)
    ap.add_argument("--spin-us", type=int, help="SYS_SPIN_US (the loop's busy-wait)")
    ap.add_argument("--rt-io", type=int, choices=(0, 1), help="SYS_RT_IO (bus threads FIFO)")
    ap.add_argument("--sim-rt", type=int, default=0, help="SCHED_FIFO for the physics process")
    ap.add_argument(
        "--rt",
        type=int,
        default=50,
        help="SCHED_FIFO priority for the loop, as deploy/skyline-gimbal.service runs it "
        "(0: SCHED_OTHER; refused without CAP_SYS_NICE or an rtprio limit, and said so)",
    )
    ap.add_argument(
        "--sim-cpus", type=int, nargs="+", default=[], help="CPUs for the emulator processes"
    )
    ap.add_argument(
        "--no-canary",
        action="store_true",
        help="without the canary process (bench/canary.py: the machine's floor)",
    )
    ap.add_argument(
        "--foxglove",
        action="store_true",
        help="a soak with a flight log, then one with the log, the live view and a client",
    )
    ap.add_argument(
        "--scenario",
        default="soak",
        help="the scenario flown (a name in skyline_sim/scenarios/ or a path): `soak` "
        "hovers, so the optical flow never aids; `turning_nofc` flies flow-aided S-turns "
        "(the imu task's costliest samples: the flow's scale filter and the aided level)",
    )
    ap.add_argument("--json", help="write the results here")
    ap.add_argument(
        "--log",
        help="keep the (first) soak's flight log here (MCAP: its /status texts say when the "
        "control's estimate changed and why); by default it goes to a temporary file",
    )
    ap.add_argument(
        "--no-log",
        action="store_true",
        help="soak without a flight log (the deployed service always writes one: "
        "deploy/skyline-gimbal.service's --log-dir)",
    )
    a = ap.parse_args()
    runs = []
    plan = [(True, True, False)]
    if a.variants:
        plan = [(False, False, False), (True, False, False), (True, True, False)]
    if a.foxglove:
        plan = [(True, True, False), (True, True, True)]
    import tempfile

    tmp = tempfile.TemporaryDirectory()
    for k, (cam, vis, fx) in enumerate(plan):
        r = soak(
            a.minutes,
            cam,
            vis,
            a.seg_threads,
            a.cpu,
            a.sim_rt,
            a.rt,
            tuple(a.sim_cpus),
            a.spin_us,
            a.rt_io,
            not a.no_canary,
            log_path=_log_path(a, k, tmp.name),
            foxglove=fx,
            scenario=a.scenario,
        )
        report(r)
        runs.append(r)
    if a.foxglove:
        p0, p1 = runs[0]["jitter_us"]["p99"], runs[1]["jitter_us"]["p99"]
        m0, m1 = runs[0]["jitter_us"]["max"], runs[1]["jitter_us"]["max"]
        print(
            f"with the live view and a client / without: tick jitter p99 {p1:.0f} / {p0:.0f} us "
            f"= {p1 / p0:.2f}x, max {m1:.0f} / {m0:.0f} us = {m1 / m0:.2f}x"
        )
    tmp.cleanup()
    if a.json:
        Path(a.json).write_text(json.dumps(runs, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
