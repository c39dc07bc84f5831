"""The vision front end's per-frame error, in the simulator and on real images, side by side.

The error of one frame: the angle between the skyline line fitted on the segmenter's mask
and the line fitted on the ground-truth mask of the same frame, with the same cleanup and
the same fit (`SkylineTracker.fit`). Real: the Horizon-UAV `test` split (381 images, its
hand-drawn sky masks; measurement only, the shipped segmenter is not chosen on it).
Simulated: frames of the HIL simulator with the field realism profile (skyline_sim/realism.py),
over mountains and hills with clouds and haze, at several seeds, their ground truth the
renderer's segmentation. Prints median and p90 of each, and the sim/real ratios (the goal:
both within [0.67, 1.5]: a simulator as hard as the field for the front end, not easier
and not harder).

    python bench/frontend_sim_vs_real.py                  # seeds 0-4, both worlds
    python bench/frontend_sim_vs_real.py --profile ideal  # the ideal renderer, for the ratio
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def line_angle_deg(prob: np.ndarray, cam, rng) -> float | None:
    from firmware_app.estimation.skyline import SkylineTracker

    fit = SkylineTracker(cam).fit(0, prob, None, rng)
    return None if fit is None else math.degrees(math.atan(fit.m))


def frame_error(pred: np.ndarray, truth: np.ndarray, cam, rng) -> float | None:
    """|Δ angle| (deg) of the two fits; 90 when the prediction gives no line and the
    truth does; None when the truth has no line (no horizon in view)."""
    t = line_angle_deg(truth, cam, rng)
    if t is None:
        return None
    p = line_angle_deg(pred, cam, rng)
    return 90.0 if p is None else abs(p - t)


def real_errors(seg) -> list[float]:
    import cv2

    from firmware_app.estimation.geometry import PinholeCamera
    from skyline_tools.horizon_skyline import DATA

    names = json.loads((DATA / "split.json").read_text())["test"]
    rng = np.random.default_rng(0)
    out = []
    for n in names:
        bgr = cv2.imread(str(DATA / "images" / n))
        m = cv2.imread(str(DATA / "masks" / "sky" / (Path(n).stem + ".png")), 0)
        if bgr is None or m is None:
            continue
        h, w = m.shape
        cam = PinholeCamera.from_fovy(math.radians(60), w, h)
        prob = seg(np.ascontiguousarray(bgr[..., ::-1])).prob
        if prob.shape != m.shape:
            prob = cv2.resize(prob, (w, h))
        e = frame_error(prob, (m > 127).astype(np.float32), cam, rng)
        if e is not None:
            out.append(e)
    return out


def sim_errors(seg, seeds, profile: str, every_s: float, duration: float) -> list[float]:
    from firmware_app.estimation.geometry import PinholeCamera
    from skyline_sim.hil import run_scenario
    from skyline_sim.scenario import parse_scenario, read_scenario_file

    out = []
    for base in ("gentle_field", "demo"):
        for seed in seeds:
            path, data = read_scenario_file(base)
            data["realism"] = {"profile": profile}
            data.setdefault("params", {})["FUS_VISION"] = 0  # frames only
            sc = parse_scenario(data, str(path))
            frames = []
            every = int(every_s * 200)

            def keep(tick, app, world, frames=frames, every=every):
                cam = world.camera
                if (
                    tick % every == 0
                    and tick > 200
                    and cam is not None
                    and cam._last_img is not None
                ):
                    frames.append((cam._last_img.copy(), cam.sky_mask()))

            run_scenario(sc, None, None, seed=seed, duration_s=duration, on_tick=keep)
            rng = np.random.default_rng(seed)
            for rgb, sky in frames:
                h, w = sky.shape
                cam = PinholeCamera.from_fovy(math.radians(sc.camera.fovy_deg), w, h)
                e = frame_error(seg(rgb).prob, sky.astype(np.float32), cam, rng)
                if e is not None:
                    out.append(e)
    return out


def main() -> None:
    from firmware_app.estimation.segmenter import Segmenter

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--profile", default="field", choices=["field", "ideal"])
    ap.add_argument("--every", type=float, default=1.0, help="s between sampled frames")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--json")
    a = ap.parse_args()
    seg = Segmenter()
    real = real_errors(seg)
    sim = sim_errors(seg, a.seeds, a.profile, a.every, a.duration)
    rows = {}
    for name, e in (("real (Horizon-UAV test)", real), (f"sim ({a.profile})", sim)):
        e = np.asarray(e)
        rows[name] = {
            "n": len(e),
            "median_deg": float(np.median(e)),
            "p90_deg": float(np.percentile(e, 90)),
        }
        row = rows[name]
        print(f"{name:<24} n={len(e):4d} median {row['median_deg']:.3f}° p90 {row['p90_deg']:.3f}°")
    r, s = rows["real (Horizon-UAV test)"], rows[f"sim ({a.profile})"]
    med, p90 = s["median_deg"] / r["median_deg"], s["p90_deg"] / r["p90_deg"]
    ok = all(0.67 <= x <= 1.5 for x in (med, p90))
    verdict = "met" if ok else "missed"
    print(f"sim/real: median {med:.2f}, p90 {p90:.2f} (goal within [0.67, 1.5]: {verdict})")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
