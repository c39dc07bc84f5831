"""What one IMU sample costs the imu task's estimators, outside the loop.

Times, over 3 000 samples after a boot in motion (the gyro calibration fails, so
Madgwick's drift compensation runs), what the imu task does per sample on a board with
vision: `ImuPath.on_sample`, `Fusion.on_imu` (the particle filter's prediction) and
`Fusion.estimate` (the fused estimate it publishes), and prints the mean of each.

With a peer checkout (another commit's code) it measures both, alternating, three
passes each in fresh processes, and prints the medians and the ratio this/peer:

    git worktree add /tmp/peer HEAD~3 && python bench/imu_path_cost.py /tmp/peer

`--flow PEER` times S-turns at 25 m/s aided by an optical-flow velocity every 0.5 s (no
autopilot: the turn-rate model on the flow's velocity, and from this session on the flow's
speed scale, vel_aid.FlowScale), this checkout against a peer checkout, alternating,
three passes each:

    git worktree add /tmp/peer HEAD~3 && python bench/imu_path_cost.py --flow /tmp/peer

`--aided` times a steady turn at 25 m/s with the autopilot's velocity at 50 Hz instead (the
level velocity-aided), with the matched vertical (AHRS_VEL_MATCH 1, the default) and the
turn-rate model (0), three passes each, and prints the ratio of the two:

    python bench/imu_path_cost.py --aided
"""

from __future__ import annotations

import json
import math
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
PARTS = ("ImuPath.on_sample", "Fusion.on_imu", "Fusion.estimate")


def measure(root: Path, match: int | None = None, flow: bool = False) -> dict[str, float]:
    """Per-sample means (µs) with `root`'s code; run in a process of its own. With
    `match` (0 or 1, AHRS_VEL_MATCH) the samples are those of an autopilot-aided turn; with
    `flow`, S-turns aided by an optical-flow velocity."""
    sys.path.insert(0, str(root))
    import numpy as np

    from firmware_app.estimation import fusion as fusion_mod
    from firmware_app.estimation import gyro_cal
    from firmware_app.imu_path import ImuPath
    from firmware_app.records import ImuSample

    path = ImuPath(gyro_cal.PARAMS.snapshot_class(), lambda *a: None)
    motion = None
    if match is not None:
        from firmware_app.estimation.madgwick import PARAMS as AHRS

        path.set_params(AHRS.snapshot_class(vel_match=match))
        w, v = 0.1, 25.0  # a steady left turn: 0.1 rad/s at 25 m/s, 2.5 m/s² inward

        def motion(now_ns, _max_age):
            t_v = now_ns // 20_000_000 * 20_000_000  # the last 50 Hz velocity
            h = w * t_v * 1e-9
            return np.array([v * math.cos(h), v * math.sin(h), 0.0]), h, w, t_v

    rng = np.random.default_rng(0)
    fusion = fusion_mod.Fusion()
    tot = dict.fromkeys(PARTS, 0.0)
    bank = math.atan(0.1 * 25.0 / 9.81)
    if flow:
        from firmware_app.estimation import ground_flow
        from firmware_app.estimation.ground_flow import FlowResult

        fp = ground_flow.PARAMS.snapshot_class()
        heading = 0.0
    for k in range(6000):
        if flow:  # S-turns: yaw rate 0.14 sin(2πt/20) at 25 m/s, the camera held level
            t = k * 0.01
            w = 0.14 * math.sin(2 * math.pi * t / 20.0)
            heading += w * 0.01
            gyro = (0.0, 0.0, w)
            accel = (0.0, w * 25.0, 9.81)
            if k % 50 == 0:
                v = (25.0 * math.cos(heading), 25.0 * math.sin(heading), 0.0)
                fr = FlowResult(int(t * 1e9), 0, 0, v, 0.3, 60, 0.1, True, "", heading)
                path.set_flow(fr, int(t * 1e9), fp)
        elif motion is None:
            wobble = 0.3 * math.sin(k) if k < 1200 else 0.0  # moving at boot
            gyro = (0.01 * math.sin(k * 0.1) + wobble, 0.0, 0.0)
            accel = (0.0, 0.0, 9.81)
        else:  # banked with the turn, level camera: the apparent vertical is the bank
            gyro = (0.0, 0.0, 0.1)
            accel = (0.0, 9.81 * math.tan(bank), 9.81)
        s = ImuSample(int(k * 1e7), gyro, accel)
        t0 = time.perf_counter()
        u = path.on_sample(s, motion, None)
        t1 = time.perf_counter()
        e = u.estimate
        fusion.on_imu(
            u.t_ns, u.gyro, u.dt_s, e.roll_rad, e.pitch_rad, e.yaw_rad, rng, u.vel_aided, u.vel_sd
        )
        t2 = time.perf_counter()
        fusion.estimate()
        t3 = time.perf_counter()
        if k >= 3000:
            for name, dt in zip(PARTS, (t1 - t0, t2 - t1, t3 - t2)):
                tot[name] += dt
    if flow and path.vel_source != "flow":
        raise SystemExit("the S-turns were not flow-aided: not the case timed")
    if not flow and motion is None and not path.gyro_cal.failed:
        raise SystemExit("the boot in motion did not fail the gyro calibration: not the case timed")
    if motion is not None and not path.vel_aided:
        raise SystemExit("the turn was not velocity-aided: not the case timed")
    return {k: v / 3000 * 1e6 for k, v in tot.items()}


def run_child(root: Path, match: int | None = None, flow: bool = False) -> dict[str, float]:
    cmd = [sys.executable, __file__, "--child", str(root)]
    if flow:
        cmd.append("flow")
    elif match is not None:
        cmd.append(str(match))
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str]) -> int:
    if argv[:1] == ["--child"]:
        flow = argv[2:3] == ["flow"]
        match = int(argv[2]) if len(argv) > 2 and not flow else None
        print(json.dumps(measure(Path(argv[1]), match, flow)))
        return 0
    flow = argv[:1] == ["--flow"]
    if flow:
        if len(argv) < 2:
            raise SystemExit("--flow needs a peer checkout")
        cases = {"this": (HERE, None), "peer": (Path(argv[1]).resolve(), None)}
        print("flow-aided S-turns")
    elif argv[:1] == ["--aided"]:
        cases = {"this": (HERE, 1), "peer": (HERE, 0)}
        print("aided turn: this = AHRS_VEL_MATCH 1 (matched vertical), peer = 0 (turn-rate model)")
    else:
        cases = {"this": (HERE, None)}
        if argv:
            cases["peer"] = (Path(argv[0]).resolve(), None)
    roots = {n: c[0] for n, c in cases.items()}
    got: dict[str, list[dict[str, float]]] = {k: [] for k in roots}
    for _ in range(3 if len(cases) > 1 else 1):
        for name, (root, match) in cases.items():
            got[name].append(run_child(root, match, flow))
    med = {n: {p: statistics.median(r[p] for r in runs) for p in PARTS} for n, runs in got.items()}
    for n, root in roots.items():
        parts = ", ".join(f"{p} {med[n][p]:.1f} us" for p in PARTS)
        print(f"{n} ({root}): per sample {parts}; sum {sum(med[n].values()):.1f} us")
    if "peer" in med:
        ratios = ", ".join(f"{p} {med['this'][p] / med['peer'][p]:.2f}" for p in PARTS)
        total = sum(med["this"].values()) / sum(med["peer"].values())
        print(f"ratio this/peer (medians of 3 passes each): {ratios}; sum {total:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
