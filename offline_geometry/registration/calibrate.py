"""`python -m offline_geometry.registration.calibrate [--pairs N] [--json OUT]`: where the
free-space threshold `register.MAX_VIOLATION` comes from.

On pairs from the TRAINING frames only (0–69 and 70–139, N/2 each, the bench's sampling:
overlap 0.3–0.7, source turned up to 180° and shifted up to 0.5 m), the 16 best group
hypotheses of the shipped model are converged by the check's coarse ICP
(`register.converge`); each converged pose is labelled correct (RE < 15°, TE < 30 cm) or
not, and its `pose_violation` recorded. The printout gives the percentiles of the two
populations; the threshold sits between the correct poses' 99th percentile and the wrong
poses' 1st. The held-out frames 140–199 are not used (they are the benchmark's).

Measured 2026-12-17 (80 pairs, 1 280 converged poses): correct median 0.032, 99th
percentile 0.057, max 0.28 (a pose only just inside the success rule); wrong 1st
percentile 0.112, min 0.056. MAX_VIOLATION = 0.08.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def run(n_pairs: int = 80, seed: int = 21, progress=None) -> dict:
    from scipy.spatial import cKDTree

    from offline_geometry.common import se3
    from offline_geometry.common.points import voxel_down
    from offline_geometry.registration import data as D
    from offline_geometry.registration.bench import _score, dense_frame_cloud
    from offline_geometry.registration.icp import estimate_normals
    from offline_geometry.registration.register import (
        MAX_VIOLATION,
        LearnedRegistration,
        converge,
        pose_violation,
    )

    reg = LearnedRegistration()
    cfg, root, voxel = reg.cfg, Path(reg.cfg.data_root), 0.05
    good, bad = [], []
    halves = (range(0, 70), range(70, 140))
    for h, ids in enumerate(halves):
        frames = [D.frame_surfels(root, i, cfg.n_surfels, Path(cfg.cache_dir)) for i in ids]
        pairs = D.pairs_in_overlap(frames, *cfg.overlap, radius=cfg.corr_radius_m)
        rng = np.random.default_rng(seed + h)
        n = n_pairs // 2
        for done, k in enumerate(rng.choice(len(pairs), n, replace=False)):
            a, b, _ = pairs[k]
            s = D.make_sample(frames[a], frames[b], rng, math.pi, 0.5)
            P = np.linalg.inv(s.T) @ (np.linalg.inv(frames[b].pose) @ frames[a].pose)
            src = se3.transform(P, dense_frame_cloud(root, frames[a].index, voxel))
            tgt = dense_frame_cloud(root, frames[b].index, voxel)
            hyp = reg.hypotheses(frames[a].surfels.transformed(P), frames[b].surfels, 16)
            cs, ct = voxel_down(src, 2 * voxel), voxel_down(tgt, 2 * voxel)
            T = converge(
                cs, ct, estimate_normals(ct), cKDTree(ct), np.stack([t for t, _ in hyp]), voxel
            )
            for Tk in T:
                v = pose_violation(Tk, cs, ct, P[:3, 3], np.zeros(3), voxel)
                (good if _score(s.T, Tk)[0] else bad).append(v)
            if progress:
                progress(h * n + done + 1, 2 * n)
    pct = (0, 1, 50, 99, 100)
    return {
        "pairs": 2 * (n_pairs // 2),
        "frames": "7-Scenes 0-139 (training frames only)",
        "correct": {"n": len(good), **{f"p{p}": float(np.percentile(good, p)) for p in pct}},
        "wrong": {"n": len(bad), **{f"p{p}": float(np.percentile(bad, p)) for p in pct}},
        "MAX_VIOLATION": MAX_VIOLATION,
        "correct_above_threshold": int(np.sum(np.array(good) > MAX_VIOLATION)),
        "wrong_at_or_below_threshold": int(np.sum(np.array(bad) <= MAX_VIOLATION)),
    }


def main(argv: list[str] | None = None) -> int:
    import argparse

    from offline_geometry.registration.bench import print_result, progress_line

    ap = argparse.ArgumentParser(prog="python -m offline_geometry.registration.calibrate")
    ap.add_argument("--pairs", type=int, default=80)
    ap.add_argument("--json", help="write the result here")
    a = ap.parse_args(argv)
    return print_result(run(a.pairs, progress=progress_line), a.json)


if __name__ == "__main__":
    raise SystemExit(main())
