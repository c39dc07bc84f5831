"""The registration model's configuration and how a model is built from it: what the
trainer writes into a manifest and what inference reads back (so inference never imports
the trainer)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from offline_geometry.registration.model import SurfelRegNet

DEFAULT_ROOT = Path(__file__).resolve().parents[3] / "shared" / "data" / "rgbd_7scenes"


@dataclass
class RegTrainConfig:
    data_root: str = str(DEFAULT_ROOT)
    cache_dir: str = "runs/surfel_cache"
    n_surfels: int = 512
    channels: tuple[int, ...] = (32, 64, 128)
    hidden: int = 256
    k: int = 16
    radius_m: float = 0.3
    batch: int = 4
    lr: float = 1e-3
    steps: int = 2000
    minutes: float = 0.0  # stop after this long (0: steps only)
    delta_m: float = 0.1  # Huber δ: the thesis's 0.5 m is at outdoor scale; rooms are ~10× smaller
    group_weight: float = 1.0  # loss = Huber/δ + group_weight · cross-entropy of the group scores
    group_sigma_deg: float = 20.0  # width of the soft target over the 60 group elements
    group_norm: bool = False  # scores on centred unit descriptors (model.SurfelRegNet)
    augment_keep: float = 1.0  # each sample keeps this share of each cloud's surfels (redrawn)
    augment_jitter_m: float = 0.0  # Gaussian noise on the surfel positions
    max_angle_deg: float = 180.0
    max_shift_m: float = 0.5
    corr_radius_m: float = 0.05
    overlap: tuple[float, float] = (0.3, 0.7)
    seed: int = 0
    ckpt_every: int = 50
    # procedural-mesh pairs (registration/meshes.py): mesh_objects objects scanned from
    # mesh_views directions each; a sample comes from them with probability mesh_share
    mesh_objects: int = 0
    mesh_views: int = 8
    mesh_share: float = 0.0
    mesh_seed: int = 1
    mesh_corr_radius_m: float = 0.08  # their surfels are ~8 cm apart on a 2 m object
    init_weights: str = ""  # start from these weights (a .pt state dict)
    device: str = "auto"
    train_frames: int = 0  # the first N of frames 0-139 (0: all; a small N for a dry run)
    extra: dict = field(default_factory=dict)


def build_model(cfg: RegTrainConfig) -> SurfelRegNet:
    return SurfelRegNet(tuple(cfg.channels), cfg.k, cfg.radius_m, cfg.hidden, cfg.group_norm)
