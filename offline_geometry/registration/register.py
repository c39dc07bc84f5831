"""Learned surfel registration, alone or followed by ICP: what `register --method surfel`
/ `surfel+icp` and `bench-registration` run.

- `LearnedRegistration(weights)` loads the model and its manifest (common/manifest.py;
  the config it was trained with gives the surfel count).
- `.hypotheses(src, tgt, k)`: the poses of the k best-scoring icosahedral group elements,
  each with the decoder's residual rotation and translation (model.py), best first.
- `.register(...)`: `surfel` is the best hypothesis as it is. `surfel+icp` checks the k
  (TOP_K) hypotheses with a coarse point-to-plane ICP on a 2-voxel grid (capture radii 8 and 4
  voxels), keeps the one with the highest fitness, and refines it at 2 voxels on the
  full clouds. A room's near-symmetries (a 180° turn about the vertical maps floor and
  walls onto themselves) are what the check resolves: the group scores see shapes, the
  ICP fitness sees the overlap.
- The free-space check, when both sensors' positions are known (an RGB-D frame's points
  are in its camera frame: the origin): the space between a sensor and what it measured
  is empty, so a right pose puts few points of either cloud there. A converged candidate
  is kept only if `pose_violation` ≤ MAX_VIOLATION (0.08: on training-frame pairs the
  right poses' 99th percentile is 0.057 and the wrong ones' 1st 0.112, calibrate.py);
  while none of the top_k passes, the next top_k by group score are converged and
  checked, up to all 60. Fitness only ranks the candidates (how much of the source
  finds the target depends on the overlap, 0.3–0.7 here), so it cannot tell that all of
  the top_k went wrong; the violation is an absolute test, so it says when to look
  further. The 3 held-out pairs that the top 8 alone missed are found this way.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from offline_geometry.common import se3
from offline_geometry.common.points import direction_bins, nearest_per_bin, voxel_down
from offline_geometry.common.se3 import transform
from offline_geometry.models import SURFEL_REG
from offline_geometry.registration.icp import (
    estimate_normals,
    evaluate,
    icp_point_to_plane,
    icp_point_to_plane_batch,
)
from offline_geometry.registration.surfels import Surfels

SHIPPED = SURFEL_REG
TOP_K = 8  # hypotheses checked by ICP (bench-registration measures the choice)
# ICP stops when its step is below this many voxels (1e-6 at the 5 cm grid of the rooms)
TOL_PER_VOXEL = 2e-5
MAX_VIOLATION = 0.08  # free-space check: largest share of points in front (calibrate.py)


@dataclass
class Registration:
    T: np.ndarray  # p_tgt = T · p_src
    fitness: float  # Open3D's: share of source points with a match within the last radius
    inlier_rmse: float
    hypothesis: int  # rank (by group score) of the hypothesis kept
    scores: list[float]  # the group scores of the hypotheses tried, best first
    violation: float | None = None  # free-space violation of the kept pose (when checked)
    consistent: bool | None = None  # it passed the free-space check (when checked)


class LearnedRegistration:
    def __init__(self, weights: str | Path = SHIPPED, device: str = "cpu") -> None:
        """`device`: cpu, cuda[:N] or auto (common/training.pick_device); the ICP check
        runs on the CPU either way."""
        import torch

        from offline_geometry.common.io import GeometryInputError
        from offline_geometry.common.manifest import ManifestError, read_manifest
        from offline_geometry.common.training import pick_device
        from offline_geometry.registration.config import RegTrainConfig, build_model

        weights = Path(weights)
        try:
            man = read_manifest(weights)  # checks the sha256 against the weights
        except ManifestError as e:
            raise GeometryInputError(
                f"{e} (train with python -m offline_geometry.registration.train)"
            ) from None
        fields = RegTrainConfig.__dataclass_fields__
        self.cfg = RegTrainConfig(**{k: v for k, v in man["config"].items() if k in fields})
        self.manifest = man
        self.model = build_model(self.cfg)
        self.device = pick_device(device)
        self.model.load_state_dict(torch.load(weights, map_location="cpu"))
        self.model.to(self.device).eval()

    @property
    def n_surfels(self) -> int:
        return int(self.cfg.n_surfels)

    def hypotheses(self, src: Surfels, tgt: Surfels, k: int = 3, scale: float = 1.0):
        """[(T 4×4, score)] of the k best group elements, best first. `scale` multiplies
        the positions the model sees (it was trained on rooms in metres: a 15 cm bunny
        scan is brought to that size) and is undone on the returned translations."""
        import torch

        with torch.no_grad():
            R, t, score = self.model.hypotheses(
                surfel_tensors(src, scale, self.device), surfel_tensors(tgt, scale, self.device), k
            )
        R, t = R.cpu().numpy().astype(np.float64), t.cpu().numpy().astype(np.float64) / scale
        score = score.cpu()
        return [(se3.make_T(R[i], t[i]), float(v)) for i, v in enumerate(score)]

    def register(
        self,
        src: Surfels,
        tgt: Surfels,
        src_pts: np.ndarray | None = None,
        tgt_pts: np.ndarray | None = None,
        voxel: float = 0.05,
        refine: bool = True,
        top_k: int = TOP_K,
        scale: float = 1.0,
        tgt_normals: np.ndarray | None = None,
        src_viewpoint: np.ndarray | None = None,
        tgt_viewpoint: np.ndarray | None = None,
        accept=None,
    ) -> Registration:
        """`refine=False`: the best hypothesis (the model alone). Otherwise src_pts /
        tgt_pts (the dense clouds, on a `voxel` grid) are needed for the ICP check;
        `tgt_normals` of tgt_pts when the caller has them already.

        The viewpoints (where each cloud's sensor was, in its own frame: the origin for
        an RGB-D frame's points) turn on the free-space check: a converged candidate is
        kept only when few points of either cloud land in front of what the other sensor
        saw (`free_space_violation` ≤ MAX_VIOLATION). When none of the top_k is kept,
        the next top_k hypotheses by group score are checked, up to all 60; if none
        passes, the best fitness is returned with `consistent=False`.

        Without viewpoints, `accept(fitness, inlier_rmse)` (clouds.verdict) plays the same
        part: the best of each top_k is refined on the full clouds, and the next top_k are
        checked while the refined pose is not accepted; the first accepted pose is kept,
        or the best fitness of those refined."""
        check = refine and src_viewpoint is not None and tgt_viewpoint is not None
        deep = check or accept is not None
        hyp = self.hypotheses(src, tgt, (60 if deep else top_k) if refine else 1, scale)
        if not refine:
            return Registration(hyp[0][0], float("nan"), float("nan"), 0, [hyp[0][1]])
        return check_hypotheses(
            hyp, src_pts, tgt_pts, voxel, top_k, tgt_normals, src_viewpoint, tgt_viewpoint, accept
        )


def group_hypotheses(src_pts: np.ndarray, tgt_pts: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """The 60 icosahedral rotations in their fixed order (identity first), each with the
    translation that lays the source's centroid on the target's: what the check sees
    without a model (`check-only`, the ablation of bench-registration). Scores are NaN."""
    from offline_geometry.registration.icosahedral import ROTATIONS

    cs, ct = src_pts.mean(0), tgt_pts.mean(0)
    return [(se3.make_T(R, ct - R @ cs), float("nan")) for R in ROTATIONS]


def check_only(
    src_pts: np.ndarray,
    tgt_pts: np.ndarray,
    voxel: float = 0.05,
    top_k: int = TOP_K,
    tgt_normals: np.ndarray | None = None,
    src_viewpoint: np.ndarray | None = None,
    tgt_viewpoint: np.ndarray | None = None,
    accept=None,
) -> Registration:
    """`surfel+icp`'s check with no model: the same converge, free-space check (or
    `accept`) and refinement over the 60 group hypotheses in a fixed order, top_k at a
    time. Without viewpoints or `accept` only the first top_k are converged, as in
    `register`."""
    hyp = group_hypotheses(src_pts, tgt_pts)
    return check_hypotheses(
        hyp, src_pts, tgt_pts, voxel, top_k, tgt_normals, src_viewpoint, tgt_viewpoint, accept
    )


def check_hypotheses(
    hyp, src_pts, tgt_pts, voxel, top_k, tgt_normals, src_viewpoint, tgt_viewpoint, accept
) -> Registration:
    """Converge the hypotheses [(T, score)] top_k at a time and keep the first batch with
    a pose that passes the free-space check (both viewpoints given) or `accept`; then
    refine it on the full clouds (LearnedRegistration.register documents the rules)."""
    check = src_viewpoint is not None and tgt_viewpoint is not None
    if src_pts is None or tgt_pts is None:
        raise ValueError("refine=True needs the dense source and target points")
    from scipy.spatial import cKDTree

    cs, ct = voxel_down(src_pts, 2 * voxel), voxel_down(tgt_pts, 2 * voxel)
    nct, tree = estimate_normals(ct), cKDTree(ct)
    if tgt_normals is None:
        tgt_normals = estimate_normals(tgt_pts)
    tol = TOL_PER_VOXEL * voxel
    fits, poses, viol, refined = [], [], [], []
    for lo in range(0, len(hyp), top_k):
        T = converge(cs, ct, nct, tree, np.stack([T for T, _ in hyp[lo : lo + top_k]]), voxel)
        poses += list(T)
        fits += [evaluate(cs, tree, Tk, 2 * voxel)[0] for Tk in T]
        if check:
            viol += [pose_violation(Tk, cs, ct, src_viewpoint, tgt_viewpoint, voxel) for Tk in T]
            if min(viol) <= MAX_VIOLATION:
                break
        elif accept is not None:
            b = lo + int(np.argmax(fits[lo:]))
            r = icp_point_to_plane(
                src_pts, tgt_pts, tgt_normals, poses[b], max_dist=2 * voxel, tol=tol
            )
            refined.append((b, r))
            if accept(r.fitness, r.inlier_rmse):
                break
        else:
            break
    scores = [s for _, s in hyp[: len(fits)]]
    if refined:
        good = [(b, r) for b, r in refined if accept(r.fitness, r.inlier_rmse)]
        b, r = good[0] if good else max(refined, key=lambda br: br[1].fitness)
        return Registration(r.T, r.fitness, r.inlier_rmse, b, scores)
    fits = np.array(fits)
    ok = np.array(viol) <= MAX_VIOLATION if check else np.ones(len(fits), bool)
    consistent = bool(ok.any())
    best = int(np.argmax(np.where(ok, fits, -1.0) if consistent else fits))
    r = icp_point_to_plane(src_pts, tgt_pts, tgt_normals, poses[best], max_dist=2 * voxel, tol=tol)
    return Registration(
        r.T,
        r.fitness,
        r.inlier_rmse,
        best,
        scores,
        float(viol[best]) if check else None,
        consistent if check else None,
    )


def surfel_tensors(s: Surfels, scale: float = 1.0, device=None) -> dict:
    """The model's input for one cloud (batch 1): positions (times `scale`), normals, ε."""
    import torch

    return {
        n: torch.tensor(v[None], dtype=torch.float32, device=device)
        for n, v in (("pos", s.pos * scale), ("normal", s.normal), ("eps", s.eps))
    }


def converge(cs, ct, nct, tree, inits: np.ndarray, voxel: float) -> np.ndarray:
    """The check's coarse ICP (clouds on a 2-voxel grid, capture radius 8 then 4 voxels,
    15 steps each) from K initial poses: K×4×4."""
    T = inits
    for md in (8 * voxel, 4 * voxel):
        T = icp_point_to_plane_batch(cs, ct, nct, T, md, 15, TOL_PER_VOXEL * voxel, tree=tree).T
    return T


def pose_violation(T, cs, ct, src_viewpoint, tgt_viewpoint, voxel: float) -> float:
    """The larger free-space violation of the two directions under p_tgt = T·p_src: the
    source in front of what the target's sensor saw, and the target in front of what the
    source's saw (margin 4 voxels)."""
    return max(
        free_space_violation(transform(T, cs), ct, tgt_viewpoint, 4 * voxel),
        free_space_violation(transform(np.linalg.inv(T), ct), cs, src_viewpoint, 4 * voxel),
    )


def free_space_violation(
    pts: np.ndarray,
    surface: np.ndarray,
    viewpoint: np.ndarray,
    margin: float,
    bin_deg: float = 2.0,
) -> float:
    """The share of `pts` that lie more than `margin` in front of the `surface` a sensor at
    `viewpoint` saw: the space between a sensor and what it measured is empty, so a
    correct pose cannot put the other cloud there. Directions from the viewpoint are
    binned on a bin_deg azimuth/elevation grid; a bin's surface depth is its nearest
    surface point; points in bins the sensor saw nothing in are not counted."""
    if not len(pts) or not len(surface):
        return 0.0
    vp = np.asarray(viewpoint, np.float64)
    keys, nearest = nearest_per_bin(*direction_bins(surface - vp, bin_deg))
    rp, kp = direction_bins(pts - vp, bin_deg)
    at = np.clip(np.searchsorted(keys, kp), 0, len(keys) - 1)
    seen = keys[at] == kp
    if not seen.any():
        return 0.0
    return float((seen & (rp < nearest[at] - margin)).sum() / seen.sum())


def cloud_surfels(pts: np.ndarray, n: int, voxel: float) -> Surfels:
    """The model's input from a point cloud (no image): a voxel/2 grid, neighbourhood
    normals and density ε (surfels.surfels_from_points), then n surfels."""
    from offline_geometry.registration.surfels import downsample, surfels_from_points

    return downsample(surfels_from_points(voxel_down(pts, voxel / 2)), n)
