"""The issue-10 pipeline: posed or unposed RGB-D frames in, trajectory, mesh and report out."""

import json

import numpy as np
import pytest

from offline_geometry.common.io import GeometryInputError
from offline_geometry.common.se3 import make_T, random_rotation
from offline_geometry.pipeline import (
    PipelineConfig,
    absolute_trajectory_error,
    run_pipeline,
    umeyama_rigid,
)
from offline_geometry.reconstruction.tsdf import ReconstructionError

HW = (96, 128)


def _write_sequence(root, n=10, seed=3, poses=True):
    """A camera walking and turning inside a procedural room, written in the 7-Scenes
    layout (16-bit mm depth, colour, camera-to-world pose, intrinsics)."""
    import cv2

    from offline_geometry.reconstruction.autoencoder import kinect_intrinsics, procedural_room
    from offline_geometry.reconstruction.render import look_at, render_depth

    rng = np.random.default_rng(seed)
    v, f, (W, D, H) = procedural_room(rng)
    K = kinect_intrinsics(HW)
    root.mkdir(parents=True, exist_ok=True)
    np.savetxt(root / "camera-intrinsics.txt", K)
    gt = []
    for i in range(n):
        eye = np.array([-0.3 + 0.05 * i, -0.2 + 0.02 * i, 1.3 + 0.01 * i])
        yaw = 0.4 + 0.05 * i
        T = look_at(eye, eye + [np.cos(yaw), np.sin(yaw), -0.25], up=(0.0, 0.0, 1.0))
        d = render_depth(v, f, K, T, HW, near=0.02)
        pre = root / f"frame-{i:06d}"
        cv2.imwrite(str(pre) + ".depth.png", np.round(d * 1000).astype(np.uint16))
        cv2.imwrite(str(pre) + ".color.png", np.full(HW + (3,), 128, np.uint8))
        if poses:
            np.savetxt(str(pre) + ".pose.txt", T)
        gt.append(T)
    return gt


def test_umeyama_and_ate_undo_a_rigid_offset():
    rng = np.random.default_rng(0)
    gt = [make_T(random_rotation(rng), rng.normal(size=3)) for _ in range(12)]
    A = make_T(random_rotation(rng), np.array([1.0, -2.0, 0.5]))
    est = [A @ T for T in gt]
    pts = np.array([T[:3, 3] for T in est])
    B = umeyama_rigid(pts, np.array([T[:3, 3] for T in gt]))
    assert np.allclose(B, np.linalg.inv(A), atol=1e-9)
    assert absolute_trajectory_error(est, gt)["rmse_m"] < 1e-9
    noisy = [T.copy() for T in est]
    noisy[3][:3, 3] += [0.1, 0, 0]
    assert 0.0 < absolute_trajectory_error(noisy, gt)["rmse_m"] < 0.1


def test_estimated_poses_track_a_rendered_walk(tmp_path):
    """Chained point-to-plane ICP on the depth alone recovers the walk to about a
    centimetre (ATE after rigid alignment), and the outputs are on disk."""
    _write_sequence(tmp_path / "seq")
    cfg = PipelineConfig(poses="estimate", voxel_m=0.04, holdout_every=5)
    rep = run_pipeline(tmp_path / "seq", tmp_path / "out", cfg, progress=False)
    assert rep["registration"]["frames_failed"] == []
    assert rep["ate"]["rmse_m"] < 0.02, rep["ate"]
    for key in ("mesh", "trajectory", "report"):
        assert (tmp_path / "out" / rep[key].split("/")[-1]).exists()
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert saved["withheld"]["frames"] == 2 and saved["withheld"]["depth_err_median_m"] < 0.03
    assert {"read", "poses", "fuse", "mesh"} <= set(saved["stages"])
    rows = (tmp_path / "out" / "trajectory.txt").read_text().splitlines()
    assert len(rows) == 1 + 10 and len(rows[1].split()) == 8


def test_the_pipeline_can_fit_the_triplane_sdf_instead_of_fusing(tmp_path):
    """`method` sdf: the frames (at 1/sdf_scale) go to the triplane SDF, started inside out,
    and its mesh is what comes out; the report says which method made it."""
    _write_sequence(tmp_path / "seq", n=4)
    cfg = PipelineConfig(method="sdf", sdf_iters=5, sdf_scale=2)
    rep = run_pipeline(tmp_path / "seq", tmp_path / "out", cfg, progress=False)
    fuse = rep["stages"]["fuse"]
    assert fuse["method"] == "sdf" and fuse["resolution"] == "64x48" and fuse["frames"] == 4
    assert rep["stages"]["mesh"]["triangles"] > 0 and (tmp_path / "out" / "mesh.ply").exists()


def test_the_sdf_starts_with_every_camera_in_free_space():
    """A room: the box is fitted to what the depth saw, so the cameras sit at its edge (as
    7-Scenes', up to 1.3 half-sizes from its centre); the inside-out start sphere is
    centred on them and holds each with a margin (f > 0). An object seen from around it:
    the usual sphere at the box's centre."""
    from offline_geometry.reconstruction.sdf_frames import start_sphere
    from offline_geometry.reconstruction.triplane_sdf import SceneBox

    box = SceneBox(np.zeros(3), 2.0)
    rng = np.random.default_rng(0)
    room = [make_T(np.eye(3), np.array([0.0, 0.3, -2.2]) + rng.normal(0, 0.3, 3)) for _ in range(9)]
    s = start_sphere(room, box)
    cams = np.array([T[:3, 3] for T in room]) / box.half
    f = s["r0"] - np.linalg.norm(cams - np.array(s["init_centre"]), axis=1)
    assert s["inside_out"] and (f >= 0.3 - 1e-9).all()
    assert np.linalg.norm(cams, axis=1).max() > 0.9  # the old sphere (r0 0.9 at 0) missed them
    around = [make_T(np.eye(3), 3.0 * np.array([np.cos(a), 0.0, np.sin(a)])) for a in range(6)]
    assert start_sphere(around, box) == {
        "inside_out": False,
        "r0": 0.5,
        "init_centre": (0.0, 0.0, 0.0),
    }


def _octave_noise(rng):
    """Multi-octave colour value noise."""
    import cv2

    t = np.zeros(HW + (3,), np.float32)
    for o, s in enumerate((4, 8, 16, 32)):
        g = rng.uniform(-1, 1, (s, s, 3)).astype(np.float32)
        t += cv2.resize(g, HW[::-1], interpolation=cv2.INTER_CUBIC) / 1.6**o
    return np.clip(0.5 + 0.4 * t / np.abs(t).max(), 0, 1)


def _focal_sequence(root, n=4):
    """The rendered walk as focal-stack frames: each frame's depth map defocuses a
    procedural texture into 10 slices (thin lens, focus 0.4-2.5 m: the walk's depth),
    written as PNGs in frame-N.stack/ with focus_distances.txt; the rendered depth stays
    beside it as the reference .depth.png; no colour file (the all-in-focus composite
    stands in)."""
    import cv2

    from offline_geometry.common.io import read_depth_png
    from offline_geometry.focal_depth import synth

    _write_sequence(root, n=n)
    lens = synth.ThinLens(0.05, 1.4, 0.05 / 585.0).scaled(HW[1] / 640.0)
    fd = synth.focus_distances(10, 0.4, 2.5)
    rng = np.random.default_rng(5)
    for i in range(n):
        pre = root / f"frame-{i:06d}"
        (root / f"frame-{i:06d}.color.png").unlink()
        d = read_depth_png(str(pre) + ".depth.png")
        tex = _octave_noise(rng)
        st = synth.synth_stack(tex, np.where(d > 0, d, 2.5), fd, lens)
        sd = root / f"frame-{i:06d}.stack"
        sd.mkdir()
        for k, sl in enumerate(st):
            cv2.imwrite(
                str(sd / f"{k:02d}.png"), (np.clip(sl, 0, 1)[..., ::-1] * 255).astype(np.uint8)
            )
        (sd / "focus_distances.txt").write_text("\n".join(f"{x:.6f}" for x in fd) + "\n")


def test_focal_stack_frames_go_through_the_pipeline(tmp_path):
    """Frames given as focal stacks: depth from focus (classical here, FocDepthFormer
    below), fused at the files' poses; the reference depth beside each stack is never
    fused but scores the predicted depth and the withheld frames."""
    _focal_sequence(tmp_path / "seq", n=4)
    cfg = PipelineConfig(voxel_m=0.04, holdout_every=2, focal_method="classical")
    rep = run_pipeline(tmp_path / "seq", tmp_path / "out", cfg, progress=False)
    dff = rep["stages"]["depth_from_focus"]
    assert dff["frames"] == 4 and dff["method"] == "classical"
    assert 0.0 < dff["err_median_m"] < 0.15, dff
    assert rep["withheld"]["reference"].startswith("the .depth.png")
    assert rep["withheld"]["depth_err_median_m"] < 0.2 and rep["stages"]["mesh"]["triangles"] > 0
    former = run_pipeline(tmp_path / "seq", tmp_path / "out2",
                          PipelineConfig(voxel_m=0.04, every=2), progress=False)  # fmt: skip
    f = former["stages"]["depth_from_focus"]
    assert f["method"] == "former" and f["frames"] == 2 and np.isfinite(f["err_median_m"])
    # off the 7-Scenes room the model fails (docs/focal_depth.md), and the check says so
    assert f["agreement_with_classical_median"] < 0.8 and f["err_median_m"] > dff["err_median_m"]
    assert f["warning"].endswith("try --focal-method classical")
    (tmp_path / "seq" / "frame-000003.stack" / "focus_distances.txt").unlink()
    with pytest.raises(GeometryInputError, match="frame-000003: .*no focus-distance file"):
        run_pipeline(tmp_path / "seq", tmp_path / "out3", cfg, progress=False)


def test_bad_pipeline_input_is_refused_with_a_reason(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(GeometryInputError, match="no frames \\(\\*.depth.png, or \\*.stack/"):
        run_pipeline(tmp_path / "empty", tmp_path / "o1", progress=False)
    _write_sequence(tmp_path / "nopose", n=3, poses=False)
    with pytest.raises(GeometryInputError, match="no .pose.txt"):
        run_pipeline(tmp_path / "nopose", tmp_path / "o2", progress=False)
    gt = _write_sequence(tmp_path / "bad", n=3)
    np.savetxt(tmp_path / "bad" / "frame-000001.pose.txt", 2 * gt[1])  # not a rotation
    with pytest.raises(ReconstructionError, match="not a rotation"):
        run_pipeline(tmp_path / "bad", tmp_path / "o3", progress=False)
    import cv2

    for p in (tmp_path / "nopose").glob("*.depth.png"):
        cv2.imwrite(str(p), np.zeros(HW, np.uint16))
    with pytest.raises(ReconstructionError, match="no valid depth"):
        run_pipeline(tmp_path / "nopose", tmp_path / "o4", PipelineConfig(poses="estimate"),
                     progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="sdf loss must be depth or photometric"):
        run_pipeline(tmp_path / "bad", tmp_path / "o7", PipelineConfig(sdf_loss="rgb"))
    with pytest.raises(ValueError, match="method must be"):
        run_pipeline(tmp_path / "bad", tmp_path / "o6", PipelineConfig(method="poisson"))
    with pytest.raises(ValueError, match="poses must be"):
        run_pipeline(tmp_path / "bad", tmp_path / "o5", PipelineConfig(poses="guess"))
