"""python -m offline_geometry register SRC TGT [--method icp|surfel|surfel+icp]
[--init 4x4.txt] [--voxel V] [--max-dist D] --json

SRC and TGT are point clouds (PLY, PCD, NPY) or RGB-D frame prefixes (7-Scenes layout:
PREFIX.color.jpg, PREFIX.depth.png, camera-intrinsics.txt beside them). `T` maps source
points into the target frame (p_tgt = T·p_src, as Open3D), in the units of the inputs.
Bad input (empty, a single point, NaN, collinear, unreadable) exits 2 with the reason. A
registration that did not converge (too little overlap, a loose fit, ICP that did not
settle, no candidate through the free-space check) prints its JSON with
`"converged": false` and the `reason`, and exits 3 (registration/clouds.py). Any scale and
units: the voxel is 1/50 of the clouds' extent unless `--voxel` is given, and every radius
is a multiple of it; the learned model sees cloud files brought to 2 m across.

python -m offline_geometry focal-depth STACK_DIR --focus-distances FILE
[--method former|classical] --out D.png [--aif aif.png] [--align] [--weights W] --json

STACK_DIR holds the slices as image files in focus order (sorted by name); FILE one focus
distance in metres per line, in the same order (near to far or far to near). Writes D.png
(16-bit millimetres) and D.npy (float32 metres) beside it. A stack of one, slices of
different sizes, a missing, short or unsorted focus file exit 2 with the reason.

python -m offline_geometry bench-focal|bench-recon|bench-registration [OPTIONS]: the benchmarks,
each parsing its own options (`--help`).

python -m offline_geometry reconstruct VIEWS_DIR --method tsdf --out mesh.ply
[--voxel V] [--every K] --json: TSDF fusion of the RGB-D frames of VIEWS_DIR (7-Scenes
layout: frame-*.depth.png, frame-*.pose.txt, camera-intrinsics.txt), marching cubes, a PLY
or OBJ mesh. `--method sdf|wavelet-sdf [--iters N] [--scale S] [--sdf-loss depth|photometric]`:
the triplane SDF fitted to the frames at 1/S resolution by NeuS rendering, with
(wavelet-sdf) or without the wavelet prior's planes built from the depth frames, and with
the depth in its loss unless `--sdf-loss photometric` (the thesis's loss); the box is the
frames' depth frustum. Frames may also be focal stacks (frame-*.stack/, see `pipeline`):
their depth then comes from the shipped FocDepthFormer.
python -m offline_geometry reconstruct-points PTS --out mesh.ply [--iters N]
[--resolution R] --json: an SDF fitted to the oriented points of PTS (a PLY/PCD/NPY cloud,
normals estimated when absent, or a Stanford .conf listing range scans), marching cubes.
python -m offline_geometry bench-recon [--json FILE]: the parts of the reconstruction benchmark
that exist (TSDF, ours and Open3D's).

`--method surfel` is the learned model alone (the best of the 60 icosahedral group
hypotheses with the decoder's residual); `surfel+icp` checks its 8 best hypotheses
(`--hypotheses K`) with a coarse ICP and refines the best (registration/register.py).
When both inputs are RGB-D frames (their sensors at their origins), a candidate must also
pass the free-space check, and the next 8 hypotheses are checked while none does; the
JSON then carries `free_space_violation` and `free_space_consistent`.
The model was trained on indoor RGB-D surfels in metres (7-Scenes); `--weights W.pt`
takes another one (its manifest's sha256 is checked).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from offline_geometry.common.device import DeviceError

EXIT_INPUT = 2
CLOUD_SUFFIXES = (".ply", ".pcd", ".npy")


def _load_points(arg: str) -> np.ndarray:
    from offline_geometry.common.io import Cloud, backproject, check_cloud, read_cloud, read_rgbd

    p = Path(arg)
    if p.suffix.lower() in CLOUD_SUFFIXES:
        return read_cloud(p).points
    f = read_rgbd(p)
    pts = backproject(f.depth_m, f.K).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(1)]
    return check_cloud(Cloud(pts, source=str(p))).points


def _load_surfels(arg: str, n: int, voxel: float, segmentation: str = "slic"):
    """The model's input: SLIC (or block: `segmentation="grid"`) surfels of an RGB-D
    prefix, or surfels of a cloud file (register.cloud_surfels)."""
    from offline_geometry.common.io import read_rgbd
    from offline_geometry.registration.register import cloud_surfels
    from offline_geometry.registration.surfels import downsample, surfels_from_rgbd

    p = Path(arg)
    if p.suffix.lower() in CLOUD_SUFFIXES:
        return cloud_surfels(_load_points(arg), n, voxel)
    f = read_rgbd(p)
    return downsample(surfels_from_rgbd(f, max(2 * n, 1500), segmentation=segmentation), n)


def cmd_register(a: argparse.Namespace) -> int:
    from offline_geometry.common.io import GeometryInputError
    from offline_geometry.common.timing import perf_ns
    from offline_geometry.registration.clouds import EXIT_NOT_CONVERGED, extent, register_clouds

    learned = a.method != "icp"
    try:
        if learned and a.init:
            raise GeometryInputError("--init applies to --method icp only")
        if a.voxel is not None and not a.voxel > 0:
            raise GeometryInputError(f"--voxel must be positive, got {a.voxel}")
        src, tgt = _load_points(a.src), _load_points(a.tgt)
        init = np.eye(4)
        if a.init:
            init = np.loadtxt(a.init)
            if init.shape != (4, 4) or not np.isfinite(init).all():
                raise GeometryInputError(f"{a.init}: --init must hold a finite 4×4 matrix")
        reg = None
        if learned:
            from offline_geometry.registration.register import SHIPPED, LearnedRegistration

            reg = LearnedRegistration(a.weights or SHIPPED, a.device)
        ext_s, ext_t = extent(src), extent(tgt)
        if not min(ext_s, ext_t) > 0:
            raise GeometryInputError("a cloud has no extent (its points coincide)")
        if max(ext_s, ext_t) > 50 * min(ext_s, ext_t):
            raise GeometryInputError(
                f"the clouds' extents differ {max(ext_s, ext_t) / min(ext_s, ext_t):.0f}× "
                "(mismatched units? scale one of them first)"
            )
    except (GeometryInputError, OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    t0 = perf_ns()
    rgbd = [Path(x).suffix.lower() not in CLOUD_SUFFIXES for x in (a.src, a.tgt)]
    surfels = None
    if learned and any(rgbd):
        # SLIC surfels of an RGB-D frame (its colour image), cloud surfels of a cloud file

        def surfels(n, voxel):
            return (
                _load_surfels(a.src, n, voxel, a.surfels),
                _load_surfels(a.tgt, n, voxel, a.surfels),
            )

    try:
        r = register_clouds(
            src,
            tgt,
            a.method,
            voxel=a.voxel,
            max_dist=a.max_dist,
            init=init,
            model=reg,
            top_k=a.hypotheses,
            surfels=surfels,
            metric=any(rgbd),
            # an RGB-D frame's points are in its camera frame: the sensor sat at the origin
            viewpoints=tuple(np.zeros(3) if x else None for x in rgbd),
        )
    except GeometryInputError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    out = {"time_s": (perf_ns() - t0) * 1e-9, **r.as_json()}
    print(json.dumps(out) if a.json else json.dumps(out, indent=1))
    if not r.converged:
        print(f"error: registration did not converge: {r.reason}", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return 0


def cmd_focal_depth(a: argparse.Namespace) -> int:
    from offline_geometry.common.timing import perf_ns
    from offline_geometry.focal_depth.infer import stack_depth, write_depth

    t0 = perf_ns()
    try:
        model = None
        if a.method == "former" and a.weights:
            from offline_geometry.common.training import pick_device
            from offline_geometry.focal_depth.config import load_model

            model = load_model(a.weights).to(pick_device(a.device))
        r = stack_depth(
            a.stack_dir, a.focus_distances, a.method, model, a.work_px, a.align, a.device
        )
        stack, depth = r["stack"], r["depth"]
        paths = write_depth(a.out, depth)
        if a.aif:
            import cv2

            cv2.imwrite(a.aif, (np.clip(r["aif"], 0, 1)[..., ::-1] * 255).astype(np.uint8))
            paths["aif"] = a.aif
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    out = {
        "method": a.method,
        "slices": len(stack),
        "size": [int(stack.shape[1]), int(stack.shape[2])],
        "predict_ms": r["predict_ms"],
        "total_ms": (perf_ns() - t0) * 1e-6,
        "depth_range_m": [float(np.nanmin(depth)), float(np.nanmax(depth))],
        "outputs": paths,
    }
    if r["agreement"] is not None:
        out["agreement_with_classical"] = r["agreement"]
    if r["warning"]:
        out["warning"] = r["warning"]
        print(f"warning: {r['warning']}", file=sys.stderr)
    print(json.dumps(out) if a.json else json.dumps(out, indent=1))
    return 0


def cmd_reconstruct(a: argparse.Namespace) -> int:
    from offline_geometry.common.io import GeometryInputError
    from offline_geometry.common.timing import perf_ns
    from offline_geometry.reconstruction.tsdf import (
        ReconstructionError,
        TSDFVolume,
        frustum_bounds,
        mesh_format,
        write_mesh,
    )

    t0 = perf_ns()
    try:
        if a.method != "tsdf":
            from offline_geometry.common.device import pick_device

            pick_device(a.device)  # refused before the frames are read
        mesh_format(a.out)
        from offline_geometry.pipeline import PipelineConfig, list_frames, read_frames

        prefixes = list_frames(a.views_dir)[:: max(1, a.every)]
        frames, _ = read_frames(prefixes, PipelineConfig(), progress=False)  # focal: former
        missing = [str(f.source) for f in frames if f.pose is None]
        if missing:
            raise GeometryInputError(
                f"{missing[0]}: no .pose.txt (pose estimation is not built yet)"
            )
        K = frames[0].K
        lo, hi = frustum_bounds([f.depth_m for f in frames], [f.pose for f in frames], K, 0.1)
        if a.method == "tsdf":
            vol = TSDFVolume(lo, hi, a.voxel)
            for f in frames:
                vol.integrate(f.depth_m, K, f.pose)
            mesh = vol.extract()
        else:
            from offline_geometry.reconstruction.sdf_frames import sdf_loss_overrides, sdf_mesh

            mesh, _ = sdf_mesh(
                frames,
                [f.pose for f in frames],
                lo,
                hi,
                a.method == "wavelet-sdf",
                a.iters,
                a.scale,
                not a.json,
                sdf_loss_overrides(a.sdf_loss),
                a.device,
            )
        path = write_mesh(mesh, a.out)
    except (GeometryInputError, ReconstructionError, OSError, DeviceError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    out = {
        "method": a.method,
        "frames": len(frames),
        "voxel_m": a.voxel,
        "vertices": len(mesh.vertices),
        "triangles": len(mesh.faces),
        "mesh": path,
        "time_s": (perf_ns() - t0) * 1e-9,
    }
    print(json.dumps(out) if a.json else json.dumps(out, indent=1))
    return 0


def cmd_reconstruct_points(a: argparse.Namespace) -> int:
    from offline_geometry.common.io import GeometryInputError
    from offline_geometry.reconstruction.points_sdf import PointsSDFConfig, reconstruct_points
    from offline_geometry.reconstruction.tsdf import ReconstructionError, mesh_format

    cfg = PointsSDFConfig(iters=a.iters, resolution=a.resolution, seed=a.seed)
    try:
        from offline_geometry.common.device import pick_device

        pick_device(a.device)  # refused before the points are read
        mesh_format(a.out)
        out = reconstruct_points(a.points, a.out, cfg, progress=not a.json, device=a.device)
    except (GeometryInputError, ReconstructionError, OSError, DeviceError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    out.pop("config")
    print(json.dumps(out) if a.json else json.dumps(out, indent=1))
    return 0


def cmd_pipeline(a: argparse.Namespace) -> int:
    from offline_geometry.common.io import GeometryInputError
    from offline_geometry.pipeline import PipelineConfig, run_pipeline
    from offline_geometry.reconstruction.tsdf import ReconstructionError

    cfg = PipelineConfig(
        poses=a.poses,
        method=a.method,
        sdf_iters=a.iters,
        sdf_loss=a.sdf_loss,
        voxel_m=a.voxel,
        every=a.every,
        holdout_every=a.holdout_every,
        focal_method=a.focal_method,
        focal_weights=a.focal_weights or "",
        focal_align=a.focal_align,
    )
    try:
        rep = run_pipeline(a.input_dir, a.out, cfg, gt_mesh=a.gt_mesh, progress=not a.json)
    except (GeometryInputError, ReconstructionError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    rep.pop("config")
    if "ate" in rep:
        rep["ate"].pop("alignment")
    print(json.dumps(rep, default=float) if a.json else json.dumps(rep, indent=1, default=float))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from offline_geometry.common.device import add_device_argument
    from offline_geometry.reconstruction.sdf_frames import add_sdf_loss_argument
    from skyline_common.version import add_version_argument

    p = argparse.ArgumentParser(prog="skyline-geometry")
    add_version_argument(p, "skyline-geometry")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("register", help="register SRC onto TGT")
    r.add_argument("src")
    r.add_argument("tgt")
    r.add_argument("--method", choices=("surfel", "surfel+icp", "icp"), default="icp")
    r.add_argument("--init", help="a 4×4 initial transform (text)")
    r.add_argument(
        "--voxel", type=float, help="downsampling voxel (default: extent/50; RGB-D frames 5 cm)"
    )
    r.add_argument("--max-dist", type=float, help="ICP correspondence distance (2 voxels)")
    r.add_argument("--weights", help="surfel model weights (default: the shipped ones)")
    r.add_argument("--hypotheses", type=int, help="surfel+icp: group hypotheses checked (8)")
    r.add_argument("--json", action="store_true", help="one JSON line")
    r.add_argument(
        "--surfels",
        choices=("slic", "grid"),
        default="slic",
        help="RGB-D inputs: SLIC superpixels (as the model was trained; ~4 s a frame) or "
        "image blocks (~70 ms a frame, the same RR on the held-out pairs measured)",
    )
    add_device_argument(r)
    r.set_defaults(func=cmd_register)
    f = sub.add_parser("focal-depth", help="depth from a focal stack")
    f.add_argument("stack_dir")
    f.add_argument("--focus-distances", required=True, help="one distance (m) per line")
    f.add_argument("--method", choices=("former", "classical"), default="former")
    f.add_argument("--out", required=True, help="D.png (16-bit mm); D.npy beside it")
    f.add_argument("--aif", help="also write the all-in-focus composite here")
    f.add_argument("--align", action="store_true", help="align the slices first (ECC)")
    f.add_argument("--weights", help="FocDepthFormer weights (default: the shipped ones)")
    f.add_argument("--work-px", type=int, default=256, help="working size, long side")
    f.add_argument("--json", action="store_true", help="one JSON line")
    add_device_argument(f)
    f.set_defaults(func=cmd_focal_depth)
    rc = sub.add_parser("reconstruct", help="a mesh from posed RGB-D frames")
    rc.add_argument("views_dir")
    rc.add_argument("--method", choices=("wavelet-sdf", "sdf", "tsdf"), default="tsdf")
    rc.add_argument("--out", required=True, help="mesh.ply or mesh.obj")
    rc.add_argument("--voxel", type=float, default=0.02, help="TSDF voxel (m)")
    rc.add_argument("--every", type=int, default=1, help="use every K-th frame")
    rc.add_argument("--iters", type=int, default=1000, help="SDF fitting steps (sdf methods)")
    rc.add_argument("--scale", type=int, default=1, help="SDF fits the frames at 1/SCALE")
    add_sdf_loss_argument(rc)
    rc.add_argument("--json", action="store_true", help="one JSON line")
    add_device_argument(rc)
    rc.set_defaults(func=cmd_reconstruct)
    rp = sub.add_parser("reconstruct-points", help="a mesh from an oriented point cloud")
    rp.add_argument("points", help="PLY/PCD/NPY cloud, or a Stanford .conf of range scans")
    rp.add_argument("--out", required=True, help="mesh.ply or mesh.obj")
    rp.add_argument("--iters", type=int, default=1500, help="SDF fitting steps")
    rp.add_argument("--resolution", type=int, default=128, help="marching-cubes cells")
    rp.add_argument("--seed", type=int, default=0)
    rp.add_argument("--json", action="store_true", help="one JSON line")
    add_device_argument(rp)
    rp.set_defaults(func=cmd_reconstruct_points)
    pl = sub.add_parser("pipeline", help="RGB-D frames → poses → fused mesh, trajectory, report")
    pl.add_argument(
        "input_dir",
        help="7-Scenes-style frames (frame-*.color.jpg + .depth.png, or frame-*.stack/ focal"
        " stacks with focus_distances.txt)",
    )
    pl.add_argument("--out", required=True, help="folder for mesh.ply, trajectory.txt, report.json")
    pl.add_argument("--poses", choices=("files", "estimate"), default="files")
    pl.add_argument("--method", choices=("tsdf", "sdf", "wavelet-sdf"), default="tsdf")
    pl.add_argument("--iters", type=int, default=1000, help="SDF fitting steps (sdf methods)")
    add_sdf_loss_argument(pl)
    pl.add_argument("--voxel", type=float, default=0.02, help="TSDF voxel (m)")
    pl.add_argument("--every", type=int, default=1, help="use every K-th frame")
    pl.add_argument("--holdout-every", type=int, default=0, help="withhold every K-th frame")
    pl.add_argument("--gt-mesh", help="a ground-truth OBJ mesh for mesh metrics")
    pl.add_argument(
        "--focal-method", choices=("former", "classical"), default="former",
        help="depth of focal-stack frames: FocDepthFormer or classical depth from focus",
    )  # fmt: skip
    pl.add_argument("--focal-weights", help="FocDepthFormer weights (default: the shipped)")
    pl.add_argument("--focal-align", action="store_true", help="ECC-align each stack first")
    pl.add_argument("--json", action="store_true", help="one JSON line")
    pl.set_defaults(func=cmd_pipeline)
    for name, (_, what) in BENCHES.items():  # options: the benchmark's own parser
        sub.add_parser(name, help=what, add_help=False)
    return p


# Benchmarks parse their own options; the CLI hands them the rest of the command line.
BENCHES = {
    "bench-registration": (
        "offline_geometry.registration.bench",
        "the registration benchmarks (ours vs Open3D)",
    ),
    "bench-focal": (
        "offline_geometry.focal_depth.bench",
        "the focal-depth benchmark (ours vs classical)",
    ),
    "bench-recon": (
        "offline_geometry.reconstruction.bench",
        "the reconstruction benchmark (ours vs Open3D)",
    ),
}


def main(argv: list[str] | None = None) -> int:
    import importlib

    args = sys.argv[1:] if argv is None else list(argv)
    if args and args[0] in BENCHES:
        mod = importlib.import_module(BENCHES[args[0]][0])
        return mod.main(args[1:])
    a = build_parser().parse_args(args)
    return a.func(a)
