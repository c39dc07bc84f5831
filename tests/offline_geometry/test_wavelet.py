"""Issue 10, the wavelet prior's transform: our torch Haar against hand values, its exact
inverse, energy, the three-level pyramid, and its errors."""

from __future__ import annotations

import pytest
import torch

from offline_geometry.reconstruction.wavelet import haar2d, haar_pyramid, ihaar2d, inverse_pyramid


def test_haar_of_one_block_by_hand():
    x = torch.tensor([[1.0, 2.0], [3.0, 5.0]]).view(1, 1, 2, 2)  # a b / c d
    y = haar2d(x).flatten().tolist()
    assert y == pytest.approx([11 / 2, -5 / 2, -3 / 2, 1 / 2])  # LL, LH, HL, HH


def test_a_vertical_edge_lands_in_hl_only():
    x = torch.zeros(1, 1, 8, 8)
    x[..., 1::2] = 1.0  # every right column of each 2×2 block is 1
    ll, lh, hl, hh = haar2d(x).chunk(4, 1)
    assert torch.allclose(lh, torch.zeros_like(lh)) and torch.allclose(hh, torch.zeros_like(hh))
    assert torch.allclose(hl, torch.full_like(hl, -1.0)) and torch.allclose(ll, torch.ones_like(ll))


def test_inverse_and_energy():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, 16, 24, generator=g, dtype=torch.float64)
    y = haar2d(x)
    assert y.shape == (2, 12, 8, 12)
    assert torch.allclose(ihaar2d(y), x, atol=1e-12)
    assert float((y**2).sum()) == pytest.approx(float((x**2).sum()), rel=1e-12)


def test_three_level_pyramid_and_its_inverse():
    g = torch.Generator().manual_seed(1)
    x = torch.rand(1, 1, 64, 48, generator=g, dtype=torch.float64)
    bands = haar_pyramid(x, 3)
    assert [tuple(b.shape) for b in bands] == [(1, 4, 32, 24), (1, 4, 16, 12), (1, 4, 8, 6)]
    # the coarsest LL is the 8×8 block mean, ×2 per level
    assert torch.allclose(bands[2][:, :1], 8 * torch.nn.functional.avg_pool2d(x, 8))
    assert torch.allclose(inverse_pyramid(bands), x, atol=1e-12)


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="even"):
        haar2d(torch.zeros(1, 1, 5, 4))
    with pytest.raises(ValueError, match="B, C, H, W"):
        haar2d(torch.zeros(4, 4))
    with pytest.raises(ValueError, match="divide"):
        haar_pyramid(torch.zeros(1, 1, 20, 16), 3)


def test_multiscale_haar_matches_the_pyramid_up_to_scale():
    from offline_geometry.reconstruction.wavelet import multiscale_haar

    g = torch.Generator().manual_seed(2)
    x = torch.rand(1, 1, 32, 32, generator=g, dtype=torch.float64)
    ws, ps = multiscale_haar(x, 3), haar_pyramid(x, 3)
    for k, (w, p) in enumerate(zip(ws, ps)):
        assert torch.allclose(w * 2**k, p, atol=1e-12)
