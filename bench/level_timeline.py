"""Where in a run the camera's level error and each cue's error come from.

For a sim log (`skyline-gimbal run --board sim ... --log X.mcap`), prints per time window
the camera's level RMS against its setpoint (roll, pitch) and each cue's mean error
(roll/pitch, estimate − truth: a bias shows as a mean, noise does not), then the level
RMS from 1 s (what `evaluate` reports) and from a later start. A start in a turn, a slow
convergence and a steady offset look different here and alike in the run's one RMS.

    python bench/level_timeline.py runs/X.mcap [--from-s 5]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from skyline_sim.evaluate import (  # noqa: E402
    LogColumns,
    _columns,
    _truth,
    cue_errors,
    level_errors,
)

WINDOWS = ((1, 2), (2, 3), (3, 5), (5, 10), (10, 15), (15, 20), (20, 30), (30, 45), (45, 60))
CUES = ("imu", "imu_vel", "skyline", "ground", "fusion")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--from-s", type=float, default=5.0, help="the later start (s)")
    a = ap.parse_args(argv)
    src = LogColumns(a.log)
    tr = _truth(src)
    t0 = tr["t_ns"][0]
    ts = (tr["t_ns"] - t0) * 1e-9
    lr, lp = level_errors(_columns(src, "/loop"), tr)
    errs = {c: cue_errors(src, c, tr) for c in CUES}
    errs = {c: e for c, e in errs.items() if e is not None}
    end = float(ts[-1])
    wins = [w for w in WINDOWS if w[0] < end] + [(60, end + 1e-9)] * (end > 60)
    print(f"{a.log}: level RMS (rad, roll/pitch) and each cue's mean error (rad, roll/pitch)")
    print(f"{'window':>11} {'level':>15} " + " ".join(f"{c:>15}" for c in errs))
    for lo, hi in wins:
        m = (ts >= lo) & (ts < hi)
        rr, rp = np.sqrt(np.mean(lr[m] ** 2)), np.sqrt(np.mean(lp[m] ** 2))
        row = f"{lo:4.0f}-{hi:4.0f} s {rr:.4f}/{rp:.4f}"
        for t, er, ep in errs.values():
            k = ((t - t0) * 1e-9 >= lo) & ((t - t0) * 1e-9 < hi)
            row += f" {np.mean(er[k]):+.4f}/{np.mean(ep[k]):+.4f}" if k.any() else " " * 16
        print(row)
    for start in (1.0, a.from_s):
        m = ts >= start
        print(
            f"level RMS from {start:g} s: roll {np.sqrt(np.mean(lr[m] ** 2)):.5f}, "
            f"pitch {np.sqrt(np.mean(lp[m] ** 2)):.5f} rad"
        )
    fu = _columns(src, "/estimate/fusion")
    ok = fu["valid"] != 0
    if ok.any():
        print(f"first valid fused estimate at {(fu['t_ns'][ok][0] - t0) * 1e-9:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
