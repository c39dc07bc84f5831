"""Campaign scaling: 8 short runs on a local Ray cluster of 1 worker, then of 2, in the
same benchmark run; the ratio of their wall times (goal: 2 workers ≤ 0.6× one).

Each configuration starts its own cluster (`ray.init(num_cpus=N)`, timed apart: a user
pays it once per campaign) and a fresh cache, then runs the same 8 runs (gentle, no
camera, 15 s of simulated time, seeds 0-7). The peer is the one-worker cluster. The
configurations alternate, REPEATS times each, and each is scored by its fastest
repetition: on a shared VM the same run varies by 1.5x from one minute to the next.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

RUNS = 8
SIM_S = 15.0
REPEATS = 2


def campaign():
    from skyline_sim.campaign.spec import parse_campaign

    return parse_campaign(
        {
            "campaign": {
                "name": "scaling",
                "scenarios": ["gentle"],
                "seeds": RUNS,
                "duration_s": SIM_S,
            },  # fmt: skip
            "variant": [{"name": "nocam", "scenario": {"camera.enabled": False}}],
            "metric": [{"name": "imu_roll", "path": "estimation.imu.roll_rmse_rad"}],
        },
        "bench/campaign_scaling.py",
    )


def timed(workers: int) -> tuple[float, float]:
    import ray

    from skyline_sim.campaign.engine import run_campaign

    t0 = time.perf_counter()
    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    t_init = time.perf_counter() - t0
    try:
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            recs = run_campaign(campaign(), Path(d))
            t_run = time.perf_counter() - t0
        bad = [r.get("error") for r in recs if not r.get("ok")]
        if bad:
            raise RuntimeError(f"{len(bad)} runs failed: {bad[0]}")
    finally:
        ray.shutdown()
    return t_init, t_run


def main() -> int:
    t: dict[int, list[tuple[float, float]]] = {1: [], 2: []}
    for _ in range(REPEATS):
        for n in (1, 2):
            t[n].append(timed(n))
    r1, r2 = min(r for _, r in t[1]), min(r for _, r in t[2])
    ratio = r2 / r1
    print(f"campaign scaling: {RUNS} runs of {SIM_S:.0f} s simulated (gentle, no camera)")
    for n, name in ((1, "1 worker "), (2, "2 workers")):
        runs = ", ".join(f"{r:.1f}" for _, r in t[n])
        starts = ", ".join(f"{i:.1f}" for i, _ in t[n])
        best = min(r for _, r in t[n])
        print(f"  {name}: best {best:6.1f} s of [{runs}] (cluster start {starts} s)")
    print(f"  ratio 2/1 workers: {ratio:.2f} (goal <= 0.60) {'ok' if ratio <= 0.6 else 'MISSED'}")
    return 0 if ratio <= 0.6 else 1


if __name__ == "__main__":
    sys.exit(main())
