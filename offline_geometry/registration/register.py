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
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from offline_geometry.common import se3
from offline_geometry.common.points import voxel_down
from offline_geometry.registration.icp import estimate_normals, evaluate, icp_point_to_plane
from offline_geometry.registration.surfels import Surfels

SHIPPED = Path(__file__).resolve().parents[1] / "models" / "surfel_reg.pt"
TOP_K = 8  # hypotheses checked by ICP (bench-registration measures the choice)


@dataclass
class Registration:
    T: np.ndarray  # p_tgt = T · p_src
    fitness: float  # Open3D's: share of source points with a match within the last radius
    inlier_rmse: float
    hypothesis: int  # rank (by group score) of the hypothesis kept
    scores: list[float]  # the group scores of the hypotheses tried, best first


class LearnedRegistration:
    def __init__(self, weights: str | Path = SHIPPED) -> None:
        import torch

        from offline_geometry.common.io import GeometryInputError
        from offline_geometry.common.manifest import ManifestError, read_manifest
        from offline_geometry.registration.train import RegTrainConfig, build_model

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
        self.model.load_state_dict(torch.load(weights, map_location="cpu"))
        self.model.eval()

    @property
    def n_surfels(self) -> int:
        return int(self.cfg.n_surfels)

    def hypotheses(self, src: Surfels, tgt: Surfels, k: int = 3, scale: float = 1.0):
        """[(T 4×4, score)] of the k best group elements, best first. `scale` multiplies
        the positions the model sees (it was trained on rooms in metres: a 15 cm bunny
        scan is brought to that size) and is undone on the returned translations."""
        import torch

        def d(s: Surfels) -> dict:
            return {
                n: torch.tensor(v[None], dtype=torch.float32)
                for n, v in (("pos", s.pos * scale), ("normal", s.normal), ("eps", s.eps))
            }

        with torch.no_grad():
            R, t, score = self.model.hypotheses(d(src), d(tgt), k)
        R, t = R.numpy().astype(np.float64), t.numpy().astype(np.float64) / scale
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
    ) -> Registration:
        """`refine=False`: the best hypothesis (the model alone). Otherwise src_pts /
        tgt_pts (the dense clouds, on a `voxel` grid) are needed for the ICP check;
        `tgt_normals` of tgt_pts when the caller has them already."""
        hyp = self.hypotheses(src, tgt, top_k if refine else 1, scale)
        scores = [s for _, s in hyp]
        if not refine:
            return Registration(hyp[0][0], float("nan"), float("nan"), 0, scores)
        if src_pts is None or tgt_pts is None:
            raise ValueError("refine=True needs the dense source and target points")
        from scipy.spatial import cKDTree

        cs, ct = voxel_down(src_pts, 2 * voxel), voxel_down(tgt_pts, 2 * voxel)
        nct, tree = estimate_normals(ct), cKDTree(ct)
        best = None
        for rank, (T0, _) in enumerate(hyp):
            T = T0
            for md in (8 * voxel, 4 * voxel):
                T = icp_point_to_plane(cs, ct, nct, T, max_dist=md, max_iter=15).T
            fit, _ = evaluate(cs, tree, T, 2 * voxel)
            if best is None or fit > best[0]:
                best = (fit, rank, T)
        _, rank, T = best
        if tgt_normals is None:
            tgt_normals = estimate_normals(tgt_pts)
        r = icp_point_to_plane(src_pts, tgt_pts, tgt_normals, T, max_dist=2 * voxel)
        return Registration(r.T, r.fitness, r.inlier_rmse, rank, scores)


def cloud_surfels(pts: np.ndarray, n: int, voxel: float) -> Surfels:
    """The model's input from a point cloud (no image): a voxel/2 grid, neighbourhood
    normals and density ε (surfels.surfels_from_points), then n surfels."""
    from offline_geometry.registration.surfels import downsample, surfels_from_points

    return downsample(surfels_from_points(voxel_down(pts, voxel / 2)), n)
