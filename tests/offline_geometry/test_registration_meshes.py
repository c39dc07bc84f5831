"""Procedural-mesh training pairs (registration/meshes.py)."""

import numpy as np
import pytest

from offline_geometry.registration import data as D
from offline_geometry.registration import meshes as M


def test_procedural_objects_are_closed_2m_surfaces():
    rng = np.random.default_rng(0)
    for _ in range(3):
        v, f = M.procedural_object(rng)
        assert np.ptp(v, axis=0).max() == pytest.approx(M.EXTENT_M)
        # closed: every edge is shared by exactly two faces
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        _, counts = np.unique(e, axis=0, return_counts=True)
        assert (counts == 2).mean() > 0.99


def test_a_scan_of_a_sphere_sees_the_near_cap_only():
    """A unit sphere seen from 3 m: every kept point is on the near side (the visible cap
    reaches the tangent points, at 1/3 m from the centre along the view), none behind, and
    the z-buffer keeps one depth per direction."""
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(40_000, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    pose = M.look_at(np.array([0.0, 0.0, -3.0]), np.zeros(3), rng)
    seen = M.scan(pts, pts.copy(), pose)
    world = seen @ pose[:3, :3].T + pose[:3, 3]
    assert len(seen) > 5000
    assert world[:, 2].max() < -1 / 3 + 0.02  # nothing past the tangent circle
    assert np.all(seen[:, 2] > 0)  # in front of the camera (z towards the object)
    assert np.linalg.norm(seen, axis=1).min() == pytest.approx(2.0, abs=0.01)


def test_mesh_frames_give_pairs_the_trainer_can_use():
    frames = M.mesh_frames(2, 6, 128, seed=3, samples=20_000)
    assert len(frames) == 12 and all(len(f.surfels) == 128 for f in frames)
    obj0 = [f for f in frames if f.index // 1000 == 0]
    pairs = D.pairs_in_overlap(obj0, 0.3, 0.7, radius=0.08)
    assert pairs
    a, b, _ = pairs[0]
    s = D.make_sample(obj0[a], obj0[b], np.random.default_rng(0), np.pi, 0.5, 0.08)
    # the sample's true transform maps the perturbed source onto its correspondences
    moved = s.src.pos[s.valid] @ s.T[:3, :3].T + s.T[:3, 3]
    assert np.median(np.linalg.norm(moved - s.corr[s.valid], axis=1)) < 0.08


def test_mesh_check_scores_the_shipped_model_on_unseen_objects():
    from offline_geometry.registration.mesh_check import run
    from offline_geometry.registration.register import SHIPPED

    if not SHIPPED.exists():
        pytest.skip("no shipped registration model")
    (row,) = run([str(SHIPPED)], n_pairs=3, n_objects=2)
    assert row["pairs"] == 3
    assert 0 <= row["top1"] <= row["top8"] <= 1 and 0 <= row["surfel+icp"] <= 1
