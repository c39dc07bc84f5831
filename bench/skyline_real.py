"""Skyline roll on the real Horizon-UAV `test` split (381 images, measurement only), on the
ground-truth masks and on the shipped segmenter's masks; the issue's targets (median ≤
0.3° and ≤ 1.0°) are the peers."""

from __future__ import annotations

from firmware_app.estimation.segmenter import Segmenter
from skyline_tools.horizon_skyline import DATA, roll_errors, summary

if __name__ == "__main__":
    if not DATA.exists():
        raise SystemExit(f"no data at {DATA}")
    for name, seg, target in (
        ("ground-truth masks", None, 0.3),
        ("segmenter masks", Segmenter(), 1.0),
    ):
        s = summary(roll_errors(segmenter=seg))
        print(
            f"{name:<20} n={s['n']} median {s['median_deg']:.3f}° mean {s['mean_deg']:.3f}° "
            f"p90 {s['p90_deg']:.3f}° worst {s['worst_deg']:.2f}°; median/target "
            f"{s['median_deg'] / target:.2f}"
        )
