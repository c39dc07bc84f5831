"""The end-to-end reconstruction pipeline (thesis Chapter 1).

`python -m offline_geometry pipeline INPUT_DIR --out OUT_DIR [--poses files|estimate]`

RGB-D frames in the 7-Scenes layout go in (`frame-NNNNNN.color.jpg|png`, `.depth.png` in
16-bit millimetres, optional `.pose.txt` camera-to-world, `camera-intrinsics.txt`).

1. Poses come from the files, or are estimated by chaining frame-to-frame point-to-plane
   ICP (`registration.icp`, coarse to fine, from a constant-velocity guess), each frame
   registered to a local map of the last few frames (KinectFusion registers to its model for
   the same reason: one frame's noise then does not become the next frame's reference). A
   frame whose registration fails (too few matches, a jump beyond the motion limit) keeps
   the constant-velocity pose and is counted in the report, not silently accepted.
2. Depth is fused by our TSDF (`reconstruction.tsdf`), or the frames are fitted by the
   triplane SDF (`method` sdf / wavelet-sdf, `sdf_mesh`); `every` thins the frames and
   `holdout_every` withholds every k-th frame from fusion to score the mesh against it.
3. Out come `mesh.ply`, `trajectory.txt` (TUM format: `index tx ty tz qx qy qz qw`, the
   frame index standing in for a time stamp) and `report.json`: ATE against the files' poses
   when they exist (RMSE after a rigid Umeyama alignment, TUM's convention), the withheld
   frames' median depth error, mesh metrics when a ground-truth mesh is given, and the time
   and peak memory of each stage.

Focal-stack frames go in the same way: `frame-NNNNNN.stack/` holds the slices
(image files in focus order, sorted by name) and `focus_distances.txt` (one distance in metres
per line, in the same order), beside the frame's optional `.pose.txt` and `.color.*` and the
folder's `camera-intrinsics.txt` (at the slices' resolution). Their depth comes from
FocDepthFormer (`focal_method` "former", the shipped weights unless `focal_weights`) or the
classical depth from focus, kept only strictly inside the stack's focus range (focus says
nothing beyond it, and a peak at the first or last slice only bounds the depth). Their
colour is `.color.*` when present, else the all-in-focus composite. A `.depth.png` beside a
stack is a *reference*, never fused: the report scores the predicted depth against it, and
withheld frames are scored against it. Folders may mix both kinds.
"""

from __future__ import annotations

import json
import resource
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from offline_geometry.common.io import (
    GeometryInputError,
    RgbdFrame,
    backproject,
    read_rgbd,
)
from offline_geometry.common.points import voxel_down
from offline_geometry.common.se3 import rotmat_to_quat
from offline_geometry.common.timing import perf_ns
from offline_geometry.reconstruction.sdf_frames import sdf_loss_overrides, sdf_mesh
from offline_geometry.reconstruction.tsdf import (
    ReconstructionError,
    TSDFVolume,
    check_pose,
    frustum_bounds,
    write_mesh,
)
from offline_geometry.registration.icp import estimate_normals, icp_point_to_plane


@dataclass
class PipelineConfig:
    poses: str = "files"  # files | estimate
    voxel_m: float = 0.02  # TSDF voxel
    trunc_voxels: float = 4.0
    method: str = "tsdf"  # tsdf | sdf | wavelet-sdf (the triplane SDF, with the prior or not)
    sdf_iters: int = 1000
    sdf_scale: int = 4  # the SDF fits colour at 1/sdf_scale of the frames' resolution
    sdf_loss: str = "depth"  # depth (DEPTH_SUPERVISED) | photometric (the thesis's loss)
    every: int = 1  # use every k-th frame
    holdout_every: int = 0  # withhold every k-th used frame from fusion (0: none)
    max_depth_m: float = 4.0  # depth beyond this is ignored (sensor noise grows as z²)
    # pose estimation
    icp_voxels_m: tuple[float, ...] = (0.04, 0.02)  # coarse to fine
    icp_max_dist_m: tuple[float, ...] = (0.10, 0.04)
    icp_iters: int = 30
    local_map_frames: int = 4
    min_fitness: float = 0.3
    max_step_m: float = 0.3  # larger frame-to-frame translations are rejected
    max_step_deg: float = 30.0
    # focal-stack frames
    focal_method: str = "former"  # former | classical
    focal_weights: str = ""  # FocDepthFormer weights ("" = the shipped ones)
    focal_work_px: int = 256
    focal_align: bool = False  # ECC-align each stack's slices first (hand-held captures)
    extra: dict = field(default_factory=dict)


STACK_SUFFIX = ".stack"
FOCUS_FILE = "focus_distances.txt"


def list_frames(root: str | Path) -> list[Path]:
    root = Path(root)
    if not root.is_dir():
        raise GeometryInputError(f"{root}: not a folder")
    found = {p.with_name(p.name[: -len(".depth.png")]) for p in root.glob("*.depth.png")}
    found |= {
        p.with_name(p.name[: -len(STACK_SUFFIX)]) for p in root.glob("*" + STACK_SUFFIX)
        if p.is_dir()
    }  # fmt: skip
    if not found:
        raise GeometryInputError(
            f"{root}: no frames (*.depth.png, or *{STACK_SUFFIX}/ focal-stack folders)"
        )
    return sorted(found)


def is_focal(prefix: Path) -> bool:
    return prefix.with_name(prefix.name + STACK_SUFFIX).is_dir()


def read_focal_frame(prefix: Path, cfg: PipelineConfig, model) -> tuple[RgbdFrame, dict]:
    """One focal-stack frame: depth from its stack, colour, K, pose, and the reference
    depth (`.depth.png` beside it) when there is one, with the predicted depth's error."""
    import cv2

    from offline_geometry.common.io import color_path, read_depth_png, read_intrinsics_pose
    from offline_geometry.focal_depth.infer import stack_depth

    sd = prefix.with_name(prefix.name + STACK_SUFFIX)
    try:
        r = stack_depth(
            sd, sd / FOCUS_FILE, cfg.focal_method, model, cfg.focal_work_px, cfg.focal_align
        )
    except ValueError as e:
        raise GeometryInputError(f"{prefix}: {e}") from None
    lo, hi = float(r["focus"].min()), float(r["focus"].max())
    d = np.asarray(r["depth"], np.float64)
    # strictly inside: a peak at the first or last slice only bounds the depth
    d = np.where(np.isfinite(d) & (d > lo) & (d < hi), d, 0.0)
    col_p = color_path(prefix)
    if col_p is not None:
        bgr = cv2.imread(str(col_p), cv2.IMREAD_COLOR)
        if bgr is None or bgr.shape[:2] != d.shape:
            raise GeometryInputError(f"{col_p}: unreadable, or not the stack's size {d.shape}")
        color = bgr[..., ::-1].copy()
    else:
        color = (np.clip(r["aif"], 0, 1) * 255).astype(np.uint8)
    K, pose = read_intrinsics_pose(prefix)
    info = {"predict_ms": r["predict_ms"], "slices": len(r["focus"]), "range_m": [lo, hi]}
    if r["agreement"] is not None:
        info["agreement"] = r["agreement"]
    ref_p = prefix.with_name(prefix.name + ".depth.png")
    ref = None
    if ref_p.exists():
        ref = read_depth_png(ref_p)
        if ref.shape != d.shape:
            raise GeometryInputError(f"{ref_p}: {ref.shape} is not the stack's size {d.shape}")
        both = (ref > 0) & (d > 0)
        if both.any():
            info["err_median_m"] = float(np.median(np.abs(d[both] - ref[both])))
        info["coverage"] = float(both.sum() / max((ref > 0).sum(), 1))
    info["reference"] = ref
    return RgbdFrame(color, d, K, pose, str(prefix)), info


def read_frames(prefixes, cfg: PipelineConfig, progress: bool):
    """RGB-D and focal-stack frames in order, and per focal frame (by position) its
    depth-from-focus figures and reference depth."""
    from tqdm import tqdm

    if cfg.focal_method not in ("former", "classical"):
        raise ValueError(f"focal_method must be former or classical, not {cfg.focal_method!r}")
    model = None
    if cfg.focal_method == "former" and any(is_focal(p) for p in prefixes):
        from offline_geometry.focal_depth.config import load_model
        from offline_geometry.focal_depth.model import SHIPPED

        model = load_model(cfg.focal_weights or SHIPPED)
    frames, focal = [], {}
    for k, p in enumerate(tqdm(prefixes, desc="read", unit="frame", disable=not progress)):
        if is_focal(p):
            f, focal[k] = read_focal_frame(p, cfg, model)
        else:
            f = read_rgbd(p)
        frames.append(f)
    return frames, focal


def frame_points(f: RgbdFrame, voxel: float, max_depth: float) -> np.ndarray:
    """Camera-frame points of one depth map, voxel-averaged (metres)."""
    d = np.where((f.depth_m > 0) & (f.depth_m < max_depth), f.depth_m, 0.0)
    p = backproject(d, f.K).reshape(-1, 3)
    p = p[np.isfinite(p).all(1)]
    if len(p) < 100:
        return np.zeros((0, 3))
    return voxel_down(p, voxel)


def _rel_ok(T: np.ndarray, cfg: PipelineConfig) -> bool:
    ang = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))
    return bool(np.linalg.norm(T[:3, 3]) <= cfg.max_step_m and ang <= cfg.max_step_deg)


def estimate_trajectory(
    frames: list[RgbdFrame], cfg: PipelineConfig, progress: bool = True
) -> tuple[list[np.ndarray], dict]:
    """Camera-to-world poses, the first frame at the origin: each frame is registered by
    point-to-plane ICP to a local map (the last `local_map_frames` frames in world
    coordinates), starting from the constant-velocity guess, coarse to fine."""
    from tqdm import tqdm

    poses = [np.eye(4)]
    clouds = {v: [] for v in cfg.icp_voxels_m}
    fitness, failed = [], []
    for v in cfg.icp_voxels_m:
        clouds[v].append(frame_points(frames[0], v, cfg.max_depth_m))
    if len(clouds[cfg.icp_voxels_m[-1]][0]) == 0:
        raise ReconstructionError(f"{frames[0].source}: no valid depth in the first frame")
    vel = np.eye(4)
    bar = tqdm(range(1, len(frames)), desc="poses (ICP)", unit="frame", disable=not progress)
    for i in bar:
        guess = poses[-1] @ vel
        T = guess
        ok = True
        fit = 0.0
        for v, md in zip(cfg.icp_voxels_m, cfg.icp_max_dist_m):
            src = frame_points(frames[i], v, cfg.max_depth_m)
            clouds[v].append(src)
            if len(src) < 50:
                ok = False
                continue
            k0 = max(0, i - cfg.local_map_frames)
            tgt = np.concatenate(
                [c @ P[:3, :3].T + P[:3, 3] for c, P in zip(clouds[v][k0:i], poses[k0:i])]
            )
            tgt = voxel_down(tgt, v)
            # normals face the most recent camera: the local map is seen from there
            n = estimate_normals(tgt, k=12, viewpoint=poses[-1][:3, 3])
            res = icp_point_to_plane(src, tgt, n, init=T, max_dist=md, max_iter=cfg.icp_iters)
            T, fit = res.T, res.fitness
        rel = np.linalg.inv(poses[-1]) @ T
        if not ok or fit < cfg.min_fitness or not _rel_ok(rel, cfg):
            failed.append(i)
            T = guess
            rel = vel
        fitness.append(fit)
        poses.append(T)
        vel = rel
        bar.set_postfix(fit=f"{fit:.2f}", failed=len(failed))
    info = {
        "frames_registered": len(frames) - 1 - len(failed),
        "frames_failed": failed,
        "fitness_median": float(np.median(fitness)) if fitness else float("nan"),
    }
    return poses, info


def umeyama_rigid(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The rotation and translation (no scale) that best map src points onto dst points in
    least squares (Umeyama 1991), as a 4×4."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    cov = (dst - mu_d).T @ (src - mu_s) / len(src)
    U, _, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = mu_d - R @ mu_s
    return T


def absolute_trajectory_error(est: list[np.ndarray], gt: list[np.ndarray]) -> dict:
    """ATE (TUM): camera positions aligned rigidly onto the ground truth, then the RMSE,
    mean, median and max of the position errors (metres)."""
    pe = np.array([T[:3, 3] for T in est])
    pg = np.array([T[:3, 3] for T in gt])
    if len(pe) < 3:
        raise ReconstructionError("ATE needs at least 3 poses")
    A = umeyama_rigid(pe, pg)
    err = np.linalg.norm(pe @ A[:3, :3].T + A[:3, 3] - pg, axis=1)
    return {
        "rmse_m": float(np.sqrt(np.mean(err**2))),
        "mean_m": float(err.mean()),
        "median_m": float(np.median(err)),
        "max_m": float(err.max()),
        "alignment": A.tolist(),
    }


def write_trajectory(poses: list[np.ndarray], indices: list[int], path: Path) -> str:
    """TUM trajectory format; the frame index stands in for the time stamp."""
    lines = ["# index tx ty tz qx qy qz qw (camera-to-world)"]
    for i, T in zip(indices, poses):
        w, x, y, z = rotmat_to_quat(T[:3, :3])
        t = T[:3, 3]
        lines.append(f"{i} {t[0]:.6f} {t[1]:.6f} {t[2]:.6f} {x:.7f} {y:.7f} {z:.7f} {w:.7f}")
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def peak_rss_mb() -> float:
    """This process's peak resident memory so far (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_pipeline(
    input_dir: str | Path,
    out_dir: str | Path,
    cfg: PipelineConfig | None = None,
    gt_mesh: str | Path | None = None,
    progress: bool = True,
) -> dict:
    from tqdm import tqdm

    cfg = cfg or PipelineConfig()
    if cfg.poses not in ("files", "estimate"):
        raise ValueError(f"poses must be 'files' or 'estimate', not {cfg.poses!r}")
    if cfg.method not in ("tsdf", "sdf", "wavelet-sdf"):
        raise ValueError(f"method must be tsdf, sdf or wavelet-sdf, not {cfg.method!r}")
    sdf_loss_overrides(cfg.sdf_loss)  # a wrong loss name fails before any work
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stages: dict[str, dict] = {}

    t0 = perf_ns()
    prefixes = list_frames(input_dir)[:: max(1, cfg.every)]
    idx = [int("".join(ch for ch in p.name if ch.isdigit()) or k) for k, p in enumerate(prefixes)]
    frames, focal = read_frames(prefixes, cfg, progress)
    stages["read"] = {"s": (perf_ns() - t0) * 1e-9, "frames": len(frames)}
    refs = {i: fi.pop("reference") for i, fi in focal.items()}
    if focal:
        errs = [fi["err_median_m"] for fi in focal.values() if "err_median_m" in fi]
        stages["depth_from_focus"] = {
            "frames": len(focal),
            "method": cfg.focal_method,
            "s": sum(fi["predict_ms"] for fi in focal.values()) * 1e-3,
            "err_median_m": float(np.median(errs)) if errs else None,
            "coverage_median": (
                float(np.median([fi["coverage"] for fi in focal.values() if "coverage" in fi]))
                if errs
                else None
            ),
            "err_against": "the .depth.png beside each stack (median of the frames' medians)",
        }
        checked = [fi for fi in focal.values() if "agreement" in fi]
        if checked:
            from offline_geometry.focal_depth.infer import disagreement_warning

            dff = stages["depth_from_focus"]
            rho = float(np.median([fi["agreement"] for fi in checked]))
            dff["agreement_with_classical_median"] = rho
            warn = disagreement_warning(
                rho,
                min(fi["slices"] for fi in checked),
                "these stacks (the median frame)",
                "--focal-method classical",
            )
            if warn:
                dff["warning"] = warn
                if progress:
                    print(f"warning: {dff['warning']}", file=sys.stderr)
    gt = [f.pose for f in frames]
    have_gt = all(p is not None for p in gt)
    if have_gt:
        gt = [check_pose(p, f"{f.source}.pose.txt") for p, f in zip(gt, frames)]
    if not any((f.depth_m > 0).any() for f in frames):
        raise ReconstructionError(f"{input_dir}: no valid depth in any frame")

    t0 = perf_ns()
    report: dict = {"input": str(input_dir), "frames": len(frames), "config": asdict(cfg)}
    if cfg.poses == "files":
        if not have_gt:
            miss = next(f.source for f in frames if f.pose is None)
            raise GeometryInputError(f"{miss}: no .pose.txt (use --poses estimate)")
        poses = gt
    else:
        poses, info = estimate_trajectory(frames, cfg, progress)
        report["registration"] = info
    stages["poses"] = {"s": (perf_ns() - t0) * 1e-9, "source": cfg.poses}
    report["trajectory"] = write_trajectory(poses, idx, out / "trajectory.txt")
    if have_gt and cfg.poses == "estimate":
        report["ate"] = absolute_trajectory_error(poses, gt)

    k = cfg.holdout_every
    fuse = [i for i in range(len(frames)) if not (k and i % k == 0)]
    held = [i for i in range(len(frames)) if k and i % k == 0]
    t0 = perf_ns()
    K = frames[0].K
    depths = [np.where(frames[i].depth_m < cfg.max_depth_m, frames[i].depth_m, 0.0) for i in fuse]
    lo, hi = frustum_bounds(depths, [poses[i] for i in fuse], K, cfg.trunc_voxels * cfg.voxel_m)
    if cfg.method == "tsdf":
        vol = TSDFVolume(lo, hi, cfg.voxel_m, trunc=cfg.trunc_voxels * cfg.voxel_m)
        for d, i in tqdm(
            list(zip(depths, fuse)), desc="fuse (TSDF)", unit="frame", disable=not progress
        ):
            vol.integrate(d, K, poses[i])
        stages["fuse"] = {
            "s": (perf_ns() - t0) * 1e-9,
            "frames": len(fuse),
            "voxels": int(np.prod(vol.dims)),
            "peak_rss_mb": peak_rss_mb(),
        }
        t0 = perf_ns()
        mesh = vol.extract()
    else:
        mesh, info = sdf_mesh(
            [frames[i] for i in fuse],
            [poses[i] for i in fuse],
            lo,
            hi,
            cfg.method == "wavelet-sdf",
            cfg.sdf_iters,
            cfg.sdf_scale,
            progress,
            sdf_loss_overrides(cfg.sdf_loss),
        )
        stages["fuse"] = {
            "s": info["fit_s"],
            "frames": len(fuse),
            "method": cfg.method,
            "resolution": info["resolution"],
            "final": info["history"][-1],
            "peak_rss_mb": peak_rss_mb(),
        }
        t0 = perf_ns()
    stages["mesh"] = {"s": (perf_ns() - t0) * 1e-9, "triangles": len(mesh.faces)}
    report["mesh"] = write_mesh(mesh, out / "mesh.ply")
    if held:
        from offline_geometry.reconstruction.render import withheld_depth

        t0 = perf_ns()
        ref = [refs[i] if refs.get(i) is not None else frames[i].depth_m for i in held]
        hf = [RgbdFrame(frames[i].color, r, K, poses[i]) for i, r in zip(held, ref)]
        report["withheld"] = {
            "frames": len(held),
            **withheld_depth(mesh, hf, K, frames[0].depth_m.shape),
        }
        if any(refs.get(i) is not None for i in held):
            report["withheld"]["reference"] = "the .depth.png beside the stacks (not fused)"
        stages["withheld_depth"] = {"s": (perf_ns() - t0) * 1e-9}
    if gt_mesh:
        from offline_geometry.common.io import read_obj
        from offline_geometry.common.metrics import mesh_scores

        gv, gf = read_obj(gt_mesh)
        report["mesh_metrics"] = mesh_scores(mesh, gv, gf, tau=2 * cfg.voxel_m)
    report["stages"] = stages
    report["peak_rss_mb"] = peak_rss_mb()
    (out / "report.json").write_text(json.dumps(report, indent=1, default=float) + "\n")
    report["report"] = str(out / "report.json")
    return report
