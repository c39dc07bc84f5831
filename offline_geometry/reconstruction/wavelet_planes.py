"""Wavelet features projected onto the three triplane planes (thesis eq. at the thesis):

    {Z_xy, Z_xz, Z_yz} = P·Z_wave · cos({α, β, γ})

For each selected view, the frozen wavelet prior encodes the depth map into Z_wave (C = 4
channels at 1/8 resolution). Every latent pixel is the 8×8 block of the depth map it
summarises: its centre pixel is back-projected with that block's mean valid depth, through
the intrinsics and the camera-to-world pose (P), to a world point S, and S's orthogonal
projections onto the xy, xz and yz planes of the reconstruction box receive the block's
feature. The weight is the cosine between the pixel's ray and the plane's normal axis (z
for xy, y for xz, x for yz), |d·axis|, as the thesis says: a plane seen face-on takes the
feature at full weight, one seen edge-on almost none. Features are splatted bilinearly and
each plane cell keeps the weighted mean over everything that landed on it (cells nothing
reached stay zero, with zero weight, which the caller may use as a mask).

Plane layout, shared with the triplane model: plane k's grid spans [−1, 1]² of the box's
normalised coordinates, row index along the second axis, column along the first, so that
`sample_planes` (and torch's grid_sample) read coordinate (a, b) — xy: (x, y),
xz: (x, z), yz: (y, z).
"""

from __future__ import annotations

import numpy as np
import torch

PLANES = (("xy", (0, 1), 2), ("xz", (0, 2), 1), ("yz", (1, 2), 0))  # name, in-plane axes, normal


def block_points(depth_m: np.ndarray, K: np.ndarray, pose: np.ndarray, stride: int = 8):
    """World points and unit ray directions of the centres of the stride×stride blocks of a
    depth map, with the block's mean valid depth; and the mask of blocks with any valid
    depth. Shapes (h, w, 3), (h, w, 3), (h, w) with h = H / stride."""
    H, W = depth_m.shape
    h, w = H // stride, W // stride
    d = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m, 0.0)[: h * stride, : w * stride]
    blocks = d.reshape(h, stride, w, stride)
    n = (blocks > 0).sum((1, 3))
    z = np.where(n > 0, blocks.sum((1, 3)) / np.maximum(n, 1), 0.0)
    v, u = np.mgrid[0:h, 0:w]
    # the block's centre in OpenCV's pixel convention (pixel i's centre at integer i)
    px, py = u * stride + (stride - 1) / 2, v * stride + (stride - 1) / 2
    ray_c = np.stack([(px - K[0, 2]) / K[0, 0], (py - K[1, 2]) / K[1, 1], np.ones_like(px)], -1)
    R, t = pose[:3, :3], pose[:3, 3]
    pts = (ray_c * z[..., None]) @ R.T + t
    dirs = ray_c @ R.T
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    return pts, dirs, n > 0


def project_to_planes(
    feats: list[torch.Tensor],
    depths: list[np.ndarray],
    Ks: list[np.ndarray],
    poses: list[np.ndarray],
    centre: np.ndarray,
    half: float,
    res: int = 64,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Splat per-view latent maps (each (C, h, w), the 1/8-resolution encoding of that
    view's depth) onto three res×res planes over the box centre ± half. Returns the planes
    (3, C, res, res) and their accumulated weights (3, 1, res, res)."""
    if not feats:
        raise ValueError("no view to project")
    C = feats[0].shape[0]
    acc = torch.zeros(3, C, res * res, dtype=torch.float64)
    wsum = torch.zeros(3, 1, res * res, dtype=torch.float64)
    for Z, D, K, T in zip(feats, depths, Ks, poses):
        h, w = Z.shape[-2:]
        stride = D.shape[0] // h
        pts, dirs, ok = block_points(D, K, T, stride)
        pts, dirs, ok = pts[:h, :w], dirs[:h, :w], ok[:h, :w]
        q = (pts[ok] - centre) / half  # normalised box coordinates
        dv = dirs[ok]
        inside = (np.abs(q) <= 1).all(1)
        q, dv = q[inside], dv[inside]
        f = Z.detach().to(torch.float64)[:, torch.from_numpy(ok)][:, torch.from_numpy(inside)]
        for k, (_, (a, b), normal) in enumerate(PLANES):
            cosw = torch.from_numpy(np.abs(dv[:, normal]))
            gx = (q[:, a] + 1) / 2 * res - 0.5  # cell centres at integers (align_corners=False)
            gy = (q[:, b] + 1) / 2 * res - 0.5
            x0, y0 = np.floor(gx).astype(int), np.floor(gy).astype(int)
            for dx in (0, 1):
                for dy in (0, 1):
                    xi, yi = x0 + dx, y0 + dy
                    bw = (1 - np.abs(gx - xi)) * (1 - np.abs(gy - yi))
                    good = (xi >= 0) & (xi < res) & (yi >= 0) & (yi < res) & (bw > 0)
                    idx = torch.from_numpy(yi[good] * res + xi[good])
                    wt = torch.from_numpy(bw[good]) * cosw[good]
                    acc[k].index_add_(1, idx, f[:, good] * wt)
                    wsum[k].index_add_(1, idx, wt[None])
    planes = torch.where(wsum > 1e-12, acc / wsum.clamp_min(1e-12), torch.zeros_like(acc))
    return planes.view(3, C, res, res).float(), wsum.view(3, 1, res, res).float()


def sample_planes(planes: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Features (N, 3C) of normalised points q (N, 3) ∈ [−1, 1]³ from planes (3, C, R, R),
    sampled bilinearly (align_corners=False, border clamped) with plain indexing, so it is
    twice differentiable in q. Layout: `PLANES` (xy | xz | yz), as the splat."""
    R = planes.shape[-1]
    out = []
    for k, (_, (a, b), _) in enumerate(PLANES):
        P = planes[k].reshape(planes.shape[1], R * R)
        gx = ((q[:, a] + 1) * 0.5 * R - 0.5).clamp(0, R - 1)
        gy = ((q[:, b] + 1) * 0.5 * R - 0.5).clamp(0, R - 1)
        x0 = gx.detach().floor().clamp(0, R - 2)
        y0 = gy.detach().floor().clamp(0, R - 2)
        tx, ty = gx - x0, gy - y0
        i0 = (y0 * R + x0).long()
        f00, f01 = P[:, i0], P[:, i0 + 1]
        f10, f11 = P[:, i0 + R], P[:, i0 + R + 1]
        f = (f00 * (1 - tx) + f01 * tx) * (1 - ty) + (f10 * (1 - tx) + f11 * tx) * ty
        out.append(f.T)
    return torch.cat(out, 1)
