"""Classical depth from focus: the sum-modified-Laplacian focus measure (Nayar & Nakagawa
1994), its argmax over the stack with parabolic (three-point) refinement, and the
all-in-focus composite.

The refinement fits a parabola to the focus measure at the best slice and its two
neighbours, in slice-index space; the fractional index is mapped to a focus distance by
linear interpolation of the *inverse* focus distances (the stack is uniform in inverse
depth, so this is the natural interpolation). The peak's relative height gives a
confidence (the textureless pixels, where every slice is as sharp as the next, get ~0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class DfFResult:
    depth: np.ndarray  # H×W metres
    index: np.ndarray  # fractional slice index of the peak
    confidence: np.ndarray  # (peak − mean) / peak of the focus measure, in [0, 1]
    aif: np.ndarray  # H×W×3 all-in-focus composite (the sharpest slice per pixel)


def to_gray(stack: np.ndarray) -> np.ndarray:
    s = np.asarray(stack, dtype=np.float32)
    if s.ndim == 4:
        return s @ np.array([0.299, 0.587, 0.114], np.float32)
    return s


def modified_laplacian(gray: np.ndarray, step: int = 1, window: int = 9) -> np.ndarray:
    """Sum-modified-Laplacian: |2I − I(x−s) − I(x+s)| + |2I − I(y−s) − I(y+s)| summed over a
    `window`×`window` box."""
    import cv2

    g = np.asarray(gray, dtype=np.float32)
    p = np.pad(g, step, mode="reflect")
    c = p[step:-step, step:-step]
    ml = np.abs(2 * c - p[step:-step, : -2 * step] - p[step:-step, 2 * step :]) + np.abs(
        2 * c - p[: -2 * step, step:-step] - p[2 * step :, step:-step]
    )
    return cv2.boxFilter(ml, -1, (window, window), normalize=False, borderType=cv2.BORDER_REFLECT)


def check_stack(stack: np.ndarray, focus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate a stack (N×H×W[×3]) and its focus distances; raise ValueError with the
    reason (a stack of one, a count mismatch, non-finite or non-positive distances, or
    distances not sorted near to far)."""
    stack = np.asarray(stack)
    focus = np.asarray(focus, dtype=np.float64).ravel()
    if stack.ndim not in (3, 4):
        raise ValueError(f"a stack is N×H×W or N×H×W×3, got shape {stack.shape}")
    n = stack.shape[0]
    if n < 2:
        raise ValueError("a focal stack needs at least 2 slices (depth from focus compares them)")
    if focus.size != n:
        raise ValueError(f"{n} slices but {focus.size} focus distances")
    if not (np.isfinite(focus).all() and (focus > 0).all()):
        raise ValueError("focus distances must be finite and positive (metres)")
    if not (np.all(np.diff(focus) > 0) or np.all(np.diff(focus) < 0)):
        raise ValueError("focus distances must be strictly monotonic (slices in focus order)")
    return stack, focus


def depth_from_focus(
    stack: np.ndarray, focus: np.ndarray, window: int = 15, step: int = 1
) -> DfFResult:
    """Depth (metres) per pixel from an N×H×W×3 (or N×H×W) stack in focus order."""
    stack, focus = check_stack(stack, focus)
    gray = to_gray(stack)
    fm = np.stack([modified_laplacian(g, step, window) for g in gray])  # N×H×W
    n = fm.shape[0]
    k = np.argmax(fm, axis=0)
    km, kp = np.clip(k - 1, 0, n - 1), np.clip(k + 1, 0, n - 1)
    take = lambda idx: np.take_along_axis(fm, idx[None], 0)[0]  # noqa: E731
    f0, fm1, fp1 = take(k), take(km), take(kp)
    den = fm1 - 2 * f0 + fp1
    off = np.where(
        (k > 0) & (k < n - 1) & (den < 0), 0.5 * (fm1 - fp1) / np.where(den < 0, den, -1), 0.0
    )
    idx = np.clip(k + np.clip(off, -0.5, 0.5), 0, n - 1)
    inv = np.interp(idx, np.arange(n), 1.0 / focus)
    mean = fm.mean(0)
    conf = np.where(f0 > 1e-9, (f0 - mean) / np.maximum(f0, 1e-9), 0.0)
    aif_src = np.asarray(stack, dtype=np.float32)
    aif = np.take_along_axis(aif_src, k[None, ..., None] if aif_src.ndim == 4 else k[None], 0)[0]
    return DfFResult(1.0 / inv, idx, conf.astype(np.float32), aif)
