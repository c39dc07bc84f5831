"""What one IMU sample costs the imu task's estimators, outside the loop.

Times, over 3 000 samples after a boot in motion (the gyro calibration fails, so
Madgwick's drift compensation runs), what the imu task does per sample on a board with
vision: `ImuPath.on_sample`, `Fusion.on_imu` (the particle filter's prediction) and
`Fusion.estimate` (the fused estimate it publishes), and prints the mean of each.

With a peer checkout (another commit's code) it measures both, alternating, three
passes each in fresh processes, and prints the medians and the ratio this/peer:

    git worktree add /tmp/peer HEAD~3 && python bench/imu_path_cost.py /tmp/peer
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


def measure(root: Path) -> dict[str, float]:
    """Per-sample means (µs) with `root`'s code; run in a process of its own."""
    sys.path.insert(0, str(root))
    import numpy as np

    from firmware_app.estimation import fusion as fusion_mod
    from firmware_app.estimation import gyro_cal
    from firmware_app.imu_path import ImuPath
    from firmware_app.records import ImuSample

    path = ImuPath(gyro_cal.PARAMS.snapshot_class(), lambda *a: None)
    fusion = fusion_mod.Fusion()
    rng = np.random.default_rng(0)
    tot = dict.fromkeys(PARTS, 0.0)
    for k in range(6000):
        wobble = 0.3 * math.sin(k) if k < 1200 else 0.0  # moving at boot
        s = ImuSample(int(k * 1e7), (0.01 * math.sin(k * 0.1) + wobble, 0.0, 0.0), (0.0, 0.0, 9.81))
        t0 = time.perf_counter()
        u = path.on_sample(s, None, None)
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
    if not path.gyro_cal.failed:
        raise SystemExit("the boot in motion did not fail the gyro calibration: not the case timed")
    return {k: v / 3000 * 1e6 for k, v in tot.items()}


def run_child(root: Path) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, __file__, "--child", str(root)], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str]) -> int:
    if argv[:1] == ["--child"]:
        print(json.dumps(measure(Path(argv[1]))))
        return 0
    roots = {"this": HERE}
    if argv:
        roots["peer"] = Path(argv[0]).resolve()
    got: dict[str, list[dict[str, float]]] = {k: [] for k in roots}
    for _ in range(3 if argv else 1):
        for name, root in roots.items():
            got[name].append(run_child(root))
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
