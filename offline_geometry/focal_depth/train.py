"""Train FocDepthFormer on synthetic focal stacks (CPU by default).

    python -m offline_geometry.focal_depth.train --out runs/focal_v1 [--config C.toml]
        [--minutes M] [--steps S] [--no-resume]

Seeded; tqdm; a checkpoint (model, optimiser, RNG states, step) every `ckpt_every` steps,
resumed unless --no-resume; the resolved config saved beside it; `final.pt` and its
manifest (`final.json`: sha256, config, data, training summary) at the end.

Loss (thesis eq. at the thesis): MSE(D̂, D) + α · L_log with α = 0.2, where the thesis
prints L_log = log(var(ΔD̂) / var(ΔD)) (Δ the Laplacian, var over the image). As printed
it is *unbounded below*: the network lowers it without limit by smoothing its output
(var(ΔD̂) → 0), the opposite of the sharpness it is meant to reward. We use its magnitude,
|log(var(ΔD̂) / var(ΔD))| (`sharpness = "abs"`, zero when the predicted and true
Laplacian variances agree); `"signed"` is the printed form, `"none"` the MSE-only ablation.
Both terms are computed over valid ground-truth pixels (the Laplacian over pixels whose 3×3
neighbourhood is valid).
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from offline_geometry.common.timing import perf_ns
from offline_geometry.common.training import pick_device, resume_checkpoint, save_checkpoint
from offline_geometry.focal_depth.config import FocalTrainConfig, float_state
from offline_geometry.focal_depth.data import training_bank
from offline_geometry.focal_depth.model import FocDepthFormer

LAPLACE = torch.tensor([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]]).view(1, 1, 3, 3)


def _masked_var(x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    n = m.sum((1, 2, 3)).clamp_min(1.0)
    mu = (x * m).sum((1, 2, 3)) / n
    return (((x - mu.view(-1, 1, 1, 1)) ** 2) * m).sum((1, 2, 3)) / n


def focal_loss(
    pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, alpha: float, sharpness: str
) -> tuple[torch.Tensor, dict]:
    """pred, gt: B×1×H×W metres; valid: B×1×H×W {0, 1}."""
    v = valid.float()
    mse = (((pred - gt) ** 2) * v).sum() / v.sum().clamp_min(1.0)
    if sharpness == "none" or alpha == 0:
        return mse, {"mse": float(mse.detach())}
    k = LAPLACE.to(pred)
    v3 = -F.max_pool2d(-v, 3, stride=1, padding=1)  # pixels whose 3×3 neighbourhood is valid
    lp = F.conv2d(pred, k, padding=1)
    lg = F.conv2d(gt * v, k, padding=1)
    ratio = torch.log(_masked_var(lp, v3) + 1e-8) - torch.log(_masked_var(lg, v3) + 1e-8)
    reg = ratio.abs().mean() if sharpness == "abs" else ratio.mean()
    return mse + alpha * reg, {"mse": float(mse.detach()), "log_var": float(reg.detach())}


def sample_batch(bank: dict, idx: np.ndarray, crop: tuple[int, int], rng, device):
    imgs, foc, dep, val = [], [], [], []
    h, w = bank["images"].shape[2:4]
    ch, cw = crop
    for i in idx:
        y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        st = bank["images"][i, :, y0 : y0 + ch, x0 : x0 + cw]
        d = bank["depth"][i, y0 : y0 + ch, x0 : x0 + cw]
        m = bank["valid"][i, y0 : y0 + ch, x0 : x0 + cw]
        if rng.uniform() < 0.5:
            st, d, m = st[:, :, ::-1], d[:, ::-1], m[:, ::-1]
        imgs.append(st)
        foc.append(bank["focus"][i])
        dep.append(d)
        val.append(m)
    x = torch.from_numpy(np.ascontiguousarray(np.stack(imgs))).to(device)
    x = x.permute(0, 1, 4, 2, 3).float().div_(255.0)
    f = torch.from_numpy(np.stack(foc)).float().to(device)
    d = torch.from_numpy(np.ascontiguousarray(np.stack(dep)))[:, None].float().to(device)
    m = torch.from_numpy(np.ascontiguousarray(np.stack(val)))[:, None].to(device)
    return x, f, d, m


def train(cfg: FocalTrainConfig, out: Path, resume: bool = True, progress: bool = True) -> dict:
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    dev = pick_device(cfg.device)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    bank = training_bank(
        cfg.stack_spec(), cfg.variants_per_frame, cfg.n_procedural, cfg.seed,
        cfg.cache_dir, Path(cfg.data_root), progress,
    )  # fmt: skip
    model = FocDepthFormer(cfg.model_config()).to(dev)
    if cfg.init_weights:
        model.load_state_dict(float_state(torch.load(cfg.init_weights, map_location=dev)))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ck = out / "ckpt_last.pt"
    step, history = resume_checkpoint(ck, model, opt, rng, dev) if resume else (0, [])
    t0 = perf_ns()
    bar = tqdm(total=cfg.steps, initial=step, desc="train", disable=not progress)
    model.train()
    n = len(bank["images"])
    warm = min(100, cfg.steps // 10)
    while step < cfg.steps:
        if cfg.minutes and (perf_ns() - t0) * 1e-9 > cfg.minutes * 60:
            break
        x, f, d, m = sample_batch(bank, rng.integers(0, n, cfg.batch), cfg.crop, rng, dev)
        done = step / cfg.steps  # cosine over steps, or over the time budget when it binds
        if cfg.minutes:
            done = max(done, (perf_ns() - t0) * 1e-9 / (cfg.minutes * 60))
        scale = (step + 1) / warm if step < warm else 0.5 * (1 + math.cos(math.pi * min(done, 1.0)))
        for g in opt.param_groups:
            g["lr"] = cfg.lr * scale
        loss, parts = focal_loss(model(x, f), d, m, cfg.alpha, cfg.sharpness)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        step += 1
        history.append(float(loss))
        bar.update(1)
        bar.set_postfix(loss=f"{np.mean(history[-20:]):.4f}", mse=f"{parts['mse']:.4f}")
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            save_checkpoint(ck, model, opt, step, history, rng, asdict(cfg))
    save_checkpoint(ck, model, opt, step, history, rng, asdict(cfg))
    bar.close()
    torch.save(model.state_dict(), out / "final.pt")
    summary = {
        "steps": step,
        "stacks": n,
        "loss_first_50": float(np.mean(history[:50])),
        "loss_last_50": float(np.mean(history[-50:])),
        "train_s": (perf_ns() - t0) * 1e-9,
        "device": str(dev),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    from offline_geometry.common.manifest import write_manifest

    write_manifest(
        out / "final.pt",
        asdict(cfg),
        "rgbd_7scenes frames 0-149 (synthetic focal stacks, train) + procedural scenes; "
        "frames 150-199 held out, never trained on",
        summary,
    )
    return summary


def ship_weights(run_dir: str | Path, out: str | Path, metrics: dict | None = None) -> Path:
    """A run's final weights stored as FP16 (half the size; inference casts back to FP32)
    at `out`, with its manifest (the run's config, data, training summary, metrics)."""
    from offline_geometry.common.manifest import read_manifest, write_manifest

    run = Path(run_dir)
    man = read_manifest(run / "final.pt")
    sd = torch.load(run / "final.pt", map_location="cpu")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({k: v.half() if v.is_floating_point() else v for k, v in sd.items()}, out)
    training = {**man["training"], "run": str(run), "stored": "float16"}
    return write_manifest(out, man["config"], man["data"], training, metrics or man["metrics"])


def load_config(path: str | None) -> FocalTrainConfig:
    from offline_geometry.common.config import read_overrides

    if not path:
        return FocalTrainConfig()
    return FocalTrainConfig(**read_overrides(path, set(asdict(FocalTrainConfig()))))


def main(argv: list[str] | None = None) -> int:
    from offline_geometry.common.training import training_main

    return training_main(argv, "python -m offline_geometry.focal_depth.train", load_config, train)


if __name__ == "__main__":
    sys.exit(main())
