"""Depth rendering of a triangle mesh with a z-buffer (numpy, vectorised over triangles).

Used to compare a reconstructed mesh with real depth at withheld poses. Each
triangle is projected with the pinhole intrinsics; every pixel centre in its bounding box is
tested with barycentric coordinates and the interpolated camera depth is kept when nearer
(`np.minimum.at`). Triangles whose box exceeds `tile` pixels on a side are split into tiles,
so the cost stays bounded by the covered area. Triangles behind the near plane are dropped
(no clipping: meshes here are seen from inside their bounds, at ≥ `near` metres).
"""

from __future__ import annotations

import numpy as np

CHUNK = 40_000  # tiles per vectorised batch (~64 candidate pixels each; bounds memory)


def _raster(vertices, faces, K, pose, hw, near, tile):
    """Yield, per vectorised batch of triangle tiles, the covered pixels: (flat pixel index,
    camera depth, barycentric weights (l1, l2, l3) made perspective-correct, triangle)."""
    h, w = hw
    T = np.asarray(pose, dtype=np.float64)
    v = (np.asarray(vertices, dtype=np.float64) - T[:3, 3]) @ T[:3, :3]  # world → camera
    f = np.asarray(faces, dtype=np.int64)
    z = v[:, 2]
    keep = np.flatnonzero((z[f] > near).all(1))
    f = f[keep]
    zc = np.maximum(z, near)
    # OpenCV's pixel convention, as `common.io.backproject` and the datasets: the centre
    # of pixel (u, v) is at integer (u, v)
    u = v[:, 0] * K[0, 0] / zc + K[0, 2]
    vv = v[:, 1] * K[1, 1] / zc + K[1, 2]
    P = np.stack([u[f], vv[f]], -1)  # F×3×2
    Z = z[f]  # F×3
    lo = np.floor(P.min(1)).astype(np.int64) + 1
    hi = np.floor(P.max(1)).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [w - 1, h - 1])
    ok = (hi >= lo).all(1)
    P, Z, lo, hi, keep = P[ok], Z[ok], lo[ok], hi[ok], keep[ok]
    # split large boxes into tile×tile pieces
    nx = (hi[:, 0] - lo[:, 0]) // tile + 1
    ny = (hi[:, 1] - lo[:, 1]) // tile + 1
    rep = nx * ny
    tri = np.repeat(np.arange(len(P)), rep)
    k = np.arange(len(tri)) - np.repeat(np.cumsum(rep) - rep, rep)
    ox = lo[tri, 0] + (k % np.repeat(nx, rep)) * tile
    oy = lo[tri, 1] + (k // np.repeat(nx, rep)) * tile
    off = np.arange(tile)
    for start in range(0, len(tri), CHUNK):
        sl = slice(start, start + CHUNK)
        t = tri[sl]
        px = ox[sl, None, None] + off[None, None, :]
        py = oy[sl, None, None] + off[None, :, None]
        px, py = np.broadcast_arrays(px, py)
        inside = (px <= hi[t, 0, None, None]) & (py <= hi[t, 1, None, None])
        a, b, c = P[t, 0], P[t, 1], P[t, 2]
        den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
        good = np.abs(den) > 1e-12
        den = np.where(good, den, 1.0)[:, None, None]
        dx, dy = px - c[:, 0, None, None], py - c[:, 1, None, None]
        l1 = (
            (b[:, 1] - c[:, 1])[:, None, None] * dx + (c[:, 0] - b[:, 0])[:, None, None] * dy
        ) / den
        l2 = (
            (c[:, 1] - a[:, 1])[:, None, None] * dx + (a[:, 0] - c[:, 0])[:, None, None] * dy
        ) / den
        l3 = 1.0 - l1 - l2
        eps = -1e-9
        hit = inside & good[:, None, None] & (l1 >= eps) & (l2 >= eps) & (l3 >= eps)
        # perspective-correct: interpolate 1/z, and the attributes as l_i/z_i
        zt = Z[t][:, :, None, None]
        q1, q2, q3 = l1 / zt[:, 0], l2 / zt[:, 1], l3 / zt[:, 2]
        inv = q1 + q2 + q3
        d = 1.0 / np.where(hit, inv, 1.0)
        tt = np.broadcast_to(t[:, None, None], hit.shape)
        yield (
            (py[hit] * w + px[hit]),
            d[hit],
            np.stack([q1[hit], q2[hit], q3[hit]], 1) * d[hit][:, None],
            keep[tt[hit]],
        )


def render_depth(
    vertices: np.ndarray,
    faces: np.ndarray,
    K: np.ndarray,
    pose: np.ndarray,
    hw: tuple[int, int],
    near: float = 0.05,
    tile: int = 8,
) -> np.ndarray:
    """H×W depth in metres (0 where no triangle is seen) of a mesh from a camera with
    intrinsics K and camera-to-world `pose` (OpenCV axes)."""
    h, w = hw
    zbuf = np.full(h * w, np.inf)
    for pix, d, _, _ in _raster(vertices, faces, K, pose, hw, near, tile):
        np.minimum.at(zbuf, pix, d)
    zbuf[~np.isfinite(zbuf)] = 0.0
    return zbuf.reshape(h, w)


def render_depth_color(
    vertices: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray,
    K: np.ndarray,
    pose: np.ndarray,
    hw: tuple[int, int],
    near: float = 0.05,
    tile: int = 8,
    background: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H×W, 0 = nothing) and colour (H×W×3 in [0, 1], `background` where nothing is
    seen) of a mesh with per-vertex colours: a z-buffer pass, then the nearest surface's
    perspective-correct interpolation of its triangle's vertex colours."""
    h, w = hw
    depth = render_depth(vertices, faces, K, pose, hw, near, tile).ravel()
    col = np.full((h * w, 3), float(background))
    f = np.asarray(faces, dtype=np.int64)
    c = np.asarray(colors, dtype=np.float64)
    for pix, d, bary, tri in _raster(vertices, faces, K, pose, hw, near, tile):
        front = np.abs(d - depth[pix]) <= 1e-9 * np.maximum(d, 1.0)
        fv = f[tri[front]]
        col[pix[front]] = np.einsum("nk,nkc->nc", bary[front], c[fv])
    return depth.reshape(h, w), col.reshape(h, w, 3)


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes: x right, y down, z forward) looking at target;
    the image's up is the world direction `up`."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.asarray(up))
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


def sphere_poses(centre: np.ndarray, radius: float, n: int, seed: int = 0) -> list[np.ndarray]:
    """`n` cameras on a Fibonacci sphere (upper 80 %) looking at the centre."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 1.6 * i / n)  # from the top down to ~−53° elevation
    th = np.pi * (1 + 5**0.5) * i
    dirs = np.stack([np.cos(th) * np.sin(phi), np.cos(phi), np.sin(th) * np.sin(phi)], 1)
    return [look_at(centre + radius * d, centre) for d in dirs]


def withheld_depth(mesh, frames, K, hw) -> dict:
    """The mesh's (.vertices, .faces) depth rendered at the withheld poses against the
    real depth: the median
    absolute error over pixels valid in both, and the coverage (the share of the real
    depth's valid pixels where the mesh has a surface; a mesh that covers little could
    otherwise score a small error)."""
    errs, n_real, n_both = [], 0, 0
    for f in frames:
        d = render_depth(mesh.vertices, mesh.faces, K, f.pose, hw)
        real = f.depth_m > 0
        both = (d > 0) & real
        n_real += int(real.sum())
        n_both += int(both.sum())
        errs.append(np.abs(d[both] - f.depth_m[both]))
    e = np.concatenate(errs)
    return {
        "depth_err_median_m": float(np.median(e)) if len(e) else float("nan"),
        "depth_coverage": n_both / max(n_real, 1),
    }
