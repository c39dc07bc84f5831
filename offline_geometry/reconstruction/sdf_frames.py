"""The triplane SDF (NeuS) fitted to posed RGB-D frames: the loss chosen by name, the
starting sphere, and the fit at a reduced resolution. The pipeline and the CLI's
`reconstruct --method sdf|wavelet-sdf` on frames use it."""

from __future__ import annotations

import numpy as np

from offline_geometry.common.io import RgbdFrame, scale_intrinsics
from offline_geometry.reconstruction.tsdf import ReconstructionError

SDF_LOSSES = ("depth", "photometric")


def sdf_loss_overrides(loss: str, empty_background: bool = False) -> dict:
    """TriplaneSDFConfig fields of a named SDF loss: "depth" (the views' depth in the loss,
    DEPTH_SUPERVISED) or "photometric" (the thesis's photometric + Eikonal only). With
    `empty_background` (rendered views, where depth 0 is empty space, not a sensor's
    hole) the depth loss also asks for zero opacity on those rays."""
    from offline_geometry.reconstruction.triplane_sdf import DEPTH_SUPERVISED

    if loss not in SDF_LOSSES:
        raise ValueError(f"sdf loss must be depth or photometric, not {loss!r}")
    if loss == "photometric":
        return {}
    return {**DEPTH_SUPERVISED, **({"lam_mask": 0.5} if empty_background else {})}


def add_sdf_loss_argument(parser) -> None:
    """`--sdf-loss depth|photometric` on an argparse parser (the CLIs and bench-recon)."""
    parser.add_argument(
        "--sdf-loss",
        choices=SDF_LOSSES,
        default="depth",
        help="depth: the frames' depth in the triplane SDF's loss; photometric: the thesis's",
    )


def start_sphere(poses, box) -> dict:
    """The sphere an SDF of posed frames starts from (TriplaneSDFConfig fields, normalised
    units). Cameras all around the box, each beyond its inscribed sphere (an object seen
    from around it): radius 0.5 at the centre, outside in. Otherwise a room seen from
    within: inside out, centred on the cameras' mean and 0.3 wider than the farthest of
    them, so every camera starts in free space (f > 0). The box is fitted to what the depth
    saw, so a room's cameras sit near its edge or beyond, not at its centre: with the
    sphere at the box's centre, 7-Scenes' cameras started inside the solid and the fit
    kept a false wall in front of them."""
    cams = np.array([(np.asarray(T)[:3, 3] - box.centre) / box.half for T in poses])
    dist = np.linalg.norm(cams, axis=1)
    if dist.min() > 1.0 and np.linalg.norm(cams.mean(0)) < 0.5 * dist.mean():
        return {"inside_out": False, "r0": 0.5, "init_centre": (0.0, 0.0, 0.0)}
    c0 = cams.mean(0)
    r0 = max(float(np.linalg.norm(cams - c0, axis=1).max()) + 0.3, 0.9)
    return {"inside_out": True, "r0": r0, "init_centre": tuple(float(v) for v in c0)}


def sdf_mesh(
    frames: list[RgbdFrame],
    poses: list[np.ndarray],
    lo: np.ndarray,
    hi: np.ndarray,
    use_wavelet: bool,
    iters: int,
    scale: int = 4,
    progress: bool = True,
    overrides: dict | None = None,
    device: str = "cpu",
):
    """The triplane SDF (NeuS) fitted to posed RGB-D frames, colour and depth at 1/scale
    resolution (K scaled), from `start_sphere` (a room: inside out, the cameras in free
    space); `overrides` are TriplaneSDFConfig fields (e.g. DEPTH_SUPERVISED).
    Returns (mesh, fit info)."""
    import cv2

    from offline_geometry.reconstruction.triplane_sdf import (
        SceneBox,
        TriplaneSDFConfig,
        reconstruct_views,
    )
    from offline_geometry.reconstruction.views import Views

    H, W = frames[0].depth_m.shape
    hw = (H // scale, W // scale)
    if use_wavelet and (hw[0] % 8 or hw[1] % 8):
        raise ReconstructionError(
            f"the wavelet prior needs the fitted frames' size to divide by 8: {W}×{H} at"
            f" 1/{scale} is {hw[1]}×{hw[0]} (choose another scale)"
        )
    Ks = [scale_intrinsics(f.K, 1.0 / scale) for f in frames]
    V = Views(
        [cv2.resize(f.color, hw[::-1], interpolation=cv2.INTER_AREA) / 255.0 for f in frames],
        [cv2.resize(f.depth_m, hw[::-1], interpolation=cv2.INTER_NEAREST) for f in frames],
        Ks,
        list(poses),
        hw,
    )
    box = SceneBox(0.5 * (lo + hi), float(np.max(hi - lo)) / 2 * 1.05)
    start = start_sphere(poses, box)
    cfg = TriplaneSDFConfig(
        iters=iters,
        use_wavelet=use_wavelet,
        background=0.5 if start["inside_out"] else 0.0,
        **start,
        **(overrides or {}),
    )
    mesh, info = reconstruct_views(V, box, cfg, progress=progress, device=device)
    info["resolution"] = f"{hw[1]}x{hw[0]}"
    return mesh, info
