"""Registration of a user's two clouds at any scale and in any units, with a verdict:
what `register` runs for `icp`, `surfel` and `surfel+icp`.

Scale. Every grid, radius and tolerance below is a multiple of the voxel, and the voxel is
a fixed share of the clouds' extent (1/VOXELS_PER_EXTENT, or the `--voxel` a user gives),
so a bunny in millimetres and the same bunny in metres give the same pose. The learned
model is the exception: it was trained on rooms in metres and on procedural objects about
2 m across (registration/config.py), so cloud files are brought to that size before it
sees them (`scale`: MODEL_EXTENT_M / extent, or MODEL_VOXEL_M / voxel), and the
translation it returns is brought back. RGB-D frames are metric by construction (depth in
metres from a room-scale sensor): they are not rescaled, and their voxel is 5 cm.

Verdict. A registration that did not converge is reported as failed, never as a pose that
looks plausible: `converged` is False with the `reason`, and the CLI exits
EXIT_NOT_CONVERGED. The tests, on the final full-resolution ICP at 2 voxels:
- the overlap: fewer than MIN_FITNESS of the source points found the target;
- the fit: the inlier RMSE is above MAX_RMSE_VOXELS voxels (a right pose on a voxel grid
  sits near 0.5 voxel; a pose that only touches the other cloud spreads to the radius);
- for `icp`, the iterations ran out before the step fell below tolerance;
- for `surfel+icp` with both sensors known (RGB-D frames), no candidate passed the
  free-space check (register.py).
The thresholds come from the committed cases (bench/register_cases.py): the right poses'
and the wrong ones' figures are printed there.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from offline_geometry.common.points import voxel_down

EXIT_NOT_CONVERGED = 3  # the inputs were fine, no pose passed the checks (exit 2: bad input)
VOXELS_PER_EXTENT = 50  # default voxel: 1/50 of the clouds' extent
MODEL_EXTENT_M = 2.0  # the learned model sees cloud files at this extent
MODEL_VOXEL_M = MODEL_EXTENT_M / VOXELS_PER_EXTENT
RGBD_VOXEL_M = 0.05  # metric inputs (RGB-D frames): the grid the model's benchmark uses
MIN_FITNESS = 0.25
MAX_RMSE_VOXELS = 0.8


def extent(pts: np.ndarray) -> float:
    """The cloud's size: its largest axis-aligned spread between the 1st and 99th
    percentiles (a few stray points do not set the scale)."""
    lo, hi = np.percentile(pts, [1.0, 99.0], axis=0)
    return float((hi - lo).max())


@dataclass
class CloudRegistration:
    T: np.ndarray  # p_tgt = T · p_src, in the inputs' units
    fitness: float
    inlier_rmse: float  # in the inputs' units
    converged: bool
    reason: str | None  # why it is not converged (None when it is)
    voxel: float  # in the inputs' units
    model_scale: float  # what the learned model's positions were multiplied by (1: none)
    details: dict = field(default_factory=dict)

    def as_json(self) -> dict:
        return {
            "T": self.T.tolist(),
            "converged": self.converged,
            "reason": self.reason,
            "fitness": self.fitness,
            "inlier_rmse": self.inlier_rmse,
            "voxel": self.voxel,
            "model_scale": self.model_scale,
            **self.details,
        }


def verdict(
    fitness: float, rmse: float, voxel: float, extra: str | None = None
) -> tuple[bool, str | None]:
    reasons = []
    if not np.isfinite(fitness) or fitness < MIN_FITNESS:
        reasons.append(f"fitness {fitness:.3f} < {MIN_FITNESS} (too little overlap)")
    if not np.isfinite(rmse) or rmse > MAX_RMSE_VOXELS * voxel:
        reasons.append(f"inlier RMSE {rmse / voxel:.2f} voxels > {MAX_RMSE_VOXELS}")
    if extra:
        reasons.append(extra)
    return (not reasons), ("; ".join(reasons) or None)


def register_clouds(
    src: np.ndarray,
    tgt: np.ndarray,
    method: str = "surfel+icp",
    *,
    voxel: float | None = None,
    max_dist: float | None = None,
    init: np.ndarray | None = None,
    model=None,
    top_k: int | None = None,
    surfels=None,
    metric: bool = False,
    viewpoints: tuple = (None, None),
) -> CloudRegistration:
    """Register `src` onto `tgt` (N×3, same units). `model` is a LearnedRegistration
    (needed for surfel and surfel+icp; `check-only` is their check without it, the
    benchmark's ablation); `surfels(pts, n, voxel)` → (src, tgt) Surfels overrides
    the cloud surfels (RGB-D frames: SLIC on the colour image). `metric`: the inputs are
    in metres at room scale (RGB-D), the model sees them as they are."""
    from offline_geometry.registration.icp import estimate_normals, evaluate, icp_point_to_plane
    from offline_geometry.registration.register import TOL_PER_VOXEL

    ext = max(extent(src), extent(tgt))
    if not ext > 0:
        from offline_geometry.common.io import GeometryInputError

        raise GeometryInputError("the clouds have no extent (all points coincide)")
    if not voxel:
        voxel = RGBD_VOXEL_M if metric else ext / VOXELS_PER_EXTENT
    voxel = float(voxel)
    s, t = voxel_down(src, voxel), voxel_down(tgt, voxel)
    radius = max_dist or 2.0 * voxel
    details: dict = {"method": method, "extent": ext}
    extra = None
    if method == "icp":
        res = icp_point_to_plane(
            s, t, estimate_normals(t), init, max_dist=radius, max_iter=60, tol=TOL_PER_VOXEL * voxel
        )
        T, fitness, rmse = res.T, res.fitness, res.inlier_rmse
        details["iterations"] = res.iterations
        if not res.converged:
            extra = f"ICP did not settle in {res.iterations} iterations"
        scale = 1.0
    elif method == "check-only":  # the ablation: the same search and verdict, no model
        from offline_geometry.registration.register import TOP_K, check_only

        r = check_only(
            s,
            t,
            voxel,
            top_k or TOP_K,
            src_viewpoint=viewpoints[0],
            tgt_viewpoint=viewpoints[1],
            accept=lambda f, e: verdict(f, e, voxel)[0],
        )
        T, fitness, rmse, scale = r.T, r.fitness, r.inlier_rmse, 1.0
        details["hypothesis"] = r.hypothesis
        if r.consistent is False:
            extra = "no candidate passed the free-space check"
    else:
        from offline_geometry.registration.register import TOP_K, cloud_surfels

        scale = 1.0 if metric else MODEL_VOXEL_M / voxel
        n = model.n_surfels
        if surfels is not None:
            ss, st = surfels(n, voxel)
        else:
            ss, st = cloud_surfels(src, n, voxel), cloud_surfels(tgt, n, voxel)
        r = model.register(
            ss,
            st,
            s,
            t,
            voxel=voxel,
            refine=method == "surfel+icp",
            top_k=top_k or TOP_K,
            scale=scale,
            src_viewpoint=viewpoints[0],
            tgt_viewpoint=viewpoints[1],
            accept=lambda f, e: verdict(f, e, voxel)[0],
        )
        T = r.T
        if method == "surfel":  # scored like ICP's result, on the same clouds
            from scipy.spatial import cKDTree

            fitness, rmse = evaluate(s, cKDTree(t), T, radius)
        else:
            fitness, rmse = r.fitness, r.inlier_rmse
        details.update(hypothesis=r.hypothesis, group_scores=r.scores)
        if r.consistent is not None:
            details.update(free_space_violation=r.violation, free_space_consistent=r.consistent)
            if not r.consistent:
                extra = "no candidate passed the free-space check"
    ok, reason = verdict(fitness, rmse, voxel, extra)
    return CloudRegistration(T, fitness, rmse, ok, reason, voxel, scale, details)
