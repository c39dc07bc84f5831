"""Issue 10 foundations: surface metrics (DTU-style Chamfer, F1, normal consistency),
surface sampling, our TSDF fusion, marching cubes and the mesh writer, and their errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from offline_geometry.common.metrics import sample_surface, surface_metrics
from offline_geometry.reconstruction.tsdf import (
    ReconstructionError,
    TSDFVolume,
    check_pose,
    frustum_bounds,
    marching_cubes,
    write_mesh,
)

SQUARE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
SQUARE_F = np.array([[0, 1, 2], [0, 2, 3]])


def test_surface_sampling_is_uniform_by_area():
    rng = np.random.default_rng(0)
    p, n = sample_surface(SQUARE_V, SQUARE_F, 100_000, rng)
    assert p.shape == (100_000, 3) and np.allclose(p[:, 2], 0)
    assert (p[:, :2] >= 0).all() and (p[:, :2] <= 1).all()
    assert abs(np.mean(p[:, 0] < 0.5) - 0.5) < 0.01 and abs(np.mean(p[:, 1] > p[:, 0]) - 0.5) < 0.01
    assert np.allclose(np.abs(n[:, 2]), 1)
    with pytest.raises(ValueError, match="no faces"):
        sample_surface(SQUARE_V, np.zeros((0, 3), int), 10, rng)


def test_surface_metrics_identity_and_offset():
    rng = np.random.default_rng(1)
    g, ng = sample_surface(SQUARE_V, SQUARE_F, 100_000, rng)
    p, npred = sample_surface(SQUARE_V, SQUARE_F, 100_000, rng)
    m = surface_metrics(p, g, tau=0.01, pred_normals=npred, gt_normals=ng)
    assert m["chamfer"] < 0.003 and m["f1"] > 0.99 and m["normal_consistency"] > 0.999
    shifted = surface_metrics(p + [0, 0, 0.05], g, tau=0.01)
    assert shifted["accuracy"] == pytest.approx(0.05, abs=0.002)
    assert shifted["f1"] == 0.0
    far = surface_metrics(np.vstack([p, [[0, 0, 10.0]]]), g, tau=0.01, outlier_cut=0.2)
    assert far["accuracy"] < 0.003 and far["outliers_pred"] > 0  # the outlier is cut
    with pytest.raises(ValueError, match="empty"):
        surface_metrics(np.zeros((0, 3)), g, 0.01)


def test_the_sampling_floor_is_what_a_perfect_mesh_scores_and_shrinks_with_samples():
    from offline_geometry.common.metrics import sampling_floor

    coarse, fine = (
        sampling_floor(SQUARE_V, SQUARE_F, 10_000),
        sampling_floor(SQUARE_V, SQUARE_F, 40_000),
    )
    # the mean nearest-neighbour distance of uniform samples: about 1 / (2·sqrt(n / area))
    assert coarse == pytest.approx(0.5 / np.sqrt(10_000), rel=0.15)
    assert coarse / fine == pytest.approx(2.0, rel=0.15)


def test_bench_recon_runs_and_prints_the_few_view_bunny_as_its_own_part(capsys):
    """bench-recon's parts include the few-view bunny (its own views, its own line, its
    ratio to our TSDF); an unknown part is refused with the known ones."""
    from offline_geometry.reconstruction import bench

    assert "bunny_few_views" in bench.PARTS and bench.FEW_VIEWS < 24
    m = {"chamfer": 0.5, "f1": 0.99, "time_s": 1.0, "sdf_loss": "depth", "iters": 10}
    part = lambda n, c: {  # noqa: E731
        "views": n, "resolution": [240, 320], "chamfer_floor": 0.27,
        "tsdf": {**m, "chamfer": c}, "wavelet_sdf": m, "sdf": {**m, "chamfer": 0.6},
    }  # fmt: skip
    bench.print_summary({"bunny_views": part(24, 0.5), "bunny_few_views": part(6, 1.0)})
    out = capsys.readouterr().out
    assert "bunny (24 views" in out and "bunny (6 views" in out
    assert "ratio to our TSDF 1.00" in out and "ratio to our TSDF 0.50" in out
    assert "bunny_points: None" in out  # parts that did not run are named
    with pytest.raises(SystemExit):
        bench.main(["--parts", "bunny_views,teapot"])
    assert "unknown parts ['teapot']" in capsys.readouterr().err


def test_bench_recon_runs_7scenes_focal_stacks_through_the_pipeline(tmp_path):
    """The focal-stack part on three real frames: stacks written in the pipeline's layout,
    both depth-from-focus methods and the Kinect reference fused and scored."""
    from offline_geometry.reconstruction import bench

    if not (bench.SHARED / "rgbd_7scenes").exists():
        pytest.skip("no 7-Scenes data")
    r = bench.seven_scenes_focal(tmp_path, frames=range(150, 153), holdout_every=3)
    assert r["frames"] == 3
    assert (tmp_path / "7scenes_focal_frames" / "frame-000151.stack" / "09.png").exists()
    for key in ("former", "classical"):
        assert 0.0 < r[key]["depth_err_median_m"] < 0.5, r[key]
        assert Path(r[key]["mesh"]).exists()
    assert r["kinect_depth"]["depth_err_median_m"] is None  # its depth is the reference
    assert r["kinect_depth"]["withheld_depth_err_median_m"] < r["classical"]["depth_err_median_m"]


def _sphere_depth(T, K, hw, centre, r):
    """Exact ray-cast depth of a sphere seen from camera-to-world pose T."""
    h, w = hw
    v, u = np.mgrid[0:h, 0:w].astype(float)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    c = T[:3, :3].T @ (centre - T[:3, 3])  # sphere centre in the camera
    a = (d**2).sum(-1)
    b = d @ c
    disc = b * b - a * (c @ c - r * r)
    t = np.where(disc > 0, (b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    return t  # z = t, since the ray's z component is 1


def _look_at(eye, target):
    from offline_geometry.reconstruction.render import look_at

    return look_at(eye, target)


def test_tsdf_fusion_recovers_a_sphere():
    K = np.array([[120.0, 0, 80], [0, 120.0, 60], [0, 0, 1]])
    centre, r = np.array([0.0, 0.0, 0.0]), 0.5
    poses, depths = [], []
    for ang in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        eye = np.array([2.0 * np.cos(ang), 0.3, 2.0 * np.sin(ang)])
        T = _look_at(eye, centre)
        poses.append(T)
        depths.append(_sphere_depth(T, K, (120, 160), centre, r))
    lo, hi = frustum_bounds(depths, poses, K, margin=0.1)
    vol = TSDFVolume(lo, hi, voxel=0.02)
    for d, T in zip(depths, poses):
        assert vol.integrate(d, K, T) > 0
    mesh = vol.extract()
    rad = np.linalg.norm(mesh.vertices - centre, axis=1)
    assert np.median(np.abs(rad - r)) < 0.01
    out = (mesh.vertices - centre) / rad[:, None]
    assert np.mean(np.sum(mesh.normals * out, 1)) > 0.9  # normals point outwards


def test_reconstruction_errors_are_clear(tmp_path):
    K = np.eye(3)
    with pytest.raises(ReconstructionError, match="no valid depth"):
        frustum_bounds([np.zeros((4, 4))], [np.eye(4)], K, 0.1)
    bad = np.eye(4)
    bad[:3, :3] *= 2.0
    with pytest.raises(ReconstructionError, match="not a rotation"):
        check_pose(bad)
    with pytest.raises(ReconstructionError, match="finite 4×4"):
        check_pose(np.full((4, 4), np.nan))
    with pytest.raises(ReconstructionError, match="empty"):
        marching_cubes(np.ones((5, 5, 5)), None, np.zeros(3), 0.1)
    with pytest.raises(ReconstructionError, match="no voxel was observed"):
        TSDFVolume(np.zeros(3), np.ones(3), 0.1).extract()
    with pytest.raises(ReconstructionError, match="use a larger voxel"):
        TSDFVolume(np.zeros(3), np.full(3, 100.0), 0.001)


def test_mesh_writer_round_trips_through_our_readers(tmp_path):
    """trimesh writes what the mesh holds, unprocessed: the PLY's vertices and normals and
    the OBJ's vertices and faces read back as they were, in order; other extensions are
    refused."""
    from offline_geometry.common.io import read_cloud, read_obj

    g = (np.arange(20) + 0.5) * 0.1 - 1.0
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    mesh = marching_cubes(np.sqrt(X**2 + Y**2 + Z**2) - 0.6, None, np.full(3, -1.0), 0.1)
    path = write_mesh(mesh, tmp_path / "m.ply")
    cloud = read_cloud(path)
    assert np.allclose(cloud.points, mesh.vertices, atol=1e-6)
    assert cloud.normals is not None
    n = mesh.normals / np.linalg.norm(mesh.normals, axis=1, keepdims=True)
    assert np.allclose(cloud.normals, n, atol=1e-5)
    v, f = read_obj(write_mesh(mesh, tmp_path / "sub" / "m.obj"))
    assert np.allclose(v, mesh.vertices, atol=1e-6)
    assert np.array_equal(f, mesh.faces)
    with pytest.raises(ReconstructionError, match=r"\.ply or \.obj"):
        write_mesh(mesh, tmp_path / "m.stl")


def test_mesh_depth_rendering_matches_ray_casting():
    """The z-buffer depth of a marching-cubes sphere agrees with the exact ray-cast depth
    of the sphere (to the mesh's own accuracy), and is 0 off the object."""
    from offline_geometry.reconstruction.render import render_depth

    g = (np.arange(60) + 0.5) * (1.4 / 60) - 0.7
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    mesh = marching_cubes(np.sqrt(X**2 + Y**2 + Z**2) - 0.5, None, np.full(3, -0.7), 1.4 / 60)
    K = np.array([[120.0, 0, 80], [0, 120.0, 60], [0, 0, 1]])
    T = _look_at(np.array([0.3, -0.2, -2.0]), np.zeros(3))
    d = render_depth(mesh.vertices, mesh.faces, K, T, (120, 160))
    ref = _sphere_depth(T, K, (120, 160), np.zeros(3), 0.5)
    both = (d > 0) & (ref > 0)
    assert both.sum() > 0.95 * (ref > 0).sum()
    assert np.median(np.abs(d[both] - ref[both])) < 0.005
    assert (d[ref == 0] == 0).mean() > 0.99


def test_rendering_backprojection_and_rays_share_one_pixel_convention():
    """OpenCV's: the centre of pixel (u, v) is at integer (u, v), on the ray
    ((u − cx)/fx, (v − cy)/fy, 1). A rendered plane's depth back-projects onto the plane,
    and the SDF's pixel rays run through the back-projected points."""
    from offline_geometry.common.io import backproject
    from offline_geometry.reconstruction.render import render_depth
    from offline_geometry.reconstruction.triplane_sdf import SceneBox, ray_lengths, rays_of

    # a plane tilted about both image axes, 1.5 m in front of the camera
    n = np.array([0.3, -0.4, -1.0])
    n /= np.linalg.norm(n)
    c = np.array([0.0, 0.0, 1.5])
    a = np.cross(n, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    V = np.array([c + (sa * a + sb * b) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    K = np.array([[50.0, 0, 20.0], [0, 60.0, 15.0], [0, 0, 1]])
    hw = (30, 40)
    d = render_depth(V, F, K, np.eye(4), hw)
    assert (d > 0).all()
    P = backproject(d, K).reshape(-1, 3)
    assert np.abs((P - c) @ n).max() < 1e-6  # every back-projected pixel lies on the plane
    box = SceneBox(np.zeros(3), 1.0)
    o, r = rays_of(K, np.eye(4), hw, box)
    along = (P / np.linalg.norm(P, axis=1, keepdims=True)) * r.numpy()
    assert np.allclose(along.sum(1), 1.0, atol=1e-6) and o.abs().max() == 0
    pix = np.arange(hw[0] * hw[1])
    assert np.allclose(d.reshape(-1) * ray_lengths(K, hw, pix), np.linalg.norm(P, axis=1))


def _write_views(folder, n=6, blank=False):
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    K = np.array([[120.0, 0, 80], [0, 120.0, 60], [0, 0, 1]])
    np.savetxt(folder / "camera-intrinsics.txt", K)
    for i, ang in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False)):
        T = _look_at(np.array([2.0 * np.cos(ang), 0.3, 2.0 * np.sin(ang)]), np.zeros(3))
        d = np.zeros((120, 160)) if blank else _sphere_depth(T, K, (120, 160), np.zeros(3), 0.5)
        pre = folder / f"frame-{i:06d}"
        cv2.imwrite(str(pre) + ".depth.png", np.round(d * 1000).astype(np.uint16))
        cv2.imwrite(str(pre) + ".color.png", np.full((120, 160, 3), 128, np.uint8))
        np.savetxt(str(pre) + ".pose.txt", T)


def test_cli_reconstruct_tsdf_and_its_errors(tmp_path, capsys):
    import json

    from offline_geometry.cli import main

    _write_views(tmp_path / "views")
    out = tmp_path / "mesh.ply"
    rc = main(["reconstruct", str(tmp_path / "views"), "--method", "tsdf", "--out", str(out),
               "--voxel", "0.02", "--json"])  # fmt: skip
    assert rc == 0 and out.exists()
    rep = json.loads(capsys.readouterr().out)
    assert rep["frames"] == 6 and rep["triangles"] > 1000
    _write_views(tmp_path / "blank", blank=True)
    assert main(["reconstruct", str(tmp_path / "blank"), "--out", str(tmp_path / "b.ply")]) == 2
    assert "no valid depth" in capsys.readouterr().err
    assert main(["reconstruct", str(tmp_path), "--out", str(tmp_path / "c.ply")]) == 2
    assert "no frames (*.depth.png, or *.stack/" in capsys.readouterr().err
    # a mesh format we do not write is refused before any work, not after the fit
    assert main(["reconstruct", str(tmp_path / "views"), "--out", str(tmp_path / "m.stl")]) == 2
    assert "write a .ply or .obj mesh" in capsys.readouterr().err
    # the learned methods run end to end (a few steps only: the fit itself is benchmarked)
    for method in ("sdf", "wavelet-sdf"):
        out = tmp_path / f"{method}.ply"
        args = ["reconstruct", str(tmp_path / "views"), "--method", method, "--out", str(out),
                "--iters", "3", "--json"]  # fmt: skip
        assert main(args) == 0 and out.exists()
        assert json.loads(capsys.readouterr().out)["triangles"] > 100
    args = ["reconstruct", str(tmp_path / "views"), "--method", "wavelet-sdf", "--scale", "3",
            "--out", str(tmp_path / "w.ply"), "--iters", "3"]  # fmt: skip
    assert main(args) == 2
    assert (
        "the wavelet prior needs the fitted frames' size to divide by 8" in capsys.readouterr().err
    )


def test_obj_reader(tmp_path):
    from offline_geometry.common.io import GeometryInputError, read_obj

    p = tmp_path / "q.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1 4//1\n")
    v, f = read_obj(p)
    assert v.shape == (4, 3) and f.tolist() == [[0, 1, 2], [0, 2, 3]]
    p.write_text("v 0 0 0\nf 1 2 3\n")
    with pytest.raises(GeometryInputError, match="does not exist"):
        read_obj(p)
    p.write_text("v 0 zero 0\n")
    with pytest.raises(GeometryInputError, match="malformed"):
        read_obj(p)


def test_colour_rendering_takes_the_nearest_surface_and_interpolates_vertex_colours():
    from offline_geometry.reconstruction.render import render_depth, render_depth_color

    K = np.array([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]])
    T = np.eye(4)  # camera at the origin looking down +z
    v = np.array(
        [[-1, -1, 2], [1, -1, 2], [0, 1, 2],  # far triangle, vertex colours R, G, B
         [-0.2, -0.2, 1], [0.2, -0.2, 1], [0, 0.2, 1]], float  # near small grey one
    )  # fmt: skip
    f = np.array([[0, 1, 2], [3, 4, 5]])
    col = np.array(
        [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.5, 0.5, 0.5], [0.5, 0.5, 0.5], [0.5, 0.5, 0.5]]
    )
    d, c = render_depth_color(v, f, col, K, T, (64, 64), background=0.25)
    assert np.array_equal(d, render_depth(v, f, K, T, (64, 64)))
    assert d[32, 32] == pytest.approx(1.0) and np.allclose(c[32, 32], 0.5)  # the near one
    assert np.allclose(c[63, 63], 0.25) and d[63, 63] == 0  # nothing there: background
    # pixel (row 2, col 7) sees world (-0.5, -0.6, 2) on the far triangle (OpenCV's pixel
    # centres): barycentric weights R 0.65, G 0.15, B 0.2 (fronto-parallel, so affine =
    # perspective-correct)
    assert d[2, 7] == pytest.approx(2.0)
    assert np.allclose(c[2, 7], [0.65, 0.15, 0.2], atol=1e-3)
