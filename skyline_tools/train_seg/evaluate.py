"""Evaluate a segmenter ONNX model on a Horizon-UAV-style folder.

Per image: mask IoU (sky) at the label resolution, and the horizon line in Hesse form
(θ, ρ): a least-squares fit to the predicted mask's sky/ground boundary against the
`label.csv` line y = slope·x + offset·H. A frame passes when |Δθ| < 5° and |Δρ|/H < 5%
(the Horizon-UAV evaluation convention). ρ is measured from the image centre.

Two post-processing rules are scored (issue 35), so no figure depends on the firmware's
`clean_mask` alone:
- `clean` (`clean_mask`, the firmware's): the largest sky region touching the top edge,
  the largest ground region, every other ground blob turned into sky;
- `weak` (`weak_mask`): the largest sky region touching the top edge, and the ground holes
  it encloses filled, nothing more: a ground blob that touches an edge of the frame stays.
The line fit, the pass rule and the angle errors are reported for both (keys `*_weak` for
the weak rule). The cloud error of an image: the share of its true sky pixels predicted
as ground in regions not connected to the true ground (error blobs with no true-ground
pixel within 1 px): bright clouds read as ground.
"""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path

import numpy as np

from firmware_app.estimation.skyline import clean_mask
from skyline_tools.train_seg.data import list_pairs, split_names


def weak_mask(sky: np.ndarray) -> np.ndarray:
    """The largest sky region touching the top edge, with the ground holes it encloses
    filled (ground regions that touch no edge of the frame), nothing more."""
    import cv2

    sky = np.asarray(sky, bool)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(sky.astype(np.uint8), connectivity=4)
    top = set(np.unique(lab[0][sky[0]]))
    if not top:
        return np.zeros_like(sky)
    s = lab == max(top, key=lambda i: stats[i, cv2.CC_STAT_AREA])
    n, lab = cv2.connectedComponents((~s).astype(np.uint8), connectivity=4)
    edge = set(np.unique(np.r_[lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    holes = np.isin(lab, [i for i in range(1, n) if i not in edge])
    return s | holes


def cloud_error(pred_sky: np.ndarray, gt_sky: np.ndarray) -> float:
    """The share of the true sky predicted as ground in blobs with no true-ground pixel
    within 1 px (not a boundary error: a cloud read as ground); 0 without true sky."""
    import cv2

    gt_sky = np.asarray(gt_sky, bool)
    n_sky = int(gt_sky.sum())
    if n_sky == 0:
        return 0.0
    err = gt_sky & ~np.asarray(pred_sky, bool)
    if not err.any():
        return 0.0
    near_ground = cv2.dilate((~gt_sky).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    n, lab = cv2.connectedComponents(err.astype(np.uint8), connectivity=4)
    touching = set(np.unique(lab[err & near_ground]))
    floating = np.isin(lab, [i for i in range(1, n) if i not in touching])
    return float(floating.sum() / n_sky)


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

    ious, clouds = [], []
    rules = {"clean": clean_mask, "weak": weak_mask}
    err = {r: {"dtheta": [], "drho": [], "passes": []} for r in rules}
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
        ce = cloud_error(pred, gt)
        clouds.append(ce)
        rec = {"file": img_p.name, "iou": iou, "inter": inter, "union": u, "cloud_error": ce}
        if img_p.name in labels:
            s_gt, off = labels[img_p.name]
            th_gt, rho_gt = hesse(s_gt, off * h, w, h)
            for rule, clean in rules.items():
                dt, dr = _line_error(clean(pred), th_gt, rho_gt, w, h)
                ok = dt < 5.0 and dr < 0.05
                e = err[rule]
                e["dtheta"].append(dt)
                e["drho"].append(dr)
                e["passes"].append(ok)
                sfx = "" if rule == "clean" else "_weak"
                rec.update({f"dtheta_deg{sfx}": dt, f"drho_norm{sfx}": dr, f"passed{sfx}": ok})
        per.append(rec)
    out = {
        "n": len(pairs),
        "iou_mean": float(np.mean(ious)),
        "iou_dataset": inter_sum / max(union_sum, 1),  # Σ∩ / Σ∪ over the set (PASCAL VOC style)
        "cloud_error_mean": float(np.mean(clouds)) if clouds else float("nan"),
        "cloud_error_p90": float(np.percentile(clouds, 90)) if clouds else float("nan"),
        "cloud_error_max": float(np.max(clouds)) if clouds else float("nan"),
    }
    for rule, e in err.items():
        sfx = "" if rule == "clean" else "_weak"
        dth = np.array(e["dtheta"]) if e["dtheta"] else np.array([np.nan])
        out.update(
            {
                f"pass_rate{sfx}": float(np.mean(e["passes"])) if e["passes"] else float("nan"),
                f"angle_err_deg_mean{sfx}": float(np.mean(dth)),
                f"angle_err_deg_median{sfx}": float(np.median(dth)),
                f"angle_err_deg_p90{sfx}": float(np.percentile(dth, 90)),
                f"rho_err_norm_mean{sfx}": float(np.mean(e["drho"])) if e["drho"] else float("nan"),
            }
        )
    out["per_image"] = per
    return out


def _line_error(sky: np.ndarray, th_gt: float, rho_gt: float, w: int, h: int):
    """(|Δθ| deg, |Δρ| / H) of the line fitted to a post-processed mask's boundary; (90, 1)
    when no line can be fitted."""
    fit = fit_line(boundary_points(sky))
    if fit is None:
        return 90.0, 1.0
    th, rho = hesse(fit[0], fit[1], w, h)
    dt = abs(math.degrees(th - th_gt))
    return min(dt, 180 - dt), abs(rho - rho_gt) / h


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
