"""The velocity-aided IMU level through one lockstep sim run, half a second at a time: the
aided accelerometer's vertical (the matched vertical with a flight controller on the link)
against the camera's true attitude (its mean, and its spread about that mean within the
half second), the aided
Madgwick level's error, and the boosted start's disagreement (AHRS_BOOST_AP). Where
bench/fusion_trace.py looks at the fusion, this one looks at what the IMU's level is
corrected by: on the field profile the propellers' vibration, aliased by the BNO055's
100 Hz output, is in it.

    python bench/aided_vertical.py demo --seed 42 [--profile ideal] [--calibrated] [--until 10]
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str]) -> int:
    from fusion_trace import load_rig, rig_parser

    from firmware_app.estimation.geometry import roll_pitch_from_up
    from skyline_sim.hil import run_scenario

    a = rig_parser(__doc__, 10.0, "seconds to run").parse_args(argv)
    sc = load_rig(a)
    rows, hooked = [], {}

    def on_tick(tick, app, world) -> None:
        path = app.imu
        if not hooked:
            orig = path._aided_accel

            def traced(*args, **kw):
                hooked["aided"] = out = orig(*args, **kw)
                return out

            path._aided_accel = traced
            hooked["on"] = True
        aided, tr = hooked.get("aided"), world.truth_sample()
        ar = ap_ = math.nan
        if aided is not None and np.linalg.norm(aided) > 1e-6:
            ar, ap_ = roll_pitch_from_up(aided / np.linalg.norm(aided))
        mr, mp = path.madgwick.roll_pitch()
        dis = path._disagree if path._disagree is not None else math.nan
        rows.append((world.t_ns * 1e-9, ar - tr.cam_roll_rad, ap_ - tr.cam_pitch_rad,
                     mr - tr.cam_roll_rad, mp - tr.cam_pitch_rad, dis))  # fmt: skip

    run_scenario(sc, seed=a.seed, duration_s=a.until, on_tick=on_tick)
    r = np.array(rows)
    t = r[:, 0] - r[0, 0]
    seed = sc.seed if a.seed is None else a.seed
    print(f"{sc.name} seed {seed}, {sc.realism.profile} profile: mrad")
    print("   s   aided vertical: mean r/p   sd    aided level: r/p   boost disagreement")
    for lo in np.arange(0.0, a.until, 0.5):
        q = r[(t >= lo) & (t < lo + 0.5)]
        if not np.isfinite(q[:, 1]).any():
            continue
        m = np.nanmean(q[:, 1:], axis=0) * 1e3
        sd = float(np.sqrt(np.nanvar(q[:, 1]) + np.nanvar(q[:, 2]))) * 1e3  # about the mean
        print(f"{lo:5.1f}   {m[0]:+7.1f}/{m[1]:+7.1f}   {sd:6.1f}   {m[2]:+7.1f}/{m[3]:+7.1f}"
              f"   {m[4]:7.1f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
