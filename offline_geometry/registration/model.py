"""The surfel registration model (thesis §4.3–4.4, the thesis): a shared E2PN-style
encoder for source and target, linear maps to Q, K, V, the 12 × 12 cross-attention

    α_ij = softmax_j(Q_iᵀ K_j),  V̂_i = Σ_j α_ij V_j   (seed eq. at line 1174),

and a fully connected decoder to a rotation (unit quaternion) and a translation.

Departure, documented: the encoder only sees offsets between surfels, so its descriptors
cannot carry where a cloud is. The decoder therefore predicts the rotation R and a
residual Δt, and the translation is t = c_tgt − R·c_src + Δt with c the (1 − ε)-weighted
centroids. The thesis's FC head predicts t outright, from features that (in E2PN) are
centred the same way; this makes that explicit.

Loss (the thesis): Huber, on the source surfels moved by the estimate against their
ground-truth correspondences (nearest target surfel under the true pose, within a
radius), δ a parameter scaled to the scene units (0.5 m of the thesis's ablation at the
scale of outdoor scans; `delta` here).

Second departure, documented: the rotation comes from the group, not from the FC head
alone. The thesis's decoder regresses the quaternion from the flattened 12 × C
descriptors, which leaves the network to learn every rotation of SO(3) by itself (our
first run of that design registered 0 % of the held-out pairs alone, 22 % with ICP). The
encoder is exactly equivariant to the 60 icosahedral rotations: rotating the source by
R_g moves its vertex-k feature to vertex P_g(k). So the attention logits
A_ij = Q_iᵀ K_j already hold, along each permutation, how well "target = R_g · source"
explains the pair:

    s_g = τ · Σ_i A_{i, P_g(i)},   g = 1 … 60,

a group correlation (as in the SO(3) correlation of equivariant registration). The pose
is R = R_g · R_res with g the best-scoring element; the decoder sees the source
descriptors and the cross-attention over the target's descriptors re-indexed by P_g (the
target brought back by R_g⁻¹), and predicts the residual rotation R_res (within the
≤ 42° cell of g) and Δt. Training adds a cross-entropy on s against a soft target over
the 60 elements (Gaussian in the angle to the true rotation); the Huber loss trains the
residual with g the element nearest the truth.

`group_norm` (on in the shipped config): the scores compare Q and K with their mean over
the 12 vertices removed, as unit vectors, at temperature 10. The mean is the part of a
descriptor that no rotation changes; left in, it dominated the raw dot products, and 300
training steps left the held-out top-1 where random weights have it (0.30); with it, the
training pairs' top-1 passed 0.8 within 200 steps.
"""

from __future__ import annotations

import torch
from torch import nn

from offline_geometry.registration.e2pn import E2PNEncoder
from offline_geometry.registration.icosahedral import ROTATIONS, VERTEX_PERM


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
    def __init__(
        self,
        channels=(32, 64, 128),
        k: int = 16,
        radius: float = 0.3,
        hidden=256,
        group_norm: bool = False,
    ):
        super().__init__()
        self.encoder = E2PNEncoder(channels, k, radius)
        c = self.encoder.out_channels
        self.q, self.k, self.v = nn.Linear(c, c), nn.Linear(c, c), nn.Linear(c, c)
        self.scale = c**-0.5
        # group_norm: the scores compare unit vectors with their mean over the 12 vertices
        # removed (the part of the descriptor that turns with the cloud), temperature 10
        self.group_norm = group_norm
        self.log_tau = nn.Parameter(torch.tensor(2.3 if group_norm else 0.0))
        self.decoder = nn.Sequential(
            nn.Linear(12 * 2 * c, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden // 2),
            nn.ReLU(),
            nn.Linear(hidden // 2, 7),
        )
        with torch.no_grad():  # start at the identity residual rotation and zero Δt
            self.decoder[-1].weight.mul_(0.01)
            self.decoder[-1].bias.copy_(torch.tensor([1.0, 0, 0, 0, 0, 0, 0]))
        self.register_buffer("perm", torch.as_tensor(VERTEX_PERM), persistent=False)
        self.register_buffer(
            "rotations", torch.as_tensor(ROTATIONS, dtype=torch.float32), persistent=False
        )

    def encode(self, s: dict) -> torch.Tensor:
        """{'pos': B×N×3, 'normal': B×N×3, 'eps': B×N} → B×12×C descriptors."""
        return self.encoder(s["pos"], s["normal"], s["eps"])

    def group_logits(self, ds: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
        """B×60 scores s_g = τ Σ_i A_{i,P_g(i)} of 'target = R_g · source'."""
        q, k = self.q(ds), self.k(dt)
        if self.group_norm:
            q = nn.functional.normalize(q - q.mean(1, keepdim=True), dim=-1)
            k = nn.functional.normalize(k - k.mean(1, keepdim=True), dim=-1)
            A = torch.einsum("bic,bjc->bij", q, k) / 12.0
        else:
            A = torch.einsum("bic,bjc->bij", q, k) * self.scale
        along = A[:, torch.arange(12, device=A.device)[None, :], self.perm]  # B×60×12
        return along.sum(-1) * self.log_tau.exp()

    @staticmethod
    def centroid(s: dict) -> torch.Tensor:
        w = 1.0 - s["eps"]
        return (s["pos"] * w[..., None]).sum(1) / w.sum(1, keepdim=True).clamp(min=1e-6)

    def decode(self, ds, dt, c_s, c_t, g: torch.Tensor):
        """The pose for group element g (B long): R = R_g·R_res, t = c_t − R c_s + Δt.
        Returns (R, t, the 12×12 attention over the re-indexed target)."""
        b = torch.arange(len(g), device=ds.device)[:, None]
        dt_g = dt[b, self.perm[g]]  # dt_g[i] = dt[P_g(i)]: the target turned back by R_g⁻¹
        a = torch.softmax(torch.einsum("bic,bjc->bij", self.q(ds), self.k(dt_g)) * self.scale, -1)
        vhat = torch.einsum("bij,bjc->bic", a, self.v(dt_g))
        out = self.decoder(torch.cat([ds, vhat], -1).flatten(1))
        R = self.rotations[g] @ quat_to_rotmat_t(out[:, :4])
        t = c_t - torch.einsum("bij,bj->bi", R, c_s) + out[:, 4:]
        return R, t, a

    def forward(self, src: dict, tgt: dict, g: torch.Tensor | None = None):
        """src/tgt: {'pos': B×N×3, 'normal': B×N×3, 'eps': B×N}. Returns (R B×3×3,
        t B×3, the B×12×12 attention map, the B×60 group scores). `g` (B long) fixes the
        group element (training: the one nearest the truth); default the best-scoring."""
        ds, dt = self.encode(src), self.encode(tgt)
        logits = self.group_logits(ds, dt)
        if g is None:
            g = logits.argmax(-1)
        R, t, a = self.decode(ds, dt, self.centroid(src), self.centroid(tgt), g)
        return R, t, a, logits

    def hypotheses(self, src: dict, tgt: dict, top_k: int = 3):
        """The poses of the top_k group elements of one pair (batch 1), best first:
        (R k×3×3, t k×3, scores k)."""
        ds, dt = self.encode(src), self.encode(tgt)
        logits = self.group_logits(ds, dt)[0]
        score, g = logits.topk(min(top_k, 60))
        n = len(g)
        R, t, _ = self.decode(
            ds.expand(n, -1, -1),
            dt.expand(n, -1, -1),
            self.centroid(src).expand(n, -1),
            self.centroid(tgt).expand(n, -1),
            g,
        )
        return R, t, score


def rotation_targets(R_true, sigma_deg: float = 20.0):
    """Soft targets over the 60 elements (B×60) and the nearest element (B long) for the
    true rotations R_true (B×3×3): weights exp(−θ²/2σ²) of each element's angle θ to R."""
    Rg = torch.as_tensor(ROTATIONS, dtype=R_true.dtype, device=R_true.device)
    tr = torch.einsum("gij,bij->bg", Rg, R_true)  # trace(R_gᵀ R)
    theta = torch.arccos(((tr - 1) / 2).clamp(-1.0, 1.0))
    w = torch.softmax(-(theta**2) / (2 * (sigma_deg * torch.pi / 180) ** 2), -1)
    return w, theta.argmin(-1)


def group_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the group scores against the soft targets."""
    return -(target * torch.log_softmax(logits, -1)).sum(-1).mean()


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
