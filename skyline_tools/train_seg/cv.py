"""Leave-one-video-out cross-validation of a training recipe on the real `finetune` split.

`python -m skyline_tools.train_seg cv --config C.toml [--select DIR ...] --json`

The 109 Horizon-UAV `finetune` images come from 4 videos. For each video the recipe is
trained with that video held out (`TrainConfig.real_holdout`) and scored on it with the
evaluator's metrics, so every real image is scored by a model that never saw it, and the
`test` split stays untouched for the one final measurement. The recipe should start from
weights that saw no real image (a synthetic-only run), otherwise the held-out video is not
held out. Rendered selection sets (`--select`, never trained on) are scored too, as the
dataset IoU (Σ∩ / Σ∪), so the real and the synthetic sides of a recipe are read together.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from skyline_tools.train_seg.config import TrainConfig
from skyline_tools.train_seg.data import list_pairs, load_pair, split_names, video_of


@torch.no_grad()
def dataset_iou(model, dirs: list[str], cfg: TrainConfig) -> dict[str, float]:
    """Σ∩ / Σ∪ of the model's masks (input_hw, bilinear back to the label size) per folder."""
    import cv2

    from skyline_tools.train_seg.train import to_tensor

    model.eval()
    out = {}
    h, w = cfg.input_hw
    for d in dirs:
        inter = union = 0
        for img, mask in list_pairs(d):
            gt = cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE) > 127
            x, _ = load_pair(img, mask, (h, w))
            z = model(to_tensor(x[None], cfg)).numpy()[0, 0]
            pred = cv2.resize(z, gt.shape[::-1], interpolation=cv2.INTER_LINEAR) > 0
            inter += int((pred & gt).sum())
            union += int((pred | gt).sum())
        out[d] = inter / max(union, 1)
    return out


def cross_validate(
    cfg: TrainConfig, select: list[str] | None = None, progress: bool = False
) -> dict:
    from skyline_tools.train_seg import train as T
    from skyline_tools.train_seg.model import SkySegNet

    if cfg.real_holdout:
        raise ValueError("cross-validation chooses the held-out video itself: no real_holdout")
    if not cfg.init_weights:
        warnings.warn("no init_weights: each fold trains from scratch (slow)", stacklevel=2)
    names = split_names(cfg.real_root, cfg.real_split)
    videos = sorted({video_of(n) for n in names})
    if len(videos) < 2:
        raise ValueError(f"split {cfg.real_split!r} has {len(videos)} video: nothing to hold out")
    cache: dict = {}
    orig = T.synth_arrays

    def synth_once(c):  # every fold trains on the same renders: load them once
        key = (c.synth_dir, tuple(c.extra_synth_dirs), c.input_hw)
        if key not in cache:
            cache[key] = orig(c)
        return cache[key]

    folds = {}
    T.synth_arrays = synth_once
    try:
        for v in videos:
            fc = replace(cfg, out_dir=str(Path(cfg.out_dir) / f"holdout_{v}"), real_holdout=[v])
            summ = T.train(fc, progress=progress)
            last = summ["history"][-1]
            row = {"holdout": last["real_holdout"], "synth_val_iou": last["synth_val_iou"]}
            if select:
                m = SkySegNet()
                m.load_state_dict(torch.load(Path(fc.out_dir) / "final.pt", map_location="cpu"))
                row["select_iou"] = dataset_iou(m, select, fc)
            folds[v] = row
    finally:
        T.synth_arrays = orig
    n = np.array([f["holdout"]["n"] for f in folds.values()], float)

    def pooled(key):
        return float(np.sum(n * [f["holdout"][key] for f in folds.values()]) / n.sum())

    agg = {
        "images": int(n.sum()),
        "pass_rate": pooled("pass_rate"),
        "angle_err_deg_mean": pooled("angle_err_deg_mean"),
        # the weak post-processing rule and the cloud error (evaluate.py)
        "pass_rate_weak": pooled("pass_rate_weak"),
        "angle_err_deg_mean_weak": pooled("angle_err_deg_mean_weak"),
        "cloud_error_mean": pooled("cloud_error_mean"),
        "iou_mean": pooled("iou_mean"),
        "synth_val_iou_mean": float(np.mean([f["synth_val_iou"] for f in folds.values()])),
    }
    if select:
        for d in select:
            agg[f"select_iou_mean[{d}]"] = float(
                np.mean([f["select_iou"][d] for f in folds.values()])
            )
    res = {"config": cfg.to_dict(), "videos": videos, "folds": folds, "aggregate": agg}
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "cv.json").write_text(json.dumps(res, indent=1))
    return res
