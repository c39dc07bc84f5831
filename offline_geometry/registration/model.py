"""The surfel registration model (thesis §4.3–4.4, seed lines 1146–1190): a shared E2PN-style
encoder for source and target, linear maps to Q, K, V, the 12 × 12 cross-attention

    α_ij = softmax_j(Q_iᵀ K_j),  V̂_i = Σ_j α_ij V_j   (seed eq. at line 1174),

and a fully connected decoder to a rotation (unit quaternion) and a translation.

Departure, documented: the encoder only sees offsets between surfels, so its descriptors
cannot carry where a cloud is. The decoder therefore predicts the rotation R and a
residual Δt, and the translation is t = c_tgt − R·c_src + Δt with c the (1 − ε)-weighted
centroids. The thesis's FC head predicts t outright, from features that (in E2PN) are
centred the same way; this makes that explicit.

Loss (seed line 1183): Huber, on the source surfels moved by the estimate against their
ground-truth correspondences (nearest target surfel under the true pose, within a
radius), δ a parameter scaled to the scene units (0.5 m of the thesis's ablation at the
scale of outdoor scans; `delta` here).
"""

from __future__ import annotations

import torch
from torch import nn

from offline_geometry.registration.e2pn import E2PNEncoder


def quat_to_rotmat_t(q: torch.Tensor) -> torch.Tensor:
    q = q / q.norm(dim=-1, keepdim=True).clamp(min=1e-8)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(*q.shape[:-1], 3, 3)


class SurfelRegNet(nn.Module):
    def __init__(self, channels=(32, 64, 128), k: int = 16, radius: float = 0.3, hidden=256):
        super().__init__()
        self.encoder = E2PNEncoder(channels, k, radius)
        c = self.encoder.out_channels
        self.q, self.k, self.v = nn.Linear(c, c), nn.Linear(c, c), nn.Linear(c, c)
        self.scale = c**-0.5
        self.decoder = nn.Sequential(
            nn.Linear(12 * 2 * c, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden // 2),
            nn.ReLU(),
            nn.Linear(hidden // 2, 7),
        )
        with torch.no_grad():  # start at the identity rotation and zero residual
            self.decoder[-1].weight.mul_(0.01)
            self.decoder[-1].bias.copy_(torch.tensor([1.0, 0, 0, 0, 0, 0, 0]))

    def forward(self, src: dict, tgt: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """src/tgt: {'pos': B×N×3, 'normal': B×N×3, 'eps': B×N}. Returns (R B×3×3,
        t B×3, the B×12×12 attention map)."""
        ds = self.encoder(src["pos"], src["normal"], src["eps"])
        dt = self.encoder(tgt["pos"], tgt["normal"], tgt["eps"])
        a = torch.softmax(torch.einsum("bic,bjc->bij", self.q(ds), self.k(dt)) * self.scale, -1)
        vhat = torch.einsum("bij,bjc->bic", a, self.v(dt))
        out = self.decoder(torch.cat([ds, vhat], -1).flatten(1))
        R = quat_to_rotmat_t(out[:, :4])
        w_s, w_t = 1.0 - src["eps"], 1.0 - tgt["eps"]
        c_s = (src["pos"] * w_s[..., None]).sum(1) / w_s.sum(1, keepdim=True).clamp(min=1e-6)
        c_t = (tgt["pos"] * w_t[..., None]).sum(1) / w_t.sum(1, keepdim=True).clamp(min=1e-6)
        t = c_t - torch.einsum("bij,bj->bi", R, c_s) + out[:, 4:]
        return R, t, a


def huber_registration_loss(
    R: torch.Tensor,
    t: torch.Tensor,
    src_pos: torch.Tensor,
    tgt_corr: torch.Tensor,
    valid: torch.Tensor,
    delta: float,
) -> torch.Tensor:
    """Huber on ‖R·x_i + t − y_j*‖ over the source surfels with a correspondence."""
    moved = torch.einsum("bij,bnj->bni", R, src_pos) + t[:, None]
    err = (moved - tgt_corr).norm(dim=-1)
    h = torch.where(err <= delta, 0.5 * err**2, delta * (err - 0.5 * delta))
    return (h * valid).sum() / valid.sum().clamp(min=1.0)


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
