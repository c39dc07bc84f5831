"""FocDepthFormer (thesis Ch. 5): early multi-scale convolutions, a ViT encoder shared by
the slices, a latent LSTM along the stack, and a DPT-style decoder. Plain torch, CPU-sized
by default; `THESIS_CONFIG` is the thesis's ViT-B/16 at 384².

Per slice (the thesis):
- three parallel convolutions (kernel sizes `early_kernels`), concatenated, then a spatial
  3×3 depthwise convolution and a 1×1 convolution across channels (stride 2 overall);
- patches of 16×16 image pixels (8×8 on the stride-2 features) linearly embedded, plus a
  learned position embedding (interpolated for other image sizes) and a *global embedding
  token* (an MLP of the pooled feature map of the whole image) added to every patch token;
- `depth` pre-norm transformer blocks.

Across the stack (the thesis): a token is *activated* when its RMS norm
‖t‖₂/√D exceeds `token_threshold` (0.4, the thesis's value; the thesis does not say
which normalisation its 0.4 refers to, and on LayerNorm-ed tokens the RMS is the one that is
scale-free). Activated tokens go through an LSTM in focus order (its state is updated only
at the slices where the token is activated) and are max-pooled over the stack; a position
that is never activated takes the average of its tokens. Any stack length works.

Departures, each for a stated reason:
- **Focus-distance embedding.** Each slice's tokens also get an embedding of its focus
  distance (sinusoids of the dioptres 1/d_f, then a linear map). The thesis trains on
  datasets whose focus settings never change; with a stack of any length and any focus
  distances (the CLI's `--focus-distances`), depth in metres is otherwise ambiguous.
- **One LSTM layer.** The thesis sets "the number of hidden layers ... the same as the
  stack size N", which ties the weights to one N; one layer (hidden D) runs any N.
- **Skips across the stack keep the focus position.** The decoder's skips come from
  encoder layers of every slice (and, at H/2, from the early convolutions); the thesis does
  not say how a skip of N slices becomes one. Averaging them (our first version) throws
  away which slice is sharp, and the depth could then only come from the 16-pixel LSTM
  tokens: after 15 CPU minutes it stayed far behind the classical method (held-out RMSE
  0.28 m against 0.15 m). Each skip is now a `FocusPool`: a learned per-slice focus score,
  a softmax over the stack, the weighted features and the weighted dioptres (a soft
  argmax). The output is log-depth = −log(dioptres of the fine pool) + the decoder's
  residual (initialised to zero), so training starts from a learned depth-from-focus and
  learns the corrections (textureless areas, noise, occlusion edges) from context.
  The fine pool's score also gets the explicit focus measure of the classical method (log
  sum-modified-Laplacian, `focus_measure`), weighted by a learned temperature: with a
  learned scorer alone, 15 CPU minutes left the softmax nearly uniform (held-out RMSE
  0.55 m, flat in N); with it, the model starts as a soft-argmax depth from focus.
  `prior="parabolic"` puts the classical argmax + parabolic depth (`parabolic_prior`, at
  full resolution) under the residual instead: the untrained model is then the classical
  method. Trained with the same budget it ended worse than its start on held-out stacks
  (docs/focal_depth.md), so the shipped model keeps the soft prior.

Ablations (`FocalModelConfig`): `multiscale=False` (one 3×3 convolution stem of the same
width), `lstm=False` (each slice decoded alone and the depth maps averaged).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

from offline_geometry.models import FOCDEPTHFORMER

SHIPPED = FOCDEPTHFORMER  # the shipped FocDepthFormer weights (manifest beside)


@dataclass
class FocalModelConfig:
    img_hw: tuple[int, int] = (128, 128)  # training size; any multiple of 16 at inference
    patch: int = 16
    early_kernels: tuple[int, ...] = (3, 5, 7)
    early_ch: int = 16  # per kernel branch
    stem_ch: int = 48
    dim: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    hooks: tuple[int, ...] = (1, 2, 3, 4)  # 1-based encoder layers feeding the decoder
    dec_ch: int = 64
    token_threshold: float = 0.4
    focus_freqs: int = 8
    multiscale: bool = True
    lstm: bool = True
    focus_embedding: bool = True
    focus_measure: bool = True  # the fine FocusPool also sees log sum-modified-Laplacian
    focus_window: int = 15  # its window (px at the input size), as the classical method's
    # the depth the residual corrects: "soft" (the fine pool's soft-argmax, at H/2) or
    # "parabolic" (the classical argmax + parabolic refinement of the same focus measure,
    # at full resolution: the model starts as the classical method)
    prior: str = "soft"

    def __post_init__(self) -> None:
        self.img_hw = tuple(int(v) for v in self.img_hw)
        self.early_kernels = tuple(int(v) for v in self.early_kernels)
        self.hooks = tuple(int(v) for v in self.hooks)
        if any(v % self.patch for v in self.img_hw) or self.patch % 2:
            raise ValueError(f"img_hw {self.img_hw} must be multiples of the patch {self.patch}")
        if len(self.hooks) != 4 or max(self.hooks) > self.depth or min(self.hooks) < 1:
            raise ValueError(f"hooks {self.hooks}: four encoder layers in 1..{self.depth}")
        if self.dim % self.heads:
            raise ValueError("dim must be divisible by heads")
        if self.prior not in ("soft", "parabolic"):
            raise ValueError(f"prior must be soft or parabolic, not {self.prior!r}")

    def to_dict(self) -> dict:
        return asdict(self)


# The thesis's scale (ViT-B/16, 384², 12 layers, DPT hooks 3/6/9/12), kept as a config.
THESIS_CONFIG = FocalModelConfig(
    img_hw=(384, 384), dim=768, depth=12, heads=12, hooks=(3, 6, 9, 12), dec_ch=256, stem_ch=96
)


class EarlyStem(nn.Module):
    """Parallel multi-scale convolutions → concat → depthwise 3×3 → pointwise 1×1 (stride 2)."""

    def __init__(self, cfg: FocalModelConfig):
        super().__init__()
        ks = cfg.early_kernels if cfg.multiscale else (3,)
        ch = cfg.early_ch * (len(cfg.early_kernels) if not cfg.multiscale else 1)
        self.branches = nn.ModuleList(
            nn.Sequential(nn.Conv2d(3, ch, k, stride=2, padding=k // 2), nn.GELU()) for k in ks
        )
        cat = ch * len(ks)
        self.dw = nn.Conv2d(cat, cat, 3, padding=1, groups=cat)
        self.pw = nn.Conv2d(cat, cfg.stem_ch, 1)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.cat([b(x) for b in self.branches], 1)
        return self.act(self.pw(self.act(self.dw(y))))


class Block(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.n1 = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.n2 = nn.LayerNorm(dim)
        hid = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hid), nn.GELU(), nn.Linear(hid, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.n1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.n2(x))


def focus_features(focus_m: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """Sinusoids of the dioptres (1/d_f) at octave frequencies: (..., 2·n_freqs)."""
    dpt = 1.0 / focus_m.clamp_min(1e-3)
    f = (2.0 ** torch.arange(n_freqs, dtype=dpt.dtype, device=dpt.device)) * (math.pi / 4)
    a = dpt[..., None] * f
    return torch.cat([torch.sin(a), torch.cos(a)], -1)


class StackLSTM(nn.Module):
    """Fuse tokens along the stack: LSTM over the activated tokens (state held where a token
    is not activated), max-pooled; never-activated positions averaged."""

    def __init__(self, dim: int, threshold: float):
        super().__init__()
        self.cell = nn.LSTMCell(dim, dim)
        self.threshold = threshold

    def forward(self, tok: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # tok: B×N×K×D → fused B×K×D, and the activation mask B×N×K
        b, n, k, d = tok.shape
        act = tok.norm(dim=-1) / math.sqrt(d) > self.threshold
        x = tok.permute(0, 2, 1, 3).reshape(b * k, n, d)
        a = act.permute(0, 2, 1).reshape(b * k, n, 1).to(tok.dtype)
        h = x.new_zeros(b * k, d)
        c = x.new_zeros(b * k, d)
        best = x.new_full((b * k, d), float("-inf"))
        for i in range(n):
            h2, c2 = self.cell(x[:, i], (h, c))
            ai = a[:, i]
            h = ai * h2 + (1 - ai) * h
            c = ai * c2 + (1 - ai) * c
            best = torch.where(ai > 0, torch.maximum(best, h2), best)
        any_act = a.sum(1) > 0
        fused = torch.where(any_act, best, x.mean(1))
        return fused.view(b, k, d), act


class Reassemble(nn.Module):
    """Tokens of one encoder layer → a feature map at a DPT scale (×4, ×2, ×1, ×½)."""

    def __init__(self, dim: int, out: int, scale: float):
        super().__init__()
        self.proj = nn.Conv2d(dim, out, 1)
        if scale == 4:
            self.rs = nn.ConvTranspose2d(out, out, 4, stride=4)
        elif scale == 2:
            self.rs = nn.ConvTranspose2d(out, out, 2, stride=2)
        elif scale == 1:
            self.rs = nn.Identity()
        else:
            self.rs = nn.Conv2d(out, out, 3, stride=2, padding=1)
        self.out = nn.Conv2d(out, out, 3, padding=1)

    def forward(self, t: torch.Tensor, gh: int, gw: int) -> torch.Tensor:
        m = t.transpose(1, 2).reshape(t.shape[0], t.shape[2], gh, gw)
        return self.out(self.rs(self.proj(m)))


class RCU(nn.Module):
    def __init__(self, ch: int):
        super().__init__()
        self.c1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.c2 = nn.Conv2d(ch, ch, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.c2(F.relu(self.c1(F.relu(x))))


class Fusion(nn.Module):
    def __init__(self, ch: int):
        super().__init__()
        self.skip = RCU(ch)
        self.path = RCU(ch)
        self.out = nn.Conv2d(ch, ch, 1)

    def forward(self, path: torch.Tensor, skip: torch.Tensor | None) -> torch.Tensor:
        if skip is not None:
            if path.shape[-2:] != skip.shape[-2:]:
                path = F.interpolate(
                    path, size=skip.shape[-2:], mode="bilinear", align_corners=False
                )
            path = path + self.skip(skip)
        path = self.path(path)
        path = F.interpolate(path, scale_factor=2, mode="bilinear", align_corners=False)
        return self.out(path)


class DPTDecoder(nn.Module):
    def __init__(self, dim: int, ch: int):
        super().__init__()
        self.re = nn.ModuleList(Reassemble(dim, ch, s) for s in (4, 2, 1, 0.5))
        self.fuse = nn.ModuleList(Fusion(ch) for _ in range(4))
        self.fine_conv = nn.Conv2d(ch, ch, 3, padding=1)
        self.head = nn.Sequential(
            nn.Conv2d(ch, ch // 2, 3, padding=1),
            nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
            nn.Conv2d(ch // 2, 32, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 1, 1),
        )
        nn.init.zeros_(self.head[-1].weight)  # start from the focus prior (a zero residual)
        nn.init.zeros_(self.head[-1].bias)

    def forward(
        self, layers: list[torch.Tensor], gh: int, gw: int, fine: torch.Tensor
    ) -> torch.Tensor:
        f = [r(t, gh, gw) for r, t in zip(self.re, layers)]
        p = self.fuse[3](f[3], None)
        p = self.fuse[2](p, f[2])
        p = self.fuse[1](p, f[1])
        p = self.fuse[0](p, f[0])  # at H/2
        if p.shape[-2:] != fine.shape[-2:]:
            p = F.interpolate(p, size=fine.shape[-2:], mode="bilinear", align_corners=False)
        p = p + fine
        return self.head(p + self.fine_conv(F.relu(p)))  # at H


DPT_MEAN, DPT_SCALE = 0.8, 0.4  # dioptres of the training focus range (1/3.5..1/0.7 m)


class FocusPool(nn.Module):
    """Aggregate per-slice feature maps over the stack, keeping *where* along it they are
    sharp: a small convolutional scorer rates every slice at every location, a softmax
    over the stack turns the scores into weights, and the output is the weighted feature
    plus the weighted dioptres (1/d_f), the soft-argmax of a learned focus measure. Any N."""

    def __init__(self, ch: int, energy: bool = False):
        super().__init__()
        self.score = nn.Sequential(nn.Conv2d(ch, 8, 1), nn.GELU(), nn.Conv2d(8, 1, 5, padding=2))
        # weight of the explicit focus measure (log sum-modified-Laplacian), when given
        self.tau = nn.Parameter(torch.tensor(16.0)) if energy else None  # chosen on training frames

    def forward(self, feats: torch.Tensor, dioptre: torch.Tensor, energy=None):
        b, n, c, h, w = feats.shape
        z = self.score(feats.reshape(b * n, c, h, w)).view(b, n, 1, h, w)
        if self.tau is not None and energy is not None:
            z = z + self.tau * energy
        a = z.softmax(1)
        pooled = (a * feats).sum(1)
        e = (a * dioptre.view(b, n, 1, 1, 1)).sum(1)  # B×1×h×w dioptres
        return pooled, e


class FocDepthFormer(nn.Module):
    def __init__(self, cfg: FocalModelConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or FocalModelConfig()
        self.stem = EarlyStem(cfg)
        half = cfg.patch // 2
        self.embed = nn.Conv2d(cfg.stem_ch, cfg.dim, half, stride=half)
        gh, gw = cfg.img_hw[0] // cfg.patch, cfg.img_hw[1] // cfg.patch
        self.pos = nn.Parameter(torch.zeros(1, cfg.dim, gh, gw))
        nn.init.trunc_normal_(self.pos, std=0.02)
        self.global_mlp = nn.Sequential(
            nn.Linear(cfg.stem_ch * 16, cfg.dim), nn.GELU(), nn.Linear(cfg.dim, cfg.dim)
        )
        self.focus_mlp = nn.Linear(2 * cfg.focus_freqs, cfg.dim) if cfg.focus_embedding else None
        self.blocks = nn.ModuleList(
            Block(cfg.dim, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(cfg.dim)
        self.fusion = StackLSTM(cfg.dim, cfg.token_threshold) if cfg.lstm else None
        self.decoder = DPTDecoder(cfg.dim, cfg.dec_ch)
        self.skip_pools = nn.ModuleList(FocusPool(cfg.dim) for _ in cfg.hooks[:-1])
        self.skip_e = nn.Linear(1, cfg.dim)
        self.fine_pool = FocusPool(cfg.stem_ch, energy=cfg.focus_measure)
        self.fine_proj = nn.Conv2d(cfg.stem_ch + 1, cfg.dec_ch, 1)
        self.last_activation: torch.Tensor | None = None

    def encode(
        self, x: torch.Tensor, focus: torch.Tensor
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """x: M×3×H×W slices, focus: M → the stem features (M×C×H/2×W/2) and the hook
        tokens, each M×K×D (the last one normed)."""
        f = self.stem(x)
        e = self.embed(f)
        gh, gw = e.shape[-2:]
        pos = self.pos
        if pos.shape[-2:] != (gh, gw):
            pos = F.interpolate(pos, size=(gh, gw), mode="bicubic", align_corners=False)
        g = self.global_mlp(F.adaptive_avg_pool2d(f, 4).flatten(1))
        t = (e + pos).flatten(2).transpose(1, 2) + g[:, None]
        if self.focus_mlp is not None:
            t = t + self.focus_mlp(focus_features(focus, self.cfg.focus_freqs))[:, None]
        outs = []
        for i, blk in enumerate(self.blocks, start=1):
            t = blk(t)
            if i in self.cfg.hooks:
                outs.append(self.norm(t) if i == self.cfg.hooks[-1] else t)
        return f, outs

    def forward(self, stack: torch.Tensor, focus: torch.Tensor) -> torch.Tensor:
        """stack: B×N×3×H×W in [0, 1] (near to far), focus: B×N metres → B×1×H×W metres."""
        b, n, _, h, w = stack.shape
        if h % self.cfg.patch or w % self.cfg.patch:
            raise ValueError(f"image size {h}×{w} must be a multiple of {self.cfg.patch}")
        x = (stack.reshape(b * n, 3, h, w) - 0.45) / 0.25
        stem, hooks = self.encode(x, focus.reshape(b * n))
        if self.fusion is None:  # ablation: each slice decoded alone, the depths averaged
            d = self._decode(stem, hooks, focus.reshape(b * n, 1), b * n, 1, h, w, None, x)
            return d.view(b, n, 1, h, w).mean(1)
        k, dd = hooks[0].shape[1:]
        last, act = self.fusion(hooks[-1].view(b, n, k, dd))
        self.last_activation = act.detach()
        return self._decode(stem, hooks, focus, b, n, h, w, last, x)

    def _focus_measure(self, x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """log sum-modified-Laplacian of each slice (grey), box-summed over
        `focus_window`, at the stem's resolution: M×1×h×w."""
        g = x.mean(1, keepdim=True)
        kx = g.new_tensor([[[[1.0, -2.0, 1.0]]]])
        ml = (
            F.conv2d(g, kx, padding=(0, 1)).abs()
            + F.conv2d(g, kx.transpose(2, 3), padding=(1, 0)).abs()
        )
        k = self.cfg.focus_window
        ml = F.avg_pool2d(ml, k, stride=1, padding=k // 2, count_include_pad=False)
        return torch.log(F.adaptive_avg_pool2d(ml, size) + 1e-3)

    def _decode(self, stem, hooks, focus, b, n, h, w, last, x_in) -> torch.Tensor:
        gh, gw = h // self.cfg.patch, w // self.cfg.patch
        k, d = hooks[0].shape[1:]
        dpt = 1.0 / focus.clamp_min(1e-3)
        skips = []
        for pool, t in zip(self.skip_pools, hooks[:-1]):
            maps = t.view(b, n, gh, gw, d).permute(0, 1, 4, 2, 3)
            pooled, e = pool(maps, dpt)
            tok = pooled.flatten(2).transpose(1, 2)
            skips.append(tok + self.skip_e((e.flatten(2).transpose(1, 2) - DPT_MEAN) / DPT_SCALE))
        if last is None:
            last = hooks[-1].view(b, n, k, d)[:, 0]
        c, sh, sw = stem.shape[1:]
        energy = None
        if self.cfg.focus_measure:
            energy = self._focus_measure(x_in, (sh, sw)).view(b, n, 1, sh, sw)
        fine, e = self.fine_pool(stem.view(b, n, c, sh, sw), dpt, energy)
        fine = self.fine_proj(torch.cat([fine, (e - DPT_MEAN) / DPT_SCALE], 1))
        residual = self.decoder([*skips, last], gh, gw, fine)
        if self.cfg.prior == "parabolic":
            raw = (x_in * 0.25 + 0.45).view(b, n, 3, h, w)
            prior = parabolic_prior(raw, dpt.view(b, n), self.cfg.focus_window)
        else:
            prior = F.interpolate(e, size=(h, w), mode="bilinear", align_corners=False)
        log_d = -torch.log(prior.clamp_min(1e-3)) + residual.clamp(-4, 4)
        return torch.exp(log_d)


LUMA = (0.299, 0.587, 0.114)  # as classical.to_gray


@torch.no_grad()
def parabolic_prior(stack: torch.Tensor, dioptre: torch.Tensor, window: int) -> torch.Tensor:
    """The classical depth from focus (`classical.depth_from_focus`) in torch, as dioptres:
    sum-modified-Laplacian over a `window` box, argmax over the stack, three-point parabolic
    refinement (offset clipped to ±½ slice), inverse focus distance interpolated at the
    fractional index. stack: B×N×3×H×W in [0, 1] near to far; dioptre: B×N → B×1×H×W.
    Only the box's border handling differs (reflect-101 here, cv2's reflect there)."""
    b, n, _, h, w = stack.shape
    if n == 1:
        return dioptre.view(b, 1, 1, 1).expand(b, 1, h, w)
    g = (stack * stack.new_tensor(LUMA).view(1, 1, 3, 1, 1)).sum(2).view(b * n, 1, h, w)
    p = F.pad(g, (1, 1, 1, 1), mode="reflect")
    c = p[..., 1:-1, 1:-1]
    ml = (2 * c - p[..., 1:-1, :-2] - p[..., 1:-1, 2:]).abs()
    ml = ml + (2 * c - p[..., :-2, 1:-1] - p[..., 2:, 1:-1]).abs()
    r = window // 2
    fm = F.avg_pool2d(F.pad(ml, (r, r, r, r), mode="reflect"), window, stride=1).view(b, n, h, w)
    k = fm.argmax(1, keepdim=True)
    f0 = fm.gather(1, k)
    fm1, fp1 = fm.gather(1, (k - 1).clamp(0, n - 1)), fm.gather(1, (k + 1).clamp(0, n - 1))
    den = fm1 - 2 * f0 + fp1
    ok = (k > 0) & (k < n - 1) & (den < 0)
    off = torch.where(ok, 0.5 * (fm1 - fp1) / torch.where(ok, den, -torch.ones_like(den)), 0.0)
    idx = (k + off.clamp(-0.5, 0.5)).clamp(0, n - 1)
    i0 = idx.floor().long().clamp(0, n - 2)
    d = dioptre.view(b, n, 1, 1).expand(b, n, h, w)
    d0, d1 = d.gather(1, i0), d.gather(1, i0 + 1)
    return d0 + (idx - i0) * (d1 - d0)


def count_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())
