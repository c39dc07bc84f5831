"""Point-to-plane ICP (numpy + scipy cKDTree), the refinement after the learned estimate
and the "ICP from identity" baseline of issue 8.

Each iteration matches every source point to its nearest target point within
`max_dist`, and solves the linearised point-to-plane problem
min Σ ((R p + t − q) · n_q)² for a small rotation ω and translation t (Gauss-Newton on
SE(3), Low 2004), with a Huber weight on the residual so a few wrong matches cannot pull
it. `fitness` and `inlier_rmse` are Open3D's: the fraction of source points with a match
within `max_dist`, and the RMS distance of those matches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from offline_geometry.common.se3 import so3_exp, transform


@dataclass
class IcpResult:
    T: np.ndarray
    fitness: float
    inlier_rmse: float
    iterations: int
    converged: bool


def estimate_normals(pts: np.ndarray, k: int = 16, viewpoint: np.ndarray | None = None):
    """Unit normals from the smallest principal axis of each point's k neighbours,
    oriented towards `viewpoint` (default: the origin, a scanner's position)."""
    k = max(3, min(k, len(pts)))
    _, idx = cKDTree(pts).query(pts, k=k)
    nb = pts[idx]  # N×k×3
    c = nb - nb.mean(1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", c, c)
    _, vec = np.linalg.eigh(cov)
    n = vec[:, :, 0]
    vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, np.float64)
    flip = np.einsum("ni,ni->n", n, vp - pts) < 0
    n[flip] *= -1
    return n


def evaluate(src: np.ndarray, tgt_tree: cKDTree, T: np.ndarray, max_dist: float):
    d, _ = tgt_tree.query(transform(T, src), distance_upper_bound=max_dist)
    ok = np.isfinite(d)
    fit = float(ok.mean()) if len(d) else 0.0
    rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else 0.0
    return fit, rmse


def icp_point_to_plane(
    src: np.ndarray,
    tgt: np.ndarray,
    tgt_normals: np.ndarray | None = None,
    init: np.ndarray | None = None,
    max_dist: float = 0.05,
    max_iter: int = 50,
    tol: float = 1e-6,
    huber: float | None = None,
) -> IcpResult:
    if tgt_normals is None:
        tgt_normals = estimate_normals(tgt)
    T = np.eye(4) if init is None else np.array(init, np.float64)
    tree = cKDTree(tgt)
    delta = huber if huber is not None else max_dist / 3.0
    converged = False
    it = 0
    while it < max_iter:
        it += 1
        p = transform(T, src)
        d, j = tree.query(p, distance_upper_bound=max_dist)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            break
        p, q, n = p[ok], tgt[j[ok]], tgt_normals[j[ok]]
        r = np.einsum("ni,ni->n", p - q, n)
        a = np.concatenate([np.cross(p, n), n], 1)  # d r / d (ω, t)
        w = np.where(np.abs(r) <= delta, 1.0, delta / np.maximum(np.abs(r), 1e-12))
        H = (a * w[:, None]).T @ a
        g = (a * w[:, None]).T @ r
        try:
            x = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        dT = np.eye(4)
        dT[:3, :3] = so3_exp(x[:3])
        dT[:3, 3] = x[3:]
        T = dT @ T
        if np.linalg.norm(x) < tol:
            converged = True
            break
    fit, rmse = evaluate(src, tree, T, max_dist)
    return IcpResult(T, fit, rmse, it, converged)
