"""Point-to-plane ICP (numpy + scipy cKDTree), the refinement after the learned estimate
and the "ICP from identity" baseline.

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

# a tree query of fewer points than this runs on one thread: below it the thread pool's
# start-up costs more than it saves (8 hypotheses × 800 points: 0.17 s on one, 0.23 s on
# both cores of this machine; 8 × 3 500: 0.77 s on one, 0.68 s on both)
PARALLEL_QUERY_MIN = 20_000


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
    T0 = np.eye(4) if init is None else np.asarray(init, np.float64)
    r = icp_point_to_plane_batch(
        src, tgt, tgt_normals, T0[None], max_dist, max_iter, tol, huber, cKDTree(tgt)
    )
    return IcpResult(
        r.T[0],
        float(r.fitness[0]),
        float(r.inlier_rmse[0]),
        int(r.iterations[0]),
        bool(r.converged[0]),
    )


@dataclass
class IcpBatchResult:
    T: np.ndarray  # K×4×4
    fitness: np.ndarray  # K
    inlier_rmse: np.ndarray  # K
    iterations: np.ndarray  # K
    converged: np.ndarray  # K bool


def icp_point_to_plane_batch(
    src: np.ndarray,
    tgt: np.ndarray,
    tgt_normals: np.ndarray,
    inits: np.ndarray,
    max_dist: float = 0.05,
    max_iter: int = 50,
    tol: float = 1e-6,
    huber: float | None = None,
    tree: cKDTree | None = None,
) -> IcpBatchResult:
    """The same ICP from K initial poses (K×4×4) at once: each iteration moves the
    hypotheses still running with one tree query for all of them and K 6×6 solves, so
    checking many hypotheses costs numpy calls per iteration, not per hypothesis. A
    hypothesis stops when its step is below `tol` or it has fewer than 6 matches."""
    tree = cKDTree(tgt) if tree is None else tree
    T = np.array(inits, np.float64).reshape(-1, 4, 4)
    K, M = len(T), len(src)
    delta = huber if huber is not None else max_dist / 3.0
    running = np.ones(K, bool)
    converged = np.zeros(K, bool)
    iters = np.zeros(K, int)
    for _ in range(max_iter):
        act = np.flatnonzero(running)
        if not len(act) or M == 0:
            break
        iters[act] += 1
        p = np.einsum("kij,mj->kmi", T[act, :3, :3], src) + T[act, None, :3, 3]
        workers = -1 if p.shape[0] * p.shape[1] >= PARALLEL_QUERY_MIN else 1
        d, j = tree.query(p.reshape(-1, 3), distance_upper_bound=max_dist, workers=workers)
        ok = np.isfinite(d).reshape(len(act), M)
        j = np.where(ok.ravel(), j, 0).reshape(len(act), M)
        q, n = tgt[j], tgt_normals[j]
        r = np.einsum("kmi,kmi->km", p - q, n)
        a = np.concatenate([np.cross(p, n), n], -1)  # d r / d (ω, t)
        w = np.where(np.abs(r) <= delta, 1.0, delta / np.maximum(np.abs(r), 1e-12)) * ok
        aw = a * w[..., None]
        H = aw.transpose(0, 2, 1) @ a + 1e-9 * np.eye(6)
        g = np.einsum("kmi,km->ki", aw, r)
        few = ok.sum(1) < 6
        try:
            x = -np.linalg.solve(H, g[..., None])[..., 0]
        except np.linalg.LinAlgError:  # a singular system: those hypotheses stop
            x = np.zeros_like(g)
            for i in range(len(act)):
                try:
                    x[i] = -np.linalg.solve(H[i], g[i])
                except np.linalg.LinAlgError:
                    few[i] = True
        x[few] = 0.0
        for i, k in enumerate(act):
            if few[i]:
                continue
            dT = np.eye(4)
            dT[:3, :3] = so3_exp(x[i, :3])
            dT[:3, 3] = x[i, 3:]
            T[k] = dT @ T[k]
        small = np.linalg.norm(x, axis=1) < tol
        converged[act[small & ~few]] = True
        running[act[small | few]] = False
    fit, rmse = np.zeros(K), np.zeros(K)
    for k in range(K):
        fit[k], rmse[k] = evaluate(src, tree, T[k], max_dist)
    return IcpBatchResult(T, fit, rmse, iters, converged)
