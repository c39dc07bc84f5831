"""Depth from a focal stack with either method, on stacks of any size and length.

`predict_former` resizes the stack to a multiple of 16 near `work_px` on its long side
(the model was trained on 192×144 stacks, so defocus in pixels is comparable at that
scale), runs FocDepthFormer with the slices ordered near to far, and resizes the depth back.
`predict_classical` runs the focus measure at the same working size. Both validate the
stack and its focus distances first (`classical.check_stack`).

Stacks read from disk (`read_stack`) are image files sorted by name; focus distances are
one value per line. `align_stack` registers every slice onto the middle one (ECC,
homography), for hand-held captures such as the phone stack.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from offline_geometry.focal_depth.classical import check_stack, depth_from_focus

IMAGE_EXT = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
# Spearman (textured pixels) between FocDepthFormer and the classical method below which
# `stack_depth` warns, on stacks of at least AGREE_SLICES slices (with fewer the classical
# method is the weaker one: bench-focal's any-length table). A judgment threshold: the
# real stacks read 0.93 (Lytro, no warning) and 0.48 (phone, warned) in bench-focal
# (docs/focal_depth.md).
AGREE_MIN = 0.8
AGREE_SLICES = 8


def read_focus_distances(path: str | Path) -> np.ndarray:
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{p}: no focus-distance file")
    vals = []
    for ln, line in enumerate(p.read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        try:
            vals.append(float(s))
        except ValueError:
            raise ValueError(f"{p}:{ln}: not a number: {s!r}") from None
    return np.array(vals, dtype=np.float64)


def read_stack(folder: str | Path) -> tuple[np.ndarray, list[str]]:
    """N×H×W×3 float32 in [0, 1] (RGB) from the image files of `folder`, sorted by name."""
    import cv2

    d = Path(folder)
    if not d.is_dir():
        raise ValueError(f"{d}: not a folder of slices")
    files = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_EXT)
    if not files:
        raise ValueError(f"{d}: no image files ({', '.join(IMAGE_EXT)})")
    imgs = []
    for f in files:
        im = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if im is None:
            raise ValueError(f"{f}: unreadable image")
        if imgs and im.shape != imgs[0].shape:
            raise ValueError(
                f"{f.name}: size {im.shape[1]}×{im.shape[0]} differs from "
                f"{files[0].name}'s {imgs[0].shape[1]}×{imgs[0].shape[0]}"
            )
        imgs.append(im)
    st = np.stack(imgs)[..., ::-1].astype(np.float32) / 255.0
    return np.ascontiguousarray(st), [f.name for f in files]


def align_stack(stack: np.ndarray, ref: int | None = None, iters: int = 60) -> np.ndarray:
    """Warp every slice onto slice `ref` (default: the middle) with an ECC homography
    estimated on a half-size grey image; a slice whose ECC does not converge is left as is."""
    import cv2

    n = len(stack)
    ref = n // 2 if ref is None else ref
    h, w = stack.shape[1:3]
    small = lambda im: cv2.resize(  # noqa: E731
        cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), (w // 2, h // 2), interpolation=cv2.INTER_AREA
    )
    target = small(stack[ref])
    out = stack.copy()
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iters, 1e-5)
    s = np.diag([2.0, 2.0, 1.0])
    for i in range(n):
        if i == ref:
            continue
        warp = np.eye(3, dtype=np.float32)
        try:
            _, warp = cv2.findTransformECC(
                target, small(stack[i]), warp, cv2.MOTION_HOMOGRAPHY, crit, None, 5
            )
        except cv2.error:
            continue
        full = (s @ warp @ np.linalg.inv(s)).astype(np.float32)
        out[i] = cv2.warpPerspective(
            stack[i], full, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REFLECT,
        )  # fmt: skip
    return out


def working_size(h: int, w: int, work_px: int) -> tuple[int, int]:
    """The working size: scaled down (never up) to `work_px` on the long side, rounded to
    multiples of 16 (the patch)."""
    s = min(1.0, work_px / max(h, w))
    return max(16, int(round(h * s / 16)) * 16), max(16, int(round(w * s / 16)) * 16)


def _resize_stack(stack: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    import cv2

    return np.stack([cv2.resize(s, (hw[1], hw[0]), interpolation=cv2.INTER_AREA) for s in stack])


def _near_to_far(stack: np.ndarray, focus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if focus[0] > focus[-1]:
        return stack[::-1].copy(), focus[::-1].copy()
    return stack, focus


def predict_former(model, stack, focus, work_px: int = 192, threads: int = 0) -> np.ndarray:
    import cv2
    import torch

    stack, focus = check_stack(stack, focus)
    if stack.ndim != 4:
        raise ValueError("FocDepthFormer needs colour slices (N×H×W×3)")
    stack, focus = _near_to_far(np.asarray(stack, np.float32), focus)
    h, w = stack.shape[1:3]
    hw = working_size(h, w, work_px)
    small = _resize_stack(stack, hw) if (h, w) != hw else stack
    if threads:
        torch.set_num_threads(threads)
    dev = next(model.parameters()).device  # the model's device (--device)
    x = torch.from_numpy(np.ascontiguousarray(small)).permute(0, 3, 1, 2)[None].to(dev)
    f = torch.from_numpy(focus.astype(np.float32))[None].to(dev)
    with torch.no_grad():
        d = model(x, f)[0, 0].cpu().numpy()
    if (h, w) != hw:
        d = cv2.resize(d, (w, h), interpolation=cv2.INTER_LINEAR)
    return d.astype(np.float32)


def predict_classical(stack, focus, work_px: int = 192, window: int = 15):
    import cv2

    stack, focus = check_stack(stack, focus)
    h, w = stack.shape[1:3]
    hw = working_size(h, w, work_px)
    small = _resize_stack(np.asarray(stack, np.float32), hw) if (h, w) != hw else stack
    r = depth_from_focus(small, focus, window=window)
    d = r.depth.astype(np.float32)
    aif = r.aif
    if (h, w) != hw:
        d = cv2.resize(d, (w, h), interpolation=cv2.INTER_LINEAR)
        aif = cv2.resize(aif, (w, h), interpolation=cv2.INTER_LINEAR)
        conf = cv2.resize(r.confidence, (w, h), interpolation=cv2.INTER_LINEAR)
    else:
        conf = r.confidence
    return d, aif, conf


def textured(aif: np.ndarray, top: float = 0.3) -> np.ndarray:
    """The `top` share of pixels with the most gradient energy in the all-in-focus
    composite (Sobel magnitude, Gaussian σ 3): where depth from focus has something to
    measure."""
    import cv2

    g = np.asarray(aif, np.float32)
    if g.ndim == 3:
        g = cv2.cvtColor((np.clip(g, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    g = np.asarray(g, np.float32)
    energy = cv2.GaussianBlur(
        np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)), (0, 0), 3
    )
    return energy >= np.percentile(energy, 100 * (1 - top))


def agreement(depth: np.ndarray, classical: np.ndarray, aif: np.ndarray) -> float | None:
    """Spearman rank correlation between a depth map and the classical method's on the
    textured pixels of the composite (`textured`): the check that needs no ground truth,
    as bench-focal reports it for the real stacks. None when it is undefined (fewer than 3
    such pixels, or a constant depth map)."""
    import warnings

    from offline_geometry.common.metrics import spearman

    tex = textured(aif) & np.isfinite(depth) & np.isfinite(classical)
    if tex.sum() < 3:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scipy warns on a constant input, then gives NaN
        rho = spearman(depth[tex], classical[tex])
    return rho if np.isfinite(rho) else None


def write_depth(path: str | Path, depth_m: np.ndarray) -> dict:
    """D.png (16-bit millimetres, 0 = invalid) and D.npy (float32 metres) beside it."""
    import cv2

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    d = np.asarray(depth_m, np.float32)
    mm = np.where(np.isfinite(d) & (d > 0), np.clip(np.round(d * 1000.0), 0, 65535), 0)
    if not cv2.imwrite(str(p), mm.astype(np.uint16)):
        raise OSError(f"{p}: could not write the depth PNG")
    npy = p.with_suffix(".npy")
    np.save(npy, d)
    return {"png": str(p), "npy": str(npy)}


def stack_depth(
    stack_dir: str | Path,
    focus_file: str | Path,
    method: str = "former",
    model=None,
    work_px: int = 256,
    align: bool = False,
    device: str = "cpu",
) -> dict:
    """Depth from the focal stack in `stack_dir` (image files in focus order) with the focus
    distances of `focus_file`: the one reader and predictor behind the `focal-depth` CLI
    and the pipeline's focal-stack frames. `model` is a loaded FocDepthFormer (the shipped
    one is loaded when None). Returns depth (H×W metres at the slices' size), the stack,
    its focus distances, `aif` (the classical method's all-in-focus composite: it runs
    with either method, as the former's check), predict_ms (the chosen method's), and
    for the former its `agreement` with the classical method and a `warning` when they
    disagree (`disagreement_warning`). ValueError names a bad input."""
    from offline_geometry.common.timing import perf_ns

    stack, _ = read_stack(stack_dir)
    focus = read_focus_distances(focus_file)
    if len(focus) != len(stack):
        raise ValueError(
            f"{stack_dir}: {len(stack)} slices but {len(focus)} focus distances in {focus_file}"
        )
    if align:
        stack = align_stack(stack)
    if method not in ("former", "classical"):
        raise ValueError(f"method must be former or classical, not {method!r}")
    composite = None
    if method == "former" and model is None:
        from offline_geometry.common.training import pick_device
        from offline_geometry.focal_depth.config import load_model
        from offline_geometry.focal_depth.model import SHIPPED

        model = load_model(SHIPPED).to(pick_device(device))
    t0 = perf_ns()
    if method == "classical":
        depth, composite, _ = predict_classical(stack, focus, work_px)
    else:
        depth = predict_former(model, stack, focus, work_px=work_px)
    t1 = perf_ns()
    rho = None
    if method == "former":  # the classical method as a check (~15 ms at 256 px)
        classical, composite, _ = predict_classical(stack, focus, work_px)
        rho = agreement(depth, classical, composite)
    warn = disagreement_warning(rho, len(focus))
    return {
        "depth": depth,
        "stack": stack,
        "focus": focus,
        "aif": composite,
        "predict_ms": (t1 - t0) * 1e-6,
        "agreement": rho,
        "warning": warn,
    }


def disagreement_warning(
    rho: float | None, slices: int, what: str = "this stack", fix: str = "--method classical"
) -> str | None:
    """The warning for a FocDepthFormer depth that ranks the textured pixels unlike the
    classical method (Spearman below AGREE_MIN) on a stack of AGREE_SLICES or more slices:
    the model is outside what it was trained on (docs/focal_depth.md: it leans on the
    7-Scenes room's appearance). None otherwise."""
    if rho is None or rho >= AGREE_MIN or slices < AGREE_SLICES:
        return None
    return (
        f"FocDepthFormer and the classical method disagree on {what}: Spearman "
        f"{rho:.2f} < {AGREE_MIN} on textured pixels, so the model is likely outside its "
        f"training data; try {fix}"
    )
