"""Issue 9: focal-stack synthesis, classical depth from focus, the DDFF-12 metrics,
FocDepthFormer (any length, token gating, ablations), its loss, training, the CLI and bad
input. The benchmark figures themselves come from `bench-focal` (not timed here)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from offline_geometry.common.metrics import depth_metrics, spearman
from offline_geometry.focal_depth import synth
from offline_geometry.focal_depth.classical import check_stack, depth_from_focus
from offline_geometry.focal_depth.config import load_model
from offline_geometry.focal_depth.model import FocalModelConfig, FocDepthFormer, StackLSTM
from offline_geometry.focal_depth.train import focal_loss

REPO = Path(__file__).resolve().parents[2]
SEVEN = REPO.parent / "shared" / "data" / "rgbd_7scenes"


def test_circle_of_confusion_is_the_thin_lens_formula():
    lens = synth.ThinLens(focal_length_m=0.05, f_number=2.0, pixel_pitch_m=5e-6)
    f, n, d_f, z = 0.05, 2.0, 1.0, 2.0
    c = f * f / (n * (d_f - f)) * abs(1 - d_f / z)
    assert lens.coc_m(z, d_f) == pytest.approx(c)
    assert lens.radius_px(z, d_f) == pytest.approx(c / (2 * 5e-6))
    assert lens.coc_m(d_f, d_f) == 0.0  # in focus
    assert lens.coc_m(0.5, d_f) > lens.coc_m(0.8, d_f)  # grows away from the focus plane
    with pytest.raises(ValueError, match="exceed the focal length"):
        lens.coc_m(1.0, 0.04)


def test_focus_distances_are_uniform_in_inverse_depth():
    fd = synth.focus_distances(10, 0.7, 3.5)
    inv = 1 / fd
    assert fd[0] == pytest.approx(0.7) and fd[-1] == pytest.approx(3.5)
    assert np.allclose(np.diff(inv), np.diff(inv)[0])
    rng = np.random.default_rng(0)
    j = synth.focus_distances(10, 0.7, 3.5, rng)
    assert np.all(np.diff(j) > 0)
    strata = np.floor((1 / 0.7 - 1 / j) / ((1 / 0.7 - 1 / 3.5) / 10)).astype(int)
    assert list(strata) == list(range(10))  # one per equal inverse-depth stratum


def test_disc_kernel_is_normalised_and_round():
    k = synth.disc_kernel(3.0)
    assert k.sum() == pytest.approx(1.0, abs=1e-6)
    c = k.shape[0] // 2
    assert k[c, c] > 0 and k[0, 0] == 0 and np.allclose(k, k.T) and np.allclose(k, k[::-1])
    small = synth.disc_kernel(0.3)  # sub-pixel: mostly the centre, a little around it
    assert small.shape == (3, 3) and 0.5 < small[1, 1] < 1.0
    assert small.sum() == pytest.approx(1.0, abs=1e-6)
    assert synth.disc_kernel(0.01).shape == (1, 1)


def test_layered_defocus_has_no_dark_halo_at_an_occlusion_edge():
    """A bright near square over a bright far background, focused far: the blurred edge
    must stay between the two brightnesses (no dip from missing background colour)."""
    h = w = 64
    img = np.full((h, w, 3), 0.8, np.float32)
    img[16:48, 16:48] = 0.9
    depth = np.full((h, w), 3.0)
    depth[16:48, 16:48] = 0.6
    lens = synth.ThinLens(0.05, 1.4, 0.05 / 175.0)
    st = synth.synth_stack(img, depth, np.array([3.0, 0.6]), lens)
    far_focus = st[0]
    assert far_focus.min() >= 0.8 - 1e-3 and far_focus.max() <= 0.9 + 1e-3
    # focused on the far plane, the near square's edge is blurred; focused near, it is sharp
    assert abs(far_focus[32, 14, 0] - 0.8) > 1e-3
    assert st[1][32, 14, 0] == pytest.approx(0.8, abs=1e-3)


def test_synth_rejects_bad_depth_and_fills_holes():
    img = np.zeros((8, 8, 3), np.float32)
    d = np.ones((8, 8))
    d[2, 2] = 0.0
    with pytest.raises(ValueError, match="finite and positive"):
        synth.synth_stack(img, d, np.array([1.0, 2.0]))
    d[3, 3] = np.nan
    filled = synth.fill_depth_holes(d)
    assert np.isfinite(filled).all() and (filled > 0).all() and filled[2, 2] == 1.0
    with pytest.raises(ValueError, match="no valid pixel"):
        synth.fill_depth_holes(np.zeros((4, 4)))


def test_procedural_scene_depth_in_range():
    img, d = synth.procedural_scene(np.random.default_rng(3), (48, 64))
    assert img.shape == (48, 64, 3) and d.shape == (48, 64)
    assert np.isfinite(d).all() and d.min() > 0.5 and d.max() < 4.0


def test_classical_recovers_the_depths_of_a_textured_scene():
    rng = np.random.default_rng(1)
    h, w = 64, 96
    img = rng.uniform(0, 1, (h, w, 3)).astype(np.float32)
    depth = np.where(np.arange(w)[None, :] < w // 2, 1.0, 2.5) * np.ones((h, 1))
    fd = synth.focus_distances(10, 0.7, 3.5)
    st = synth.synth_stack(img, depth, fd, synth.ThinLens(0.05, 1.4, 0.05 / 175.0))
    r = depth_from_focus(st, fd, window=7)
    left, right = np.median(r.depth[8:-8, 8:40]), np.median(r.depth[8:-8, 56:-8])
    assert left == pytest.approx(1.0, rel=0.1) and right == pytest.approx(2.5, rel=0.1)
    assert r.aif.shape == img.shape
    assert np.abs(r.aif[8:-8, 8:40] - img[8:-8, 8:40]).mean() < 0.05  # sharpest slice


@pytest.mark.parametrize(
    "stack,focus,msg",
    [
        (np.zeros((1, 8, 8, 3)), [1.0], "at least 2 slices"),
        (np.zeros((3, 8, 8, 3)), [1.0, 2.0], "3 slices but 2 focus distances"),
        (np.zeros((3, 8, 8, 3)), [1.0, 3.0, 2.0], "strictly monotonic"),
        (np.zeros((2, 8, 8, 3)), [1.0, np.nan], "finite and positive"),
        (np.zeros((2, 8, 8, 3)), [-1.0, 1.0], "finite and positive"),
    ],
)
def test_stack_validation(stack, focus, msg):
    with pytest.raises(ValueError, match=msg):
        check_stack(stack, focus)


def test_depth_metrics_by_hand():
    gt = np.full((10, 10), 2.0)
    pred = np.full((10, 10), 2.0)
    pred[0, :] = 3.0  # 10 % of the pixels off by 1 m
    m = depth_metrics(pred, gt)
    assert m["rmse"] == pytest.approx(math.sqrt(0.1))
    assert m["abs_rel"] == pytest.approx(0.1 * 0.5)
    assert m["sqr_rel"] == pytest.approx(0.1 * 1.0 / 2.0)
    assert m["log_rmse"] == pytest.approx(math.sqrt(0.1) * math.log(1.5))
    assert m["delta1"] == pytest.approx(90.0) and m["delta2"] == pytest.approx(100.0)
    flat = depth_metrics(gt + 0.1, gt)  # a constant offset has zero Hessian: no bump
    assert flat["bump"] == pytest.approx(0.0, abs=1e-9)
    valid = np.ones_like(gt, bool)
    valid[0, :] = False
    assert depth_metrics(pred, gt, valid)["rmse"] == 0.0
    with pytest.raises(ValueError, match="no valid"):
        depth_metrics(pred, np.zeros_like(gt))
    assert spearman(np.arange(5), np.arange(5) ** 2) == pytest.approx(1.0)


def _tiny_cfg(**kw):
    return FocalModelConfig(
        img_hw=(32, 32), dim=32, depth=4, heads=2, dec_ch=16, stem_ch=16, early_ch=4, **kw
    )


def test_model_runs_any_stack_length_and_size():
    torch.manual_seed(0)
    m = FocDepthFormer(_tiny_cfg()).eval()
    for n in (1, 2, 5, 10):
        x = torch.rand(2, n, 3, 32, 48)
        f = torch.linspace(0.7, 3.5, n).repeat(2, 1)
        y = m(x, f)
        assert y.shape == (2, 1, 32, 48) and torch.isfinite(y).all() and (y > 0).all()
    with pytest.raises(ValueError, match="multiple of 16"):
        m(torch.rand(1, 2, 3, 30, 32), torch.ones(1, 2))


def test_ablation_variants_build_and_differ_in_structure():
    full = FocDepthFormer(_tiny_cfg())
    no_lstm = FocDepthFormer(_tiny_cfg(lstm=False))
    single = FocDepthFormer(_tiny_cfg(multiscale=False))
    assert full.fusion is not None and no_lstm.fusion is None
    assert len(full.stem.branches) == 3 and len(single.stem.branches) == 1
    x, f = torch.rand(1, 3, 3, 32, 32), torch.tensor([[0.8, 1.5, 3.0]])
    assert no_lstm(x, f).shape == single(x, f).shape == (1, 1, 32, 32)


def test_stack_lstm_gates_tokens_by_norm():
    """Tokens under the RMS threshold skip the LSTM; a position never activated gets the
    average of its tokens; an activated one gets the max-pooled LSTM outputs."""
    torch.manual_seed(0)
    lstm = StackLSTM(8, 0.4)
    tok = torch.zeros(1, 3, 2, 8)
    tok[0, :, 0] = 0.1 * torch.arange(1, 4).view(3, 1)  # position 0: RMS 0.1..0.3 < 0.4
    tok[0, :, 1] = torch.randn(3, 8) * 2  # position 1: active
    fused, act = lstm(tok)
    assert not act[0, :, 0].any() and act[0, :, 1].all()
    assert torch.allclose(fused[0, 0], tok[0, :, 0].mean(0))
    h, c = torch.zeros(1, 8), torch.zeros(1, 8)
    outs = []
    for i in range(3):
        h, c = lstm.cell(tok[0, i, 1][None], (h, c))
        outs.append(h)
    assert torch.allclose(fused[0, 1], torch.stack(outs).max(0).values[0], atol=1e-6)


def test_loss_terms():
    gt = torch.rand(2, 1, 16, 16) + 1.0
    v = torch.ones_like(gt)
    loss, parts = focal_loss(gt.clone(), gt, v, 0.2, "abs")
    assert float(loss) == pytest.approx(0.0, abs=1e-5)  # perfect prediction: both terms 0
    smooth = torch.full_like(gt, 1.5)
    la, _ = focal_loss(smooth, gt, v, 0.2, "abs")
    ls, _ = focal_loss(smooth, gt, v, 0.2, "signed")
    ln, _ = focal_loss(smooth, gt, v, 0.2, "none")
    assert float(la) > float(ln)  # |log ratio| penalises the over-smooth prediction
    assert float(ls) < float(ln)  # the printed signed form *rewards* it (why we use |·|)
    v[:, :, :8] = 0  # invalid pixels do not count
    bad = gt.clone()
    bad[:, :, :8] = 100.0
    assert float(focal_loss(bad, gt, v, 0.0, "none")[0]) == pytest.approx(0.0, abs=1e-6)


def test_tiny_training_lowers_the_loss(tmp_path, monkeypatch):
    """A few steps on a handful of procedural stacks: the loss goes down; config,
    checkpoint and manifest are written and the manifest's sha256 is checked on load."""
    from offline_geometry.common.manifest import ManifestError
    from offline_geometry.focal_depth import train as T
    from offline_geometry.focal_depth.data import StackSpec, make_stack

    rng = np.random.default_rng(0)
    spec = StackSpec(n_slices=4)
    stacks = []
    for _ in range(3):
        img, d = synth.procedural_scene(rng, (48, 48))
        stacks.append(make_stack(img, d, spec, rng, True))
    bank = {
        "images": np.stack([s.images for s in stacks]),
        "focus": np.stack([s.focus for s in stacks]),
        "depth": np.stack([s.depth for s in stacks]),
        "valid": np.stack([s.valid for s in stacks]),
    }
    cfg = T.FocalTrainConfig(
        crop=(32, 32), batch=3, steps=40, lr=2e-3, ckpt_every=20, cache_dir="",
        model={"dim": 32, "depth": 4, "heads": 2, "dec_ch": 16, "stem_ch": 16, "early_ch": 4},
    )  # fmt: skip
    monkeypatch.setattr(T, "training_bank", lambda *a, **k: bank)
    s = T.train(cfg, tmp_path, progress=False)
    hist = torch.load(tmp_path / "ckpt_last.pt", weights_only=False)["history"]
    assert np.mean(hist[-10:]) < np.mean(hist[:10])
    assert s["steps"] == 40 and (tmp_path / "config.json").exists()
    m = load_model(tmp_path / "final.pt")
    assert isinstance(m, FocDepthFormer)
    # a run started from shipped (FP16-stored) weights begins where they left off
    shipped = tmp_path / "ship" / "w.pt"
    T.ship_weights(tmp_path, shipped)
    cfg.init_weights, cfg.steps, cfg.lr = str(shipped), 1, 0.0
    T.train(cfg, tmp_path / "init", resume=False, progress=False)
    a = torch.load(shipped)
    b = torch.load(tmp_path / "init" / "final.pt")
    assert all(torch.equal(a[k].float(), b[k]) for k in a if a[k].is_floating_point())
    (tmp_path / "final.pt").write_bytes((tmp_path / "final.pt").read_bytes() + b"x")
    with pytest.raises(ManifestError, match="sha256"):
        load_model(tmp_path / "final.pt")


def test_nan_depth_in_training_data_is_masked_not_learnt():
    from offline_geometry.focal_depth.data import StackSpec, make_stack

    rng = np.random.default_rng(0)
    img, d = synth.procedural_scene(rng, (32, 32))
    d = d.astype(np.float32)
    d[:4] = np.nan
    s = make_stack(img, d, StackSpec(n_slices=3), rng, True, "nan test")
    assert not s.valid[:4].any() and s.valid[4:].all() and np.isfinite(s.depth).all()
    d[:] = np.nan
    with pytest.raises(ValueError, match="nan test: only 0% of the depth is valid"):
        make_stack(img, d, StackSpec(n_slices=3), rng, True, "nan test")


def _write_stack(folder: Path, n=4, size=(48, 64), sizes=None):
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    img, d = synth.procedural_scene(rng, size)
    fd = synth.focus_distances(n, 0.7, 3.5)
    st = synth.synth_stack(img, d, fd, synth.ThinLens(0.05, 1.4, 0.05 / 175.0))
    for i, s in enumerate(st):
        im = (s[..., ::-1] * 255).astype(np.uint8)
        if sizes and i == 1:
            im = cv2.resize(im, sizes)
        cv2.imwrite(str(folder / f"{i:02d}.png"), im)
    return fd


def test_cli_classical_writes_depth_png_and_npy(tmp_path):
    import cv2

    from offline_geometry.cli import main

    fd = _write_stack(tmp_path / "stack")
    (tmp_path / "f.txt").write_text("\n".join(f"{v:.6f}" for v in fd) + "\n")
    out = tmp_path / "o" / "D.png"
    rc = main(
        ["focal-depth", str(tmp_path / "stack"), "--focus-distances", str(tmp_path / "f.txt"),
         "--method", "classical", "--out", str(out), "--aif", str(tmp_path / "aif.png"), "--json"]
    )  # fmt: skip
    assert rc == 0
    png = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    npy = np.load(out.with_suffix(".npy"))
    assert png.dtype == np.uint16 and npy.dtype == np.float32 and png.shape == npy.shape == (48, 64)
    assert np.allclose(png / 1000.0, npy, atol=6e-4)
    assert 0.6 < npy.min() and npy.max() < 3.6 and (tmp_path / "aif.png").exists()


@pytest.mark.parametrize(
    "case,msg",
    [
        ("one", "at least 2 slices"),
        ("sizes", "differs from"),
        ("missing", "no focus-distance file"),
        ("short", "4 slices but 3 focus distances"),
        ("unsorted", "strictly monotonic"),
        ("text", "not a number"),
    ],
)
def test_cli_bad_input_exits_2_with_the_reason(tmp_path, capsys, case, msg):
    from offline_geometry.cli import main

    stack = tmp_path / "stack"
    fd = _write_stack(
        stack, n=1 if case == "one" else 4, sizes=(40, 30) if case == "sizes" else None
    )
    vals = [f"{v}" for v in fd]
    if case == "short":
        vals = vals[:3]
    if case == "unsorted":
        vals[1], vals[2] = vals[2], vals[1]
    if case == "text":
        vals[0] = "near"
    f = tmp_path / "f.txt"
    if case != "missing":
        f.write_text("\n".join(vals))
    rc = main(["focal-depth", str(stack), "--focus-distances", str(f), "--method", "classical",
               "--out", str(tmp_path / "D.png")])  # fmt: skip
    assert rc == 2
    assert msg in capsys.readouterr().err


@pytest.mark.skipif(not SEVEN.exists(), reason="../shared/data/rgbd_7scenes is absent")
def test_7scenes_stacks_respect_the_split():
    from offline_geometry.focal_depth import data as D

    assert list(D.TRAIN_FRAMES) == list(range(150)) and list(D.HELD_OUT_FRAMES) == list(
        range(150, 200)
    )
    s = D.held_out_stacks(D.StackSpec(), frames=[150])[0]
    assert s.images.shape == (10, 144, 192, 3) and s.source == "7scenes frame 150"
    assert 0.7 < s.valid.mean() < 1.0  # Kinect holes are masked


def test_focus_pool_soft_argmax_follows_the_sharpest_slice():
    """With the explicit focus measure peaked at slice k, the pooled dioptre is slice k's."""
    from offline_geometry.focal_depth.model import FocusPool

    pool = FocusPool(4, energy=True)
    feats = torch.zeros(1, 5, 4, 6, 6)
    dpt = torch.tensor([[1.4, 1.0, 0.7, 0.5, 0.3]])
    energy = torch.zeros(1, 5, 1, 6, 6)
    energy[0, 3] = 2.0
    _, e = pool(feats, dpt, energy)
    assert torch.allclose(e, torch.full_like(e, 0.5), atol=1e-3)


def test_untrained_model_starts_as_depth_from_focus():
    """At initialisation the output is the soft-argmax depth from focus (zero residual):
    on a two-plane textured scene it already separates the planes."""
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    img = rng.uniform(0, 1, (64, 96, 3)).astype(np.float32)
    depth = np.where(np.arange(96)[None, :] < 48, 1.0, 2.5) * np.ones((64, 1))
    fd = synth.focus_distances(10, 0.7, 3.5)
    st = synth.synth_stack(img, depth, fd, synth.ThinLens(0.05, 1.4, 0.05 / 175.0))
    m = FocDepthFormer(_tiny_cfg(focus_window=7)).eval()
    x = torch.from_numpy(st).permute(0, 3, 1, 2)[None]
    with torch.no_grad():
        y = m(x, torch.from_numpy(fd).float()[None])[0, 0].numpy()
    assert np.median(y[8:-8, 8:40]) < 1.4 and np.median(y[8:-8, 56:-8]) > 1.9


def test_parabolic_prior_is_the_classical_method_and_the_untrained_model_returns_it():
    """prior="parabolic": at initialisation (zero residual) the model's depth is the
    classical argmax + parabolic depth from focus at full resolution, pixel for pixel away
    from the border (only the box filter's border handling differs); one slice gives its
    own focus distance, two slices the sharper one's."""
    from offline_geometry.focal_depth.model import parabolic_prior

    torch.manual_seed(0)
    rng = np.random.default_rng(2)
    img = rng.uniform(0, 1, (48, 64, 3)).astype(np.float32)
    depth = np.where(np.arange(64)[None, :] < 32, 1.1, 2.2) * np.ones((48, 1))
    depth = depth + 0.3 * np.linspace(0, 1, 48)[:, None]  # a ramp between the slices
    fd = synth.focus_distances(8, 0.7, 3.5)
    st = synth.synth_stack(img, depth, fd, synth.ThinLens(0.05, 1.4, 0.05 / 175.0))
    ref = depth_from_focus(st, fd, window=7).depth
    m = FocDepthFormer(_tiny_cfg(focus_window=7, prior="parabolic")).eval()
    x = torch.from_numpy(st).permute(0, 3, 1, 2)[None]
    with torch.no_grad():
        y = m(x, torch.from_numpy(fd).float()[None])[0, 0].numpy()
    inner = (slice(4, -4), slice(4, -4))
    assert np.allclose(y[inner], ref[inner], rtol=1e-4)
    assert len(np.unique(np.round(ref[inner], 3))) > 8  # refined between slices, not snapped
    dpt = 1.0 / torch.from_numpy(fd).float()[None]
    one = parabolic_prior(x[:, 2:3], dpt[:, 2:3], 7)
    assert torch.allclose(one, dpt[0, 2].expand_as(one))
    two = parabolic_prior(x[:, [1, 6]], dpt[:, [1, 6]], 7)[0, 0].numpy()
    near_one = np.minimum(np.abs(two - float(dpt[0, 1])), np.abs(two - float(dpt[0, 6])))
    assert near_one[inner].max() < 1e-6
    with pytest.raises(ValueError, match="prior must be soft or parabolic"):
        FocalModelConfig(prior="hard")


def test_shipped_model_loads_and_runs_through_the_cli(tmp_path, capsys):
    """The shipped FP16 weights, their manifest (sha256, config, data, metrics), and the
    former method end to end on a small stack of another size and length."""
    from offline_geometry.cli import main
    from offline_geometry.common.manifest import read_manifest
    from offline_geometry.focal_depth.model import SHIPPED

    if not SHIPPED.exists():
        pytest.skip("no shipped FocDepthFormer weights")
    man = read_manifest(SHIPPED)
    assert SHIPPED.stat().st_size <= 10 * 1024 * 1024
    assert "150-199 held out" in man["data"] and man["training"]["stored"] == "float16"
    assert man["metrics"]["held_out_n10"]["former"]["n_images"] == 50
    fd = _write_stack(tmp_path / "stack", n=5, size=(60, 80))
    (tmp_path / "f.txt").write_text("\n".join(f"{v:.6f}" for v in fd[::-1]) + "\n")  # far→near
    out = tmp_path / "D.png"
    rc = main(["focal-depth", str(tmp_path / "stack_rev"), "--focus-distances",
               str(tmp_path / "f.txt"), "--out", str(out)])  # fmt: skip
    assert rc == 2  # no such folder
    capsys.readouterr()
    import shutil

    (tmp_path / "stack_rev").mkdir()
    for i, f in enumerate(sorted((tmp_path / "stack").iterdir())[::-1]):
        shutil.copy(f, tmp_path / "stack_rev" / f"{i:02d}.png")
    rc = main(["focal-depth", str(tmp_path / "stack_rev"), "--focus-distances",
               str(tmp_path / "f.txt"), "--out", str(out), "--json"])  # fmt: skip
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    d = np.load(out.with_suffix(".npy"))
    assert d.shape == (60, 80) and np.isfinite(d).all() and rep["slices"] == 5
    assert 0.3 < d.min() and d.max() < 6.0
    # the classical method runs beside it as a check; 5 slices: too few to warn on
    assert -1.0 <= rep["agreement_with_classical"] <= 1.0 and "warning" not in rep


def test_the_former_is_checked_against_the_classical_method():
    """agreement: Spearman on the composite's textured pixels (1 for the same ranking, −1
    reversed, flat regions ignored); the warning below AGREE_MIN names the fix."""
    from offline_geometry.focal_depth.infer import (
        AGREE_MIN,
        agreement,
        disagreement_warning,
        textured,
    )

    rng = np.random.default_rng(0)
    aif = np.zeros((60, 80, 3), np.float32)
    aif[:, 40:] = rng.random((60, 40, 3))  # texture on the right half only
    tex = textured(aif)
    assert tex[:, 45:75].mean() > 0.5 and tex[:, :30].mean() == 0.0
    depth = 1.0 + rng.random((60, 80))
    assert agreement(depth, depth, aif) == pytest.approx(1.0)
    assert agreement(depth, 3.0 - depth, aif) == pytest.approx(-1.0)
    assert agreement(np.ones((60, 80)), depth, aif) is None  # a constant map ranks nothing
    assert agreement(depth[:1, :2], depth[:1, :2], aif[:1, :2]) is None  # too few pixels
    assert disagreement_warning(AGREE_MIN + 0.01, 10) is None
    assert disagreement_warning(None, 10) is None
    assert disagreement_warning(0.3, 5) is None  # too few slices to judge by
    w = disagreement_warning(0.3, 10, "these stacks", "--focal-method classical")
    assert "Spearman 0.30" in w and "these stacks" in w and w.endswith("--focal-method classical")


def test_training_config_errors(tmp_path):
    from offline_geometry.focal_depth.train import FocalTrainConfig, load_config, main

    p = tmp_path / "c.toml"
    p.write_text("minutes = 1.0\nbogus = 3\n")
    with pytest.raises(ValueError, match=r"unknown keys \['bogus'\]"):
        load_config(str(p))
    p.write_text("minutes = [\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_config(str(p))
    assert main(["--out", str(tmp_path / "o"), "--config", str(p)]) == 2
    with pytest.raises(ValueError, match="sharpness"):
        FocalTrainConfig(sharpness="printed")
    shipped = Path(__file__).resolve().parents[2] / "offline_geometry/focal_depth/configs"
    for c in shipped.glob("*.toml"):
        cfg = load_config(str(c))
        cfg.model_config()  # every named config builds (the thesis's included)


def test_cli_hands_benchmark_options_to_the_benchmark(tmp_path, capsys):
    from offline_geometry.cli import main

    rc = main(["bench-focal", "--weights", str(tmp_path / "none.pt"), "--out", str(tmp_path)])
    assert rc == 2
    assert "weights not found" in capsys.readouterr().err
