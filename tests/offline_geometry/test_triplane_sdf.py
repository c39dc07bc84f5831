"""Issue 10: the triplane SDF and its NeuS renderer: our bilinear plane sampling against
torch's grid_sample (and its second derivative, which the Eikonal term needs), ray-box
bounds, the rendering of an exact sphere SDF (opacity and depth), and a short per-scene fit
that lowers the photometric loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from offline_geometry.reconstruction.triplane_sdf import (
    SceneBox,
    TriplaneSDF,
    TriplaneSDFConfig,
    fit_views,
    ray_box,
    render_rays,
)
from offline_geometry.reconstruction.wavelet_planes import PLANES, sample_planes


def test_bilinear_gather_matches_grid_sample_and_is_twice_differentiable():
    g = torch.Generator().manual_seed(0)
    planes = torch.randn(3, 5, 16, 16, generator=g, dtype=torch.float64)
    q = torch.rand(200, 3, generator=g, dtype=torch.float64) * 1.8 - 0.9
    ours = sample_planes(planes, q)
    ref = torch.cat(
        [
            torch.nn.functional.grid_sample(
                planes[k : k + 1], q[:, list(ab)].view(1, -1, 1, 2), align_corners=False
            )[0, :, :, 0].T
            for k, (_, ab, _) in enumerate(PLANES)
        ],
        1,
    )
    assert torch.allclose(ours, ref, atol=1e-10)
    qq = q[:4].clone().requires_grad_(True)
    pl = planes[:, :2, :4, :4].clone().requires_grad_(True)
    assert torch.autograd.gradgradcheck(lambda a, b: sample_planes(b, a).sum(1), (qq, pl))


def test_ray_box_bounds():
    o = torch.tensor([[0.0, 0.0, -3.0], [0.0, 5.0, -3.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    near, far = ray_box(o, d)
    assert near[0] == pytest.approx(2.0) and far[0] == pytest.approx(4.0)
    assert far[1] <= near[1]  # a miss


def _sphere_model(r0=0.5, inside_out=False):
    cfg = TriplaneSDFConfig(
        use_wavelet=False, r0=r0, n_samples=64, n_importance=32, res=16, inside_out=inside_out
    )
    m = TriplaneSDF(cfg)
    with torch.no_grad():
        m.planes.zero_()
        m.sdf_out.weight.zero_()
        m.variance.fill_(0.8)  # s = e^8 ≈ 3000: a sharp surface
    return m


def test_neus_rendering_of_an_exact_sphere():
    """f(x) = ‖x‖ − 0.5 exactly: a ray through the centre from z = −3 is opaque with its
    expected depth at the surface (2.5); a ray beside the sphere stays transparent."""
    m = _sphere_model()
    o = torch.tensor([[0.0, 0.0, -3.0], [0.0, 0.8, -3.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        c, acc, eik, depth = render_rays(m, o, d, m.fused_planes(), gen, train=False)
    assert acc[0] > 0.98 and acc[1] < 0.02
    assert depth[0] / acc[0] == pytest.approx(2.5, abs=0.02)
    assert float(eik) < 1e-6  # an exact distance field


def test_inside_out_start_puts_the_cameras_in_free_space():
    """A room seen from within: f = r0 − ‖x‖, so a camera at the centre is outside the
    surface (f > 0) and every ray meets the wall at r0, whatever its direction."""
    m = _sphere_model(r0=0.9, inside_out=True)
    o = torch.zeros(3, 3)
    d = torch.nn.functional.normalize(torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [1.0, 1.0, 1.0]]))
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        f, _ = m.sdf(o[:1], m.fused_planes())
        c, acc, eik, depth = render_rays(m, o, d, m.fused_planes(), gen, train=False)
    assert float(f[0]) == pytest.approx(0.9)
    assert (acc > 0.98).all()
    assert torch.allclose(depth / acc, torch.full((3,), 0.9), atol=0.02)


def test_a_short_fit_lowers_the_photometric_loss():
    from offline_geometry.reconstruction.autoencoder import _sphere
    from offline_geometry.reconstruction.render import render_depth_color, sphere_poses

    v, f = _sphere(np.zeros(3), 0.3, 12, 20)
    col = 0.4 + 0.5 * (v - v.min(0)) / np.ptp(v, 0)
    K = np.array([[60.0, 0, 24], [0, 60.0, 24], [0, 0, 1]])
    poses = sphere_poses(np.zeros(3), 1.5, 6)
    imgs = [
        render_depth_color(v, f, col, K, T, (48, 48), near=0.01)[1].astype(np.float32)
        for T in poses
    ]
    cfg = TriplaneSDFConfig(
        use_wavelet=False,
        res=16,
        ch=8,
        unet_base=8,
        hidden=32,
        rays=128,
        n_samples=16,
        n_importance=8,
        iters=40,
        threads=2,
    )
    seen: list[int] = []
    _, info = fit_views(
        imgs, [K] * 6, poses, SceneBox(np.zeros(3), 0.5), cfg, step_callback=seen.append
    )
    h = info["history"]
    assert h[-1]["rgb"] < 0.7 * h[0]["rgb"], h
    assert seen == list(range(cfg.iters))  # the timing hook sees every step, in order


def test_depth_supervision_pulls_the_surface_onto_the_depth_points():
    """A sphere of radius 0.3 (0.6 normalised) seen by six cameras; the SDF starts at
    radius 0.5. With the views' depth in the loss, |f| at the back-projected points and the
    rendered-depth error fall, and the fitted zero level sits near radius 0.6."""
    from offline_geometry.reconstruction.autoencoder import _sphere
    from offline_geometry.reconstruction.render import render_depth_color, sphere_poses
    from offline_geometry.reconstruction.triplane_sdf import DEPTH_SUPERVISED

    v, f = _sphere(np.zeros(3), 0.3, 12, 20)
    col = 0.4 + 0.5 * (v - v.min(0)) / np.ptp(v, 0)
    K = np.array([[60.0, 0, 24], [0, 60.0, 24], [0, 0, 1]])
    poses = sphere_poses(np.zeros(3), 1.5, 6)
    rend = [render_depth_color(v, f, col, K, T, (48, 48), near=0.01) for T in poses]
    imgs = [c.astype(np.float32) for _, c in rend]
    deps = [d for d, _ in rend]
    cfg = TriplaneSDFConfig(
        use_wavelet=False, res=16, ch=8, unet_base=8, hidden=32, rays=128, n_samples=16,
        n_importance=8, iters=60, threads=2, surface_batch=512, lam_mask=0.5,
        **DEPTH_SUPERVISED,
    )  # fmt: skip
    box = SceneBox(np.zeros(3), 0.5)
    model, info = fit_views(imgs, [K] * 6, poses, box, cfg, depths=deps)
    h = info["history"]
    assert h[-1]["surface"] < 0.5 * h[0]["surface"], h
    assert h[-1]["depth"] < 0.5 * h[0]["depth"], h
    dirs = torch.nn.functional.normalize(torch.randn(64, 3, generator=torch.Generator()), dim=1)
    with torch.no_grad():
        planes = model.fused_planes()
        inside = model.sdf(dirs * 0.5, planes)[0]
        outside = model.sdf(dirs * 0.7, planes)[0]
    assert (inside < 0).float().mean() > 0.9 and (outside > 0).float().mean() > 0.9
    with pytest.raises(ValueError, match="one depth map per view"):
        fit_views(imgs, [K] * 6, poses, box, cfg)


def test_the_free_space_term_carves_only_what_the_camera_saw_through():
    """The start SDF is the sphere ‖x‖ − 0.5; a ray along +z from (0, 0, −3) meets it at
    t = 2.5. Depth that agrees leaves no solid in front of it (free term 0); depth that says
    the camera saw through to t = 3.4 finds solid in front (free term > 0), and its
    gradient pushes f up there."""
    from offline_geometry.reconstruction.triplane_sdf import depth_terms

    cfg = TriplaneSDFConfig(
        use_wavelet=False, res=16, ch=8, unet_base=8, hidden=32, n_samples=64,
        n_importance=0, lam_free=1.0,
    )  # fmt: skip
    m = TriplaneSDF(cfg)
    o = torch.tensor([[0.0, 0.0, -3.0]]).repeat(4, 1)
    d = torch.tensor([[0.0, 0.0, 1.0]]).repeat(4, 1)
    gen = torch.Generator().manual_seed(0)
    planes = m.fused_planes()
    samples = {}
    _, acc, _, depth = render_rays(m, o, d, planes, gen, True, samples)
    assert samples["t"].shape == samples["f"].shape == (4, 64)
    box = SceneBox(np.zeros(3), 1.0)
    _, agree = depth_terms(
        m, planes, depth, acc, np.full(4, 2.5), np.ones(4), None, box, cfg, gen, samples
    )
    _, through = depth_terms(
        m, planes, depth, acc, np.full(4, 3.4), np.ones(4), None, box, cfg, gen, samples
    )
    assert float(agree["free"]) == 0.0
    assert float(through["free"]) > 0.1  # f down to −0.5 inside
    through["free"].backward()
    assert m.sdf_out.bias.grad is not None and float(m.sdf_out.bias.grad) < 0  # raise f


def test_wavelet_mode_needs_planes_of_the_right_shape():
    with pytest.raises(ValueError, match="wave planes"):
        TriplaneSDF(TriplaneSDFConfig(use_wavelet=True))
