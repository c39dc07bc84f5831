"""An E2PN-style SE(3)-equivariant surfel encoder in plain torch (CPU), written here.

Features live on the 12 vertices of the icosahedron (the discretised sphere S²' of
E2PN, thesis the thesis): a point's feature is a 12 × C array, one C-vector per
vertex direction v_k. Rotating the input by any of the 60 icosahedral rotations g permutes
the 12 vectors by g's vertex permutation (`icosahedral.VERTEX_PERM`), exactly, by
construction:

- **Kernel-point convolution with symmetric kernels.** For vertex k, the contribution of
  neighbour j of point i depends only on quantities that a rotation about v_k leaves
  alone: the offset d = p_j − p_i measured along v_k and away from it (d·v_k, |d × v_k|),
  and the neighbour's normal along v_k (n_j·v_k). The kernel is a learnt function of
  those (Gaussian radial bases on a fixed grid of kernel points in that 3-D space, then a
  linear map to C channels): one kernel on the position terms and one on the normal
  term, concatenated (the thesis's κ₁ and κ₂). A rotation g maps (d, n) to (g d, g n), and
  (g d)·v_k = d·(gᵀ v_k): the vertex index is permuted and nothing else changes.
- **Inputs weighted by (1 − ε)**, the surfel's uncertainty radius.
- **Vertex mixing** between layers: out_k = Σ_l W_{c(k,l)} in_l, with c(k,l) the angle
  class between v_k and v_l (0°, 63.4°, 116.6°, 180°): a rotation preserves angles, so
  this commutes with the permutation (a group convolution on the quotient S²').
- Later layers convolve the previous layer's per-vertex features with the same symmetric
  geometry weights, per vertex. A final masked mean over the points gives the 12 × C
  descriptors D (translation invariant: only offsets enter).

Equivariance is to the 60-element group; between its elements it is approximate (the
sampling noise the issue allows), which `tests/offline_geometry` measures.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from offline_geometry.registration.icosahedral import VERTICES


def _angle_classes() -> torch.Tensor:
    c = np.round(VERTICES @ VERTICES.T, 6)
    vals = sorted(set(c.ravel()), reverse=True)  # 1, 1/√5, −1/√5, −1
    return torch.as_tensor(np.searchsorted(-np.array(vals), -c), dtype=torch.long)


class VertexMix(nn.Module):
    """Equivariant linear map on 12 × C vertex features (weights by angle class)."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.register_buffer("cls", _angle_classes(), persistent=False)
        n_cls = int(self.cls.max()) + 1
        # member[a, k, l] = 1 where vertices k and l are in angle class a
        member = (self.cls[None] == torch.arange(n_cls)[:, None, None]).float()
        self.register_buffer("member", member, persistent=False)
        self.w = nn.Parameter(torch.randn(n_cls, c_in, c_out) / math.sqrt(c_in * n_cls))
        self.b = nn.Parameter(torch.zeros(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: ... × 12 × C_in
        """out_k = Σ_l W_{c(k,l)} in_l, computed as Σ_a (Σ_{l: c(k,l)=a} in_l) W_a: the
        inputs summed per angle class first, so one matmul of 4·C_in (not 12·C_in) rows;
        `dense` is the same map written out, which the tests compare."""
        agg = torch.einsum("akl,...li->...kai", self.member, x).flatten(-2)
        return agg @ self.w.flatten(0, 1) + self.b

    def dense(self, x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("...lc,klcd->...kd", x, self.w[self.cls]) + self.b


class SymmetricGeometry(nn.Module):
    """Per (point, neighbour, vertex) weights: Gaussian bases on the invariants of a
    rotation about the vertex axis (axial and radial offset, normal component)."""

    def __init__(self, n_axial: int = 5, n_radial: int = 3, n_normal: int = 3) -> None:
        super().__init__()
        a = torch.linspace(-1, 1, n_axial)
        r = torch.linspace(0, 1, n_radial)
        nn_ = torch.linspace(-1, 1, n_normal)
        self.register_buffer("kp_pos", torch.cartesian_prod(a, r), persistent=False)
        self.register_buffer("kp_nrm", nn_.clone(), persistent=False)
        self.sigma_pos = 1.0 / max(n_axial - 1, 1)
        self.sigma_nrm = 1.0 / max(n_normal - 1, 1)
        self.register_buffer("v", torch.as_tensor(VERTICES, dtype=torch.float32), persistent=False)

    @property
    def n_bases(self) -> int:
        return len(self.kp_pos) + len(self.kp_nrm)

    def forward(self, d: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        """d, n: B × N × K × 3 (offsets over the radius, neighbour normals) →
        B × N × K × 12 × n_bases."""
        ax = torch.einsum("bnkc,vc->bnkv", d, self.v)  # axial component
        rad = torch.sqrt(torch.clamp((d * d).sum(-1, keepdim=True) - ax * ax, min=0.0) + 1e-12)
        pos = torch.stack([ax, rad], -1)  # ... × 12 × 2
        g_pos = torch.exp(
            -((pos[..., None, :] - self.kp_pos) ** 2).sum(-1) / (2 * self.sigma_pos**2)
        )
        nv = torch.einsum("bnkc,vc->bnkv", n, self.v)
        g_nrm = torch.exp(-((nv[..., None] - self.kp_nrm) ** 2) / (2 * self.sigma_nrm**2))
        return torch.cat([g_pos, g_nrm], -1)


class E2PNEncoder(nn.Module):
    """Surfels (positions, normals, ε) → 12 × C equivariant descriptors."""

    def __init__(
        self, channels: tuple[int, ...] = (32, 64, 128), k: int = 16, radius: float = 0.3
    ) -> None:
        super().__init__()
        self.k, self.radius = k, radius
        self.geom = SymmetricGeometry()
        nb = self.geom.n_bases
        self.first = nn.Linear(nb, channels[0])
        self.layers = nn.ModuleList()
        self.mix = nn.ModuleList([VertexMix(channels[0], channels[0])])
        for c_in, c_out in zip(channels[:-1], channels[1:]):
            self.layers.append(nn.Linear(nb * c_in, c_out))
            self.mix.append(VertexMix(c_out, c_out))
        self.out_channels = channels[-1]

    def neighbours(self, pos: torch.Tensor) -> torch.Tensor:
        """B × N × K indices of the k nearest points (self included)."""
        d2 = torch.cdist(pos, pos)
        return d2.topk(self.k, largest=False).indices

    def forward(self, pos: torch.Tensor, normal: torch.Tensor, eps: torch.Tensor):
        """pos, normal: B × N × 3; eps: B × N. Returns B × 12 × C."""
        B, N, _ = pos.shape
        idx = self.neighbours(pos)
        gather = torch.arange(B)[:, None, None]
        d = (pos[gather, idx] - pos[:, :, None]) / self.radius  # B × N × K × 3
        d = d / torch.clamp(d.norm(dim=-1, keepdim=True), min=1.0)  # inside the unit ball
        n = normal[gather, idx]
        w = (1.0 - eps)[gather, idx]  # confidence of each neighbour
        # B × N × K × 12 × nb, with the 1/K of the mean over the neighbours folded in
        g = self.geom(d, n) * (w / self.k)[..., None, None]
        x = torch.relu(self.mix[0](self.first(g.sum(2))))  # B × N × 12 × C0
        for lin, mix in zip(self.layers, self.mix[1:]):
            f = x[gather, idx]  # B × N × K × 12 × C
            h = torch.einsum("bnkvg,bnkvc->bnvgc", g, f).flatten(-2)
            x = torch.relu(mix(lin(h)))
        wsum = (1.0 - eps).sum(1).clamp(min=1e-6)
        return torch.einsum("bnvc,bn->bvc", x, 1.0 - eps) / wsum[:, None, None]
