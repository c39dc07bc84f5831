"""Voxel-grid averaging, the one downsampling every offline_geometry path uses."""

from __future__ import annotations

import numpy as np


def voxel_groups(pts: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """(voxel index of each point, points per voxel) on a grid of cell size `voxel`."""
    key = np.floor(np.asarray(pts) / voxel).astype(np.int64)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return inv.ravel(), cnt


def voxel_mean(values: np.ndarray, inv: np.ndarray, cnt: np.ndarray) -> np.ndarray:
    """Per-voxel mean of `values` (N or N×k) for the grouping of `voxel_groups`."""
    out = np.zeros((len(cnt),) + values.shape[1:])
    np.add.at(out, inv, values)
    return out / cnt.reshape((-1,) + (1,) * (values.ndim - 1))


def voxel_down(pts: np.ndarray, voxel: float) -> np.ndarray:
    """The centroid of the points in each occupied voxel."""
    inv, cnt = voxel_groups(pts, voxel)
    return voxel_mean(np.asarray(pts, np.float64), inv, cnt)
