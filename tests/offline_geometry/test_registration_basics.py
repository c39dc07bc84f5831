"""Issue 8 foundations: input checks, SE(3) helpers and metrics, the icosahedral group,
surfels, point-to-plane ICP and the `register` CLI (the learned model:
test_surfel_registration.py)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offline_geometry.common import se3
from offline_geometry.common.io import (
    Cloud,
    GeometryInputError,
    check_cloud,
    read_3dmatch_info,
    read_3dmatch_log,
    read_bun_conf,
    read_cloud,
    read_rgbd,
)
from offline_geometry.registration import icosahedral as ico
from offline_geometry.registration.icp import (
    estimate_normals,
    icp_point_to_plane,
    icp_point_to_plane_batch,
)
from offline_geometry.registration.surfels import (
    downsample,
    surfels_from_points,
    uncertainty_radius,
)

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data"
ROOT = Path(__file__).resolve().parents[2]


def _box(rng, n=3000):
    """Points on three faces of a box corner: a shape ICP can lock onto in every axis."""
    a = rng.uniform(0, 1, (n, 2))
    f = rng.integers(0, 3, n)
    p = np.zeros((n, 3))
    for k in range(3):
        m = f == k
        idx = [i for i in range(3) if i != k]
        p[m, idx[0]], p[m, idx[1]] = a[m, 0], a[m, 1]
    return p + rng.normal(0, 1e-4, p.shape)


def test_quaternion_round_trip_and_metrics():
    rng = np.random.default_rng(0)
    for _ in range(50):
        R = se3.random_rotation(rng)
        assert np.allclose(se3.quat_to_rotmat(se3.rotmat_to_quat(R)), R, atol=1e-9)
    R = se3.axis_angle_to_rotmat([0, 0, 1], math.radians(30))
    assert se3.rotation_error_deg(np.eye(3), R) == pytest.approx(30.0)
    T = se3.make_T(R, [0.1, 0, 0])
    assert se3.success_3dmatch_style(T, T) and not se3.success_3dmatch_style(np.eye(4), T)
    info = np.diag([1.0, 1, 1, 1, 1, 1]) * 10
    assert se3.rmse_under_info(T, T, info) == pytest.approx(0.0, abs=1e-12)
    off = se3.make_T(R, [0.25, 0, 0])  # 15 cm off along x, rotation exact
    assert se3.rmse_under_info(T, off, info) == pytest.approx(0.15)


def test_inlier_f1_hand_values():
    """Standard precision and recall of inlier correspondences on a 10×10 grid (10 cm)."""
    from offline_geometry.registration.bench import inlier_f1

    g = np.stack(np.meshgrid(np.arange(10), np.arange(10), [0.0]), -1).reshape(-1, 3) * 0.1
    assert inlier_f1(g, g, np.eye(4), np.eye(4), 0.05) == 1.0  # the true pose
    far = se3.make_T(np.eye(3), np.array([0.0, 0.0, 1.0]))
    assert inlier_f1(g, g, far, np.eye(4), 0.05) == 0.0  # nothing within tau
    cell = se3.make_T(np.eye(3), np.array([0.1, 0.0, 0.0]))
    # one cell off, tau 5 cm: each kept pair is 10 cm off under the truth, so all wrong
    assert inlier_f1(g, g, cell, np.eye(4), 0.05) == 0.0
    # two cells off, tau 15 cm: 90 pairs kept (8 columns land on the grid, the 9th 10 cm
    # past its edge); only that 9th column's are right under the truth (10 cm < 15):
    # precision 10/90, recall 10/100, F1 2/19
    two = se3.make_T(np.eye(3), np.array([0.2, 0.0, 0.0]))
    assert inlier_f1(g, g, two, np.eye(4), 0.15) == pytest.approx(2 / 19)


def test_the_icosahedral_group_is_a_group_acting_on_12_vertices():
    R, P, C = ico.ROTATIONS, ico.VERTEX_PERM, ico.CAYLEY
    assert R.shape == (60, 3, 3) and np.allclose(R[0], np.eye(3))
    assert np.allclose(np.einsum("gij,gkj->gik", R, R), np.eye(3), atol=1e-9)  # orthonormal
    assert np.allclose(np.linalg.det(R), 1.0)
    assert len({tuple(np.round(r, 6).ravel()) for r in R}) == 60  # distinct
    for a in range(60):  # closure, and the vertex action is a homomorphism
        assert sorted(P[a]) == list(range(12))
        for b in range(0, 60, 7):
            assert np.allclose(R[a] @ R[b], R[C[a, b]], atol=1e-9)
            assert np.array_equal(P[C[a, b]], P[a][P[b]])
    assert np.allclose(R @ ico.VERTICES[0], ico.VERTICES[P[:, 0]], atol=1e-9)
    # every vertex is reached, each by 5 rotations (the stabiliser is C5)
    assert np.bincount(P[:, 0], minlength=12).tolist() == [5] * 12
    assert ico.nearest_rotation(R[17] @ se3.axis_angle_to_rotmat([1, 0, 0], 0.05)) == 17


def test_icp_point_to_plane_recovers_a_small_motion():
    rng = np.random.default_rng(1)
    tgt = _box(rng)
    T_gt = se3.make_T(se3.axis_angle_to_rotmat([1, 2, 3], math.radians(8)), [0.03, -0.02, 0.04])
    src = se3.transform(np.linalg.inv(T_gt), tgt)[rng.permutation(len(tgt))]
    res = icp_point_to_plane(
        src, tgt, estimate_normals(tgt, viewpoint=[3, 3, 3]), max_dist=0.2, max_iter=80
    )
    assert se3.rotation_error_deg(T_gt[:3, :3], res.T[:3, :3]) < 0.1
    assert se3.translation_error(T_gt[:3, 3], res.T[:3, 3]) < 1e-3
    assert res.fitness > 0.99 and res.inlier_rmse < 1e-3


def test_batched_icp_runs_each_hypothesis_as_the_single_one_does():
    rng = np.random.default_rng(2)
    tgt = _box(rng, 1500)
    nt = estimate_normals(tgt, viewpoint=[3, 3, 3])
    src = se3.transform(se3.make_T(se3.axis_angle_to_rotmat([0, 1, 1], 0.1), [0.02, 0, 0.05]), tgt)
    inits = np.stack(
        [
            np.eye(4),
            se3.make_T(se3.axis_angle_to_rotmat([1, 0, 0], 0.2), [0.0, 0.05, 0]),
            se3.make_T(se3.axis_angle_to_rotmat([0, 0, 1], math.pi), [5.0, 5.0, 5.0]),  # lost
        ]
    )
    batch = icp_point_to_plane_batch(src, tgt, nt, inits, max_dist=0.2, max_iter=30)
    for k, T0 in enumerate(inits):
        one = icp_point_to_plane(src, tgt, nt, T0, max_dist=0.2, max_iter=30)
        assert np.allclose(batch.T[k], one.T, atol=1e-9)
        assert batch.fitness[k] == pytest.approx(one.fitness)
        assert batch.iterations[k] == one.iterations and batch.converged[k] == one.converged
    assert batch.fitness[2] == 0.0 and batch.iterations[2] == 1  # no matches: it stops


def test_bad_clouds_are_refused_with_the_reason(tmp_path):
    with pytest.raises(GeometryInputError, match="empty"):
        check_cloud(Cloud(np.zeros((0, 3))))
    with pytest.raises(GeometryInputError, match="1 point"):
        check_cloud(Cloud(np.zeros((1, 3))))
    bad = np.random.default_rng(0).normal(size=(10, 3))
    bad[3, 1] = np.nan
    with pytest.raises(GeometryInputError, match="NaN or inf"):
        check_cloud(Cloud(bad))
    line = np.outer(np.arange(10.0), [1, 2, 3])
    with pytest.raises(GeometryInputError, match="collinear"):
        check_cloud(Cloud(line))
    (tmp_path / "x.ply").write_bytes(b"not a ply")
    with pytest.raises(GeometryInputError, match="not a PLY"):
        read_cloud(tmp_path / "x.ply")
    (tmp_path / "t.ply").write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\n"
        b"property float y\nproperty float z\nend_header\n" + b"\0" * 40
    )
    with pytest.raises(GeometryInputError, match="truncated"):
        read_cloud(tmp_path / "t.ply")
    ascii_hdr = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
    (tmp_path / "a.ply").write_bytes(ascii_hdr + b"end_header\n1 2\n3\n")  # row 1 short, row 2 gone
    with pytest.raises(GeometryInputError, match="truncated ASCII PLY.*vertex 1"):
        read_cloud(tmp_path / "a.ply")
    with pytest.raises(GeometryInputError, match="unknown point-cloud format"):
        read_cloud(tmp_path / "x.xyz") if (tmp_path / "x.xyz").write_text("1 2 3") else None


def test_ply_pcd_npy_readers_agree(tmp_path):
    rng = np.random.default_rng(2)
    p = rng.normal(size=(50, 3)).astype(np.float32)
    np.save(tmp_path / "c.npy", p)
    hdr = "ply\nformat ascii 1.0\nelement vertex 50\nproperty float x\nproperty float y\n"
    hdr += "property float z\nend_header\n"
    (tmp_path / "c.ply").write_text(hdr + "\n".join(" ".join(map(str, r)) for r in p) + "\n")
    pcd = "VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 50\nHEIGHT 1\n"
    pcd += "POINTS 50\nDATA binary\n"
    (tmp_path / "c.pcd").write_bytes(pcd.encode() + p.astype("<f4").tobytes())
    a, b, c = (read_cloud(tmp_path / f"c.{e}").points for e in ("npy", "ply", "pcd"))
    assert np.allclose(a, b, atol=1e-6) and np.allclose(a, c)


def test_surfels_uncertainty_and_downsampling():
    pts = np.array([[0, 0, 1.0], [0, 0, 4.0], [3.0, 0, 1.0]])
    e = uncertainty_radius(pts, 1 / 8.0, 1 / 0.2)
    assert np.all((e > 0) & (e <= 1))
    assert e[0] < e[1]  # nearer is more certain
    assert e[0] < e[2]  # on the axis is more certain than at a wide angle
    rng = np.random.default_rng(3)
    s = surfels_from_points(_box(rng, 6000), viewpoint=[3, 3, 3])
    d = downsample(s, 1024)
    assert len(d) == 1024 and np.allclose(np.linalg.norm(d.normal, axis=1), 1)
    assert len(downsample(s.subset(np.arange(100)), 1024)) == 1024


@pytest.mark.skipif(not (SHARED / "rgbd_7scenes").exists(), reason="no ../shared/data")
def test_surfels_from_a_real_rgbd_frame():
    from offline_geometry.registration.surfels import surfels_from_rgbd

    f = read_rgbd(SHARED / "rgbd_7scenes" / "frame-000000")
    s = surfels_from_rgbd(f, n_segments=600)
    assert 300 < len(s) <= 700
    assert np.all(s.pos[:, 2] > 0.2) and np.all((s.eps > 0) & (s.eps <= 1))
    facing = np.einsum("ni,ni->n", s.normal, s.pos) < 0  # normals face the camera
    assert facing.mean() > 0.95
    # the block surfels (milliseconds a frame): the same kind of surfels, as many
    g = surfels_from_rgbd(f, n_segments=600, segmentation="grid")
    assert 300 < len(g) <= 700
    assert np.all(g.pos[:, 2] > 0.2) and np.all((g.eps > 0) & (g.eps <= 1))
    assert (np.einsum("ni,ni->n", g.normal, g.pos) < 0).mean() > 0.95
    assert np.abs(np.median(g.pos, 0) - np.median(s.pos, 0)).max() < 0.2
    with pytest.raises(ValueError, match="slic or grid"):
        surfels_from_rgbd(f, segmentation="watershed")


@pytest.mark.skipif(not (SHARED / "registration").exists(), reason="no ../shared/data")
def test_ground_truth_readers_on_the_real_data():
    conf = read_bun_conf(SHARED / "registration" / "bunny" / "bun.conf")
    from scipy.spatial import cKDTree

    a = read_cloud(SHARED / "registration" / "bunny" / "bun000.ply").points
    b = read_cloud(SHARED / "registration" / "bunny" / "bun045.ply").points
    wa = se3.transform(conf["bun000.ply"], a)
    wb = se3.transform(conf["bun045.ply"], b)
    assert np.median(cKDTree(wa).query(wb)[0]) < 1e-3  # 0.3 mm: the convention is right
    d = SHARED / "registration" / "3dmatch_redkitchen"
    log, info = read_3dmatch_log(d / "gt.log"), read_3dmatch_info(d / "gt.info")
    assert (0, 4) in log and (0, 4) in info
    assert se3.rmse_under_info(log[(0, 4)], log[(0, 4)], info[(0, 4)]) < 1e-9


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "offline_geometry", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_register_cli_icp_and_bad_inputs(tmp_path):
    rng = np.random.default_rng(4)
    tgt = _box(rng)
    T_gt = se3.make_T(se3.axis_angle_to_rotmat([0, 1, 1], math.radians(5)), [0.02, 0, 0.01])
    np.save(tmp_path / "t.npy", tgt)
    np.save(tmp_path / "s.npy", se3.transform(np.linalg.inv(T_gt), tgt))
    p = _cli("register", str(tmp_path / "s.npy"), str(tmp_path / "t.npy"), "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert se3.rotation_error_deg(T_gt[:3, :3], np.array(out["T"])[:3, :3]) < 0.5
    assert set(out) >= {"T", "time_s", "fitness", "inlier_rmse"}
    np.save(tmp_path / "one.npy", np.zeros((1, 3)))
    np.save(tmp_path / "big.npy", tgt * 1000.0)  # millimetres against metres
    for bad, msg in (("one.npy", "1 point"), ("big.npy", "mismatched units")):
        p = _cli("register", str(tmp_path / bad), str(tmp_path / "t.npy"))
        assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr
    s_t = (str(tmp_path / "s.npy"), str(tmp_path / "t.npy"))
    p = _cli("register", *s_t, "--method", "surfel", "--weights", str(tmp_path / "none.pt"))
    assert p.returncode == 2 and "weights not found" in p.stderr
    p = _cli("register", *s_t, "--method", "surfel+icp", "--init", str(tmp_path / "x.txt"))
    assert p.returncode == 2 and "--init applies to --method icp only" in p.stderr


def test_training_samples_carry_the_true_transform():
    from offline_geometry.registration import data as D
    from offline_geometry.registration.surfels import Surfels

    rng = np.random.default_rng(5)
    world = _box(rng, 2000)
    pose_a = se3.make_T(se3.random_rotation(rng, 0.3), [0.1, 0.2, -0.3])
    pose_b = se3.make_T(se3.random_rotation(rng, 0.3), [0.3, 0.1, -0.2])
    keep_a, keep_b = world[:, 0] < 0.7, world[:, 0] > 0.3  # partial overlap

    def frame(i, pose, keep):
        cam = se3.transform(np.linalg.inv(pose), world[keep])
        n = len(cam)
        return D.Frame(
            i, Surfels(cam, np.tile([0, 0, 1.0], (n, 1)), np.zeros((n, 3)), np.full(n, 0.2)), pose
        )

    a, b = frame(0, pose_a, keep_a), frame(1, pose_b, keep_b)
    assert 0.3 < D.overlap(a, b, 0.02) < 0.9
    s = D.make_sample(a, b, rng)
    moved = se3.transform(s.T, s.src.pos)
    assert s.valid.mean() > 0.3
    assert np.abs(moved[s.valid] - s.corr[s.valid]).max() < 0.05
    # the perturbation really rotated the source away from its own camera frame
    assert se3.rotation_error_deg(np.linalg.inv(pose_b)[:3, :3] @ pose_a[:3, :3], s.T[:3, :3]) > 1.0
    # the exact perturbation of the robustness table turns and shifts by exactly its level
    e = D.make_sample(a, b, rng, math.radians(50.0), 1.0, exact=True)
    P = np.linalg.inv(e.T) @ np.linalg.inv(pose_b) @ pose_a  # source camera → perturbed
    assert abs(se3.rotation_error_deg(np.eye(3), P[:3, :3]) - 50.0) < 1e-6
    c = a.surfels.pos.mean(0)
    assert abs(np.linalg.norm(se3.transform(P, c[None])[0] - c) - 1.0) < 1e-6
    # training augmentation redraws the surfels and keeps each one's correspondence
    from offline_geometry.registration.train import augment

    g = augment(s, 0.7, 0.0, rng)
    assert len(g.src) == len(s.src) and len(np.unique(g.src.pos, axis=0)) <= 0.71 * len(s.src)
    moved = se3.transform(g.T, g.src.pos)
    assert np.abs(moved[g.valid] - g.corr[g.valid]).max() < 0.05


def test_manifest_beside_the_weights(tmp_path):
    import hashlib

    from offline_geometry.registration.train import RegTrainConfig, write_manifest

    w = tmp_path / "final.pt"
    w.write_bytes(b"weights")
    m = json.loads(write_manifest(w, RegTrainConfig(), {"steps": 1}).read_text())
    assert m["sha256"] == hashlib.sha256(b"weights").hexdigest()
    assert m["config"]["n_surfels"] == 512 and "140-199 held out" in m["data"]


def test_the_encoder_flops_floor_counts_the_model_shapes():
    """bench-registration's floor (issue 8's time goal): the multiply-adds of an encode,
    counted by hand for a small encoder, and a positive time at a positive rate."""
    from offline_geometry.registration.bench import encoder_flops_floor
    from offline_geometry.registration.e2pn import E2PNEncoder

    enc = E2PNEncoder(channels=(8, 16), k=4)
    nb = enc.geom.n_bases  # 5 × 3 position kernel points + 3 normal ones
    assert nb == 18
    rows = 10 * 12
    macs = rows * (nb * 8 + nb * 8 * 16 + 4 * 8 * 8 + 4 * 16 * 16) + rows * nb * 4 * 8
    f = encoder_flops_floor(enc, 10, runs=2)
    assert f["gflop_per_pair"] == pytest.approx(2 * 2 * macs / 1e9)
    assert f["dense_gflops_measured"] > 0
    assert f["pair_s"] == pytest.approx(f["gflop_per_pair"] / f["dense_gflops_measured"])


def test_check_only_registers_a_large_turn_without_a_model():
    """The ablation's search (registration/register.py): the 60 group rotations in a fixed
    order, converged 8 at a time while the verdict refuses the refined pose."""
    from offline_geometry.registration.clouds import verdict
    from offline_geometry.registration.register import check_only, group_hypotheses

    rng = np.random.default_rng(7)
    tgt = _box(rng, 4000) * np.array([1.0, 0.6, 0.3])  # three faces of unequal size
    T_gt = se3.make_T(se3.axis_angle_to_rotmat([1, -2, 0.5], math.radians(130)), [0.3, 0, 0.1])
    src = se3.transform(np.linalg.inv(T_gt), tgt)
    hyp = group_hypotheses(src, tgt)
    assert len(hyp) == 60 and np.allclose(hyp[0][0][:3, :3], np.eye(3))
    vox = 0.02
    r = check_only(src, tgt, vox, accept=lambda f, e: verdict(f, e, vox)[0])
    assert se3.rotation_error_deg(T_gt[:3, :3], r.T[:3, :3]) < 1.0
    assert verdict(r.fitness, r.inlier_rmse, vox)[0]
