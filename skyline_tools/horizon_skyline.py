"""Skyline roll on the real Horizon-UAV `test` split (measurement only): the skyline cue's
line fit against atan(slope) of the label, on the ground-truth masks (pure geometry) and
on the shipped segmenter's masks."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "horizon_uav"


def roll_errors(root: Path = DATA, segmenter=None, limit: int | None = None) -> np.ndarray:
    """|Δ roll| in degrees per test image (90° where no line was found)."""
    import cv2

    from firmware_app.estimation.geometry import PinholeCamera
    from firmware_app.estimation.skyline import SkylineTracker

    names = json.loads((root / "split.json").read_text())["test"][:limit]
    labels = {}
    for line in (root / "label.csv").read_text().splitlines()[1:]:
        f, s, _o = line.split(",")
        labels[f] = float(s)
    rng = np.random.default_rng(0)
    errs = []
    for n in names:
        if segmenter is None:
            m = cv2.imread(str(root / "masks" / "sky" / (Path(n).stem + ".png")), 0)
            prob = (m > 127).astype(np.float32)
            h, w = m.shape
            gray = None
        else:
            bgr = cv2.imread(str(root / "images" / n))
            h, w = bgr.shape[:2]
            rgb = np.ascontiguousarray(bgr[..., ::-1])
            prob = segmenter(rgb).prob
            gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        trk = SkylineTracker(PinholeCamera.from_fovy(math.radians(60), w, h))
        fit = trk.fit(0, prob, gray, rng)
        if fit is None:
            errs.append(90.0)
            continue
        errs.append(abs(math.degrees(math.atan(fit.m) - math.atan(labels[n]))))
    return np.array(errs)


def summary(e: np.ndarray) -> dict:
    return {
        "n": len(e),
        "median_deg": float(np.median(e)),
        "mean_deg": float(np.mean(e)),
        "p90_deg": float(np.percentile(e, 90)),
        "worst_deg": float(np.max(e)),
    }
