"""Scores of a reconstructed mesh: against a ground-truth mesh (Chamfer, F-score, normal
consistency) and against depth withheld from the fit. The pipeline reports them and the
benchmark tabulates them."""

from __future__ import annotations

import numpy as np

from offline_geometry.common.metrics import sample_surface, surface_metrics
from offline_geometry.reconstruction.render import render_depth
from offline_geometry.reconstruction.tsdf import Mesh


def mesh_scores(mesh: Mesh, gt_v, gt_f, tau: float, n: int = 200_000) -> dict:
    """Surface metrics of `mesh` against the ground truth (gt_v, gt_f) at distance tau."""
    rng = np.random.default_rng(0)
    p, pn = sample_surface(mesh.vertices, mesh.faces, n, rng)
    g, gn = sample_surface(gt_v, gt_f, n, rng)
    return surface_metrics(p, g, tau, pred_normals=pn, gt_normals=gn)


def withheld_depth(mesh: Mesh, frames, K, hw) -> dict:
    """The mesh's depth rendered at the withheld poses against the real depth: the median
    absolute error over pixels valid in both, and the coverage (the share of the real
    depth's valid pixels where the mesh has a surface; a mesh that covers little could
    otherwise score a small error)."""
    errs, n_real, n_both = [], 0, 0
    for f in frames:
        d = render_depth(mesh.vertices, mesh.faces, K, f.pose, hw)
        real = f.depth_m > 0
        both = (d > 0) & real
        n_real += int(real.sum())
        n_both += int(both.sum())
        errs.append(np.abs(d[both] - f.depth_m[both]))
    e = np.concatenate(errs)
    return {
        "depth_err_median_m": float(np.median(e)) if len(e) else float("nan"),
        "depth_coverage": n_both / max(n_real, 1),
    }


def sampling_floor(gt_v, gt_f, n: int = 200_000) -> float:
    """The Chamfer a perfect mesh scores: two independent n-sample sets of the ground truth
    against each other (the nearest-sample distance never reaches 0; ≈ 0.27 mm on the
    bunny at 200k samples). Read every Chamfer here against it."""
    rng = np.random.default_rng(1)
    p, _ = sample_surface(gt_v, gt_f, n, rng)
    g, _ = sample_surface(gt_v, gt_f, n, rng)
    return float(surface_metrics(p, g, 1.0)["chamfer"])
