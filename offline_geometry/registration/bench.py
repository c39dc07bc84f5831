"""`python -m offline_geometry bench-registration [--json OUT] [--pairs N] [--weights W]`

Measures, in one run, on the same pairs:
- ours (the learned surfel model, when weights exist), ours + point-to-plane ICP,
  Open3D's tutorial pipeline (FPFH + RANSAC(100k, 0.999) + point-to-plane ICP; the peer,
  `pip install open3d-cpu==0.19.0`), and our ICP from identity;
- on held-out 7-Scenes pairs (frames 140–199, overlap 0.3–0.7, source rotated by up to
  180°): RR (RE < 15° and TE < 30 cm), mean RE / TE over the successful pairs, time per
  pair;
- on real 3DMatch redkitchen fragments 0↔4: success under the 3DMatch-style rule and the
  official one (RMSE under gt.info < 0.2 m), RE, TE;
- on the real Stanford bunny scans, each → bun000.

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

from firmware_app.clock import perf_ns
from offline_geometry.common import se3
from offline_geometry.common.io import backproject, read_cloud, read_rgbd
from offline_geometry.common.points import voxel_down
from offline_geometry.registration.icp import estimate_normals, icp_point_to_plane

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data"


def open3d_pipeline(src: np.ndarray, tgt: np.ndarray, voxel: float, seed: int = 0):
    """Open3D's global-registration tutorial: FPFH + RANSAC + point-to-plane ICP."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)

    def prep(p):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        f = reg.compute_fpfh_feature(
            pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
        )
        return pc, f

    (ps, fs), (pt, ft) = prep(src), prep(tgt)
    dist = 1.5 * voxel
    ransac = reg.registration_ransac_based_on_feature_matching(
        ps,
        pt,
        fs,
        ft,
        True,
        dist,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [
            reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            reg.CorrespondenceCheckerBasedOnDistance(dist),
        ],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    icp = reg.registration_icp(
        ps, pt, 0.4 * voxel, ransac.transformation, reg.TransformationEstimationPointToPlane()
    )
    return np.asarray(icp.transformation)


class Ours:
    def __init__(self, weights: Path | None) -> None:
        self.model = None
        self.why = "no weights"
        if weights is not None and Path(weights).exists():
            import torch

            from offline_geometry.registration.train import RegTrainConfig, build_model

            man = json.loads(Path(weights).with_suffix(".json").read_text())
            cfg = RegTrainConfig(
                **{
                    k: v
                    for k, v in man["config"].items()
                    if k in RegTrainConfig.__dataclass_fields__
                }
            )
            self.cfg = cfg
            self.model = build_model(cfg)
            self.model.load_state_dict(torch.load(weights, map_location="cpu"))
            self.model.eval()
            self.why = ""

    def __call__(self, src_s, tgt_s) -> np.ndarray:
        import torch

        def d(s):
            return {
                k: torch.tensor(v[None], dtype=torch.float32)
                for k, v in (("pos", s.pos), ("normal", s.normal), ("eps", s.eps))
            }

        with torch.no_grad():
            R, t, _ = self.model(d(src_s), d(tgt_s))
        return se3.make_T(R[0].numpy().astype(np.float64), t[0].numpy().astype(np.float64))


def _score(T_gt: np.ndarray, T: np.ndarray) -> tuple[bool, float, float]:
    re = se3.rotation_error_deg(T_gt[:3, :3], T[:3, :3])
    te = se3.translation_error(T_gt[:3, 3], T[:3, 3])
    return (re < 15.0 and te < 0.30), re, te


def _summarise(rows: list[tuple[bool, float, float, float]]) -> dict:
    ok = [r for r in rows if r[0]]
    return {
        "pairs": len(rows),
        "RR": len(ok) / max(len(rows), 1),
        "RE_deg_mean_success": float(np.mean([r[1] for r in ok])) if ok else None,
        "TE_m_mean_success": float(np.mean([r[2] for r in ok])) if ok else None,
        "time_s_per_pair_median": float(np.median([r[3] for r in rows])) if rows else None,
    }


def bench_7scenes(
    n_pairs: int,
    ours: Ours,
    seed: int = 0,
    max_angle_deg: float = 180.0,
    have_o3d: bool = True,
    progress=None,
) -> dict:
    from offline_geometry.registration import data as D
    from offline_geometry.registration.train import RegTrainConfig

    cfg = ours.cfg if ours.model is not None else RegTrainConfig()
    root = Path(cfg.data_root)
    frames = [
        D.frame_surfels(root, i, cfg.n_surfels, Path(cfg.cache_dir)) for i in D.HELD_OUT_FRAMES
    ]
    pairs = D.pairs_in_overlap(frames, *cfg.overlap, radius=cfg.corr_radius_m)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(pairs), min(n_pairs, len(pairs)), replace=False)
    dense = {}

    def cloud(i):
        if i not in dense:
            f = read_rgbd(root / f"frame-{frames[i].index:06d}")
            p = backproject(f.depth_m, f.K).reshape(-1, 3)
            dense[i] = voxel_down(p[np.isfinite(p).all(1)], 0.05)
        return dense[i]

    res = {m: [] for m in ("ours", "ours+icp", "open3d", "icp")}
    for n, k in enumerate(pick):
        a, b, _ = pairs[k]
        s = D.make_sample(frames[a], frames[b], rng, math.radians(max_angle_deg))
        T_gt = s.T
        # the dense source moves with the same perturbation P = T_gt⁻¹·T_ab as its surfels
        src_dense = se3.transform(
            np.linalg.inv(T_gt) @ (np.linalg.inv(frames[b].pose) @ frames[a].pose), cloud(a)
        )
        tgt_dense = cloud(b)
        nt = estimate_normals(tgt_dense)
        if ours.model is not None:
            t0 = perf_ns()
            T0 = ours(s.src, s.tgt)
            dt = (perf_ns() - t0) * 1e-9
            res["ours"].append((*_score(T_gt, T0), dt))
            t1 = perf_ns()
            T1 = icp_point_to_plane(src_dense, tgt_dense, nt, T0, max_dist=0.1).T
            res["ours+icp"].append((*_score(T_gt, T1), dt + (perf_ns() - t1) * 1e-9))
        if have_o3d:
            t0 = perf_ns()
            T2 = open3d_pipeline(src_dense, tgt_dense, 0.05, seed=int(k))
            res["open3d"].append((*_score(T_gt, T2), (perf_ns() - t0) * 1e-9))
        t0 = perf_ns()
        T3 = icp_point_to_plane(src_dense, tgt_dense, nt, np.eye(4), max_dist=0.1).T
        res["icp"].append((*_score(T_gt, T3), (perf_ns() - t0) * 1e-9))
        if progress:
            progress(n + 1, len(pick))
    out = {m: _summarise(r) for m, r in res.items() if r}
    peer = out.get("open3d")
    if peer and peer.get("time_s_per_pair_median"):  # ratios to the peer, same run
        for m, r in out.items():
            if m != "open3d" and "RR" in r:
                r["RR_vs_open3d"] = r["RR"] / peer["RR"] if peer["RR"] else None
                r["time_vs_open3d"] = r["time_s_per_pair_median"] / peer["time_s_per_pair_median"]
    if ours.model is None:
        out["ours"] = out["ours+icp"] = {"unavailable": ours.why}
    if not have_o3d:
        out["open3d"] = {"unavailable": "open3d not installed (pip install open3d-cpu==0.19.0)"}
    out["max_angle_deg"] = max_angle_deg
    return out


def bench_3dmatch(have_o3d: bool) -> dict:
    from offline_geometry.common.io import read_3dmatch_info, read_3dmatch_log

    d = SHARED / "registration" / "3dmatch_redkitchen"
    if not d.exists():
        return {"unavailable": f"{d} missing"}
    src = read_cloud(d / "cloud_bin_4.ply").points  # gt.log `0 4`: maps 4 into 0's frame
    tgt = read_cloud(d / "cloud_bin_0.ply").points
    T_gt = read_3dmatch_log(d / "gt.log")[(0, 4)]
    info = read_3dmatch_info(d / "gt.info")[(0, 4)]
    s, t = voxel_down(src, 0.05), voxel_down(tgt, 0.05)
    out = {}
    methods = {"icp": lambda: icp_point_to_plane(s, t, estimate_normals(t), np.eye(4), 0.1).T}
    if have_o3d:
        methods["open3d"] = lambda: open3d_pipeline(s, t, 0.05)
    for name, f in methods.items():
        t0 = perf_ns()
        T = f()
        ok, re, te = _score(T_gt, T)
        rmse = se3.rmse_under_info(T_gt, T, info)
        out[name] = {
            "success_3dmatch_style": ok,
            "success_official": rmse < 0.2,
            "RE_deg": re,
            "TE_m": te,
            "rmse_m": rmse,
            "time_s": (perf_ns() - t0) * 1e-9,
        }
    return out


def bench_bunny(have_o3d: bool) -> dict:
    from offline_geometry.common.io import read_bun_conf

    d = SHARED / "registration" / "bunny"
    if not d.exists():
        return {"unavailable": f"{d} missing"}
    conf = read_bun_conf(d / "bun.conf")
    tgt = read_cloud(d / "bun000.ply").points
    ext = float(np.ptp(tgt, axis=0).max())
    vox = ext / 50.0
    t = voxel_down(tgt, vox)
    out = {}
    for name in ("bun045.ply", "bun090.ply", "bun180.ply", "bun270.ply", "bun315.ply"):
        src = voxel_down(read_cloud(d / name).points, vox)
        T_gt = np.linalg.inv(conf["bun000.ply"]) @ conf[name]
        row = {}
        T = icp_point_to_plane(src, t, estimate_normals(t), np.eye(4), 2 * vox).T
        re, te = (
            se3.rotation_error_deg(T_gt[:3, :3], T[:3, :3]),
            se3.translation_error(T_gt[:3, 3], T[:3, 3]),
        )
        row["icp"] = {"RE_deg": re, "TE_m": te, "success": re < 15 and te < 0.1 * ext}
        if have_o3d:
            T = open3d_pipeline(src, t, vox)
            re, te = (
                se3.rotation_error_deg(T_gt[:3, :3], T[:3, :3]),
                se3.translation_error(T_gt[:3, 3], T[:3, 3]),
            )
            row["open3d"] = {"RE_deg": re, "TE_m": te, "success": re < 15 and te < 0.1 * ext}
        out[name + "->bun000.ply"] = row
    return out


def run(n_pairs: int = 100, weights: str | None = None, progress=None) -> dict:
    try:
        import open3d  # noqa: F401

        have_o3d = True
    except ImportError:
        have_o3d = False
    ours = Ours(Path(weights) if weights else None)
    out = {
        "7scenes_held_out": bench_7scenes(n_pairs, ours, have_o3d=have_o3d, progress=progress),
        "3dmatch_redkitchen_0_4": bench_3dmatch(have_o3d),
        "bunny": bench_bunny(have_o3d),
    }
    if ours.model is not None:
        from offline_geometry.registration.model import parameter_count

        out["model_parameters"] = parameter_count(ours.model)
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m offline_geometry bench-registration")
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--weights", help="model weights (.pt with its .json manifest)")
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args(argv)
    res = run(
        a.pairs, a.weights, progress=lambda i, n: print(f"\r{i}/{n}", end="", file=sys.stderr)
    )
    print(file=sys.stderr)
    txt = json.dumps(res, indent=1)
    if a.json:
        Path(a.json).write_text(txt)
    print(txt)
    return 0
