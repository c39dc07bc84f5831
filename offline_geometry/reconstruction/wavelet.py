"""Haar wavelet transform of depth maps, written in torch (the wavelet prior).

One level of the orthonormal 2-D Haar transform maps each 2×2 block [[a, b], [c, d]] of a
(B, C, H, W) tensor to four sub-bands at half resolution:

    LL = (a + b + c + d) / 2      (the local mean, ×2)
    LH = (a + b − c − d) / 2      (top minus bottom: horizontal edges)
    HL = (a − b + c − d) / 2      (left minus right: vertical edges)
    HH = (a − b − c + d) / 2      (the diagonal)

stacked as channels (B, 4C, H/2, W/2) in that order. It is orthonormal, so energy is kept and
`ihaar2d` inverts it exactly. `haar_pyramid` applies it three times to the LL band, giving
the sub-bands at 1/2, 1/4 and 1/8 of the input's resolution (PyWavelets' `wavedec2` with
'haar' gives the same numbers; the test checks the hand values and the inverse).
"""

from __future__ import annotations

import torch

BANDS = ("LL", "LH", "HL", "HH")


def haar2d(x: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) → (B, 4C, H/2, W/2): [LL(C), LH(C), HL(C), HH(C)]. H and W must be even."""
    if x.dim() != 4:
        raise ValueError(f"haar2d wants (B, C, H, W), got shape {tuple(x.shape)}")
    h, w = x.shape[-2:]
    if h % 2 or w % 2:
        raise ValueError(f"haar2d wants even H and W, got {h}×{w}")
    a = x[..., 0::2, 0::2]
    b = x[..., 0::2, 1::2]
    c = x[..., 1::2, 0::2]
    d = x[..., 1::2, 1::2]
    ll = (a + b + c + d) * 0.5
    lh = (a + b - c - d) * 0.5
    hl = (a - b + c - d) * 0.5
    hh = (a - b - c + d) * 0.5
    return torch.cat([ll, lh, hl, hh], 1)


def ihaar2d(y: torch.Tensor) -> torch.Tensor:
    """The exact inverse of `haar2d`: (B, 4C, h, w) → (B, C, 2h, 2w)."""
    if y.dim() != 4 or y.shape[1] % 4:
        raise ValueError(f"ihaar2d wants (B, 4C, h, w), got shape {tuple(y.shape)}")
    ll, lh, hl, hh = torch.chunk(y, 4, dim=1)
    a = (ll + lh + hl + hh) * 0.5
    b = (ll + lh - hl - hh) * 0.5
    c = (ll - lh + hl - hh) * 0.5
    d = (ll - lh - hl + hh) * 0.5
    B, C, h, w = ll.shape
    out = y.new_empty(B, C, 2 * h, 2 * w)
    out[..., 0::2, 0::2] = a
    out[..., 0::2, 1::2] = b
    out[..., 1::2, 0::2] = c
    out[..., 1::2, 1::2] = d
    return out


def haar_pyramid(x: torch.Tensor, levels: int = 3) -> list[torch.Tensor]:
    """Sub-bands at `levels` resolutions: [level 1 (H/2), level 2 (H/4), ...], each
    (B, 4C, ·, ·); level k+1 transforms level k's LL band. H and W must divide by 2^levels."""
    h, w = x.shape[-2:]
    if h % (1 << levels) or w % (1 << levels):
        raise ValueError(f"{h}×{w} does not divide by 2^{levels}")
    out = []
    c = x.shape[1]
    cur = x
    for _ in range(levels):
        y = haar2d(cur)
        out.append(y)
        cur = y[:, :c]
    return out


def inverse_pyramid(bands: list[torch.Tensor]) -> torch.Tensor:
    """Rebuild the input from a full pyramid (the coarsest level's LL and every level's
    detail bands): the exact inverse of `haar_pyramid`."""
    cur = bands[-1]
    c = cur.shape[1] // 4
    for k in range(len(bands) - 1, 0, -1):
        ll = ihaar2d(cur)
        cur = torch.cat([ll, bands[k - 1][:, c:]], 1)
    return ihaar2d(cur)


def multiscale_haar(x: torch.Tensor, scales: int = 3) -> list[torch.Tensor]:
    """The thesis's input to the wavelet encoder (the thesis): a single-level Haar
    decomposition of the depth map at each of `scales` resolutions (the map, then its 2×2
    and 4×4 area averages), so W_k is (B, 4C, H/2^k, W/2^k) for k = 1..scales. Each W_k's
    LL band is the 2^k-block mean ×2; its detail bands are that scale's edges. (The
    recursive `haar_pyramid` gives the same bands, ×2^(k−1).)"""
    h, w = x.shape[-2:]
    if h % (1 << scales) or w % (1 << scales):
        raise ValueError(f"{h}×{w} does not divide by 2^{scales}")
    out = []
    cur = x
    for k in range(scales):
        if k:
            cur = torch.nn.functional.avg_pool2d(cur, 2)
        out.append(haar2d(cur))
    return out
