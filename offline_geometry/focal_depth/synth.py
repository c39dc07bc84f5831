"""Physically based focal-stack synthesis from an all-in-focus image and its metric depth.

Thin lens (thesis eq. at the thesis): the circle of confusion of a point at depth z,
with the lens focused at d_f, is C = f² / (N (d_f − f)) · |1 − d_f / z| (metres on the
sensor), i.e. C / r pixels for a pixel pitch r; the thesis's confusion radius is
σ = C / (2r). The point-spread function here is the geometric-optics one, a uniform disc
of radius σ (anti-aliased at its rim), not a Gaussian.

Layered defocus: the scene is cut into depth layers (uniform in inverse depth). For each
focus setting the layers are blurred with their own disc and composited back to front with
the "over" operator on premultiplied colour, using the *blurred* alpha of each layer, so a
blurred foreground spreads over the background as a real lens does. Where the blurred
layers leave less than full coverage (the background hidden behind a foreground object has
no colour to blur in), the result is normalised by the accumulated alpha, so occlusion
edges get no dark halos.

Focus distances are uniform in inverse depth (`focus_distances`), stratified with jitter
when a generator is given. Optional focus breathing (magnification that changes with the
focus setting) and small per-slice misalignment (shifts) model a real lens and a hand-held
capture.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

# 7-Scenes' Kinect colour camera: fx = 585 px at 640 px width.
SEVEN_SCENES_FX_640 = 585.0
MIN_RADIUS_PX = 0.05  # below this the disc is a single pixel


@dataclass(frozen=True)
class ThinLens:
    """Lens and sensor. The defaults make the lens consistent with a camera of focal length
    `fx_px` pixels (pitch = f / fx) and give up to ~8 px of defocus at 7-Scenes' depths
    (0.8–3.5 m) on 192×144 frames: a fast 50 mm lens, as a DSLR focal sweep."""

    focal_length_m: float = 0.05
    f_number: float = 1.4
    pixel_pitch_m: float = 0.05 / (SEVEN_SCENES_FX_640 * 0.3)

    def __post_init__(self) -> None:
        if not (self.focal_length_m > 0 and self.f_number > 0 and self.pixel_pitch_m > 0):
            raise ValueError("focal length, f-number and pixel pitch must be positive")

    def coc_m(self, z: np.ndarray | float, d_f: float) -> np.ndarray:
        """C = f² / (N (d_f − f)) · |1 − d_f / z|, in metres on the sensor."""
        f, n = self.focal_length_m, self.f_number
        if d_f <= f:
            raise ValueError(f"focus distance {d_f} m must exceed the focal length {f} m")
        z = np.maximum(np.asarray(z, dtype=np.float64), 1e-6)
        return f * f / (n * (d_f - f)) * np.abs(1.0 - d_f / z)

    def radius_px(self, z: np.ndarray | float, d_f: float) -> np.ndarray:
        """The thesis's confusion radius σ = C / (2 r), in pixels."""
        return self.coc_m(z, d_f) / (2.0 * self.pixel_pitch_m)

    def scaled(self, factor: float) -> ThinLens:
        """The same lens on an image resized by `factor` (the pixel pitch grows)."""
        return ThinLens(self.focal_length_m, self.f_number, self.pixel_pitch_m / factor)


def focus_distances(
    n: int, near: float, far: float, rng: np.random.Generator | None = None
) -> np.ndarray:
    """`n` focus distances from near to far, uniform in inverse depth (stratified: one
    jittered sample per equal inverse-depth stratum when `rng` is given; otherwise evenly
    spaced with both ends included)."""
    if n < 1:
        raise ValueError("a focal stack needs at least one slice")
    if not (0 < near < far):
        raise ValueError(f"need 0 < near < far, got {near}, {far}")
    inv_n, inv_f = 1.0 / near, 1.0 / far
    if rng is None:
        u = np.linspace(0.0, 1.0, n) if n > 1 else np.array([0.5])
    else:
        u = (np.arange(n) + rng.uniform(0.0, 1.0, n)) / n
    return 1.0 / (inv_n + (inv_f - inv_n) * u)


def disc_kernel(radius: float) -> np.ndarray:
    """The pixel kernel of a uniform disc of `radius` pixels: the disc convolved with the
    one-pixel box of the source pixel, integrated over each target pixel (7×7
    supersampling), so a sub-pixel disc still spreads a little light into its neighbours."""
    if radius < MIN_RADIUS_PX:
        return np.ones((1, 1), np.float32)
    return _disc_kernel_cached(round(float(radius), 3))


@functools.lru_cache(maxsize=512)
def _disc_kernel_cached(radius: float) -> np.ndarray:
    from scipy.signal import fftconvolve

    s = 7  # odd, so the box is centred on the fine grid
    r = int(np.ceil(radius + 0.5))
    g = (np.arange((2 * r + 1) * s) + 0.5) / s - (r + 0.5)
    yy, xx = np.meshgrid(g, g, indexing="ij")
    disc = (xx**2 + yy**2 <= radius**2).astype(np.float64)
    fine = fftconvolve(disc, np.ones((s, s)), mode="same")
    k = fine.reshape(2 * r + 1, s, 2 * r + 1, s).sum((1, 3))
    k[k < 1e-9 * k.max()] = 0.0
    return (k / k.sum()).astype(np.float32)


def _blur(img: np.ndarray, radius: float) -> np.ndarray:
    import cv2

    if radius < MIN_RADIUS_PX:
        return img
    return cv2.filter2D(img, -1, disc_kernel(radius), borderType=cv2.BORDER_REFLECT)


def depth_layers(depth: np.ndarray, n_layers: int) -> tuple[np.ndarray, np.ndarray]:
    """Labels (0 = farthest) of layers uniform in inverse depth, and each layer's depth."""
    inv = 1.0 / depth
    lo, hi = float(inv.min()), float(inv.max())
    if hi - lo < 1e-9:
        return np.zeros(depth.shape, np.int32), np.array([float(depth.flat[0])])
    edges = np.linspace(lo, hi, n_layers + 1)
    lab = np.clip(np.searchsorted(edges, inv, side="right") - 1, 0, n_layers - 1)
    centres = 1.0 / (0.5 * (edges[:-1] + edges[1:]))
    return lab.astype(np.int32), centres


def render_slice(
    aif: np.ndarray,
    labels: np.ndarray,
    layer_depth: np.ndarray,
    d_f: float,
    lens: ThinLens,
) -> np.ndarray:
    """One defocused image: layers far → near, premultiplied "over" with blurred alpha,
    normalised by the accumulated coverage."""
    h, w = labels.shape
    acc = np.zeros((h, w, 3), np.float32)
    cov = np.zeros((h, w), np.float32)
    for layer in range(len(layer_depth)):  # 0 is the farthest
        m = (labels == layer).astype(np.float32)
        if not m.any():
            continue
        rad = float(lens.radius_px(layer_depth[layer], d_f))
        a = _blur(m, rad)
        c = _blur(aif * m[..., None], rad)
        acc = acc * (1.0 - a)[..., None] + c
        cov = cov * (1.0 - a) + a
    return acc / np.maximum(cov, 1e-6)[..., None]


def _warp(img: np.ndarray, scale: float, shift: tuple[float, float]) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    m = np.array(
        [[scale, 0, (1 - scale) * w / 2 + shift[0]], [0, scale, (1 - scale) * h / 2 + shift[1]]],
        np.float32,
    )
    return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def synth_stack(
    aif: np.ndarray,
    depth: np.ndarray,
    focus: np.ndarray,
    lens: ThinLens = ThinLens(),
    n_layers: int = 16,
    breathing: float = 0.0,
    misalign_px: float = 0.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """N×H×W×3 float32 stack in [0, 1] from an all-in-focus image (H×W×3, uint8 or float in
    [0, 1]) and a dense metric depth (H×W, metres, all finite and > 0), one slice per focus
    distance. `breathing`: relative magnification change from the nearest to the farthest
    focus (e.g. 0.02); `misalign_px`: the largest random shift of a slice."""
    img = np.asarray(aif)
    if img.dtype == np.uint8:
        img = img.astype(np.float32) / 255.0
    img = img.astype(np.float32)
    depth = np.asarray(depth, dtype=np.float64)
    if img.ndim != 3 or img.shape[2] != 3 or depth.shape != img.shape[:2]:
        raise ValueError(f"image {img.shape} and depth {depth.shape} must be H×W×3 and H×W")
    if not (np.isfinite(depth).all() and (depth > 0).all()):
        raise ValueError("depth must be finite and positive everywhere (fill holes first)")
    focus = np.asarray(focus, dtype=np.float64)
    labels, centres = depth_layers(depth, n_layers)
    out = []
    n = len(focus)
    for i, d_f in enumerate(focus):
        s = render_slice(img, labels, centres, float(d_f), lens)
        if breathing or misalign_px:
            scale = 1.0 + breathing * ((i / (n - 1) if n > 1 else 0.0) - 0.5)
            shift = (0.0, 0.0)
            if misalign_px and rng is not None:
                shift = tuple(rng.uniform(-misalign_px, misalign_px, 2))
            s = _warp(s, scale, shift)
        out.append(s)
    return np.clip(np.stack(out), 0.0, 1.0).astype(np.float32)


def fill_depth_holes(depth: np.ndarray) -> np.ndarray:
    """Dense depth for synthesis: invalid pixels (0, NaN) take the nearest valid depth
    (distance transform), so every pixel has a circle of confusion. Scoring still uses the
    original valid mask."""
    from scipy import ndimage

    d = np.asarray(depth, dtype=np.float64)
    bad = ~(np.isfinite(d) & (d > 0))
    if bad.all():
        raise ValueError("depth map has no valid pixel")
    if not bad.any():
        return d
    idx = ndimage.distance_transform_edt(bad, return_distances=False, return_indices=True)
    return d[tuple(idx)]


# ---- procedural textured scenes (planes and spheres) ----


def _noise_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Multi-octave value noise in colour, sometimes with stripes or checks, sometimes flat
    (textureless regions are part of the problem)."""
    import cv2

    kind = rng.choice(["noise", "checks", "stripes", "flat"], p=[0.55, 0.15, 0.15, 0.15])
    base = rng.uniform(0.1, 0.9, 3).astype(np.float32)
    if kind == "flat":
        return np.broadcast_to(base, (h, w, 3)).copy()
    if kind == "noise":
        t = np.zeros((h, w), np.float32)
        for octave in range(5):
            s = 2 ** (octave + 2)
            g = rng.uniform(-1, 1, (s, s)).astype(np.float32)
            t += cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC) / (1.6**octave)
        t = t / (np.abs(t).max() + 1e-6)
    else:
        period = rng.uniform(4, 24)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        ang = rng.uniform(0, np.pi)
        u = np.cos(ang) * xx + np.sin(ang) * yy
        if kind == "stripes":
            t = np.sign(np.sin(2 * np.pi * u / period)).astype(np.float32)
        else:
            v = -np.sin(ang) * xx + np.cos(ang) * yy
            t = np.sign(np.sin(2 * np.pi * u / period)) * np.sign(np.sin(2 * np.pi * v / period))
            t = t.astype(np.float32)
    amp = rng.uniform(0.15, 0.45)
    tint = rng.uniform(0.5, 1.0, 3).astype(np.float32)
    return np.clip(base + amp * t[..., None] * tint, 0.0, 1.0)


def procedural_scene(
    rng: np.random.Generator,
    hw: tuple[int, int] = (144, 192),
    fx: float = SEVEN_SCENES_FX_640 * 0.3,
    near: float = 0.8,
    far: float = 3.4,
) -> tuple[np.ndarray, np.ndarray]:
    """A random textured scene: a slanted background plane (inverse depth affine in the
    pixel coordinates, as for any plane), up to two fronto-parallel or slanted rectangles,
    and up to three spheres, ray-cast exactly. Returns (H×W×3 float32 in [0, 1], depth m)."""
    h, w = hw
    cx, cy = w / 2.0, h / 2.0
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    x, y = (uu - cx) / fx, (vv - cy) / fx
    inv0 = rng.uniform(1 / far, 1 / (0.6 * far + 0.4 * near))
    gu, gv = rng.uniform(-0.25, 0.25, 2) / w
    inv = np.clip(inv0 + gu * (uu - cx) + gv * (vv - cy), 1 / far, 1 / near)
    depth = 1.0 / inv
    img = _noise_texture(rng, h, w)
    for _ in range(rng.integers(0, 3)):
        z = rng.uniform(near, far)
        x0, y0 = rng.uniform(0, w * 0.7), rng.uniform(0, h * 0.7)
        ww, hh = rng.uniform(0.15, 0.5) * w, rng.uniform(0.15, 0.5) * h
        m = (uu >= x0) & (uu < x0 + ww) & (vv >= y0) & (vv < y0 + hh)
        slope = rng.uniform(-0.3, 0.3) / w
        zi = 1.0 / np.clip(1 / z + slope * (uu - x0), 1 / far, 1 / near)
        m &= zi < depth
        depth = np.where(m, zi, depth)
        img = np.where(m[..., None], _noise_texture(rng, h, w), img)
    for _ in range(rng.integers(0, 4)):
        cz = rng.uniform(near + 0.2, far - 0.2)
        r = rng.uniform(0.08, 0.35) * cz * 0.6
        c = np.array(
            [rng.uniform(-0.5, 0.5) * cz * w / fx, rng.uniform(-0.5, 0.5) * cz * h / fx, cz]
        )
        d2 = x**2 + y**2 + 1.0
        b = x * c[0] + y * c[1] + c[2]
        disc = b * b - d2 * (c @ c - r * r)
        hit = disc > 0
        t = np.where(hit, (b - np.sqrt(np.maximum(disc, 0))) / d2, np.inf)  # z = t (dir z = 1)
        m = hit & (t > 0) & (t < depth)
        depth = np.where(m, t, depth)
        img = np.where(m[..., None], _noise_texture(rng, h, w), img)
    return img.astype(np.float32), np.clip(depth, near * 0.9, far * 1.1)
