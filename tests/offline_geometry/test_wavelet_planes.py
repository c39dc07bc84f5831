"""Issue 10: wavelet features projected onto the triplanes with cosine weights (thesis eq.
at the thesis): locations, weights and read-back."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from offline_geometry.reconstruction.render import look_at
from offline_geometry.reconstruction.wavelet_planes import (
    block_points,
    project_to_planes,
    sample_planes,
)

K = np.array([[80.0, 0, 32], [0, 80.0, 32], [0, 0, 1]])


def _floor_view():
    """A camera 2 m above the floor z = 0 looking straight down: every block sees the floor."""
    T = look_at(np.array([0.0, 0.0, 2.0]), np.zeros(3), up=(0.0, 1.0, 0.0))
    D = np.full((64, 64), 2.0)
    return T, D


def test_block_points_land_on_the_floor():
    T, D = _floor_view()
    pts, dirs, ok = block_points(D, K, T, 8)
    assert ok.all() and pts.shape == (8, 8, 3)
    # depth is along the optical axis, so the back-projected points sit on z = 0
    assert np.allclose(pts[..., 2], 0.0, atol=1e-9)
    assert np.allclose(np.linalg.norm(dirs, axis=-1), 1.0)
    assert pts[0, 0, 0] < 0 < pts[0, -1, 0]  # image u grows with world x
    # each block's point is the centroid of its pixels' back-projections (one pixel convention)
    from offline_geometry.common.io import backproject

    P = backproject(D, K) @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(pts[1, 2], P[8:16, 16:24].reshape(-1, 3).mean(0), atol=1e-9)


def test_features_land_where_the_block_sees_and_read_back():
    """Channel 0 carries each block's column index, channel 1 a constant: read back from
    the xy plane at a block's world point, channel 0 is that block's column (within the
    bilinear splat's blur) and channel 1 the constant; the xy plane (seen face-on) weighs
    far more than the yz plane (seen edge-on)."""
    T, D = _floor_view()
    Z = torch.zeros(4, 8, 8)
    Z[0] = torch.arange(8.0)[None, :].expand(8, 8)
    Z[1] = 3.0
    planes, w = project_to_planes([Z], [D], [K], [T], centre=np.zeros(3), half=1.0, res=32)
    assert planes.shape == (3, 4, 32, 32) and w.shape == (3, 1, 32, 32)
    pts, _, _ = block_points(D, K, T, 8)
    q = torch.from_numpy(pts[2:6, 2:6].reshape(-1, 3)).float()
    f = sample_planes(planes, q)  # (N, 12): xy | xz | yz
    cols = torch.arange(2, 6.0).repeat(4)
    assert torch.allclose(f[:, 0], cols, atol=0.35)
    assert torch.allclose(f[:, 1], torch.full_like(cols, 3.0), atol=1e-4)
    assert float(w[0].sum()) > 5 * float(w[2].sum())


def test_points_outside_the_box_and_empty_input():
    T, D = _floor_view()
    Z = torch.ones(4, 8, 8)
    planes, w = project_to_planes([Z], [D], [K], [T], centre=np.array([0, 0, 10.0]), half=1.0)
    assert float(w.sum()) == 0 and float(planes.abs().sum()) == 0
    with pytest.raises(ValueError, match="no view"):
        project_to_planes([], [], [], [], np.zeros(3), 1.0)
