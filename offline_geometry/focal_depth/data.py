"""Focal stacks to train and test FocDepthFormer with.

- Real colour and depth: `../shared/data/rgbd_7scenes`, frames 0–149 for training and
  150–199 held out, resized to 192×144 (the lens is scaled with them).
  Kinect holes (depth 0) and NaN are filled for the synthesis only and are excluded from
  the loss and the metrics; a frame with under 20 % valid depth is refused with its name.
- Procedural textured scenes (planes and spheres, `synth.procedural_scene`), training only.

Every stack gets sensor noise (Gaussian, `noise_std` of full scale, then 8-bit
quantisation), because a real focal sweep is noisy and a noiseless one flatters the
classical focus measure. Training stacks draw their focus distances stratified in inverse
depth; the held-out ones use evenly spaced distances and a fixed seed.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from offline_geometry.focal_depth.synth import (
    ThinLens,
    fill_depth_holes,
    focus_distances,
    procedural_scene,
    synth_stack,
)

DEFAULT_ROOT = Path(__file__).resolve().parents[3] / "shared" / "data" / "rgbd_7scenes"
TRAIN_FRAMES = range(0, 150)
HELD_OUT_FRAMES = range(150, 200)
FRAME_HW = (144, 192)  # 640×480 × 0.3
MIN_VALID = 0.2


@dataclass
class StackSpec:
    n_slices: int = 10
    near_m: float = 0.7
    far_m: float = 3.5
    noise_std: float = 0.005  # ≈ 1.3 DN of 255: a well-lit sensor
    breathing: float = 0.0
    misalign_px: float = 0.0
    n_layers: int = 16
    f_number: float = 1.4
    focal_length_m: float = 0.05

    def lens(self) -> ThinLens:
        base = ThinLens(self.focal_length_m, self.f_number, self.focal_length_m / 585.0)
        return base.scaled(FRAME_HW[1] / 640.0)


@dataclass
class Stack:
    images: np.ndarray  # N×H×W×3 uint8, near to far
    focus: np.ndarray  # N metres
    depth: np.ndarray  # H×W metres (0 where invalid)
    valid: np.ndarray  # H×W bool
    source: str


def load_frame(root: Path, i: int) -> tuple[np.ndarray, np.ndarray]:
    """7-Scenes frame i at FRAME_HW: RGB uint8 and depth in metres (0 = invalid)."""
    import cv2

    from offline_geometry.common.io import read_rgbd

    f = read_rgbd(root / f"frame-{i:06d}")
    h, w = FRAME_HW
    rgb = cv2.resize(f.color, (w, h), interpolation=cv2.INTER_AREA)
    d = f.depth_m.astype(np.float32)
    d[~np.isfinite(d)] = 0.0
    d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)
    return rgb, d


def make_stack(
    rgb: np.ndarray,
    depth: np.ndarray,
    spec: StackSpec,
    rng: np.random.Generator,
    jitter: bool,
    source: str = "",
) -> Stack:
    depth = np.where(np.isfinite(depth), depth, 0.0)
    valid = depth > 0
    if valid.mean() < MIN_VALID:
        raise ValueError(f"{source}: only {valid.mean():.0%} of the depth is valid")
    dense = np.clip(fill_depth_holes(depth), 0.3, 20.0)
    focus = focus_distances(spec.n_slices, spec.near_m, spec.far_m, rng if jitter else None)
    st = synth_stack(
        rgb, dense, focus, spec.lens(), spec.n_layers, spec.breathing, spec.misalign_px, rng
    )
    if spec.noise_std > 0:
        st = st + rng.normal(0.0, spec.noise_std, st.shape).astype(np.float32)
    img8 = np.clip(np.round(st * 255.0), 0, 255).astype(np.uint8)
    return Stack(img8, focus.astype(np.float32), depth.astype(np.float32), valid, source)


def held_out_stacks(
    spec: StackSpec, root: Path = DEFAULT_ROOT, frames=HELD_OUT_FRAMES, seed: int = 150
) -> list[Stack]:
    rng = np.random.default_rng(seed)
    out = []
    for i in frames:
        rgb, d = load_frame(root, i)
        out.append(make_stack(rgb, d, spec, rng, jitter=False, source=f"7scenes frame {i}"))
    return out


def _cache_key(spec: StackSpec, variants: int, n_proc: int, seed: int) -> str:
    blob = json.dumps([asdict(spec), variants, n_proc, seed, "v1"], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def training_bank(
    spec: StackSpec,
    variants: int,
    n_procedural: int,
    seed: int,
    cache_dir: str | Path | None,
    root: Path = DEFAULT_ROOT,
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """All training stacks, as arrays: images S×N×H×W×3 uint8, focus S×N, depth S×H×W,
    valid S×H×W. Cached on disk (keyed by the spec) so ablation runs share it."""
    from tqdm import tqdm

    path = None
    if cache_dir:
        path = Path(cache_dir) / f"bank_{_cache_key(spec, variants, n_procedural, seed)}.npz"
        if path.exists():
            with np.load(path) as z:
                return {k: z[k] for k in z.files}
    rng = np.random.default_rng(seed)
    stacks: list[Stack] = []
    frames = list(TRAIN_FRAMES)
    for i in tqdm(frames, desc="7-Scenes stacks", disable=not progress):
        rgb, d = load_frame(root, i)
        for _ in range(variants):
            stacks.append(make_stack(rgb, d, spec, rng, jitter=True, source=f"frame {i}"))
    for j in tqdm(range(n_procedural), desc="procedural stacks", disable=not progress):
        img, d = procedural_scene(rng, FRAME_HW)
        stacks.append(make_stack(img, d, spec, rng, jitter=True, source=f"procedural {j}"))
    bank = {
        "images": np.stack([s.images for s in stacks]),
        "focus": np.stack([s.focus for s in stacks]),
        "depth": np.stack([s.depth for s in stacks]),
        "valid": np.stack([s.valid for s in stacks]),
    }
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **bank)
        tmp.replace(path)
    return bank
