"""Issue 10, the wavelet prior: the LiteVAE-like autoencoder's shapes (64×64×4 latents for a
512×512 map), its losses, a short training run that lowers them, the procedural depth it
trains on, the frozen loader's checks, and the shipped weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from offline_geometry.common.manifest import ManifestError
from offline_geometry.reconstruction.autoencoder import (
    DEFAULT_WEIGHTS,
    WaveletAE,
    WaveletAEConfig,
    ae_loss,
    load_frozen,
    normalise_depth,
    procedural_depth,
    train,
)
from offline_geometry.reconstruction.tsdf import ReconstructionError


def test_latent_is_64x64x4_for_a_512_map_and_decodes_to_the_input_size():
    m = WaveletAE()
    x = torch.rand(1, 1, 512, 512)
    mu, logvar = m.encode(x)
    assert mu.shape == (1, 4, 64, 64) and logvar.shape == mu.shape
    rec, bands = m.decode(mu)
    assert rec.shape == x.shape and bands.shape == (1, 4, 256, 256)
    assert sum(p.numel() for p in m.parameters()) < 1_000_000


def test_procedural_rooms_enclose_the_camera():
    rng = np.random.default_rng(0)
    for _ in range(3):
        d = procedural_depth(rng, (64, 80))
        assert (d > 0).all() and d.max() < 12.0


def test_normalise_fills_holes_and_refuses_an_empty_map():
    d = np.full((8, 8), 2.0)
    d[2, 3] = 0.0
    d[5, 5] = np.nan
    d[0, 0] = 4.0
    n, s = normalise_depth(d)
    assert s == 4.0 and n.max() == 1.0 and n[2, 3] == 0.5 and np.isfinite(n).all()
    with pytest.raises(ReconstructionError, match="no valid pixel"):
        normalise_depth(np.zeros((4, 4)))


def test_a_short_training_run_lowers_the_losses_and_writes_a_manifest(tmp_path):
    cfg = WaveletAEConfig(hw=(64, 64), maps=16, val_maps=4, steps=60, batch=4, width=16, threads=2)
    s = train(cfg, tmp_path, progress=False)
    h = s["history"]
    assert h[-1]["rec"] < h[0]["rec"] and h[-1]["high"] < h[0]["high"]
    man = json.loads((tmp_path / "wavelet_ae.json").read_text())
    assert man["config"]["width"] == 16 and "procedural" in man["data"]
    frozen = load_frozen(tmp_path / "wavelet_ae.pt")
    assert not any(p.requires_grad for p in frozen.parameters())
    (tmp_path / "wavelet_ae.pt").write_bytes(b"not the weights")
    with pytest.raises(ManifestError, match="sha256"):
        load_frozen(tmp_path / "wavelet_ae.pt")


def test_loss_is_zero_for_a_perfect_reconstruction():
    cfg = WaveletAEConfig()
    x = torch.rand(2, 1, 32, 32)
    from offline_geometry.reconstruction.wavelet import haar2d

    bands = haar2d(x)
    mu = torch.zeros(2, 4, 4, 4)
    loss, parts = ae_loss((x, bands, mu, torch.zeros_like(mu)), x, cfg)
    assert parts["rec"] == 0 and parts["low"] == 0 and parts["kl"] == 0
    assert parts["high"] == pytest.approx(cfg.charbonnier_eps, rel=1e-4)


@pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="no shipped wavelet prior yet")
def test_the_shipped_prior_reconstructs_unseen_procedural_depth():
    from offline_geometry.reconstruction.autoencoder import evaluate, render_maps

    m = load_frozen()
    x = torch.from_numpy(render_maps(4, (128, 160), seed=987654))
    r = evaluate(m, x)
    assert r["abs_err_mean"] < 0.02 and r["psnr_db_mean"] > 28
