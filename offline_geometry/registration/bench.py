"""`python -m offline_geometry bench-registration [--json OUT] [--pairs N] [--weights W]`

Measures, in one run, on the same pairs:
- ours (the learned surfel model, when weights exist), ours + point-to-plane ICP,
  Open3D's tutorial pipeline (FPFH + RANSAC(100k, 0.999) + point-to-plane ICP; the peer,
  `pip install open3d-cpu==0.19.0`), and our ICP from identity;
- on held-out 7-Scenes pairs (frames 140–199, overlap 0.3–0.7, source rotated by up to
  180°): RR (RE < 15° and TE < 30 cm), mean RE / TE over the successful pairs, the mean
  inlier-correspondence F1 (`inlier_f1`, every method, also on 3DMatch and the bunny),
  time per pair;
- on real 3DMatch redkitchen fragments 0↔4: success under the 3DMatch-style rule and the
  official one (RMSE under gt.info < 0.2 m), RE, TE;
- on the real Stanford bunny scans, each → bun000;
- the robustness table (thesis the thesis): held-out pairs with the source perturbed
  by exactly 5°/10 cm … 100°/200 cm (`--robust-pairs` per level);
- the sparse-input table (the thesis): ours by the number of surfels (256–2048).
- the arithmetic floor of ours' two encodes (`encoder_flops_floor`): their multiply-adds at
  the fastest dense rate measured in the same run, and its ratio to Open3D's time.

`ours` is the learned model alone (the best group hypothesis with its residual);
`ours+icp` checks its 8 best hypotheses by coarse ICP and refines the best
(registration/register.py); `check-only`, the ablation, runs that check with no model:
the 60 group rotations in their fixed order (centroids aligned), 8 at a time, with the
same free-space check and the same search past the first 8. What ours+icp gains over it
is what the model adds.

Each method sees the same clouds: the learned model the frame's surfels, the others the
frame's depth points on a 5 cm voxel grid (7-Scenes) or the scans on a grid of 1/50 of
their extent. A method that is not available (no weights, no Open3D) is reported as such.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from offline_geometry.common import se3
from offline_geometry.common.io import backproject, read_rgbd
from offline_geometry.common.points import voxel_down
from offline_geometry.common.timing import perf_ns
from offline_geometry.registration.bench_metrics import (  # noqa: F401 (re-exported)
    F1_TAU_M,
    SHARED,
    _score,
    inlier_f1,
    open3d_pipeline,
)
from offline_geometry.registration.bench_real import bench_3dmatch, bench_bunny
from offline_geometry.registration.icp import estimate_normals, icp_point_to_plane
from offline_geometry.registration.register import (
    SHIPPED,
    TOP_K,
    LearnedRegistration,
    check_only,
)


def dense_frame_cloud(root: Path, index: int, voxel: float) -> np.ndarray:
    """A 7-Scenes frame's depth points (its camera frame) on a `voxel` grid."""
    f = read_rgbd(root / f"frame-{index:06d}")
    p = backproject(f.depth_m, f.K).reshape(-1, 3)
    return voxel_down(p[np.isfinite(p).all(1)], voxel)


def _row(T_gt, T, t0: int, src, tgt) -> tuple:
    """One pair's (success, RE, TE, time, inlier F1); the clock stops before scoring."""
    dt = (perf_ns() - t0) * 1e-9
    return (*_score(T_gt, T), dt, inlier_f1(src, tgt, T, T_gt, F1_TAU_M))


def _summarise(rows: list[tuple[bool, float, float, float, float]]) -> dict:
    """rows: (success, RE, TE, time, inlier F1) per pair."""
    ok = [r for r in rows if r[0]]
    return {
        "pairs": len(rows),
        "RR": len(ok) / max(len(rows), 1),
        "F1_mean": float(np.mean([r[4] for r in rows])) if rows else None,
        "RE_deg_mean_success": float(np.mean([r[1] for r in ok])) if ok else None,
        "TE_m_mean_success": float(np.mean([r[2] for r in ok])) if ok else None,
        "time_s_per_pair_median": float(np.median([r[3] for r in rows])) if rows else None,
    }


def bench_7scenes(
    n_pairs: int,
    ours: LearnedRegistration | None,
    seed: int = 0,
    max_angle_deg: float = 180.0,
    have_o3d: bool = True,
    progress=None,
    max_shift_m: float = 0.5,
    exact: bool = False,
    n_surfels: int | None = None,
    baselines: bool = True,
    surfels: str = "slic",
) -> dict:
    """`exact`: every source perturbed by exactly max_angle_deg and max_shift_m (the
    robustness table); `n_surfels`: the model's input size (default: as trained);
    `baselines=False` runs ours only. ours+icp gets the two cameras' positions (the
    source's moved by the perturbation) for its free-space check. `surfels="grid"`: the
    model sees the block surfels (surfels.py, milliseconds a frame) instead of SLIC's; the
    pairs are the same (chosen on the SLIC surfels)."""
    from offline_geometry.registration import data as D
    from offline_geometry.registration.surfels import downsample, surfels_from_rgbd
    from offline_geometry.registration.train import RegTrainConfig

    cfg = ours.cfg if ours is not None else RegTrainConfig()
    n_surf = n_surfels or cfg.n_surfels
    root = Path(cfg.data_root)
    frame_ids = D.HELD_OUT_FRAMES
    frames = [D.frame_surfels(root, i, cfg.n_surfels, Path(cfg.cache_dir)) for i in frame_ids]
    # the pairs and perturbations come from the trained count, so every n sees the same ones
    model_frames = frames
    if n_surf != cfg.n_surfels:
        model_frames = [D.frame_surfels(root, i, n_surf, Path(cfg.cache_dir)) for i in frame_ids]
    if surfels == "grid":
        model_frames = [
            D.Frame(f.index, _grid_surfels(root, f.index, n_surf), f.pose) for f in frames
        ]
    pairs = D.pairs_in_overlap(frames, *cfg.overlap, radius=cfg.corr_radius_m)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(pairs), min(n_pairs, len(pairs)), replace=False)
    dense = {}

    def cloud(i):
        if i not in dense:
            dense[i] = dense_frame_cloud(root, frames[i].index, 0.05)
        return dense[i]

    res = {m: [] for m in ("ours", "ours+icp", "check-only", "open3d", "icp")}
    fs = {"past_top_k": 0, "no_consistent_pose": 0}
    fs_check = {"past_top_k": 0, "no_consistent_pose": 0}
    for n, k in enumerate(pick):
        a, b, _ = pairs[k]
        s = D.make_sample(
            frames[a], frames[b], rng, math.radians(max_angle_deg), max_shift_m, exact=exact
        )
        T_gt = s.T
        # the dense source and the model's surfels move with the sample's perturbation
        P = np.linalg.inv(T_gt) @ (np.linalg.inv(frames[b].pose) @ frames[a].pose)
        src_dense, tgt_dense = se3.transform(P, cloud(a)), cloud(b)
        m_src, m_tgt = model_frames[a].surfels.transformed(P), model_frames[b].surfels
        nt = estimate_normals(tgt_dense) if baselines else None
        if ours is not None:
            t0 = perf_ns()
            T0 = ours.register(m_src, m_tgt, refine=False).T
            res["ours"].append(_row(T_gt, T0, t0, src_dense, tgt_dense))
            t1 = perf_ns()
            r1 = ours.register(
                m_src,
                m_tgt,
                src_dense,
                tgt_dense,
                voxel=0.05,
                tgt_normals=nt,
                src_viewpoint=P[:3, 3],
                tgt_viewpoint=np.zeros(3),
            )
            T1 = r1.T
            # how often the check went past the top_k, or found nothing consistent
            fs["past_top_k"] += len(r1.scores) > TOP_K
            fs["no_consistent_pose"] += not r1.consistent
            res["ours+icp"].append(_row(T_gt, T1, t1, src_dense, tgt_dense))
        if baselines:  # the ablation: the same check, the 60 hypotheses in a fixed order
            t1 = perf_ns()
            r2 = check_only(
                src_dense,
                tgt_dense,
                voxel=0.05,
                tgt_normals=nt,
                src_viewpoint=P[:3, 3],
                tgt_viewpoint=np.zeros(3),
            )
            fs_check["past_top_k"] += len(r2.scores) > TOP_K
            fs_check["no_consistent_pose"] += not r2.consistent
            res["check-only"].append(_row(T_gt, r2.T, t1, src_dense, tgt_dense))
        if baselines and have_o3d:
            t0 = perf_ns()
            T2 = open3d_pipeline(src_dense, tgt_dense, 0.05, seed=int(k))
            res["open3d"].append(_row(T_gt, T2, t0, src_dense, tgt_dense))
        if baselines:
            t0 = perf_ns()
            T3 = icp_point_to_plane(src_dense, tgt_dense, nt, np.eye(4), max_dist=0.1).T
            res["icp"].append(_row(T_gt, T3, t0, src_dense, tgt_dense))
        if progress:
            progress(n + 1, len(pick))
    out = {m: _summarise(r) for m, r in res.items() if r}
    if ours is not None and "ours+icp" in out:
        out["ours+icp"]["free_space_check"] = fs
    if "check-only" in out:
        out["check-only"]["free_space_check"] = fs_check
    peer = out.get("open3d")
    if peer and peer.get("time_s_per_pair_median"):  # ratios to the peer, same run
        for m, r in out.items():
            if m != "open3d" and "RR" in r:
                r["RR_vs_open3d"] = r["RR"] / peer["RR"] if peer["RR"] else None
                r["time_vs_open3d"] = r["time_s_per_pair_median"] / peer["time_s_per_pair_median"]
    if ours is None:
        out["ours"] = out["ours+icp"] = {"unavailable": "no weights"}
    if not have_o3d and baselines:
        out["open3d"] = {"unavailable": "open3d not installed (pip install open3d-cpu==0.19.0)"}
    if ours is not None and not exact and n_surfels is None:
        # the surfels are cached above; what making them costs (SLIC on the colour image,
        # or the blocks, uncached, reading the frame included), per frame, for the time
        # comparison that includes it
        ts = []
        for i in list(D.HELD_OUT_FRAMES)[:3]:
            t0 = perf_ns()
            f = read_rgbd(root / f"frame-{i:06d}")
            downsample(
                surfels_from_rgbd(
                    f, n_segments=max(2 * n_surf, 1500), seed=i, segmentation=surfels
                ),
                n_surf,
            )
            ts.append((perf_ns() - t0) * 1e-9)
        sf = float(np.median(ts))
        out["surfels_s_per_frame_median"] = sf
        if peer and peer.get("time_s_per_pair_median") and "ours+icp" in out:
            r = out["ours+icp"]
            r["time_vs_open3d_with_surfels"] = (r["time_s_per_pair_median"] + 2 * sf) / peer[
                "time_s_per_pair_median"
            ]
        # the least time the two encodes' arithmetic takes on this machine, against the
        # peer: the time goal (≤ 0.2× Open3D) is out of reach where this alone reaches it
        floor = encoder_flops_floor(ours.model.encoder, n_surf)
        if peer and peer.get("time_s_per_pair_median"):
            floor["pair_vs_open3d"] = floor["pair_s"] / peer["time_s_per_pair_median"]
        out["encoder_flops_floor"] = floor
    out.update(max_angle_deg=max_angle_deg, max_shift_m=max_shift_m, exact=exact)
    out["n_surfels"] = n_surf
    out["surfels"] = surfels
    return out


def _grid_surfels(root: Path, i: int, n: int):
    from offline_geometry.registration.surfels import downsample, surfels_from_rgbd

    f = read_rgbd(root / f"frame-{i:06d}")
    return downsample(
        surfels_from_rgbd(f, n_segments=max(2 * n, 1500), seed=i, segmentation="grid"), n, seed=i
    )


def encoder_flops_floor(encoder, n_surfels: int, runs: int = 15) -> dict:
    """The least time this machine can take for the arithmetic of the encodes of one pair
    (source and target), whatever the code's layout: the dense multiply-adds every encode
    must do (each linear map and vertex mix over the N·12 vertex rows, and each neighbour
    contraction, per point and vertex bases × K against K × C), counted from the model's
    shapes, at the best dense rate measured here (the largest of those products as one
    matrix product on random tensors, the fastest of `runs`). The gathers, the kernel
    bases, the attention, the decoder and the ICP check all come on top."""
    import torch

    rows, k, nb = n_surfels * 12, encoder.k, encoder.geom.n_bases
    shapes = [(lin.in_features, lin.out_features) for lin in [encoder.first, *encoder.layers]]
    shapes += [tuple(m.w.flatten(0, 1).shape) for m in encoder.mix]  # (4·C_in, C_out)
    flops = sum(2.0 * rows * i * o for i, o in shapes)
    flops += sum(2.0 * rows * nb * k * (lin.in_features // nb) for lin in encoder.layers)
    i, o = max(shapes, key=lambda s: s[0] * s[1])
    a, b = torch.randn(rows, i), torch.randn(i, o)
    with torch.no_grad():
        a @ b
        ts = []
        for _ in range(runs):
            t0 = perf_ns()
            a @ b
            ts.append((perf_ns() - t0) * 1e-9)
    rate = 2.0 * rows * i * o / min(ts)
    return {
        "gflop_per_pair": 2 * flops / 1e9,
        "dense_gflops_measured": rate / 1e9,
        "pair_s": 2 * flops / rate,
        "threads": torch.get_num_threads(),
    }


ROBUSTNESS_LEVELS = ((5, 0.10), (25, 0.50), (50, 1.00), (75, 1.50), (100, 2.00))


def bench_robustness(n_pairs: int, ours, have_o3d: bool, progress=None) -> dict:
    """The thesis's robustness table (the thesis): each source perturbed by exactly
    the level's angle and shift, on held-out 7-Scenes pairs (overlap 0.3–0.7) — so on top
    of the pair's own motion, which the thesis's same-scan pairs do not have."""
    out = {}
    for deg, m in ROBUSTNESS_LEVELS:
        r = bench_7scenes(
            n_pairs,
            ours,
            seed=deg,
            max_angle_deg=deg,
            have_o3d=have_o3d,
            max_shift_m=m,
            exact=True,
            progress=progress,
        )
        out[f"{deg}deg_{int(round(m * 100))}cm"] = {
            k: r[k] for k in ("ours", "ours+icp", "check-only", "open3d", "icp") if k in r
        }
    return out


def bench_sparse(n_pairs: int, ours, counts=(256, 512, 1024, 2048), progress=None) -> dict:
    """RR of ours / ours+ICP by the number of surfels the model sees (the thesis's table
    at the thesis); the ICP check always uses the same dense clouds."""
    return {
        str(n): {
            k: v
            for k, v in bench_7scenes(
                n_pairs, ours, seed=1, n_surfels=n, baselines=False, progress=progress
            ).items()
            if k in ("ours", "ours+icp")
        }
        for n in counts
    }


def run(
    n_pairs: int = 100,
    weights: str | None = None,
    progress=None,
    robust_pairs: int = 50,
    sparse_pairs: int = 50,
    surfels: str = "slic",
) -> dict:
    try:
        import open3d  # noqa: F401

        have_o3d = True
    except ImportError:
        have_o3d = False
    w = Path(weights) if weights else SHIPPED
    ours = LearnedRegistration(w) if w.exists() else None
    out = {
        "weights": str(w) if ours else None,
        "7scenes_held_out": bench_7scenes(
            n_pairs, ours, have_o3d=have_o3d, progress=progress, surfels=surfels
        ),
        "3dmatch_redkitchen_0_4": bench_3dmatch(have_o3d, ours),
        "bunny": bench_bunny(have_o3d, ours),
    }
    if ours is not None:
        from offline_geometry.registration.model import parameter_count

        out["model_parameters"] = parameter_count(ours.model)
        if robust_pairs:
            out["robustness"] = bench_robustness(robust_pairs, ours, have_o3d, progress)
        if sparse_pairs:
            out["sparse"] = bench_sparse(sparse_pairs, ours, progress=progress)
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m offline_geometry bench-registration")
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--robust-pairs", type=int, default=50, help="per level; 0 skips")
    ap.add_argument("--sparse-pairs", type=int, default=50, help="per surfel count; 0 skips")
    ap.add_argument("--weights", help="model weights (.pt with its .json manifest)")
    ap.add_argument(
        "--surfels",
        choices=("slic", "grid"),
        default="slic",
        help="the model's surfels on the held-out pairs: SLIC (as trained) or image blocks",
    )
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args(argv)
    res = run(
        a.pairs,
        a.weights,
        progress=progress_line,
        robust_pairs=a.robust_pairs,
        sparse_pairs=a.sparse_pairs,
        surfels=a.surfels,
    )
    return print_result(res, a.json)


def progress_line(i: int, n: int) -> None:
    print(f"\r{i}/{n}", end="", file=sys.stderr)


def print_result(res: dict, json_path: str | None) -> int:
    """Ends the progress line, prints the JSON and writes it to `json_path` if given."""
    print(file=sys.stderr)
    txt = json.dumps(res, indent=1)
    if json_path:
        Path(json_path).write_text(txt)
    print(txt)
    return 0
