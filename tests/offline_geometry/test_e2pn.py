"""Issue 8: the E2PN-style encoder is equivariant to the 60 icosahedral rotations (the
vertex features permute as the group says), the model has the thesis's size, and a few
training steps on a fixed pair lower the Huber loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from offline_geometry.common import se3
from offline_geometry.registration.icosahedral import CAYLEY, ROTATIONS, VERTEX_PERM
from offline_geometry.registration.model import (
    SurfelRegNet,
    group_loss,
    huber_registration_loss,
    parameter_count,
    rotation_targets,
)


def _surfels(seed: int, n: int = 256):
    rng = np.random.default_rng(seed)
    pos = torch.tensor(rng.normal(size=(1, n, 3)) * 0.4, dtype=torch.float32)
    nrm = torch.tensor(rng.normal(size=(1, n, 3)), dtype=torch.float32)
    nrm = nrm / nrm.norm(dim=-1, keepdim=True)
    eps = torch.tensor(rng.uniform(0.05, 0.6, (1, n)), dtype=torch.float32)
    return pos, nrm, eps


@pytest.mark.parametrize("g", range(60))
def test_group_rotations_permute_the_vertex_features(g):
    torch.manual_seed(0)
    enc = SurfelRegNet().encoder.eval()
    pos, nrm, eps = _surfels(1)
    R = torch.tensor(ROTATIONS[g], dtype=torch.float32)
    with torch.no_grad():
        D = enc(pos, nrm, eps)
        D_rot = enc(pos @ R.T + torch.tensor([0.3, -1.0, 2.0]), nrm @ R.T, eps)
    # feature of vertex k moves to vertex P_g(k); translation changes nothing
    err = (D_rot[:, torch.as_tensor(VERTEX_PERM[g])] - D).abs().max() / D.abs().max()
    assert err < 1e-5


def test_a_rotation_between_group_elements_is_close_not_exact():
    torch.manual_seed(0)
    enc = SurfelRegNet().encoder.eval()
    pos, nrm, eps = _surfels(2)
    R = torch.tensor(se3.axis_angle_to_rotmat([1, 1, 0], 0.3), dtype=torch.float32)
    with torch.no_grad():
        D, D_rot = enc(pos, nrm, eps), enc(pos @ R.T, nrm @ R.T, eps)
    assert float((D_rot - D).abs().max() / D.abs().max()) > 1e-4  # sanity: not invariant


def test_the_vertex_mix_summed_by_angle_class_is_the_dense_map():
    from offline_geometry.registration.e2pn import VertexMix

    torch.manual_seed(3)
    mix = VertexMix(8, 5)
    with torch.no_grad():
        mix.b.normal_()
        x = torch.randn(2, 7, 12, 8)
        assert torch.allclose(mix(x), mix.dense(x), atol=1e-5)


def test_model_size_is_the_thesis_scale():
    n = parameter_count(SurfelRegNet())
    assert 0.8e6 < n < 1.3e6, n  # thesis: 0.98 M


def test_a_few_training_steps_lower_the_loss():
    torch.manual_seed(0)
    model = SurfelRegNet(channels=(16, 32, 32), hidden=64)
    pos, nrm, eps = _surfels(3, 128)
    R_gt = torch.tensor(se3.axis_angle_to_rotmat([0, 0, 1], 0.6), dtype=torch.float32)
    t_gt = torch.tensor([0.1, -0.05, 0.2])
    tgt = {"pos": pos @ R_gt.T + t_gt, "normal": nrm @ R_gt.T, "eps": eps}
    src = {"pos": pos, "normal": nrm, "eps": eps}
    corr, valid = tgt["pos"], torch.ones(1, 128)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    target, g_near = rotation_targets(R_gt[None])
    for _ in range(30):
        R, t, _, logits = model(src, tgt, g=g_near)
        loss = huber_registration_loss(R, t, src["pos"], corr, valid, delta=0.5)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert losses[-1] < 0.5 * losses[0], losses


@pytest.mark.parametrize("h", [1, 17, 42])
def test_group_scores_shift_by_the_group_law_when_the_target_turns(h):
    """Turning the target by R_h turns the truth from R to R_h·R, so the score that
    element g had moves to element h·g (CAYLEY[h, g]), exactly: the scores are read off
    the equivariant descriptors, not learnt per rotation."""
    torch.manual_seed(0)
    model = SurfelRegNet(channels=(16, 32, 32), hidden=64).eval()
    pos, nrm, eps = _surfels(4)
    pos2, nrm2, eps2 = _surfels(5)
    Rh = torch.tensor(ROTATIONS[h], dtype=torch.float32)
    with torch.no_grad():
        ds = model.encode({"pos": pos, "normal": nrm, "eps": eps})
        dt = model.encode({"pos": pos2, "normal": nrm2, "eps": eps2})
        dt_h = model.encode({"pos": pos2 @ Rh.T, "normal": nrm2 @ Rh.T, "eps": eps2})
        s0, s1 = model.group_logits(ds, dt)[0], model.group_logits(ds, dt_h)[0]
    torch.testing.assert_close(s1[torch.as_tensor(CAYLEY[h])], s0, atol=1e-4, rtol=1e-4)


def test_soft_rotation_targets_peak_at_the_nearest_element():
    rng = np.random.default_rng(0)
    R = np.stack([se3.random_rotation(rng) for _ in range(8)])
    w, g = rotation_targets(torch.tensor(R, dtype=torch.float32))
    torch.testing.assert_close(w.sum(-1), torch.ones(8))
    assert (w.argmax(-1) == g).all()
    for i in range(8):
        angles = [se3.rotation_error_deg(Rg, R[i]) for Rg in ROTATIONS]
        assert int(g[i]) == int(np.argmin(angles)) and min(angles) < 45.0  # covering radius


def test_a_few_training_steps_raise_the_score_of_the_true_group_element():
    torch.manual_seed(0)
    model = SurfelRegNet(channels=(16, 32, 32), hidden=64)
    pos, nrm, eps = _surfels(3, 128)
    pos = pos * torch.tensor([1.0, 0.5, 0.2])  # an anisotropic cloud: its turns are visible
    R_gt = torch.tensor(se3.axis_angle_to_rotmat([1, 2, 0], 2.0), dtype=torch.float32)
    src = {"pos": pos, "normal": nrm, "eps": eps}
    tgt = {"pos": pos @ R_gt.T, "normal": nrm @ R_gt.T, "eps": eps}
    target, g_near = rotation_targets(R_gt[None])
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        loss = group_loss(model(src, tgt, g=g_near)[3], target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert losses[-1] < 0.5 * losses[0], losses
    with torch.no_grad():
        assert int(model(src, tgt)[3].argmax()) == int(g_near[0])
