"""Issue 8: the shipped surfel registration model (offline_geometry/models/surfel_reg.pt)
registers held-out 7-Scenes pairs (frames 140–199, never trained on) turned by large
angles, through the API and the CLI, and refuses weights that do not match their
manifest."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offline_geometry.common import se3
from offline_geometry.common.io import GeometryInputError, backproject, read_rgbd
from offline_geometry.common.manifest import read_manifest
from offline_geometry.common.points import voxel_down
from offline_geometry.registration.register import (
    MAX_VIOLATION,
    SHIPPED,
    LearnedRegistration,
    free_space_violation,
)
from offline_geometry.registration.surfels import downsample, surfels_from_rgbd

ROOT = Path(__file__).resolve().parents[3] / "shared" / "data" / "rgbd_7scenes"
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def reg() -> LearnedRegistration:
    return LearnedRegistration(SHIPPED)


def _frame(i: int, n: int):
    f = read_rgbd(ROOT / f"frame-{i:06d}")
    s = downsample(surfels_from_rgbd(f, n_segments=max(2 * n, 1500), seed=i), n, seed=i)
    p = backproject(f.depth_m, f.K).reshape(-1, 3)
    return s, voxel_down(p[np.isfinite(p).all(1)], 0.05), f.pose


def test_the_shipped_weights_match_their_manifest_and_size(reg):
    man = read_manifest(SHIPPED)  # raises on a sha256 mismatch
    assert SHIPPED.stat().st_size <= 10_000_000
    assert "140-199 held out" in man["data"] and man["config"]["n_surfels"] == reg.n_surfels
    assert 0.8e6 < sum(p.numel() for p in reg.model.parameters()) < 1.3e6


@pytest.mark.parametrize(("a", "b", "deg"), [(150, 165, 170.0), (180, 190, 120.0)])
def test_held_out_pairs_turned_far_away_are_registered(reg, a, b, deg):
    (sa, pa, Pa), (sb, pb, Pb) = _frame(a, reg.n_surfels), _frame(b, reg.n_surfels)
    rng = np.random.default_rng(a)
    c = sa.pos.mean(0)
    R = se3.axis_angle_to_rotmat(rng.normal(size=3), math.radians(deg))
    P = se3.make_T(R, c - R @ c + [0.3, -0.2, 0.4])  # the source moved off its camera frame
    T_gt = np.linalg.inv(Pb) @ Pa @ np.linalg.inv(P)
    r = reg.register(sa.transformed(P), sb, se3.transform(P, pa), pb, voxel=0.05)
    assert se3.rotation_error_deg(T_gt[:3, :3], r.T[:3, :3]) < 5.0
    assert se3.translation_error(T_gt[:3, 3], r.T[:3, 3]) < 0.10
    assert r.fitness > 0.3 and len(r.scores) == 8 and r.consistent is None
    # with the cameras' positions (the source's moved by P) the free-space check runs
    r2 = reg.register(
        sa.transformed(P),
        sb,
        se3.transform(P, pa),
        pb,
        0.05,
        src_viewpoint=P[:3, 3],
        tgt_viewpoint=np.zeros(3),
    )
    assert r2.consistent and r2.violation <= MAX_VIOLATION
    assert se3.rotation_error_deg(T_gt[:3, :3], r2.T[:3, :3]) < 5.0


def test_free_space_violation_counts_points_in_front_of_the_seen_surface():
    rng = np.random.default_rng(0)
    wall = np.c_[rng.uniform(-1, 1, (4000, 2)), np.full(4000, 3.0)]  # z = 3 m, seen from 0
    behind = wall * 1.2  # the same directions, farther: hidden behind the wall
    front = wall[:100] * 0.5  # the same directions at half the range: in the empty space
    assert free_space_violation(behind, wall, np.zeros(3), 0.2) == 0.0
    v = free_space_violation(np.r_[behind[:300], front], wall, np.zeros(3), 0.2)
    assert v == pytest.approx(100 / 400)
    off = wall + [10.0, 0, 0]  # directions the sensor saw nothing in are not counted
    assert free_space_violation(off, wall, np.zeros(3), 0.2) == 0.0
    assert free_space_violation(np.zeros((0, 3)), wall, np.zeros(3), 0.2) == 0.0


def test_register_cli_with_the_learned_model_on_rgbd_prefixes():
    a, b = ROOT / "frame-000150", ROOT / "frame-000160"
    rc, out, err = _register(str(a), str(b), "--method", "surfel+icp", "--voxel", "0.05")
    assert rc == 0, err
    T_gt = np.linalg.inv(read_rgbd(b).pose) @ read_rgbd(a).pose
    T = np.array(out["T"])
    assert se3.rotation_error_deg(T_gt[:3, :3], T[:3, :3]) < 5.0
    assert se3.translation_error(T_gt[:3, 3], T[:3, 3]) < 0.10
    assert out["method"] == "surfel+icp" and len(out["group_scores"]) == 8
    assert out["free_space_consistent"] and out["free_space_violation"] <= MAX_VIOLATION
    rc, grid, err = _register(str(a), str(b), "--method", "surfel+icp", "--surfels", "grid")
    assert rc == 0, err
    Tg = np.array(grid["T"])
    assert se3.rotation_error_deg(T_gt[:3, :3], Tg[:3, :3]) < 5.0


def test_weights_that_do_not_match_their_manifest_are_refused(tampered_copy):
    with pytest.raises(GeometryInputError, match="sha256 does not match"):
        LearnedRegistration(tampered_copy(SHIPPED))


BUNNY = REPO.parent / "shared" / "data" / "registration" / "bunny"


def _register(*args: str) -> tuple[int, dict, str]:
    p = subprocess.run(
        [sys.executable, "-m", "offline_geometry", "register", *args, "--json"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    return p.returncode, (json.loads(p.stdout) if p.stdout.strip() else {}), p.stderr


def test_register_cli_at_object_scale_in_any_units_and_says_when_it_failed(tmp_path):
    """The bunny (0.15 m across) with the CLI's defaults, in metres and in millimetres;
    then two unrelated clouds: `"converged": false` and exit 3, never a quiet pose."""
    from offline_geometry.common.io import read_bun_conf, read_cloud
    from offline_geometry.registration.clouds import EXIT_NOT_CONVERGED, extent

    conf = read_bun_conf(BUNNY / "bun.conf")
    T_gt = np.linalg.inv(conf["bun000.ply"]) @ conf["bun045.ply"]
    rc, out, err = _register(
        str(BUNNY / "bun045.ply"), str(BUNNY / "bun000.ply"), "--method", "surfel+icp"
    )
    assert rc == 0 and out["converged"] and out["reason"] is None, err
    T = np.array(out["T"])
    assert se3.rotation_error_deg(T_gt[:3, :3], T[:3, :3]) < 5.0
    assert se3.translation_error(T_gt[:3, 3], T[:3, 3]) < 0.005
    src, tgt = read_cloud(BUNNY / "bun045.ply").points, read_cloud(BUNNY / "bun000.ply").points
    np.save(tmp_path / "s_mm.npy", src * 1000.0)
    np.save(tmp_path / "t_mm.npy", tgt * 1000.0)
    rc, mm, err = _register(str(tmp_path / "s_mm.npy"), str(tmp_path / "t_mm.npy"))
    assert rc == 0 and mm["converged"], err  # --method icp: 34° from identity on this pair
    T_mm = np.array(mm["T"])
    assert se3.rotation_error_deg(T[:3, :3], T_mm[:3, :3]) < 0.5
    assert np.abs(T_mm[:3, 3] / 1000.0 - T[:3, 3]).max() < 0.002
    assert mm["voxel"] == pytest.approx(1000.0 * out["voxel"], rel=1e-6)
    # unrelated: a box corner of the bunny's size
    from tests.offline_geometry.test_registration_basics import _box

    np.save(tmp_path / "box.npy", _box(np.random.default_rng(4), 4000) * extent(tgt))
    for method in ("icp", "surfel", "surfel+icp"):
        rc, bad, err = _register(
            str(tmp_path / "box.npy"), str(BUNNY / "bun000.ply"), "--method", method
        )
        assert rc == EXIT_NOT_CONVERGED and bad["converged"] is False, (method, bad, err)
        assert bad["reason"] and "did not converge" in err and "Traceback" not in err
