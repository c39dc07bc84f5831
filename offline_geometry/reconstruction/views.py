"""Rendered views of the bunny for the learned reconstruction: colour (a
procedural per-vertex texture), depth and poses from our z-buffer rasteriser
(`render.render_depth_color`), on a Fibonacci sphere of cameras around the mesh."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def procedural_colours(v: np.ndarray, seed: int = 0) -> np.ndarray:
    """Per-vertex colours in [0.2, 1] from smooth 3-D stripes of three frequencies (a texture
    with detail at several scales, never black, so it stands out from the background)."""
    rng = np.random.default_rng(seed)
    ext = float(np.ptp(v, 0).max())
    x = (v - v.mean(0)) / ext
    out = np.zeros_like(x)
    for c in range(3):
        k = rng.normal(0, 1, (3, 3)) * np.array([[6.0], [14.0], [30.0]])
        ph = rng.uniform(0, 2 * np.pi, 3)
        out[:, c] = np.mean(np.sin(x @ k.T + ph), 1)
    return 0.2 + 0.8 * (out - out.min(0)) / np.ptp(out, 0).clip(1e-9)


@dataclass
class Views:
    images: list  # H×W×3 float in [0, 1]
    depths: list  # H×W metres, 0 = background
    Ks: list
    poses: list  # camera-to-world, OpenCV axes
    hw: tuple[int, int]


def render_views(v, f, n: int, hw=(240, 320), radius_factor: float = 2.2, seed: int = 0) -> Views:
    from offline_geometry.reconstruction.render import render_depth_color, sphere_poses

    centre = 0.5 * (v.min(0) + v.max(0))
    ext = float(np.ptp(v, 0).max())
    K = np.array([[300.0, 0, hw[1] / 2], [0, 300.0, hw[0] / 2], [0, 0, 1]])
    col = procedural_colours(v, seed)
    poses = sphere_poses(centre, radius_factor * ext, n)
    imgs, deps = [], []
    for T in poses:
        d, c = render_depth_color(v, f, col, K, T, hw, near=0.01)
        imgs.append(c.astype(np.float32))
        deps.append(d)
    return Views(imgs, deps, [K] * n, poses, hw)
