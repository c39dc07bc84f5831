"""Training pairs from procedural meshes ("synthetic pairs from the real depth
frames ... plus meshes"): objects, not rooms, so that the model also sees the kind of
input the bunny scans are.

- `procedural_object(rng)`: a smooth union of 3–6 random primitives (ellipsoids, boxes,
  capsules), each turned at random, as a signed distance on a 56³ grid, then marching
  cubes (scikit-image). Scaled to a 2 m extent: the size the bench brings the bunny to.
  These shapes are ours; the shared bunny mesh and scans are never trained on.
- `scan(...)`: a range scan of the object from a viewpoint, as an RGB-D camera would see
  it: area-weighted surface samples, back faces dropped, and per direction only the
  nearest surface (a z-buffer on a 0.4° azimuth/elevation grid). The points are in the
  scanner's frame (z towards the object, the scanner at the origin), so the point path
  (`register.cloud_surfels`) orients their normals as it does for a real scan.
- `object_scans(...)`: one new object's scans, each as a `data.Frame` (index, surfels,
  camera-to-world pose) with its points; `mesh_frames(...)`: the Frames of `n_objects`
  objects (training). `data.pairs_in_overlap` and `data.make_sample` treat them as they
  treat the 7-Scenes frames; `mesh_check.py` scores a model on objects of another seed.
"""

from __future__ import annotations

import numpy as np

from offline_geometry.common.points import direction_bins, nearest_per_bin
from offline_geometry.common.se3 import random_rotation
from offline_geometry.registration.data import Frame

EXTENT_M = 2.0  # objects are scaled to this (the bench scales the bunny scans the same)
GRID = 56


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def procedural_object(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(vertices V×3, faces F×3) of a random closed surface with a 2 m extent."""
    from skimage.measure import marching_cubes

    ax = np.linspace(-1.2, 1.2, GRID)
    p = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    sdf = np.full(len(p), np.inf)
    for _ in range(int(rng.integers(3, 7))):
        R = random_rotation(rng)
        c = rng.uniform(-0.45, 0.45, 3)
        q = (p - c) @ R  # the primitive's own frame
        kind = rng.integers(3)
        if kind == 0:  # ellipsoid (a distance bound, good enough near the surface)
            r = rng.uniform(0.15, 0.55, 3)
            d = (np.linalg.norm(q / r, axis=1) - 1.0) * r.min()
        elif kind == 1:  # box
            h = rng.uniform(0.1, 0.45, 3)
            e = np.abs(q) - h
            d = np.linalg.norm(np.maximum(e, 0), axis=1) + np.minimum(e.max(1), 0)
        else:  # capsule along the primitive's x axis
            half, r = rng.uniform(0.15, 0.5), rng.uniform(0.08, 0.25)
            x = np.clip(q[:, 0], -half, half)
            d = np.linalg.norm(q - np.stack([x, 0 * x, 0 * x], 1), axis=1) - r
        sdf = d if not np.isfinite(sdf).any() else _smooth_min(sdf, d, 0.12)
    vol = sdf.reshape(GRID, GRID, GRID)
    if vol.min() >= 0 or vol.max() <= 0:
        raise ValueError("the primitives left no surface on the grid")
    v, f, _n, _ = marching_cubes(vol, 0.0, spacing=(ax[1] - ax[0],) * 3)
    v = v - v.mean(0)
    v *= EXTENT_M / max(float(np.ptp(v, axis=0).max()), 1e-9)
    return v, f.astype(np.int64)


def surface_samples(v, f, n: int, rng: np.random.Generator):
    """n area-weighted points on the triangles and their (outward) face normals."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cr = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cr, axis=1)
    tri = rng.choice(len(f), n, p=area / area.sum())
    u, w = rng.random(n), rng.random(n)
    flip = u + w > 1
    u[flip], w[flip] = 1 - u[flip], 1 - w[flip]
    pts = a[tri] + u[:, None] * (b[tri] - a[tri]) + w[:, None] * (c[tri] - a[tri])
    nrm = cr[tri] / np.maximum(2 * area[tri, None], 1e-12)
    return pts, nrm


def look_at(eye: np.ndarray, target: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Camera-to-world 4×4: z towards the target, a random roll about it."""
    z = target - eye
    z /= np.linalg.norm(z)
    up = rng.normal(size=3)
    x = np.cross(up - (up @ z) * z, z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = eye
    return T


def scan(pts, nrm, pose: np.ndarray, bin_deg: float = 0.4, tol: float = 0.01) -> np.ndarray:
    """The samples a scanner at `pose` (camera-to-world) sees, in its own frame."""
    eye = pose[:3, 3]
    front = np.einsum("ni,ni->n", nrm, eye - pts) > 0
    q = (pts[front] - eye) @ pose[:3, :3]  # camera frame
    r, key = direction_bins(q, bin_deg)
    keys, nearest = nearest_per_bin(r, key)
    keep = r <= nearest[np.searchsorted(keys, key)] + tol
    return q[keep]


def object_scans(
    o: int,
    n_views: int,
    n_surfels: int,
    rng: np.random.Generator,
    samples: int = 60_000,
    voxel: float = EXTENT_M / 50,
) -> list[tuple[Frame, np.ndarray]]:
    """One new procedural object (number `o`) scanned from n_views directions spread over
    the sphere, looking at its centre from 2.5–4 m: [(Frame, the scan's points)], the
    Frame's index o·1000 + view, its surfels from the point path (cloud_surfels)."""
    from offline_geometry.registration.register import cloud_surfels

    v, f = procedural_object(rng)
    pts, nrm = surface_samples(v, f, samples, rng)
    out = []
    for k in range(n_views):
        d = rng.normal(size=3)
        pose = look_at(d / np.linalg.norm(d) * rng.uniform(2.5, 4.0), np.zeros(3), rng)
        seen = scan(pts, nrm, pose)
        if len(seen) >= 50:
            out.append((Frame(o * 1000 + k, cloud_surfels(seen, n_surfels, voxel), pose), seen))
    return out


def mesh_frames(
    n_objects: int, n_views: int, n_surfels: int, seed: int, samples: int = 60_000
) -> list[Frame]:
    """The scans of n_objects objects as Frames (pairs are only ever formed within one
    object: `pairs_in_overlap` on the frames of one index // 1000)."""
    rng = np.random.default_rng(seed)
    return [
        fr for o in range(n_objects) for fr, _ in object_scans(o, n_views, n_surfels, rng, samples)
    ]
