"""Train the surfel registration model on 7-Scenes frames 0–139 (CPU by default).

    python -m offline_geometry.registration.train --out runs/reg_v1 [--config C.toml]
        [--minutes M] [--no-resume]

Seeded; tqdm progress; a checkpoint (model, optimiser, RNG state, step) every
`ckpt_every` steps, resumed unless --no-resume; the resolved config saved beside it.
Pairs are drawn with overlap in [0.3, 0.7]; every sample gets a fresh random rotation of
the source up to `max_angle_deg` (180°) and a shift up to `max_shift_m`.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from offline_geometry.common.timing import perf_ns
from offline_geometry.common.training import pick_device, resume_checkpoint, save_checkpoint
from offline_geometry.registration import data as D
from offline_geometry.registration.config import RegTrainConfig, build_model
from offline_geometry.registration.model import (
    group_loss,
    huber_registration_loss,
    rotation_targets,
)


def _batch(samples: list[D.Sample], device) -> tuple[dict, dict, torch.Tensor, torch.Tensor]:
    """(source, target, correspondences, valid) tensors of a list of samples."""

    def t(x):
        return torch.tensor(np.stack(x), dtype=torch.float32, device=device)

    src = {
        "pos": t([s.src.pos for s in samples]),
        "normal": t([s.src.normal for s in samples]),
        "eps": t([s.src.eps for s in samples]),
    }
    tgt = {
        "pos": t([s.tgt.pos for s in samples]),
        "normal": t([s.tgt.normal for s in samples]),
        "eps": t([s.tgt.eps for s in samples]),
    }
    return src, tgt, t([s.corr for s in samples]), t([s.valid.astype(np.float32) for s in samples])


def augment(s: D.Sample, keep: float, jitter: float, rng: np.random.Generator) -> D.Sample:
    """A fresh view of a sample: each cloud keeps a random `keep` share of its surfels,
    drawn again (with repetition) up to its size, and its positions get N(0, jitter²).
    The 140 training frames are otherwise the same surfels every time they come up."""
    from offline_geometry.registration.surfels import Surfels

    def pick(n: int) -> np.ndarray:
        kept = rng.choice(n, max(1, int(round(keep * n))), replace=False)
        return np.concatenate([kept, rng.choice(kept, n - len(kept))])

    def shaken(x: Surfels, idx: np.ndarray) -> Surfels:
        x = x.subset(idx)
        return Surfels(x.pos + rng.normal(0, jitter, x.pos.shape), x.normal, x.color, x.eps)

    i, j = pick(len(s.src)), pick(len(s.tgt))
    return D.Sample(shaken(s.src, i), shaken(s.tgt, j), s.T, s.corr[i], s.valid[i])


def load_frames(cfg: RegTrainConfig, indices, progress: bool = True) -> list[D.Frame]:
    from tqdm import tqdm

    root, cache = Path(cfg.data_root), Path(cfg.cache_dir)
    it = tqdm(list(indices), desc="surfels", disable=not progress)
    return [D.frame_surfels(root, i, cfg.n_surfels, cache) for i in it]


def mesh_training_pairs(cfg: RegTrainConfig) -> list[tuple[D.Frame, D.Frame]]:
    """(source, target) scan pairs of one procedural object each, overlap in cfg.overlap."""
    from offline_geometry.registration.meshes import mesh_frames

    frames = mesh_frames(cfg.mesh_objects, cfg.mesh_views, cfg.n_surfels, cfg.mesh_seed)
    by_object: dict[int, list[D.Frame]] = {}
    for f in frames:
        by_object.setdefault(f.index // 1000, []).append(f)
    out = []
    for fs in by_object.values():
        ok = D.pairs_in_overlap(fs, *cfg.overlap, radius=cfg.mesh_corr_radius_m)
        out += [(fs[a], fs[b]) for a, b, _ in ok]
    if not out:
        raise RuntimeError("no procedural-mesh pair in the overlap range")
    return out


def train(cfg: RegTrainConfig, out: Path, resume: bool = True, progress: bool = True) -> dict:
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    dev = pick_device(cfg.device)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    indices = D.TRAIN_FRAMES[: cfg.train_frames] if cfg.train_frames else D.TRAIN_FRAMES
    frames = load_frames(cfg, indices, progress)
    pairs = D.pairs_in_overlap(frames, *cfg.overlap, radius=cfg.corr_radius_m)
    if not pairs:
        raise RuntimeError("no training pair in the overlap range")
    mesh_pairs = mesh_training_pairs(cfg) if cfg.mesh_objects and cfg.mesh_share > 0 else []
    model = build_model(cfg).to(dev)
    if cfg.init_weights:
        model.load_state_dict(torch.load(cfg.init_weights, map_location=dev))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=1e-4)
    ck = out / "ckpt_last.pt"
    step, history = resume_checkpoint(ck, model, opt, rng, dev) if resume else (0, [])
    t0 = perf_ns()
    bar = tqdm(total=cfg.steps, initial=step, desc="train", disable=not progress)
    model.train()
    hits: list[float] = []  # top-1 agreement of the group scores with the nearest element
    while step < cfg.steps:
        if cfg.minutes and (perf_ns() - t0) * 1e-9 > cfg.minutes * 60:
            break
        samples = []
        for _ in range(cfg.batch):
            if mesh_pairs and rng.random() < cfg.mesh_share:
                a, b = mesh_pairs[rng.integers(len(mesh_pairs))]
                radius = cfg.mesh_corr_radius_m
            else:
                p = pairs[rng.integers(len(pairs))]
                a, b, radius = frames[p[0]], frames[p[1]], cfg.corr_radius_m
            angle = math.radians(cfg.max_angle_deg)
            samples.append(D.make_sample(a, b, rng, angle, cfg.max_shift_m, radius))
        if cfg.augment_keep < 1.0 or cfg.augment_jitter_m > 0:
            samples = [augment(x, cfg.augment_keep, cfg.augment_jitter_m, rng) for x in samples]
        src, tgt, corr, valid = _batch(samples, dev)
        for g in opt.param_groups:  # cosine schedule
            g["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / max(cfg.steps, 1)))
        R_true = torch.tensor(np.stack([s.T[:3, :3] for s in samples]), dtype=torch.float32)
        target, g_near = rotation_targets(R_true.to(dev), cfg.group_sigma_deg)
        R, t, _, logits = model(src, tgt, g=g_near)
        huber = huber_registration_loss(R, t, src["pos"], corr, valid, cfg.delta_m)
        loss = huber / cfg.delta_m + cfg.group_weight * group_loss(logits, target)
        hits.append(float((logits.argmax(-1) == g_near).float().mean()))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        step += 1
        history.append(float(loss))
        bar.update(1)
        bar.set_postfix(loss=f"{np.mean(history[-20:]):.4f}", top1=f"{np.mean(hits[-50:]):.2f}")
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            save_checkpoint(ck, model, opt, step, history, rng, asdict(cfg))
    bar.close()
    torch.save(model.state_dict(), out / "final.pt")
    summary = {
        "steps": step,
        "pairs": len(pairs),
        "mesh_pairs": len(mesh_pairs),
        "loss_first_50": float(np.mean(history[:50])),
        "loss_last_50": float(np.mean(history[-50:])),
        "group_top1_last_200_train": float(np.mean(hits[-200:])) if hits else None,
        "train_s": (perf_ns() - t0) * 1e-9,
        "device": str(dev),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    write_manifest(out / "final.pt", cfg, summary)
    return summary


def write_manifest(weights: Path, cfg: RegTrainConfig, summary: dict, metrics=None) -> Path:
    """weights.json beside the weights (common/manifest.py): what `bench-registration
    --weights` and a shipped model need."""
    from offline_geometry.common import manifest

    data = "rgbd_7scenes frames 0-139 (train); 140-199 held out, never trained on"
    if cfg.mesh_objects and cfg.mesh_share > 0:
        data += (
            f"; plus {cfg.mesh_objects} procedural objects x {cfg.mesh_views} scans "
            f"(registration/meshes.py, seed {cfg.mesh_seed}), {cfg.mesh_share:.0%} of samples"
        )
    return manifest.write_manifest(weights, asdict(cfg), data, summary, metrics)


def load_config(path: str | None) -> RegTrainConfig:
    from offline_geometry.common.config import read_overrides

    cfg = RegTrainConfig()
    if path:
        for k, v in read_overrides(path, set(asdict(cfg))).items():
            setattr(cfg, k, v)
    return cfg


def main(argv: list[str] | None = None) -> int:
    from offline_geometry.common.training import training_main

    return training_main(argv, "python -m offline_geometry.registration.train", load_config, train)


if __name__ == "__main__":
    sys.exit(main())
