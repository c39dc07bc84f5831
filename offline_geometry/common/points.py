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


def direction_bins(d: np.ndarray, bin_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(range, bin key) of offsets d (N×3) from a sensor: directions binned on a bin_deg
    azimuth (about y, from +z) / elevation grid, as a range image's pixels would be."""
    r = np.linalg.norm(d, axis=1)
    az = np.arctan2(d[:, 0], d[:, 2])
    el = np.arcsin(np.clip(d[:, 1] / np.maximum(r, 1e-12), -1.0, 1.0))
    b = np.radians(bin_deg)
    return r, np.floor(az / b).astype(np.int64) * 1_000_003 + np.floor(el / b).astype(np.int64)


def nearest_per_bin(r: np.ndarray, key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sorted distinct keys, the smallest range in each): what a sensor saw per direction."""
    order = np.argsort(key, kind="stable")
    keys, first = np.unique(key[order], return_index=True)
    return keys, np.minimum.reduceat(r[order], first)
