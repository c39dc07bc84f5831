"""Issue 8: the E2PN-style encoder is equivariant to the 60 icosahedral rotations (the
vertex features permute as the group says), the model has the thesis's size, and a few
training steps on a fixed pair lower the Huber loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from offline_geometry.common import se3
from offline_geometry.registration.icosahedral import ROTATIONS, VERTEX_PERM
from offline_geometry.registration.model import (
    SurfelRegNet,
    huber_registration_loss,
    parameter_count,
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
    for _ in range(30):
        R, t, _ = model(src, tgt)
        loss = huber_registration_loss(R, t, src["pos"], corr, valid, delta=0.5)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert losses[-1] < 0.5 * losses[0], losses
