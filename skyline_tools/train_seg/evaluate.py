"""Evaluate a segmenter ONNX model on a Horizon-UAV-style folder.

Per image: mask IoU (sky) at the label resolution, and the horizon line in Hesse form
(θ, ρ): a least-squares fit to the predicted mask's sky/ground boundary against the
`label.csv` line y = slope·x + offset·H. A frame passes when |Δθ| < 5° and |Δρ|/H < 5%
(the Horizon-UAV evaluation convention). ρ is measured from the image centre.
"""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path

import numpy as np

from firmware_app.estimation.skyline import clean_mask
from skyline_tools.train_seg.data import list_pairs, split_names


def boundary_points(sky: np.ndarray) -> np.ndarray:
    """(x, y) of the sky/ground boundary of a (cleaned) mask: per column, the first ground
    pixel below the sky that touches the top edge."""
    h, w = sky.shape
    pts = []
    for x in range(w):
        col = sky[:, x]
        if not col[0] or col.all():
            continue
        y = int(np.argmin(col))  # first ground pixel from the top
        pts.append((x + 0.5, float(y)))
    return np.array(pts, dtype=float).reshape(-1, 2)


def fit_line(pts: np.ndarray) -> tuple[float, float] | None:
    """Least-squares y = a·x + b (as the labels were made); None with too few points."""
    if len(pts) < 5:
        return None
    a, b = np.polyfit(pts[:, 0], pts[:, 1], 1)
    return float(a), float(b)


def hesse(slope: float, intercept: float, w: int, h: int) -> tuple[float, float]:
    """(θ, ρ): θ the line's angle (rad), ρ the signed distance of the image centre."""
    theta = math.atan(slope)
    cx, cy = w / 2.0, h / 2.0
    rho = (slope * cx - cy + intercept) / math.sqrt(1 + slope * slope)
    return theta, rho


def read_labels(root: Path) -> dict[str, tuple[float, float]]:
    out = {}
    with open(root / "label.csv", newline="") as f:
        for row in csv.DictReader(f):
            out[row["filename"]] = (float(row["slope"]), float(row["offset"]))
    return out


def score_pairs(logits_of, pairs, labels: dict[str, tuple[float, float]]) -> dict:
    """Score `logits_of(rgb uint8 H×W×3) -> sky logit map` (any size: resized bilinearly to
    the label resolution) on (image, mask) pairs. Shared by `evaluate` (an ONNX model) and
    training's real hold-out (torch weights), so both report the same metrics."""
    import cv2

    ious, dtheta, drho, passes = [], [], [], []
    inter_sum = union_sum = 0
    per = []
    for img_p, mask_p in pairs:
        bgr = cv2.imread(str(img_p))
        gt = cv2.imread(str(mask_p), cv2.IMREAD_GRAYSCALE) > 127
        h, w = gt.shape
        z = logits_of(np.ascontiguousarray(bgr[..., ::-1]))
        zf = cv2.resize(z.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
        pred = zf > 0
        u = int((pred | gt).sum())
        inter = int((pred & gt).sum())
        inter_sum += inter
        union_sum += u
        iou = 1.0 if u == 0 else inter / u
        ious.append(iou)
        rec = {"file": img_p.name, "iou": iou, "inter": inter, "union": u}
        if img_p.name in labels:
            s_gt, off = labels[img_p.name]
            th_gt, rho_gt = hesse(s_gt, off * h, w, h)
            fit = fit_line(boundary_points(clean_mask(pred)))
            if fit is None:
                dt, dr = 90.0, 1.0
            else:
                th, rho = hesse(fit[0], fit[1], w, h)
                dt = abs(math.degrees(th - th_gt))
                dt = min(dt, 180 - dt)
                dr = abs(rho - rho_gt) / h
            dtheta.append(dt)
            drho.append(dr)
            ok = dt < 5.0 and dr < 0.05
            passes.append(ok)
            rec.update(dtheta_deg=dt, drho_norm=dr, passed=ok)
        per.append(rec)
    dth = np.array(dtheta) if dtheta else np.array([np.nan])
    return {
        "n": len(pairs),
        "iou_mean": float(np.mean(ious)),
        "iou_dataset": inter_sum / max(union_sum, 1),  # Σ∩ / Σ∪ over the set (PASCAL VOC style)
        "pass_rate": float(np.mean(passes)) if passes else float("nan"),
        "angle_err_deg_mean": float(np.mean(dth)),
        "angle_err_deg_median": float(np.median(dth)),
        "angle_err_deg_p90": float(np.percentile(dth, 90)),
        "rho_err_norm_mean": float(np.mean(drho)) if drho else float("nan"),
        "per_image": per,
    }


def evaluate(
    model_path: str,
    data: str,
    split: str | None = "test",
    limit: int | None = None,
    latency_runs: int = 200,
) -> dict:
    import cv2

    from firmware_app.estimation.segmenter import Segmenter

    root = Path(data)
    names = None
    if split:
        names = split_names(root, split)
    pairs = list_pairs(root, names)
    if limit:
        pairs = pairs[:limit]
    labels = read_labels(root) if (root / "label.csv").exists() else {}
    seg = Segmenter(model_path)
    res = score_pairs(seg.logits, pairs, labels)
    x = np.ascontiguousarray(cv2.imread(str(pairs[0][0]))[..., ::-1])
    for _ in range(10):
        seg.logits(x)
    times = []
    for _ in range(latency_runs):
        t = time.perf_counter()
        seg.logits(x)
        times.append(time.perf_counter() - t)
    per = res.pop("per_image")
    return {
        **res,
        "latency_ms_median": float(np.median(times) * 1000),
        "providers": seg.providers,
        "per_image": per,
    }
