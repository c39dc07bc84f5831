"""Trace the fusion's inner state through one lockstep sim run: per second, the mean error
(estimate − the camera's true attitude, roll/pitch, mrad) of the fused estimate and of the
IMU's level, the skyline reference's tracked offset, and the references taken (how many,
and why). Where bench/level_timeline.py reads a log, this one looks inside the fusion
(`run_scenario`'s `on_tick` hook), for what the log does not hold.

    python bench/fusion_trace.py turning_yaw --seed 1 [--profile field] [--calibrated] [--until 30]

The rig is the scenario's own (`demo`: the field profile, calibrated) unless --profile
or --calibrated say otherwise.
"""

from __future__ import annotations

import argparse
import collections
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def rig_parser(doc: str, until_s: float, until_help: str) -> argparse.ArgumentParser:
    """The arguments of a trace of one run (also bench/aided_vertical.py's): the scenario,
    its seed, the rig (the scenario's own unless --profile or --calibrated say otherwise)
    and how long."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("scenario")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--profile", choices=["ideal", "field"], help="the realism profile")
    ap.add_argument("--calibrated", action="store_true", help="after the documented calibration")
    ap.add_argument("--until", type=float, default=until_s, help=until_help)
    return ap


def load_rig(a: argparse.Namespace):
    """The scenario of rig_parser's arguments, with its rig as they set it."""
    from skyline_sim.scenario import load_scenario

    sc = load_scenario(a.scenario)
    if a.profile is not None:
        sc = replace(sc, realism=replace(sc.realism, profile=a.profile))
    if a.calibrated:
        sc = replace(sc, realism=replace(sc.realism, calibrated=True))
    return sc


def main(argv: list[str]) -> int:
    from skyline_sim.hil import run_scenario

    a = rig_parser(__doc__, 30.0, "print the first N seconds").parse_args(argv)
    sc = load_rig(a)
    rows, refs, hooked = [], [], []

    def on_tick(tick, app, world) -> None:
        f = app.fusion
        if not hooked:  # count the references the vision gives the fusion
            orig = f.new_reference

            def traced(why, resume=None):
                refs.append((world.t_ns * 1e-9, why))
                return orig(why, resume)

            f.new_reference = traced
            hooked.append(True)
        if tick % 10:
            return
        tr = world.truth_sample()
        er, ep = f.level()[:2] if f.pf.initialised else (math.nan, math.nan)
        ir, ip = f._last_imu or (math.nan, math.nan)
        rows.append((world.t_ns * 1e-9, er - tr.cam_roll_rad, ep - tr.cam_pitch_rad,
                     ir - tr.cam_roll_rad, ip - tr.cam_pitch_rad, *f.ref.offset))  # fmt: skip

    run_scenario(sc, seed=a.seed, on_tick=on_tick)
    r = np.array(rows)
    t = r[:, 0] - r[0, 0]
    print(f"{sc.name} seed {sc.seed if a.seed is None else a.seed}: {len(refs)} references "
          f"({dict(collections.Counter(w for _, w in refs))})")  # fmt: skip
    print(" second   fusion err (mrad)   IMU err (mrad)   ref offset (mrad)")
    for lo in np.arange(0.0, min(a.until, float(t[-1])), 1.0):
        k = (t >= lo) & (t < lo + 1) & np.isfinite(r[:, 1])
        if not k.any():
            continue
        m = r[k, 1:].mean(0) * 1e3
        print(f"{lo:6.0f}   {m[0]:+7.1f}/{m[1]:+6.1f}    {m[2]:+7.1f}/{m[3]:+6.1f}"
              f"   {m[4]:+6.1f}/{m[5]:+5.1f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
