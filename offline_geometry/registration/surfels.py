"""Surfels: the registration model's input (thesis §4, the thesis).

From an RGB-D frame: SLIC superpixels on the colour image (valid depth only); each
superpixel gives one surfel, the mean of its pixels' position, normal and colour (seed
eq. at line 1101). Normals come from Sobel gradients of the back-projected point map
(n = ∂P/∂u × ∂P/∂v, turned towards the camera). The uncertainty radius is

    ε = C · e^(−ρ̂) / (1 + e^(−tan θ)),   ρ̂ = clip(1/z, ρ_min, ρ_max),

θ the angle between the pixel's ray and the principal axis (the thesis). The
thesis leaves C as "the normalisation factor"; we take C = e^(ρ_min), so ε ∈ (0, 1] and
the encoder's weight (1 − ε) stays in [0, 1). Near, central surfels are the most certain.

`segmentation="grid"` replaces SLIC (4 s a 640×480 frame on this CPU) by square blocks of
the image, as many as SLIC's segments, for a frame in milliseconds: the same means, normals
and ε per block; what it costs the registration is measured by `bench-registration
--surfels grid` (docs/results/registration.md).

From a raw point cloud or LiDAR scan (no image): normals from the k nearest neighbours
(icp.estimate_normals) and ε from the local density: the mean distance to the k
neighbours over its 95th percentile, clipped to (0, 1].

`downsample(s, n)` voxel-grids the surfels (averaging within a voxel) with the voxel size
found by bisection to give at least n, then draws exactly n (seeded) — N = 1024 by default.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from offline_geometry.common.io import GeometryInputError, RgbdFrame, backproject


@dataclass
class Surfels:
    pos: np.ndarray  # N×3
    normal: np.ndarray  # N×3 unit
    color: np.ndarray  # N×3 in [0, 1] (0.5 grey when unknown)
    eps: np.ndarray  # N, uncertainty radius in (0, 1]

    def __len__(self) -> int:
        return len(self.pos)

    def subset(self, idx: np.ndarray) -> Surfels:
        return Surfels(self.pos[idx], self.normal[idx], self.color[idx], self.eps[idx])

    def transformed(self, T: np.ndarray) -> Surfels:
        R, t = T[:3, :3], T[:3, 3]
        return Surfels(self.pos @ R.T + t, self.normal @ R.T, self.color, self.eps)


def normals_from_depth(points: np.ndarray) -> np.ndarray:
    """H×W×3 unit normals from Sobel derivatives of the point map (NaN where invalid)."""
    import cv2

    P = np.nan_to_num(points, nan=0.0).astype(np.float32)
    du = np.stack([cv2.Sobel(P[..., c], cv2.CV_32F, 1, 0, ksize=3) for c in range(3)], -1)
    dv = np.stack([cv2.Sobel(P[..., c], cv2.CV_32F, 0, 1, ksize=3) for c in range(3)], -1)
    n = np.cross(du, dv).astype(np.float64)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(norm > 1e-12, n / np.maximum(norm, 1e-12), np.nan)
    flip = np.einsum("hwc,hwc->hw", n, np.nan_to_num(points)) > 0  # face the camera
    n[flip] *= -1
    # a neighbour without depth corrupts the 3×3 stencil: invalidate those pixels
    valid = np.isfinite(points).all(-1).astype(np.uint8)
    valid = cv2.erode(valid, np.ones((3, 3), np.uint8)).astype(bool)
    n[~valid] = np.nan
    return n


def uncertainty_radius(points: np.ndarray, rho_min: float, rho_max: float) -> np.ndarray:
    """ε of each camera-frame point (last axis xyz; optical axis +z)."""
    z = points[..., 2]
    rho = np.clip(1.0 / np.where(z > 0, z, np.inf), rho_min, rho_max)
    cos_t = z / np.maximum(np.linalg.norm(points, axis=-1), 1e-12)
    theta = np.arccos(np.clip(cos_t, -1.0, 1.0))
    C = np.exp(rho_min)
    return C * np.exp(-rho) / (1.0 + np.exp(-np.tan(theta)))


def surfels_from_rgbd(
    frame: RgbdFrame,
    n_segments: int = 1500,
    compactness: float = 10.0,
    depth_range_m: tuple[float, float] = (0.2, 8.0),
    world: bool = False,
    seed: int = 0,
    segmentation: str = "slic",
) -> Surfels:
    """One surfel per SLIC superpixel (or square block: `segmentation="grid"`) with valid
    depth and normals (camera frame, or world with `world=True` and a frame pose)."""
    if segmentation not in ("slic", "grid"):
        raise ValueError(f"segmentation must be slic or grid, not {segmentation!r}")
    if segmentation == "grid" and min(frame.depth_m.shape) >= 240:
        # the blocks are ~14 px: every second pixel of them carries the same surfel
        K = frame.K.copy()
        K[:2] /= 2.0
        frame = RgbdFrame(
            frame.color[::2, ::2], frame.depth_m[::2, ::2], K, frame.pose, frame.source
        )
    z0, z1 = depth_range_m
    d = np.where((frame.depth_m >= z0) & (frame.depth_m <= z1), frame.depth_m, 0.0)
    pts = backproject(d, frame.K)
    nrm = normals_from_depth(pts)
    ok = np.isfinite(pts).all(-1) & np.isfinite(nrm).all(-1)
    if ok.sum() < 100:
        raise GeometryInputError(f"{frame.source}: fewer than 100 pixels with valid depth")
    if segmentation == "grid":
        h, w = ok.shape
        b = max(2, int(round(np.sqrt(h * w / max(n_segments, 1)))))
        vv, uu = np.mgrid[0:h, 0:w]
        labels = 1 + (vv // b) * ((w + b - 1) // b) + (uu // b)
    else:
        from skimage.segmentation import slic

        labels = slic(
            frame.color,
            n_segments=n_segments,
            compactness=compactness,
            mask=ok,
            start_label=1,
            channel_axis=-1,
        )
    lab = labels[ok]
    eps = uncertainty_radius(pts, 1.0 / z1, 1.0 / z0)
    n_lab = int(lab.max()) + 1
    cnt = np.bincount(lab, minlength=n_lab).astype(np.float64)

    def mean(a: np.ndarray) -> np.ndarray:
        return (
            np.stack([np.bincount(lab, a[:, c], n_lab) for c in range(a.shape[1])], 1)
            / (np.maximum(cnt, 1.0)[:, None])
        )

    keep = cnt >= 4
    keep[0] = False  # label 0 is the masked-out background
    p = mean(pts[ok])[keep]
    n = mean(nrm[ok])[keep]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    c = mean(frame.color[ok].astype(np.float64) / 255.0)[keep]
    e = (np.bincount(lab, eps[ok], n_lab) / np.maximum(cnt, 1.0))[keep]
    s = Surfels(p, n, c, e)
    if world:
        if frame.pose is None:
            raise GeometryInputError(f"{frame.source}: world surfels need a pose")
        s = s.transformed(frame.pose)
    return s


def surfels_from_points(
    pts: np.ndarray, normals: np.ndarray | None = None, k: int = 16, viewpoint=None
) -> Surfels:
    from scipy.spatial import cKDTree

    from offline_geometry.registration.icp import estimate_normals

    pts = np.asarray(pts, np.float64)
    if normals is None:
        normals = estimate_normals(pts, k, viewpoint)
    kk = max(2, min(k, len(pts)))
    dist, _ = cKDTree(pts).query(pts, k=kk)
    spacing = dist[:, 1:].mean(1)
    eps = np.clip(spacing / max(np.percentile(spacing, 95), 1e-12), 1e-6, 1.0)
    return Surfels(pts, normals, np.full_like(pts, 0.5), eps)


def voxel_average(s: Surfels, voxel: float) -> Surfels:
    from offline_geometry.common.points import voxel_groups, voxel_mean

    inv, cnt = voxel_groups(s.pos, voxel)
    n = voxel_mean(s.normal, inv, cnt)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return Surfels(
        voxel_mean(s.pos, inv, cnt), n, voxel_mean(s.color, inv, cnt), voxel_mean(s.eps, inv, cnt)
    )


def downsample(s: Surfels, n: int = 1024, seed: int = 0) -> Surfels:
    """Exactly n surfels: a voxel grid fine enough to leave ≥ n, then a seeded draw (with
    repetition only if the input itself has fewer than n)."""
    rng = np.random.default_rng(seed)
    if len(s) <= n:
        idx = np.concatenate([np.arange(len(s)), rng.integers(0, len(s), n - len(s))])
        return s.subset(idx)
    ext = float(np.max(np.ptp(s.pos, axis=0)))
    lo, hi = 0.0, ext
    best = s
    for _ in range(20):
        mid = 0.5 * (lo + hi)
        v = voxel_average(s, mid)
        if len(v) >= n:
            best, lo = v, mid
        else:
            hi = mid
    return best.subset(rng.choice(len(best), n, replace=False))
