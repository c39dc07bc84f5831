"""The reconstruction benchmark: our TSDF fusion against Open3D's
`VoxelBlockGrid` (the peer, when `pip install -e .[geometry-bench]` is there) on

- the bunny, rendered views: depth maps rendered from the Stanford bunny mesh with our
  z-buffer (`render.py`) at `views` poses on a sphere around it, fused, and the mesh scored
  against the ground-truth mesh (Chamfer, F1 at τ, normal consistency; 200k samples each);
- real 7-Scenes, 200 frames: fuse 180 (every tenth withheld), render the mesh's depth at the
  20 withheld poses and compare it with the real Kinect depth (median absolute error over
  pixels valid in both).

- the bunny range scans (the point path): the six real scans registered through bun.conf,
  an SDF fitted to their oriented points (`points_sdf.py`), scored against the
  reconstructed bunny mesh, with Open3D's screened Poisson on the same points as the peer.

- real 7-Scenes, the pipeline: poses estimated by chained ICP on the 200 frames' depth
  (every tenth withheld from fusion), ATE against the files' poses; the peer is Open3D's
  point-to-plane ICP chained on the same points.

- the bunny, colour views (the same poses, a procedural per-vertex texture): the triplane
  SDF with NeuS rendering, with the wavelet prior's planes (`wavelet_sdf`) and without
  (`sdf`), scored like the TSDF mesh.

- real 7-Scenes as focal stacks (`7scenes_focal`): frames 150-199 as the focal benchmark's synthetic
  stacks through the pipeline, depth from FocDepthFormer and from the classical method,
  fused, the withheld frames' real depth scoring the meshes (`seven_scenes_focal`).

- the bunny from few views (`bunny_few_views`, `FEW_VIEWS` = 6 by default): the same three
  methods on 6 views. From 24 exact depth maps the TSDF mesh is already within 1.22× of the
  metric's sampling floor (a perfect mesh scores 0.82× the TSDF's Chamfer), so that part
  cannot separate the methods; from few views the TSDF leaves the surface no view saw
  open, and the SDF's prior (Eikonal smoothness, the wavelet planes) has to close it.

Time and peak memory of each stage are reported.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from offline_geometry.common.io import read_obj, read_rgbd, scale_intrinsics
from offline_geometry.common.metrics import mesh_scores, sampling_floor
from offline_geometry.common.timing import perf_ns
from offline_geometry.pipeline import list_frames, peak_rss_mb
from offline_geometry.reconstruction.bench_report import PARTS, print_summary
from offline_geometry.reconstruction.open3d_peers import (
    open3d_poisson,
    open3d_trajectory,
    open3d_tsdf,
)
from offline_geometry.reconstruction.render import render_depth, sphere_poses, withheld_depth
from offline_geometry.reconstruction.sdf_frames import add_sdf_loss_argument
from offline_geometry.reconstruction.tsdf import TSDFVolume, frustum_bounds, write_mesh

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared" / "data"


def bunny_views(
    out: Path, views: int, hw=(240, 320), sdf_iters: int = 1000, sdf_loss: str = "depth"
) -> dict:
    gt_v, gt_f = read_obj(SHARED / "meshes" / "stanford_bunny.obj")
    centre = 0.5 * (gt_v.min(0) + gt_v.max(0))
    ext = float(np.ptp(gt_v, 0).max())
    K = np.array([[300.0, 0, hw[1] / 2], [0, 300.0, hw[0] / 2], [0, 0, 1]])
    poses = sphere_poses(centre, 2.2 * ext, views)
    t0 = perf_ns()
    depths = [render_depth(gt_v, gt_f, K, T, hw) for T in poses]
    t_render = (perf_ns() - t0) * 1e-9
    voxel = ext / 128.0
    tau = ext / 100.0  # 1 % of the object's size (≈ 1.5 mm on the 0.156 m bunny)
    res = {
        "views": views,
        "resolution": list(hw),
        "voxel": voxel,
        "tau": tau,
        "units": "metres (the mesh's units)",
        "render_s": t_render,
        "chamfer_floor": sampling_floor(gt_v, gt_f),
    }
    t0 = perf_ns()
    lo, hi = frustum_bounds(depths, poses, K, 4 * voxel)
    vol = TSDFVolume(lo, hi, voxel)
    for d, T in zip(depths, poses):
        vol.integrate(d, K, T)
    mesh = vol.extract()
    t_ours = (perf_ns() - t0) * 1e-9
    m = mesh_scores(mesh, gt_v, gt_f, tau)
    m.update(mesh=write_mesh(mesh, out / "bunny_tsdf.ply"), time_s=t_ours)
    res["tsdf"] = m
    t0 = perf_ns()
    o3 = open3d_tsdf(depths, poses, K, voxel, 4 * voxel, hw)
    if o3 is not None:
        mo = mesh_scores(o3, gt_v, gt_f, tau)
        mo.update(
            mesh=write_mesh(o3, out / "bunny_open3d_tsdf.ply"), time_s=(perf_ns() - t0) * 1e-9
        )
        res["open3d_tsdf"] = mo
    res.update(learned_views(out, gt_v, gt_f, views, hw, tau, sdf_iters, sdf_loss))
    return res


def learned_views(
    out: Path,
    gt_v,
    gt_f,
    n_views: int,
    hw,
    tau: float,
    iters: int,
    sdf_loss: str = "depth",
    scale: dict | None = None,
    device: str = "cpu",
    score_n: int = 200_000,
) -> dict:
    """The triplane SDF on colour renders of the bunny (procedural texture), with and
    without the wavelet prior's planes (the depth of the same views feeds the prior and,
    with `sdf_loss` "depth", the loss, with the empty background as free space). `scale`:
    TriplaneSDFConfig fields (triplane_sdf.THESIS_SCALE: the thesis's rays, samples and
    decoder; bench/gpu_run.sh); `device` where the fit runs; `score_n` the surface samples
    each way for the scores (a dry run's untrained blob is far from the bunny everywhere,
    which makes the nearest-neighbour search slow: 40 s at 200 000)."""
    from offline_geometry.reconstruction.sdf_frames import sdf_loss_overrides
    from offline_geometry.reconstruction.triplane_sdf import (
        SceneBox,
        TriplaneSDFConfig,
        reconstruct_views,
    )
    from offline_geometry.reconstruction.views import render_views

    V = render_views(gt_v, gt_f, n_views, hw)
    centre = 0.5 * (gt_v.min(0) + gt_v.max(0))
    box = SceneBox(centre, float(np.ptp(gt_v, 0).max()) / 2 / 0.8)
    res = {}
    for key, use_w in (("wavelet_sdf", True), ("sdf", False)):
        loss = sdf_loss_overrides(sdf_loss, empty_background=True)
        cfg = TriplaneSDFConfig(**{**(scale or {}), "iters": iters, "use_wavelet": use_w, **loss})
        t0 = perf_ns()
        mesh, info = reconstruct_views(V, box, cfg, progress=True, device=device)
        m = mesh_scores(mesh, gt_v, gt_f, tau, n=score_n)
        m.update(
            mesh=write_mesh(mesh, out / f"bunny_{key}.ply"),
            time_s=(perf_ns() - t0) * 1e-9,
            fit_s=info["fit_s"],
            iters=iters,
            sdf_loss=sdf_loss,
            device=device,
            final=info["history"][-1],
            peak_rss_mb=peak_rss_mb(),
        )
        res[key] = m
    return res


def bunny_points(out: Path, iters: int = 1500) -> dict:
    """The point path on the real bunny range scans (registered through bun.conf), scored
    against the reconstructed bunny mesh; Open3D's Poisson on the same points beside it."""
    from offline_geometry.reconstruction.points_sdf import (
        PointsSDFConfig,
        extract_mesh,
        fit_points_sdf,
        oriented_cloud,
    )

    gt_v, gt_f = read_obj(SHARED / "meshes" / "stanford_bunny.obj")
    tau = float(np.ptp(gt_v, 0).max()) / 100.0
    cloud = oriented_cloud(SHARED / "registration" / "bunny" / "bun.conf")
    cfg = PointsSDFConfig(iters=iters)
    t0 = perf_ns()
    sdf = fit_points_sdf(cloud, cfg, progress=True)
    t_fit = (perf_ns() - t0) * 1e-9
    t0 = perf_ns()
    mesh = extract_mesh(sdf, cfg.resolution)
    t_mc = (perf_ns() - t0) * 1e-9
    res = mesh_scores(mesh, gt_v, gt_f, tau)
    res.update(
        mesh=write_mesh(mesh, out / "bunny_points_sdf.ply"),
        time_s=t_fit + t_mc,
        fit_s=t_fit,
        marching_cubes_s=t_mc,
        points=len(cloud),
        scans=cloud.source,
        iters=iters,
        peak_rss_mb=peak_rss_mb(),
    )
    t0 = perf_ns()
    po = open3d_poisson(cloud)
    if po is not None:
        mo = mesh_scores(po, gt_v, gt_f, tau)
        mo.update(
            mesh=write_mesh(po, out / "bunny_open3d_poisson.ply"), time_s=(perf_ns() - t0) * 1e-9
        )
        res["open3d_poisson"] = mo
    return res


def seven_scenes(
    out: Path, voxel: float = 0.02, sdf_iters: int = 1000, sdf_loss: str = "depth"
) -> dict:
    root = SHARED / "rgbd_7scenes"
    frames = [read_rgbd(root / f"frame-{i:06d}") for i in range(200)]
    held = [f for i, f in enumerate(frames) if i % 10 == 0]
    fuse = [f for i, f in enumerate(frames) if i % 10 != 0]
    K = frames[0].K
    hw = frames[0].depth_m.shape
    res = {"frames_fused": len(fuse), "frames_withheld": len(held), "voxel_m": voxel}
    t0 = perf_ns()
    lo, hi = frustum_bounds([f.depth_m for f in fuse], [f.pose for f in fuse], K, 0.1)
    vol = TSDFVolume(lo, hi, voxel)
    for f in fuse:
        vol.integrate(f.depth_m, K, f.pose)
    t_fuse = (perf_ns() - t0) * 1e-9
    t0 = perf_ns()
    mesh = vol.extract()
    t_mc = (perf_ns() - t0) * 1e-9
    res["tsdf"] = {
        **withheld_depth(mesh, held, K, hw),
        "mesh": write_mesh(mesh, out / "7scenes_tsdf.ply"),
        "fuse_s": t_fuse,
        "fuse_ms_per_frame": 1e3 * t_fuse / len(fuse),
        "marching_cubes_s": t_mc,
        "voxels": int(np.prod(vol.dims)),
        "peak_rss_mb": peak_rss_mb(),
    }
    t0 = perf_ns()
    o3 = open3d_tsdf([f.depth_m for f in fuse], [f.pose for f in fuse], K, voxel, 4 * voxel, hw)
    if o3 is not None:
        res["open3d_tsdf"] = {
            **withheld_depth(o3, held, K, hw),
            "mesh": write_mesh(o3, out / "7scenes_open3d_tsdf.ply"),
            "time_s": (perf_ns() - t0) * 1e-9,
        }
    if sdf_iters:
        res.update(seven_scenes_learned(out, fuse, held, lo, hi, sdf_iters, sdf_loss=sdf_loss))
    else:
        res["wavelet_sdf"] = res["sdf"] = "not run (--sdf-iters 0)"
    res.update(seven_scenes_pipeline(root, out))
    return res


def seven_scenes_focal(out: Path, frames=range(150, 200), holdout_every: int = 10) -> dict:
    """The pipeline on focal-stack frames: 7-Scenes frames 150-199 (the focal benchmark's held-out
    frames, never trained on) at 192×144, each turned into the focal benchmark's synthetic 10-slice
    stack and written in the pipeline's layout (stack + focus distances + the files' pose,
    the real Kinect depth beside it only as the reference). Depth from FocDepthFormer and
    from the classical method, TSDF-fused at the files' poses with every tenth frame
    withheld; the withheld frames' real depth scores the meshes, and the Kinect depth itself
    fused at the same resolution is the reference row."""
    import cv2

    from offline_geometry.focal_depth import data as FD
    from offline_geometry.pipeline import FOCUS_FILE, STACK_SUFFIX, PipelineConfig, run_pipeline

    root = SHARED / "rgbd_7scenes"
    t0 = perf_ns()
    stacks = FD.held_out_stacks(FD.StackSpec(), root, frames)
    seq, kin = out / "7scenes_focal_frames", out / "7scenes_focal_kinect"
    # FD.load_frame resizes the depth with INTER_NEAREST
    Ks = scale_intrinsics(np.loadtxt(root / "camera-intrinsics.txt"), FD.FRAME_HW[1] / 640.0)
    for folder in (seq, kin):
        folder.mkdir(parents=True, exist_ok=True)
        np.savetxt(folder / "camera-intrinsics.txt", Ks)
    for i, st in zip(frames, stacks):
        name = f"frame-{i:06d}"
        rgb, d = FD.load_frame(root, i)
        mm = np.round(np.where(d > 0, d, 0) * 1000).astype(np.uint16)
        sd = seq / (name + STACK_SUFFIX)
        sd.mkdir(exist_ok=True)
        for k, im in enumerate(st.images):
            cv2.imwrite(str(sd / f"{k:02d}.png"), im[..., ::-1])
        (sd / FOCUS_FILE).write_text("\n".join(f"{x:.6f}" for x in st.focus) + "\n")
        for folder in (seq, kin):
            cv2.imwrite(str(folder / f"{name}.depth.png"), mm)
            (folder / f"{name}.pose.txt").write_bytes((root / f"{name}.pose.txt").read_bytes())
        cv2.imwrite(str(kin / f"{name}.color.png"), rgb[..., ::-1])
    res = {
        "frames": len(stacks),
        "holdout_every": holdout_every,
        "resolution": f"{FD.FRAME_HW[1]}x{FD.FRAME_HW[0]}",
        "stacks": "the focal benchmark's held-out synthesis: 10 slices, 0.7-3.5 m, f/1.4",
        "synth_s": (perf_ns() - t0) * 1e-9,
    }
    runs = (
        ("former", seq, "former"),
        ("classical", seq, "classical"),
        ("kinect_depth", kin, "former"),
    )
    for key, folder, method in runs:
        cfg = PipelineConfig(holdout_every=holdout_every, focal_method=method)
        t0 = perf_ns()
        rep = run_pipeline(folder, out / f"7scenes_focal_{key}", cfg, progress=False)
        dff = rep["stages"].get("depth_from_focus", {})
        res[key] = {
            "depth_err_median_m": dff.get("err_median_m"),
            "withheld_depth_err_median_m": rep["withheld"]["depth_err_median_m"],
            "withheld_coverage": rep["withheld"]["depth_coverage"],
            "mesh": rep["mesh"],
            "time_s": (perf_ns() - t0) * 1e-9,
            "depth_from_focus_s": dff.get("s"),
        }
    return res


def seven_scenes_learned(
    out: Path, fuse, held, lo, hi, iters: int, scale: int = 4, sdf_loss: str = "depth"
) -> dict:
    """The triplane SDF (with and without the wavelet prior) on the 180 fused frames at 1/4
    resolution (160×120; `pipeline.sdf_mesh`: started inside out, a room seen from within),
    its mesh scored like the TSDF's: depth rendered at the 20 withheld poses (full
    resolution) against the real depth."""
    from offline_geometry.reconstruction.sdf_frames import sdf_loss_overrides, sdf_mesh

    H, W = fuse[0].depth_m.shape
    res = {}
    for key, use_w in (("wavelet_sdf", True), ("sdf", False)):
        t0 = perf_ns()
        mesh, info = sdf_mesh(
            fuse, [f.pose for f in fuse], lo, hi, use_w, iters, scale, True,
            sdf_loss_overrides(sdf_loss),
        )  # fmt: skip
        res[key] = {
            **withheld_depth(mesh, held, held[0].K, (H, W)),
            "mesh": write_mesh(mesh, out / f"7scenes_{key}.ply"),
            "time_s": (perf_ns() - t0) * 1e-9,
            "fit_s": info["fit_s"],
            "iters": iters,
            "sdf_loss": sdf_loss,
            "views": len(fuse),
            "resolution": info["resolution"],
            "final": info["history"][-1],
            "peak_rss_mb": peak_rss_mb(),
        }
    return res


def seven_scenes_pipeline(root: Path, out: Path) -> dict:
    """The pipeline with estimated poses (chained point-to-plane ICP on the depth, every
    tenth frame withheld from fusion) against the files' poses; the peer is Open3D's
    point-to-plane ICP chained frame to frame on the same points."""
    from offline_geometry.pipeline import PipelineConfig, absolute_trajectory_error, run_pipeline

    cfg = PipelineConfig(poses="estimate", holdout_every=10)
    rep = run_pipeline(root, out / "7scenes_pipeline", cfg, progress=False)
    res = {
        "pipeline_ate_m": rep["ate"]["rmse_m"],
        "pipeline": {
            "ate": {k: v for k, v in rep["ate"].items() if k != "alignment"},
            "registration": rep["registration"],
            "withheld_depth_err_median_m": rep["withheld"]["depth_err_median_m"],
            "mesh": rep["mesh"],
            "trajectory": rep["trajectory"],
            "stages": rep["stages"],
        },
    }
    t0 = perf_ns()
    frames = [read_rgbd(p) for p in list_frames(root)]
    o3 = open3d_trajectory(frames, cfg)
    if o3 is not None:
        ate = absolute_trajectory_error(o3, [f.pose for f in frames])
        res["open3d_icp"] = {
            "ate_rmse_m": ate["rmse_m"],
            "ate_median_m": ate["median_m"],
            "time_s": (perf_ns() - t0) * 1e-9,
        }
    return res


FEW_VIEWS = 6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m offline_geometry bench-recon")
    ap.add_argument("--out", default="runs/bench_recon")
    ap.add_argument("--views", type=int, default=24, help="rendered bunny views")
    ap.add_argument(
        "--few-views", type=int, default=FEW_VIEWS, help="bunny views of the few-view part"
    )
    ap.add_argument("--points-iters", type=int, default=1500, help="point-path SDF steps")
    ap.add_argument("--sdf-iters", type=int, default=1000, help="triplane SDF steps per method")
    add_sdf_loss_argument(ap)
    ap.add_argument(
        "--parts",
        default=",".join(PARTS),
        help="comma-separated parts to run (the others are reported as not run)",
    )
    ap.add_argument("--json", help="also write the results to this file")
    a = ap.parse_args(argv)
    parts = set(a.parts.split(","))
    if parts - set(PARTS):
        ap.error(f"unknown parts {sorted(parts - set(PARTS))}; known: {', '.join(PARTS)}")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    run = {
        "bunny_views": lambda: bunny_views(
            out, a.views, sdf_iters=a.sdf_iters, sdf_loss=a.sdf_loss
        ),
        "bunny_few_views": lambda: bunny_views(
            out / "few_views", a.few_views, sdf_iters=a.sdf_iters, sdf_loss=a.sdf_loss
        ),
        "bunny_points": lambda: bunny_points(out, a.points_iters),
        "7scenes": lambda: seven_scenes(out, sdf_iters=a.sdf_iters, sdf_loss=a.sdf_loss),
        "7scenes_focal": lambda: seven_scenes_focal(out),
    }
    res = {k: run[k]() if k in parts else "not run (--parts)" for k in PARTS}
    text = json.dumps(res, indent=1, default=float)
    if a.json:
        Path(a.json).write_text(text)
    print_summary(res)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
