"""python -m offline_geometry register SRC TGT [--method icp|surfel|surfel+icp]
[--init 4x4.txt] [--voxel V] [--max-dist D] --json

SRC and TGT are point clouds (PLY, PCD, NPY) or RGB-D frame prefixes (7-Scenes layout:
PREFIX.color.jpg, PREFIX.depth.png, camera-intrinsics.txt beside them). `T` maps source
points into the target frame (p_tgt = T·p_src, as Open3D), in the units of the inputs.
Bad input (empty, a single point, NaN, collinear, unreadable) exits 2 with the reason.

Status (issue 8): `icp` works; the learned surfel model (`surfel`, `surfel+icp`) is not
trained yet and is refused with that reason.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

EXIT_INPUT = 2


def _load_points(arg: str) -> np.ndarray:
    from offline_geometry.common.io import Cloud, backproject, check_cloud, read_cloud, read_rgbd

    p = Path(arg)
    if p.suffix.lower() in (".ply", ".pcd", ".npy"):
        return read_cloud(p).points
    f = read_rgbd(p)
    pts = backproject(f.depth_m, f.K).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(1)]
    return check_cloud(Cloud(pts, source=str(p))).points


def cmd_register(a: argparse.Namespace) -> int:
    from firmware_app.clock import perf_ns
    from offline_geometry.common.io import GeometryInputError
    from offline_geometry.common.points import voxel_down
    from offline_geometry.registration.icp import estimate_normals, icp_point_to_plane

    if a.method != "icp":
        print(
            f"error: --method {a.method}: the learned surfel registration model is not trained "
            "yet (issue 8 open); use --method icp",
            file=sys.stderr,
        )
        return EXIT_INPUT
    try:
        src, tgt = _load_points(a.src), _load_points(a.tgt)
        init = np.eye(4)
        if a.init:
            init = np.loadtxt(a.init)
            if init.shape != (4, 4) or not np.isfinite(init).all():
                raise GeometryInputError(f"{a.init}: --init must hold a finite 4×4 matrix")
    except (GeometryInputError, OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    ext_s, ext_t = np.ptp(src, axis=0).max(), np.ptp(tgt, axis=0).max()
    if max(ext_s, ext_t) > 50 * min(ext_s, ext_t):
        print(
            f"error: the clouds' extents differ {max(ext_s, ext_t) / min(ext_s, ext_t):.0f}× "
            "(mismatched units? scale one of them first)",
            file=sys.stderr,
        )
        return EXIT_INPUT
    t0 = perf_ns()
    voxel = a.voxel or float(max(ext_s, ext_t)) / 100.0
    s, t = voxel_down(src, voxel), voxel_down(tgt, voxel)
    res = icp_point_to_plane(
        s, t, estimate_normals(t), init, max_dist=a.max_dist or 2.0 * voxel, max_iter=60
    )
    out = {
        "T": res.T.tolist(),
        "time_s": (perf_ns() - t0) * 1e-9,
        "fitness": res.fitness,
        "inlier_rmse": res.inlier_rmse,
        "method": a.method,
        "iterations": res.iterations,
    }
    print(json.dumps(out) if a.json else json.dumps(out, indent=1))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m offline_geometry")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("register", help="register SRC onto TGT")
    r.add_argument("src")
    r.add_argument("tgt")
    r.add_argument("--method", choices=("surfel", "surfel+icp", "icp"), default="icp")
    r.add_argument("--init", help="a 4×4 initial transform (text)")
    r.add_argument("--voxel", type=float, help="downsampling voxel (default: extent/100)")
    r.add_argument("--max-dist", type=float, help="ICP correspondence distance (2 voxels)")
    r.add_argument("--json", action="store_true", help="one JSON line")
    r.set_defaults(func=cmd_register)
    b = sub.add_parser("bench-registration", help="the issue-8 benchmarks (ours vs Open3D)")
    b.add_argument("--pairs", type=int, default=100)
    b.add_argument("--weights", help="learned model weights (.pt beside its .json)")
    b.add_argument("--json", help="also write the results to this file")
    b.set_defaults(func=cmd_bench)
    return p


def cmd_bench(a: argparse.Namespace) -> int:
    from offline_geometry.registration.bench import main as bench_main

    argv = ["--pairs", str(a.pairs)]
    if a.weights:
        argv += ["--weights", a.weights]
    if a.json:
        argv += ["--json", a.json]
    return bench_main(argv)


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    return a.func(a)
