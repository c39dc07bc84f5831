"""Evaluation metrics shared by the offline_geometry benchmarks.

Depth maps follow the DDFF-12 evaluation (Hazirbas et al. 2018, its `eval`
code): RMSE, logRMSE, absRel, sqrRel, Bump and the δ accuracies, all over the valid
ground-truth pixels only. Every number here is computed on whatever the caller passes; the
focal-stack benchmark passes **metric depth in metres** (not disparity), and says so.
"""

from __future__ import annotations

import numpy as np

BUMP_CAP = 0.05  # DDFF-12: min(‖H‖_F, 0.05), then × 100


def _scharr_hessian_norm(diff: np.ndarray) -> np.ndarray:
    """‖Hessian(diff)‖_F per pixel, with Scharr derivatives (as DDFF-12's bump metric)."""
    import cv2

    d = diff.astype(np.float64)
    dx = cv2.Scharr(d, cv2.CV_64F, 1, 0)
    dy = cv2.Scharr(d, cv2.CV_64F, 0, 1)
    dxx = cv2.Scharr(dx, cv2.CV_64F, 1, 0)
    dxy = cv2.Scharr(dx, cv2.CV_64F, 0, 1)
    dyx = cv2.Scharr(dy, cv2.CV_64F, 1, 0)
    dyy = cv2.Scharr(dy, cv2.CV_64F, 0, 1)
    return np.sqrt(dxx**2 + dxy**2 + dyx**2 + dyy**2)


def depth_metrics(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> dict:
    """DDFF-12 metrics of `pred` against `gt` over `valid` (default: finite gt > 0).

    RMSE = √mean(Δ²); logRMSE = √mean((log p − log g)²); absRel = mean(|Δ|/g);
    sqrRel = mean(Δ²/g); Bump = mean(min(‖H(Δ)‖_F, 0.05))·100 (Scharr Hessian of
    Δ = pred − gt, invalid pixels set to 0 before differentiation); δ_k = % of pixels with
    max(p/g, g/p) < 1.25^k. Predictions are clipped to ≥ 1e-6 for the log and ratios.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    if valid is None:
        valid = np.isfinite(gt) & (gt > 0)
    valid = valid & np.isfinite(pred)
    n = int(valid.sum())
    if n == 0:
        raise ValueError("no valid ground-truth pixel to score")
    p = np.maximum(pred[valid], 1e-6)
    g = gt[valid]
    d = p - g
    ratio = np.maximum(p / g, g / p)
    diff = np.where(valid, np.nan_to_num(pred) - np.nan_to_num(gt), 0.0)
    bump = np.minimum(_scharr_hessian_norm(diff)[valid], BUMP_CAP).mean() * 100.0
    return {
        "rmse": float(np.sqrt(np.mean(d**2))),
        "log_rmse": float(np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2))),
        "abs_rel": float(np.mean(np.abs(d) / g)),
        "sqr_rel": float(np.mean(d**2 / g)),
        "bump": float(bump),
        "delta1": float(np.mean(ratio < 1.25) * 100),
        "delta2": float(np.mean(ratio < 1.25**2) * 100),
        "delta3": float(np.mean(ratio < 1.25**3) * 100),
        "n_pixels": n,
    }


def mean_metrics(rows: list[dict]) -> dict:
    """Per-image metrics averaged over images (DDFF-12 reports the mean over the test set)."""
    if not rows:
        return {}
    keys = [k for k in rows[0] if k != "n_pixels"]
    out = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    out["n_images"] = len(rows)
    return out


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two equal-length samples (average ranks for ties)."""
    from scipy.stats import spearmanr

    a, b = np.ravel(a), np.ravel(b)
    if a.size != b.size or a.size < 3:
        raise ValueError("spearman needs two samples of the same length ≥ 3")
    return float(spearmanr(a, b).statistic)


# ---- surfaces: DTU-style Chamfer, Tanks-and-Temples F1, normal consistency ----


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """`n` points uniformly by area on a triangle mesh, and the face normals at them."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        raise ValueError("the mesh has no faces to sample")
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    if area.sum() <= 0:
        raise ValueError("the mesh has zero area")
    idx = rng.choice(len(f), n, p=area / area.sum())
    r1, r2 = rng.uniform(size=(2, n))
    s = np.sqrt(r1)
    pts = (1 - s)[:, None] * a[idx] + (s * (1 - r2))[:, None] * b[idx] + (s * r2)[:, None] * c[idx]
    nrm = cross[idx] / np.maximum(np.linalg.norm(cross[idx], axis=1, keepdims=True), 1e-30)
    return pts, nrm


def surface_metrics(
    pred_pts: np.ndarray,
    gt_pts: np.ndarray,
    tau: float,
    outlier_cut: float | None = None,
    pred_normals: np.ndarray | None = None,
    gt_normals: np.ndarray | None = None,
) -> dict:
    """Point-sample metrics between a prediction and the ground truth, both ≥ 100k samples
    of their surfaces in the same units.

    accuracy = mean nearest distance pred → gt, completeness = gt → pred, each over the
    distances ≤ `outlier_cut` (DTU's evaluation drops farther ones; default 20·τ), and
    chamfer = their mean; precision / recall = % within τ each way and F1 their harmonic
    mean (Tanks and Temples); normal consistency = mean |n_p · n_g| of nearest pairs, both
    ways (when normals are given)."""
    from scipy.spatial import cKDTree

    p = np.asarray(pred_pts, dtype=np.float64)
    g = np.asarray(gt_pts, dtype=np.float64)
    if len(p) == 0 or len(g) == 0:
        raise ValueError("empty point sample: nothing to compare")
    cut = 20.0 * tau if outlier_cut is None else outlier_cut
    d_pg, i_pg = cKDTree(g).query(p, workers=-1)
    d_gp, i_gp = cKDTree(p).query(g, workers=-1)
    acc = float(d_pg[d_pg <= cut].mean()) if (d_pg <= cut).any() else float("inf")
    comp = float(d_gp[d_gp <= cut].mean()) if (d_gp <= cut).any() else float("inf")
    prec = float(np.mean(d_pg < tau))
    rec = float(np.mean(d_gp < tau))
    out = {
        "accuracy": acc,
        "completeness": comp,
        "chamfer": 0.5 * (acc + comp),
        "precision": prec,
        "recall": rec,
        "f1": 0.0 if prec + rec == 0 else 2 * prec * rec / (prec + rec),
        "tau": tau,
        "outlier_cut": cut,
        "outliers_pred": float(np.mean(d_pg > cut)),
        "outliers_gt": float(np.mean(d_gp > cut)),
        "n_pred": len(p),
        "n_gt": len(g),
    }
    if pred_normals is not None and gt_normals is not None:
        a = np.abs(np.sum(pred_normals * gt_normals[i_pg], axis=1)).mean()
        b = np.abs(np.sum(gt_normals * pred_normals[i_gp], axis=1)).mean()
        out["normal_consistency"] = float(0.5 * (a + b))
    return out


def mesh_scores(mesh, gt_v, gt_f, tau: float, n: int = 200_000) -> dict:
    """Surface metrics of `mesh` (.vertices, .faces) against the ground truth mesh
    (gt_v, gt_f) at distance tau."""
    rng = np.random.default_rng(0)
    p, pn = sample_surface(mesh.vertices, mesh.faces, n, rng)
    g, gn = sample_surface(gt_v, gt_f, n, rng)
    return surface_metrics(p, g, tau, pred_normals=pn, gt_normals=gn)


def sampling_floor(gt_v, gt_f, n: int = 200_000) -> float:
    """The Chamfer a perfect mesh scores: two independent n-sample sets of the ground truth
    against each other (the nearest-sample distance never reaches 0; ≈ 0.27 mm on the
    bunny at 200k samples). Read every Chamfer here against it."""
    rng = np.random.default_rng(1)
    p, _ = sample_surface(gt_v, gt_f, n, rng)
    g, _ = sample_surface(gt_v, gt_f, n, rng)
    return float(surface_metrics(p, g, 1.0)["chamfer"])
