"""`python -m offline_geometry.registration.mesh_check WEIGHTS [WEIGHTS ...] [--pairs N]`:
how a model does on procedural objects it never saw (registration/meshes.py, seed 999:
training uses `mesh_seed` 1), the selection check of the mesh-trained runs; the bench's
data (7-Scenes 140–199, 3DMatch, the bunny) are not used.

12 objects × 6 scans; N pairs with overlap 0.3–0.7, each source turned up to 180° and
shifted up to 0.5 m (`data.make_sample`). Per model: the share of pairs whose group
element nearest the truth is ranked first / in the top 8 by the group scores (chance:
1/60 and 8/60), and the share that `surfel+icp` (with the free-space check; the scans'
points on a 4 cm grid) registers within 15° and 20 cm (10 % of the 2 m objects).
"""

from __future__ import annotations

import math
import sys

import numpy as np


def object_pairs(seed: int = 999, n_objects: int = 12, n_views: int = 6, n_surfels: int = 512):
    """[((Frame, scan points), (Frame, scan points))] of held-out procedural objects."""
    from offline_geometry.registration import data as D
    from offline_geometry.registration.meshes import object_scans

    rng = np.random.default_rng(seed)
    pairs = []
    for o in range(n_objects):
        views = object_scans(o, n_views, n_surfels, rng)
        for a, b, _ in D.pairs_in_overlap([x[0] for x in views], 0.3, 0.7, radius=0.08):
            pairs.append((views[a], views[b]))
    return pairs


def run(weights: list[str], n_pairs: int = 40, progress=None, n_objects: int = 12) -> list[dict]:
    import torch

    from offline_geometry.common import se3
    from offline_geometry.common.points import voxel_down
    from offline_geometry.registration import data as D
    from offline_geometry.registration.icosahedral import ROTATIONS
    from offline_geometry.registration.register import LearnedRegistration, surfel_tensors

    pairs = object_pairs(n_objects=n_objects)
    pick = np.random.default_rng(5).choice(len(pairs), min(n_pairs, len(pairs)), replace=False)

    out = []
    for w in weights:
        reg = LearnedRegistration(w)
        rng = np.random.default_rng(7)  # the same perturbations for every model
        top1 = top8 = ok = 0
        for done, i in enumerate(pick):
            (fa, sa), (fb, sb) = pairs[i]
            s = D.make_sample(fa, fb, rng, math.pi, 0.5, 0.08)
            with torch.no_grad():
                enc = reg.model.encode
                ds, dt = enc(surfel_tensors(s.src)), enc(surfel_tensors(s.tgt))
                lg = reg.model.group_logits(ds, dt)[0].numpy()
            g = int(np.argmax(np.einsum("gij,ij->g", ROTATIONS, s.T[:3, :3])))  # nearest
            rank = int((lg > lg[g]).sum())
            top1 += rank == 0
            top8 += rank < 8
            P = np.linalg.inv(s.T) @ (np.linalg.inv(fb.pose) @ fa.pose)
            src, tgt = voxel_down(se3.transform(P, sa), 0.04), voxel_down(sb, 0.04)
            r = reg.register(
                s.src, s.tgt, src, tgt, 0.04, src_viewpoint=P[:3, 3], tgt_viewpoint=np.zeros(3)
            )
            re = se3.rotation_error_deg(s.T[:3, :3], r.T[:3, :3])
            ok += re < 15 and se3.translation_error(s.T[:3, 3], r.T[:3, 3]) < 0.2
            if progress:
                progress(done + 1, len(pick))
        n = len(pick)
        out.append(
            {"weights": w, "pairs": n, "top1": top1 / n, "top8": top8 / n, "surfel+icp": ok / n}
        )
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse

    from offline_geometry.registration.bench import print_result, progress_line

    ap = argparse.ArgumentParser(prog="python -m offline_geometry.registration.mesh_check")
    ap.add_argument("weights", nargs="+")
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--json", help="write the result here")
    a = ap.parse_args(argv)
    from offline_geometry.common.io import GeometryInputError

    try:
        res = run(a.weights, a.pairs, progress_line)
    except GeometryInputError as e:  # weights without their manifest, or not matching it
        print(f"error: {e}", file=sys.stderr)
        return 2
    return print_result({"mesh_check": res}, a.json)


if __name__ == "__main__":
    raise SystemExit(main())
