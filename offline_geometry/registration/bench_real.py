"""The registration benchmark's real scans (bench.py runs them): 3DMatch redkitchen
fragments 4 → 0 and the Stanford bunny scans, each → bun000, for every method in the same
run: our ICP from identity, Open3D's FPFH + RANSAC + ICP (when installed), the learned
model alone (`ours`), with its check (`ours+icp`), and the check with no model
(`check-only`: the 60 group hypotheses in a fixed order, registration/register.py)."""

from __future__ import annotations

import numpy as np

from offline_geometry.common import se3
from offline_geometry.common.io import read_cloud
from offline_geometry.common.points import voxel_down
from offline_geometry.common.timing import perf_ns
from offline_geometry.registration.bench_metrics import (
    F1_TAU_M,
    SHARED,
    _score,
    inlier_f1,
    open3d_pipeline,
)
from offline_geometry.registration.icp import estimate_normals, icp_point_to_plane
from offline_geometry.registration.register import LearnedRegistration, check_only


def bench_3dmatch(have_o3d: bool, ours: LearnedRegistration | None = None) -> dict:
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
    if ours is not None:
        from offline_geometry.registration.register import cloud_surfels

        n = ours.n_surfels

        def learned(refine: bool):
            ss, st = cloud_surfels(src, n, 0.05), cloud_surfels(tgt, n, 0.05)
            return ours.register(ss, st, s, t, voxel=0.05, refine=refine).T

        methods["ours"] = lambda: learned(False)
        methods["ours+icp"] = lambda: learned(True)
    methods["check-only"] = lambda: check_only(s, t, voxel=0.05).T
    for name, f in methods.items():
        t0 = perf_ns()
        T = f()
        dt = (perf_ns() - t0) * 1e-9
        ok, re, te = _score(T_gt, T)
        rmse = se3.rmse_under_info(T_gt, T, info)
        out[name] = {
            "F1": inlier_f1(s, t, T, T_gt, F1_TAU_M),
            "success_3dmatch_style": ok,
            "success_official": rmse < 0.2,
            "RE_deg": re,
            "TE_m": te,
            "rmse_m": rmse,
            "time_s": dt,
        }
    return out


def _methods(src_full, src, tgt_full, t, nt, vox, ext, have_o3d, ours) -> dict:
    """The bunny's methods for one scan, as callables returning T."""
    methods = {"icp": lambda: icp_point_to_plane(src, t, nt, np.eye(4), 2 * vox).T}
    if have_o3d:
        methods["open3d"] = lambda: open3d_pipeline(src, t, vox)
    if ours is not None:
        from offline_geometry.registration.register import cloud_surfels

        def learned(refine: bool):
            n = ours.n_surfels
            ss, st = cloud_surfels(src_full, n, vox), cloud_surfels(tgt_full, n, vox)
            return ours.register(ss, st, src, t, vox, refine, scale=2.0 / ext, tgt_normals=nt).T

        methods["ours"] = lambda: learned(False)
        methods["ours+icp"] = lambda: learned(True)
    methods["check-only"] = lambda: check_only(src, t, vox, tgt_normals=nt).T
    return methods


def bench_bunny(have_o3d: bool, ours: LearnedRegistration | None = None) -> dict:
    """Each real scan → bun000 (ground truth from bun.conf). The learned model sees the
    scans scaled to 2 m (it was trained on rooms), the ICP stages work in the scans' units.
    Success: RE < 15° and TE < 10 % of the bunny's extent."""
    from offline_geometry.common.io import read_bun_conf

    d = SHARED / "registration" / "bunny"
    if not d.exists():
        return {"unavailable": f"{d} missing"}
    conf = read_bun_conf(d / "bun.conf")
    tgt_full = read_cloud(d / "bun000.ply").points
    ext = float(np.ptp(tgt_full, axis=0).max())
    vox = ext / 50.0
    t = voxel_down(tgt_full, vox)
    nt = estimate_normals(t)
    out = {}
    for name in ("bun045.ply", "bun090.ply", "bun180.ply", "bun270.ply", "bun315.ply"):
        src_full = read_cloud(d / name).points
        src = voxel_down(src_full, vox)
        T_gt = np.linalg.inv(conf["bun000.ply"]) @ conf[name]
        methods = _methods(src_full, src, tgt_full, t, nt, vox, ext, have_o3d, ours)
        row = {}
        for m, f in methods.items():
            t0 = perf_ns()
            T = f()
            dt = (perf_ns() - t0) * 1e-9
            re, te = _score(T_gt, T)[1:]
            row[m] = {
                "RE_deg": re,
                "TE_m": te,
                "success": re < 15 and te < 0.1 * ext,
                "F1": inlier_f1(src, t, T, T_gt, 2 * vox),
                "time_s": dt,
            }
        out[name + "->bun000.ply"] = row
    return out
