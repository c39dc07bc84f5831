"""The wavelet prior of the reconstruction: a LiteVAE-like autoencoder of wavelet-transformed depth
(thesis Ch. 6, the thesis), pre-trained offline and then frozen.

- Input: a depth map normalised by its largest valid value (so the prior is scale-free),
  holes filled from the nearest valid pixel; its single-level Haar decompositions at three
  scales W1 (H/2), W2 (H/4), W3 (H/8), four sub-bands each (`wavelet.multiscale_haar`).
- Encoder: one small ResNet per scale (Φ1, Φ2, Φ3); the two finer ones are brought down to
  the coarsest scale by strided convolutions (×1/4 and ×1/2) and the three are summed,
  Z = Φ1(W1) + Φ2(W2) + Φ3(W3) (the thesis's aggregation); a 1×1 head gives the latent
  mean and log-variance, C = 4 channels at H/8 (64×64×4 for a 512×512 map, what the
  triplane model projects).
- Decoder: fully convolutional, from Z up to the finest Haar sub-bands (H/2, 4 channels),
  then the exact inverse Haar transform gives the depth.
- Loss (the thesis): reconstruction L1 on the depth, an L1 between Gaussian-
  blurred low bands (LL), a Charbonnier loss on the three high bands, and LiteVAE's small KL
  regulariser. The thesis adds an adversarial term; we leave it out (it sharpens images for
  people, and it is not in the issue's list).
- Data: depth maps of procedural rooms (boxes, spheres and slabs in a walled room, seen from
  random poses) rendered with our z-buffer, so none comes from a test scene (the bunny and
  7-Scenes are measured on, never trained on).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from offline_geometry.models import WAVELET_AE
from offline_geometry.reconstruction.wavelet import haar2d, ihaar2d, multiscale_haar

DEFAULT_WEIGHTS = WAVELET_AE


@dataclass
class WaveletAEConfig:
    width: int = 32
    latent: int = 4
    scales: int = 3
    hw: tuple[int, int] = (256, 320)  # training renders (H, W), multiples of 2^scales
    crop: tuple[int, int] = (128, 160)  # random training crops (the model is convolutional)
    maps: int = 600  # procedural depth maps rendered for training
    val_maps: int = 40
    steps: int = 1500
    batch: int = 8
    lr: float = 1e-3
    kl_weight: float = 1e-6
    charbonnier_eps: float = 1e-3
    blur_sigma: float = 1.0
    seed: int = 0
    minutes: float = 0.0  # wall-clock cap (0: none)
    threads: int = 0

    def __post_init__(self) -> None:
        self.hw = tuple(int(v) for v in self.hw)
        self.crop = tuple(min(int(c), h) for c, h in zip(self.crop, self.hw))
        m = 1 << self.scales
        for name, v in (("hw", self.hw), ("crop", self.crop)):
            if v[0] % m or v[1] % m:
                raise ValueError(f"{name} {v} must be multiples of 2^scales = {m}")


class ResBlock(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.GroupNorm(8, c), nn.SiLU(), nn.Conv2d(c, c, 3, padding=1),
            nn.GroupNorm(8, c), nn.SiLU(), nn.Conv2d(c, c, 3, padding=1),
        )  # fmt: skip

    def forward(self, x):
        return x + self.body(x)


class WaveletAE(nn.Module):
    def __init__(self, width: int = 32, latent: int = 4, scales: int = 3) -> None:
        super().__init__()
        w = width
        self.scales = scales
        self.enc = nn.ModuleList(
            nn.Sequential(nn.Conv2d(4, w, 3, padding=1), ResBlock(w), ResBlock(w))
            for _ in range(scales)
        )
        self.align = nn.ModuleList()
        for k in range(scales):  # scale k (H/2^(k+1)) down to H/2^scales
            layers: list[nn.Module] = []
            for _ in range(scales - 1 - k):
                layers += [nn.Conv2d(w, w, 3, stride=2, padding=1), nn.SiLU()]
            self.align.append(nn.Sequential(*layers) if layers else nn.Identity())
        self.head = nn.Sequential(
            ResBlock(w), nn.GroupNorm(8, w), nn.SiLU(), nn.Conv2d(w, 2 * latent, 1)
        )
        dec: list[nn.Module] = [nn.Conv2d(latent, 2 * w, 3, padding=1), ResBlock(2 * w)]
        c = 2 * w
        for _ in range(scales - 1):  # H/2^scales up to H/2
            dec += [
                nn.Upsample(scale_factor=2, mode="nearest"),
                nn.Conv2d(c, w, 3, padding=1),
                ResBlock(w),
            ]
            c = w
        dec += [nn.GroupNorm(8, c), nn.SiLU(), nn.Conv2d(c, 4, 3, padding=1)]
        self.dec = nn.Sequential(*dec)

    def encode(self, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 1, H, W) normalised depth → latent mean and log-variance (B, C, H/8, W/8)."""
        ws = multiscale_haar(depth, self.scales)
        z = sum(al(enc(wk)) for wk, enc, al in zip(ws, self.enc, self.align))
        mu, logvar = self.head(z).chunk(2, 1)
        return mu, logvar.clamp(-20, 10)

    def decode(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Latent → (depth (B, 1, H, W), finest Haar sub-bands (B, 4, H/2, W/2))."""
        bands = self.dec(z)
        return ihaar2d(bands), bands

    def forward(self, depth: torch.Tensor, sample: bool = True):
        mu, logvar = self.encode(depth)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if sample else mu
        rec, bands = self.decode(z)
        return rec, bands, mu, logvar


def _gauss_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    r = max(1, int(math.ceil(3 * sigma)))
    t = torch.arange(-r, r + 1, dtype=x.dtype)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    c = x.shape[1]
    x = F.conv2d(
        F.pad(x, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c
    )
    return F.conv2d(
        F.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c
    )


def ae_loss(model_out, depth: torch.Tensor, cfg: WaveletAEConfig) -> tuple[torch.Tensor, dict]:
    rec, bands, mu, logvar = model_out
    gt = haar2d(depth)
    l_rec = (rec - depth).abs().mean()
    l_low = (
        (_gauss_blur(bands[:, :1], cfg.blur_sigma) - _gauss_blur(gt[:, :1], cfg.blur_sigma))
        .abs()
        .mean()
    )
    l_high = torch.sqrt((bands[:, 1:] - gt[:, 1:]) ** 2 + cfg.charbonnier_eps**2).mean()
    kl = -0.5 * torch.mean(1 + logvar - mu**2 - logvar.exp())
    loss = l_rec + l_low + l_high + cfg.kl_weight * kl
    parts = {
        "rec": float(l_rec.detach()),
        "low": float(l_low.detach()),
        "high": float(l_high.detach()),
        "kl": float(kl.detach()),
    }
    return loss, parts


# ----- input preparation --------------------------------------------------------------------
def normalise_depth(depth_m: np.ndarray) -> tuple[np.ndarray, float]:
    """Depth (0 or non-finite = invalid) → holes filled from the nearest valid pixel, divided
    by the largest valid depth: (map in (0, 1], scale). No valid pixel is an error."""
    from scipy import ndimage

    d = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        from offline_geometry.reconstruction.tsdf import ReconstructionError

        raise ReconstructionError("the depth map has no valid pixel")
    if not valid.all():
        idx = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
        d = d[tuple(idx)]
    s = float(d.max())
    return (d / s).astype(np.float32), s


# ----- procedural training depth ------------------------------------------------------------
def _quad_grid(p0, du, dv, cell: float):
    """A planar rectangle p0 + s·du + t·dv (s, t in [0, 1]) as a grid of triangles of about
    `cell` size (the z-buffer drops triangles that cross the near plane, so big walls seen
    from inside must be tessellated)."""
    nu = max(1, int(np.ceil(np.linalg.norm(du) / cell)))
    nv = max(1, int(np.ceil(np.linalg.norm(dv) / cell)))
    s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    v = np.asarray(p0) + s[..., None] * du + t[..., None] * dv
    i = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    a, b, c, d = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
    return v.reshape(-1, 3), np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _box(lo, hi, cell: float = 1e9):
    """The six faces of an axis-aligned box, each tessellated at `cell`."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    e = np.diag(hi - lo)
    vs, fs, off = [], [], 0
    for ax in range(3):
        u_ax, v_ax = [k for k in range(3) if k != ax]
        for side in (lo, hi):
            p0 = lo.copy()
            p0[ax] = side[ax]
            v, f = _quad_grid(p0, e[u_ax], e[v_ax], cell)
            vs.append(v)
            fs.append(f + off)
            off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def _sphere(c, r, n_lat: int = 10, n_lon: int = 16):
    th = np.linspace(0, np.pi, n_lat + 1)
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    v = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    f = []
    for i in range(n_lat):
        for j in range(n_lon):
            a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
            c2, d = a + n_lon, b + n_lon
            f += [[a, c2, b], [b, c2, d]]
    return np.asarray(c) + r * v, np.array(f)


def procedural_room(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, tuple]:
    """A random room mesh (z up): walls, floor and ceiling, 3-9 boxes, spheres and slabs on
    the floor or in the air. Returns vertices, faces and the room's size (W, D, H)."""
    W, D, Hh = rng.uniform(2.5, 7.0), rng.uniform(2.5, 7.0), rng.uniform(2.3, 3.2)
    parts = [_box((-W / 2, -D / 2, 0), (W / 2, D / 2, Hh), cell=0.2)]
    for _ in range(int(rng.integers(3, 10))):
        kind = rng.choice(["box", "sphere", "slab"], p=[0.5, 0.3, 0.2])
        x, y = rng.uniform(-W / 2 + 0.3, W / 2 - 0.3), rng.uniform(-D / 2 + 0.3, D / 2 - 0.3)
        if kind == "sphere":
            r = rng.uniform(0.1, 0.5)
            parts.append(_sphere((x, y, rng.uniform(r, Hh - r)), r))
        else:
            sx, sy = rng.uniform(0.15, 1.2, 2)
            sz = rng.uniform(0.03, 0.08) if kind == "slab" else rng.uniform(0.2, 1.4)
            z0 = rng.uniform(0.4, 1.2) if kind == "slab" else 0.0
            parts.append(_box((x - sx / 2, y - sy / 2, z0), (x + sx / 2, y + sy / 2, z0 + sz)))
    vs, fs, off = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs), (W, D, Hh)


def kinect_intrinsics(hw: tuple[int, int]) -> np.ndarray:
    h, w = hw
    fx = 0.914 * w  # 585 px at 640 (7-Scenes' Kinect)
    return np.array([[fx, 0, w / 2], [0, fx, h / 2], [0, 0, 1.0]])


def procedural_depth(rng: np.random.Generator, hw: tuple[int, int]) -> np.ndarray:
    """Depth (m) of a random room (`procedural_room`) seen from a random pose inside it
    (Kinect-like field of view)."""
    from offline_geometry.reconstruction.render import look_at, render_depth

    v, f, (W, D, Hh) = procedural_room(rng)
    eye = np.array(
        [
            rng.uniform(-W / 2 + 0.4, W / 2 - 0.4),
            rng.uniform(-D / 2 + 0.4, D / 2 - 0.4),
            rng.uniform(0.6, 2.0),
        ]
    )
    yaw, pitch = rng.uniform(-np.pi, np.pi), rng.uniform(-0.6, 0.2)
    target = eye + np.array(
        [np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)]
    )
    pose = look_at(eye, target, up=(0.0, 0.0, 1.0))
    return render_depth(v, f, kinect_intrinsics(hw), pose, hw, near=0.02)


def render_maps(n: int, hw: tuple[int, int], seed: int, progress: bool = False) -> np.ndarray:
    rng = np.random.default_rng(seed)
    it = range(n)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="depth maps", unit="map")
    out = np.empty((n, 1, *hw), np.float32)
    for i in it:
        out[i, 0] = normalise_depth(procedural_depth(rng, hw))[0]
    return out


# ----- training ----------------------------------------------------------------------------
def train(cfg: WaveletAEConfig, out_dir: Path, resume: bool = True, progress: bool = True) -> dict:
    from offline_geometry.common.manifest import write_manifest
    from offline_geometry.common.timing import perf_ns
    from offline_geometry.common.training import resume_checkpoint, save_checkpoint

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t0 = perf_ns()
    data = render_maps(cfg.maps + cfg.val_maps, cfg.hw, cfg.seed + 1, progress)
    t_data = (perf_ns() - t0) * 1e-9
    train_x, val_x = torch.from_numpy(data[: cfg.maps]), torch.from_numpy(data[cfg.maps :])
    model = WaveletAE(cfg.width, cfg.latent, cfg.scales)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=1e-5)
    ckpt = out_dir / "ckpt_last.pt"
    step, history = resume_checkpoint(ckpt, model, opt, rng, "cpu") if resume else (0, [])
    it = range(step, cfg.steps)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="wavelet AE", unit="step", initial=step, total=cfg.steps)
    t1 = perf_ns()
    done = step
    for step in it:
        done = step + 1
        for g in opt.param_groups:
            g["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))
        idx = rng.choice(cfg.maps, cfg.batch, replace=False)
        y0 = int(rng.integers(0, cfg.hw[0] - cfg.crop[0] + 1))
        x0 = int(rng.integers(0, cfg.hw[1] - cfg.crop[1] + 1))
        x = train_x[idx, :, y0 : y0 + cfg.crop[0], x0 : x0 + cfg.crop[1]]
        x = x / x.amax((1, 2, 3), keepdim=True)  # each crop normalised as a whole map is
        if rng.random() < 0.5:
            x = x.flip(-1)
        model.train()
        loss, parts = ae_loss(model(x), x, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % 100 == 0 or step == cfg.steps - 1:
            history.append({"step": step, "loss": float(loss.detach()), **parts})
            save_checkpoint(ckpt, model, opt, step + 1, history, rng, asdict(cfg))
            if progress:
                it.set_postfix(loss=f"{float(loss.detach()):.4f}")
        if cfg.minutes and (perf_ns() - t1) * 1e-9 > 60 * cfg.minutes:
            break
    model.eval()
    val = evaluate(model, val_x)
    weights = out_dir / "wavelet_ae.pt"
    torch.save(model.state_dict(), weights)
    summary = {
        "steps": done,
        "train_s": (perf_ns() - t1) * 1e-9,
        "data_s": t_data,
        "history": history,
        "val": val,
        "params": sum(p.numel() for p in model.parameters()),
    }
    write_manifest(
        weights,
        asdict(cfg),
        f"{cfg.maps} procedural room depth maps (seed {cfg.seed + 1}, {cfg.hw[0]}x{cfg.hw[1]}), "
        f"{cfg.val_maps} more held out; no test scene (bunny, 7-Scenes) is trained on",
        summary,
        {"procedural_val": val},
    )
    return summary


@torch.no_grad()
def evaluate(model: WaveletAE, x: torch.Tensor) -> dict:
    """Reconstruction of normalised depth through the latent mean: mean absolute error and
    PSNR (peak 1), and the same for the high bands alone."""
    errs, psnr, high = [], [], []
    for i in range(0, len(x), 8):
        b = x[i : i + 8]
        rec, bands, _, _ = model(b, sample=False)
        e = (rec - b).abs()
        errs.append(e.mean((1, 2, 3)))
        psnr.append(-10 * torch.log10(((rec - b) ** 2).mean((1, 2, 3)).clamp_min(1e-12)))
        high.append((bands[:, 1:] - haar2d(b)[:, 1:]).abs().mean((1, 2, 3)))
    return {
        "maps": len(x),
        "abs_err_mean": float(torch.cat(errs).mean()),
        "psnr_db_mean": float(torch.cat(psnr).mean()),
        "high_band_abs_err_mean": float(torch.cat(high).mean()),
    }


def load_frozen(weights: str | Path = DEFAULT_WEIGHTS) -> WaveletAE:
    """The shipped prior, checked against its manifest, frozen (no gradients, eval mode)."""
    from offline_geometry.common.manifest import read_manifest

    man = read_manifest(weights)
    c = man["config"]
    model = WaveletAE(c["width"], c["latent"], c["scales"])
    model.load_state_dict(torch.load(weights, map_location="cpu"))
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def load_config(path: str | None) -> WaveletAEConfig:
    from offline_geometry.common.config import read_overrides

    over = read_overrides(path, set(asdict(WaveletAEConfig()))) if path else {}
    return WaveletAEConfig(**over)


def main(argv: list[str] | None = None) -> int:
    """python -m offline_geometry.reconstruction.autoencoder --out DIR [--config C.toml]
    [--steps S] [--minutes M] [--no-resume]; copy DIR/wavelet_ae.{pt,json} to
    offline_geometry/models/ to ship them."""
    from offline_geometry.common.training import training_main

    def _train(cfg, out, resume=True):
        s = train(cfg, out, resume=resume)
        return {k: s[k] for k in ("steps", "train_s", "data_s", "val", "params")}

    return training_main(
        argv, "python -m offline_geometry.reconstruction.autoencoder", load_config, _train
    )


if __name__ == "__main__":
    import sys

    sys.exit(main())
