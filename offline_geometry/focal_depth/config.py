"""FocDepthFormer's training configuration (what a manifest records) and the loading of a
trained model from its weights and manifest: what inference needs, without the trainer."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from offline_geometry.focal_depth.data import DEFAULT_ROOT, StackSpec
from offline_geometry.focal_depth.model import FocalModelConfig, FocDepthFormer


@dataclass
class FocalTrainConfig:
    data_root: str = str(DEFAULT_ROOT)
    cache_dir: str = "runs/focal_cache"
    stack: dict = field(default_factory=dict)  # StackSpec overrides
    model: dict = field(default_factory=dict)  # FocalModelConfig overrides
    variants_per_frame: int = 3
    n_procedural: int = 300
    crop: tuple[int, int] = (128, 128)
    batch: int = 4
    lr: float = 3e-4
    weight_decay: float = 1e-4
    steps: int = 3000
    minutes: float = 0.0  # stop after this long (0: steps only)
    alpha: float = 0.2
    sharpness: str = "abs"  # abs | signed | none
    seed: int = 0
    ckpt_every: int = 100
    device: str = "auto"
    num_threads: int = 0
    init_weights: str = ""  # start from these weights (a .pt state dict; FP16 ones are cast)

    def __post_init__(self) -> None:
        if self.sharpness not in ("abs", "signed", "none"):
            raise ValueError(f"sharpness must be abs, signed or none, not {self.sharpness!r}")
        self.crop = tuple(int(v) for v in self.crop)

    def stack_spec(self) -> StackSpec:
        return StackSpec(**self.stack)

    def model_config(self) -> FocalModelConfig:
        return FocalModelConfig(**{"img_hw": self.crop, **self.model})


def float_state(sd: dict) -> dict:
    return {k: v.float() if v.is_floating_point() else v for k, v in sd.items()}


def load_model(weights: str | Path, map_location: str = "cpu") -> FocDepthFormer:
    """A trained model from its weights and the manifest beside them (sha256 checked);
    FP16-stored weights are cast back to FP32."""
    from offline_geometry.common.manifest import read_manifest

    man = read_manifest(weights)
    cfg = FocalTrainConfig(**man["config"])
    model = FocDepthFormer(cfg.model_config())
    sd = torch.load(weights, map_location=map_location)
    model.load_state_dict(float_state(sd))
    return model.eval()
