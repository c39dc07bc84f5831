"""Wavelet-conditioned triplane SDF with NeuS volume rendering (thesis Ch. 6).

Model (the thesis):
- learnable triplanes F_xy, F_xz, F_yz, 3 × C × R × R (C = 16, R = 64 by default);
- the frozen wavelet prior's features projected onto the same planes with cosine weights
  (`wavelet_planes.project_to_planes`, 4 channels), concatenated to each plane;
- one 2-D U-Net ψ shared by the three planes (four down and four up blocks, as the thesis)
  fuses [F; Z] into the plane features the decoder reads, plus the learnable planes
  themselves (a residual, so the planes keep their own gradient path);
- an MLP SDF decoder g on the three bilinear samples and the position, written as a
  correction to a sphere, f(x) = ‖x‖ − r0 + g(·) with g's last layer starting near zero
  (the geometric initialisation NeuS uses; for a room seen from inside, r0 − ‖x‖), and a
  colour head on g's feature, the normal and the view direction.

The "sdf" ablation is the same model with the wavelet planes set to zero, so the two differ
only in the prior's input.

Rendering (NeuS, Wang et al. 2021): along each ray, α_i = max((Φ_s(f_i) − Φ_s(f_{i+1})) /
Φ_s(f_i), 0) with Φ_s the logistic sigmoid of slope s = exp(10·v), v learnable; weights
w_i = α_i Π_{j<i}(1 − α_j); colour Σ w_i c_i + (1 − Σ w_i)·background. Hierarchical
sampling: a stratified coarse pass without gradients, then importance samples drawn from its
weights at a fixed sharper s, merged and sorted. Loss: photometric L2 + λ·Eikonal
((‖∇f‖ − 1)² at the samples).

Depth supervision (`DEPTH_SUPERVISED`, a departure from the thesis's loss, which is
photometric + Eikonal only): the views' depth maps, which the wavelet prior already reads,
also enter the loss as IGR's surface terms (|f| and normal alignment,
`points_sdf.igr_terms`) at the back-projected depth points with their Sobel normals,
Eikonal near them, a free-space term (no solid, f ≥ 0, at the ray samples in front of the
views' depth), and, for rendered views with an empty background, zero opacity where the
depth is 0. An L1 on the rendered depth is available (`lam_depth`) but off in the preset:
it biases the surface (see DEPTH_SUPERVISED).
The photometric-only fit needs two orders of magnitude more steps than this CPU gives
(docs/results/reconstruction.md); with depth the surface is where the data put it within a few
hundred steps. Both losses stay available (all depth weights 0: the thesis's).

Plane sampling is our own bilinear gather (not grid_sample) because the Eikonal term needs
the second derivative through the sampling, which torch's grid_sample does not provide.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from offline_geometry.reconstruction.wavelet_planes import sample_planes


@dataclass
class TriplaneSDFConfig:
    res: int = 64
    ch: int = 16
    wave_ch: int = 4
    use_wavelet: bool = True
    unet_base: int = 16
    hidden: int = 64
    n_samples: int = 24  # coarse, stratified
    n_importance: int = 24
    rays: int = 256
    iters: int = 1000
    lr_planes: float = 1e-2
    lr_net: float = 2e-3
    lam_eikonal: float = 0.1
    init_var: float = 0.3  # s = exp(10·v): 20 at the start
    r0: float = 0.5  # the sphere the SDF starts from (normalised units)
    # a scene seen from inside (a room): start from the inside of the sphere, f = r0 − ‖x‖,
    # so the cameras sit in free space (MonoSDF's inverted initialisation for indoor scenes)
    inside_out: bool = False
    init_centre: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the start sphere's centre
    background: float = 0.0
    # Depth supervision (a departure from the thesis's photometric + Eikonal loss; see the
    # module docstring): `lam_depth` × L1 of the rendered depth against the views' depth;
    # `lam_surface` × IGR's |f| + (1 − cos(∇f, n)) at the back-projected depth points
    # (plus the Eikonal term near them); `lam_mask` × zero opacity on the rays whose depth
    # is 0 (an empty background, as in rendered views; leave it 0 for a sensor's holes).
    lam_depth: float = 0.0
    lam_surface: float = 0.0
    lam_mask: float = 0.0
    # `lam_free` × mean relu(−f) at the ray samples more than `free_margin` (normalised units)
    # in front of the views' depth: the space a camera saw through holds no solid. Unlike
    # the rendered-depth L1 it does not pull the surface (NeuS's expected depth is biased
    # at finite sharpness, most at oblique incidence), it only carves free space.
    lam_free: float = 0.0
    free_margin: float = 0.02
    surface_batch: int = 2048  # depth points per step for the surface terms
    surface_sigma: float = 0.02  # near-surface Eikonal samples (normalised units)
    surface_max_points: int = 200_000
    mc_resolution: int = 128
    seed: int = 0
    threads: int = 0


# The thesis's scale (the thesis: the same 64×64×16 planes; SDFStudio-like ray
# budgets and a GPU's iteration count). The default above is sized for a 2-core CPU.
THESIS_SCALE = dict(rays=1024, n_samples=64, n_importance=64, iters=100_000, hidden=256)
# The depth-supervised fit: the same model and renderer, with the views' depth in the loss.
# The rendered-depth L1 (lam_depth) is left out: NeuS's expected depth is biased at finite
# sharpness and pulled the bunny's surface ~0.5 mm off (1000 steps: Chamfer 0.81 mm with
# lam_depth 0.5, 0.32 mm with the free-space term instead; 7-Scenes withheld depth 1.00 cm
# with it, 1.07 cm without; docs/results/reconstruction.md).
DEPTH_SUPERVISED = dict(lam_surface=1.0, lam_free=10.0)


class UNet2D(nn.Module):
    """Four down and four up blocks with skips (64 → 4 → 64 for R = 64)."""

    def __init__(self, cin: int, cout: int, base: int = 16, depth: int = 4) -> None:
        super().__init__()
        chs = [base * min(2**i, 4) for i in range(depth + 1)]

        def block(a, b):
            return nn.Sequential(
                nn.Conv2d(a, b, 3, padding=1), nn.GroupNorm(4, b), nn.SiLU(),
                nn.Conv2d(b, b, 3, padding=1), nn.GroupNorm(4, b), nn.SiLU(),
            )  # fmt: skip

        self.inc = block(cin, chs[0])
        self.down = nn.ModuleList(block(chs[i], chs[i + 1]) for i in range(depth))
        self.up = nn.ModuleList(block(chs[i + 1] + chs[i], chs[i]) for i in reversed(range(depth)))
        self.out = nn.Conv2d(chs[0], cout, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x):
        skips = [self.inc(x)]
        for d in self.down:
            skips.append(d(F.max_pool2d(skips[-1], 2)))
        y = skips.pop()
        for u in self.up:
            s = skips.pop()
            y = u(torch.cat([F.interpolate(y, size=s.shape[-2:], mode="nearest"), s], 1))
        return self.out(y)


class TriplaneSDF(nn.Module):
    def __init__(self, cfg: TriplaneSDFConfig, wave_planes: torch.Tensor | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        R, C = cfg.res, cfg.ch
        g = torch.Generator().manual_seed(cfg.seed)
        self.planes = nn.Parameter(torch.randn(3, C, R, R, generator=g) * 0.01)
        wp = torch.zeros(3, cfg.wave_ch, R, R)
        if cfg.use_wavelet:
            if wave_planes is None or tuple(wave_planes.shape) != (3, cfg.wave_ch, R, R):
                raise ValueError(
                    f"use_wavelet needs wave planes of shape (3, {cfg.wave_ch}, {R}, {R})"
                )
            wp = wave_planes.detach().float()
        self.register_buffer("wave", wp)
        self.fuse = UNet2D(C + cfg.wave_ch, C, cfg.unet_base)
        h = cfg.hidden
        self.sdf_net = nn.Sequential(
            nn.Linear(3 * C + 3, h), nn.Softplus(beta=100), nn.Linear(h, h), nn.Softplus(beta=100)
        )
        self.sdf_out = nn.Linear(h, 1)
        nn.init.normal_(self.sdf_out.weight, 0.0, 1e-4)
        nn.init.zeros_(self.sdf_out.bias)
        self.color = nn.Sequential(nn.Linear(h + 6, h), nn.ReLU(), nn.Linear(h, 3))
        self.variance = nn.Parameter(torch.tensor(cfg.init_var))

    def fused_planes(self) -> torch.Tensor:
        return self.planes + self.fuse(torch.cat([self.planes, self.wave], 1))

    def sdf(self, q: torch.Tensor, planes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        hfeat = self.sdf_net(torch.cat([sample_planes(planes, q), q], 1))
        base = (q - q.new_tensor(self.cfg.init_centre)).norm(dim=1) - self.cfg.r0
        f = (-base if self.cfg.inside_out else base) + self.sdf_out(hfeat)[:, 0]
        return f, hfeat

    @property
    def s(self) -> torch.Tensor:
        return torch.exp(10.0 * self.variance).clamp(1.0, 1e4)


def ray_box(o: torch.Tensor, d: torch.Tensor, lim: float = 1.0):
    """Near and far of rays against the cube [−lim, lim]³ (far ≤ near: a miss)."""
    inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
    t0, t1 = (-lim - o) * inv, (lim - o) * inv
    near = torch.minimum(t0, t1).amax(1).clamp_min(0.0)
    far = torch.maximum(t0, t1).amin(1)
    return near, far


def _alpha(f: torch.Tensor, s) -> torch.Tensor:
    """NeuS discrete opacity of each interval [t_i, t_{i+1}] from the SDF at its ends."""
    p, n = torch.sigmoid(f[:, :-1] * s), torch.sigmoid(f[:, 1:] * s)
    return ((p - n) / (p + 1e-5)).clamp(0.0, 1.0)


def _weights(alpha: torch.Tensor) -> torch.Tensor:
    T = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha + 1e-7], 1), 1)[:, :-1]
    return alpha * T


def render_rays(
    model: TriplaneSDF, o: torch.Tensor, d: torch.Tensor, planes, gen, train=True, samples=None
):
    """Colour (N, 3), accumulated opacity (N,), Eikonal term, and the expected depth of
    rays (o, d) in normalised units. A dict `samples` receives the samples' ray distances
    "t" and SDF values "f" (both (N, M))."""
    cfg = model.cfg
    near, far = ray_box(o, d)
    hit = far > near + 1e-4
    far = torch.where(hit, far, near + 1e-3)
    N, S = len(o), cfg.n_samples
    # the draws come from the CPU generator (the same samples on every device), then move
    jitter = torch.rand(N, S, generator=gen).to(o.device) if train else 0.5
    u = (torch.arange(S, dtype=o.dtype, device=o.device) + jitter) / S
    t = near[:, None] + (far - near)[:, None] * u
    if cfg.n_importance:
        with torch.no_grad():
            p = o[:, None] + d[:, None] * t[..., None]
            f, _ = model.sdf(p.reshape(-1, 3), planes)
            w = _weights(_alpha(f.view(N, S), 64.0)) + 1e-5
            cdf = torch.cumsum(w / w.sum(1, keepdim=True), 1)
            cdf = torch.cat([torch.zeros_like(cdf[:, :1]), cdf], 1)
            uu = torch.rand(N, cfg.n_importance, generator=gen).to(o.device) if train else (
                torch.linspace(0, 1, cfg.n_importance + 2, device=o.device)[1:-1].expand(N, -1)
            )  # fmt: skip
            idx = torch.searchsorted(cdf, uu.contiguous(), right=True).clamp(1, S - 1)
            lo, hi = t.gather(1, idx - 1), t.gather(1, idx)
            c0, c1 = cdf.gather(1, idx - 1), cdf.gather(1, idx)
            frac = ((uu - c0) / (c1 - c0).clamp_min(1e-6)).clamp(0, 1)
            t = torch.sort(torch.cat([t, lo + (hi - lo) * frac], 1), 1).values
    M = t.shape[1]
    p = (o[:, None] + d[:, None] * t[..., None]).reshape(-1, 3).detach().requires_grad_(True)
    with torch.enable_grad():  # the normals need ∇f even when rendering without training
        f, hfeat = model.sdf(p, planes)
        (grad,) = torch.autograd.grad(f.sum(), p, create_graph=train)
    if not train:
        f, hfeat = f.detach(), hfeat.detach()
    if samples is not None:
        samples.update(t=t, f=f.view(N, M))
    normal = grad / grad.norm(dim=1, keepdim=True).clamp_min(1e-6)
    dirs = d[:, None].expand(N, M, 3).reshape(-1, 3)
    rgb = torch.sigmoid(model.color(torch.cat([hfeat, normal, dirs], 1))).view(N, M, 3)
    alpha = _alpha(f.view(N, M), model.s)
    alpha = alpha * hit[:, None]
    w = _weights(alpha)  # (N, M−1)
    acc = w.sum(1)
    colour = (w[..., None] * rgb[:, :-1]).sum(1) + (1 - acc[:, None]) * cfg.background
    eik = ((grad.norm(dim=1) - 1) ** 2).mean()
    depth = (w * 0.5 * (t[:, :-1] + t[:, 1:])).sum(1)
    return colour, acc, eik, depth


class SceneBox:
    """World ↔ normalised coordinates: q = (x − centre) / half."""

    def __init__(self, centre: np.ndarray, half: float) -> None:
        self.centre = np.asarray(centre, np.float64)
        self.half = float(half)


def rays_of(K: np.ndarray, pose: np.ndarray, hw, box: SceneBox, pix: np.ndarray | None = None):
    """Normalised origins and unit directions of pixel-centre rays (all, or the flat indices
    `pix`); OpenCV's convention (pixel (u, v)'s centre at integer (u, v)), as
    `common.io.backproject`."""
    h, w = hw
    if pix is None:
        pix = np.arange(h * w)
    u, v = pix % w, pix // w
    dc = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], 1)
    dw = dc @ pose[:3, :3].T
    dw /= np.linalg.norm(dw, axis=1, keepdims=True)
    o = np.broadcast_to((pose[:3, 3] - box.centre) / box.half, dw.shape)
    return torch.from_numpy(np.ascontiguousarray(o)).float(), torch.from_numpy(dw).float()


def ray_lengths(K: np.ndarray, hw, pix: np.ndarray) -> np.ndarray:
    """Distance along each pixel's ray per unit of depth (z): ‖K⁻¹·(u, v, 1)‖."""
    w = hw[1]
    u, v = pix % w, pix // w
    return np.sqrt(((u - K[0, 2]) / K[0, 0]) ** 2 + ((v - K[1, 2]) / K[1, 1]) ** 2 + 1.0)


def oriented_depth_points(depths, Ks, poses, box: SceneBox, max_points: int, rng):
    """The views' depth back-projected to oriented points in normalised units: positions and
    unit normals (Sobel normals of each point map, facing its camera), at most `max_points`
    of them (a random subset)."""
    from offline_geometry.common.io import backproject
    from offline_geometry.registration.surfels import normals_from_depth

    pts, nrm = [], []
    for D, K, T in zip(depths, Ks, poses):
        P = backproject(np.where(np.isfinite(D), D, 0.0), K)
        N = normals_from_depth(P)
        ok = np.isfinite(P).all(-1) & np.isfinite(N).all(-1)
        pts.append((P[ok] @ T[:3, :3].T + T[:3, 3] - box.centre) / box.half)
        nrm.append(N[ok] @ T[:3, :3].T)
    p, n = np.concatenate(pts), np.concatenate(nrm)
    if len(p) == 0:
        raise ValueError("depth supervision: no view has valid depth")
    if len(p) > max_points:
        keep = rng.choice(len(p), max_points, replace=False)
        p, n = p[keep], n[keep]
    return torch.from_numpy(p.astype(np.float32)), torch.from_numpy(n.astype(np.float32))


def depth_terms(model, planes, depth_r, acc, z, ray_len, surf, box, cfg, gen, samples=None):
    """The depth-supervision losses of one step (see TriplaneSDFConfig): z is the views'
    depth of the rendered pixels in world units (0 or non-finite: none); `surf` the
    oriented depth points (positions, normals) to draw IGR's surface terms from; `samples`
    the rays' sample distances and SDF values (`render_rays`) for the free-space term."""
    from offline_geometry.reconstruction.points_sdf import igr_terms

    z = np.where(np.isfinite(z), z, 0.0)
    dev = depth_r.device
    ok = torch.from_numpy(z > 0).to(dev)
    t_true = torch.from_numpy((z * ray_len / box.half).astype(np.float32)).to(dev)
    zero = depth_r.new_zeros(())
    terms = {"depth": zero, "surface": zero, "normal": zero, "mask": zero}
    if ok.any():
        terms["depth"] = (depth_r[ok] - t_true[ok]).abs().mean()
        if cfg.lam_free and samples is not None:
            front = ok[:, None] & (samples["t"] < (t_true - cfg.free_margin)[:, None])
            terms["free"] = torch.relu(-samples["f"][front]).mean() if front.any() else zero
    if cfg.lam_surface:
        idx = torch.randint(0, len(surf[0]), (cfg.surface_batch,), generator=gen).to(dev)
        x = surf[0][idx]
        near = x + torch.randn(x.shape, generator=gen).to(dev) * cfg.surface_sigma
        l_s, l_n, l_e, _ = igr_terms(
            lambda q: model.sdf(q, planes)[0], x, surf[1][idx], near
        )  # fmt: skip
        terms.update(surface=l_s, normal=l_n, eikonal_near=l_e)
    if cfg.lam_mask and (~ok).any():
        a = acc[~ok].clamp(1e-4, 1 - 1e-4)
        terms["mask"] = -torch.log(1 - a).mean()
    loss = cfg.lam_depth * terms["depth"] + cfg.lam_mask * terms["mask"]
    if "free" in terms:
        loss = loss + cfg.lam_free * terms["free"]
    if cfg.lam_surface:
        loss = loss + cfg.lam_surface * (terms["surface"] + terms["normal"])
        loss = loss + cfg.lam_eikonal * terms["eikonal_near"]
    return loss, terms


def fit_views(
    images,
    Ks,
    poses,
    box: SceneBox,
    cfg: TriplaneSDFConfig,
    wave_planes=None,
    progress=False,
    depths=None,
    step_callback=None,
    device="cpu",
):
    """Per-scene optimisation on posed colour images (each H×W×3 in [0, 1]), and on their
    depth maps (H×W, world units, 0 = none) when the config's depth weights are set.
    `step_callback(step)`, if given, is called after each optimiser step (a timing or
    progress hook). `device` (common/device.py): where the model and the rays live; every
    random draw comes from the CPU generator, so a seed fits the same on every device.
    Returns the model and its history."""
    from offline_geometry.common.device import pick_device
    from offline_geometry.common.timing import perf_ns

    dev = pick_device(device)

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    use_depth = bool(cfg.lam_depth or cfg.lam_surface or cfg.lam_mask or cfg.lam_free)
    if use_depth and (depths is None or len(depths) != len(images)):
        raise ValueError("depth supervision needs one depth map per view")
    surf, flat_depths = None, None
    if use_depth:
        flat_depths = [np.asarray(D, np.float64).reshape(-1) for D in depths]
    if cfg.lam_surface:
        surf = oriented_depth_points(depths, Ks, poses, box, cfg.surface_max_points, rng)
        surf = tuple(x.to(dev) for x in surf)
    model = TriplaneSDF(cfg, wave_planes).to(dev)
    net_params = [p for n, p in model.named_parameters() if n != "planes"]
    opt = torch.optim.Adam(
        [{"params": [model.planes], "lr": cfg.lr_planes}, {"params": net_params, "lr": cfg.lr_net}]
    )
    hw = images[0].shape[:2]
    n_pix = hw[0] * hw[1]
    cols = [torch.from_numpy(np.asarray(im, np.float32).reshape(-1, 3)) for im in images]
    history = []
    t0 = perf_ns()
    it = range(cfg.iters)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="triplane SDF", unit="it")
    for step in it:
        frac = step / max(cfg.iters - 1, 1)
        for g, base in zip(opt.param_groups, (cfg.lr_planes, cfg.lr_net)):
            g["lr"] = base * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))
        v = int(rng.integers(len(images)))
        pix = rng.choice(n_pix, cfg.rays, replace=False)
        o, d = (x.to(dev) for x in rays_of(Ks[v], poses[v], hw, box, pix))
        planes = model.fused_planes()
        samples = {} if cfg.lam_free else None
        c, acc, eik, depth_r = render_rays(model, o, d, planes, gen, True, samples)
        l_rgb = ((c - cols[v][pix].to(dev)) ** 2).mean()
        loss = l_rgb + cfg.lam_eikonal * eik
        terms = {}
        if use_depth:
            z = flat_depths[v][pix]
            rl = ray_lengths(Ks[v], hw, pix)
            l_d, terms = depth_terms(
                model, planes, depth_r, acc, z, rl, surf, box, cfg, gen, samples
            )  # fmt: skip
            loss = loss + l_d
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step_callback is not None:
            step_callback(step)
        if step % 50 == 0 or step == cfg.iters - 1:
            psnr = -10 * math.log10(max(float(l_rgb.detach()), 1e-10))
            history.append(
                {
                    "iter": step,
                    "rgb": float(l_rgb.detach()),
                    "psnr": psnr,
                    "eikonal": float(eik.detach()),
                    "s": float(model.s.detach()),
                    **{k: float(t.detach()) for k, t in terms.items()},
                }
            )
            if progress:
                it.set_postfix(psnr=f"{psnr:.1f}", s=f"{float(model.s.detach()):.0f}")
    model.eval()
    return model, {"history": history, "fit_s": (perf_ns() - t0) * 1e-9, "config": asdict(cfg)}


@torch.no_grad()
def extract_mesh(model: TriplaneSDF, box: SceneBox, resolution: int = 128):
    """Marching cubes of the SDF over the normalised cube, back in world units."""
    from offline_geometry.reconstruction.points_sdf import mesh_of_sdf

    planes = model.fused_planes()

    dev = planes.device

    def f(x: np.ndarray) -> np.ndarray:
        return model.sdf(torch.from_numpy(x).float().to(dev), planes)[0].cpu().numpy()

    m = mesh_of_sdf(f, np.full(3, -1.0), 2.0 / resolution, (resolution,) * 3)
    m.vertices = m.vertices * box.half + box.centre
    return m


def wavelet_planes_for(views, box: SceneBox, res: int, weights=None) -> torch.Tensor:
    """Encode every view's depth with the frozen wavelet prior and project the latents onto
    the planes (`wavelet_planes.project_to_planes`)."""
    from offline_geometry.reconstruction.autoencoder import (
        DEFAULT_WEIGHTS,
        load_frozen,
        normalise_depth,
    )
    from offline_geometry.reconstruction.wavelet_planes import project_to_planes

    ae = load_frozen(weights or DEFAULT_WEIGHTS)
    feats = []
    with torch.no_grad():
        for D in views.depths:
            n, _ = normalise_depth(D)
            feats.append(ae.encode(torch.from_numpy(n)[None, None])[0][0])
    planes, _ = project_to_planes(
        feats, views.depths, views.Ks, views.poses, box.centre, box.half, res
    )
    return planes


def reconstruct_views(
    views,
    box: SceneBox,
    cfg: TriplaneSDFConfig,
    progress: bool = False,
    ae_weights=None,
    device="cpu",
):
    """Posed colour (and, for the wavelet prior, depth) views → fitted SDF → mesh; returns
    (mesh, info) with the fit's history and timings."""
    from offline_geometry.common.timing import perf_ns

    t0 = perf_ns()
    wp = wavelet_planes_for(views, box, cfg.res, ae_weights) if cfg.use_wavelet else None
    t_wave = (perf_ns() - t0) * 1e-9
    model, info = fit_views(
        views.images, views.Ks, views.poses, box, cfg, wp, progress, views.depths, device=device
    )
    t0 = perf_ns()
    mesh = extract_mesh(model, box, cfg.mc_resolution)
    info.update(wavelet_s=t_wave, marching_cubes_s=(perf_ns() - t0) * 1e-9)
    return mesh, info
