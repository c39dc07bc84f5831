"""Training and held-out pairs from the real 7-Scenes RGB-D frames (the registration split:
frames 0–139 train, 140–199 held out; never mixed).

Each frame becomes N surfels in its camera frame (cached as .npz beside nothing in the
repository: under the cache directory). A pair (i, j) of frames of one split is kept when
its overlap, the fraction of i's surfels with a j surfel within `overlap_radius` under
the true poses, lies in [0.3, 0.7]. A sample perturbs the source by a random rotation
(up to `max_angle`, about the source centroid) and a translation, and carries the true
transform and the ground-truth correspondences the Huber loss needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from offline_geometry.common.io import read_rgbd
from offline_geometry.common.se3 import axis_angle_to_rotmat, make_T, random_rotation, transform
from offline_geometry.registration.surfels import Surfels, downsample, surfels_from_rgbd

TRAIN_FRAMES = range(0, 140)
HELD_OUT_FRAMES = range(140, 200)


@dataclass
class Frame:
    index: int
    surfels: Surfels  # camera frame
    pose: np.ndarray  # camera-to-world


def frame_surfels(root: Path, i: int, n: int, cache: Path) -> Frame:
    cache.mkdir(parents=True, exist_ok=True)
    c = cache / f"frame-{i:06d}-n{n}.npz"
    prefix = root / f"frame-{i:06d}"
    if c.exists():
        z = np.load(c)
        return Frame(i, Surfels(z["pos"], z["normal"], z["color"], z["eps"]), z["pose"])
    f = read_rgbd(prefix)
    s = downsample(surfels_from_rgbd(f, n_segments=max(2 * n, 1500), seed=i), n, seed=i)
    np.savez(c, pos=s.pos, normal=s.normal, color=s.color, eps=s.eps, pose=f.pose)
    return Frame(i, s, f.pose)


def overlap(a: Frame, b: Frame, radius: float) -> float:
    wa = transform(a.pose, a.surfels.pos)
    wb = transform(b.pose, b.surfels.pos)
    d, _ = cKDTree(wb).query(wa, distance_upper_bound=radius)
    return float(np.isfinite(d).mean())


def pairs_in_overlap(
    frames: list[Frame], lo: float = 0.3, hi: float = 0.7, radius: float = 0.05
) -> list[tuple[int, int, float]]:
    out = []
    for a in range(len(frames)):
        for b in range(len(frames)):
            if a == b:
                continue
            ov = overlap(frames[a], frames[b], radius)
            if lo <= ov <= hi:
                out.append((a, b, ov))
    return out


@dataclass
class Sample:
    src: Surfels  # perturbed source, camera frame of i
    tgt: Surfels  # camera frame of j
    T: np.ndarray  # true p_tgt = T·p_src for the perturbed source
    corr: np.ndarray  # N×3 target positions matched to each source surfel
    valid: np.ndarray  # N bool


def make_sample(
    a: Frame,
    b: Frame,
    rng: np.random.Generator,
    max_angle: float = math.pi,
    max_shift: float = 0.5,
    corr_radius: float = 0.05,
    exact: bool = False,
) -> Sample:
    """`exact`: the perturbation turns by exactly `max_angle` (random axis) and shifts by
    exactly `max_shift` (random direction), the robustness table's levels; otherwise the
    angle is uniform up to `max_angle` and each shift component up to `max_shift`."""
    T_ab = np.linalg.inv(b.pose) @ a.pose  # camera a → camera b
    c = a.surfels.pos.mean(0)
    if exact:
        R = axis_angle_to_rotmat(rng.normal(size=3), max_angle)
        u = rng.normal(size=3)
        shift = max_shift * u / np.linalg.norm(u)
    else:
        R = random_rotation(rng, max_angle)
        shift = rng.uniform(-max_shift, max_shift, 3)
    P = make_T(R, c - R @ c + shift)  # perturbation
    src = a.surfels.transformed(P)
    T = T_ab @ np.linalg.inv(P)
    moved = transform(T, src.pos)
    d, j = cKDTree(b.surfels.pos).query(moved, distance_upper_bound=corr_radius)
    valid = np.isfinite(d)
    corr = np.zeros_like(moved)
    corr[valid] = b.surfels.pos[j[valid]]
    return Sample(src, b.surfels, T, corr, valid)
