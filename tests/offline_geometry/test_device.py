"""`--device cpu|cuda[:N]|auto` (issue 37): the choice, its refusals, and the commands
that take it, on this CPU machine. Where torch sees a GPU the refusal tests do not apply."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from offline_geometry.common import se3
from offline_geometry.common.device import DeviceError, pick_device

NO_CUDA = not torch.cuda.is_available()


def test_pick_device():
    assert pick_device("cpu") == torch.device("cpu")
    assert pick_device("auto") == torch.device("cuda" if not NO_CUDA else "cpu")
    assert pick_device(None) == pick_device("auto")
    with pytest.raises(DeviceError, match="expected one of"):
        pick_device("tpu")


@pytest.mark.skipif(not NO_CUDA, reason="a GPU is visible")
def test_cuda_is_refused_with_the_reason_where_there_is_none(tmp_path, capsys):
    with pytest.raises(DeviceError, match="use cpu or auto"):
        pick_device("cuda")
    from offline_geometry.cli import main
    from offline_geometry.registration.train import main as train_main

    assert train_main(["--out", str(tmp_path / "o"), "--steps", "1", "--device", "cuda"]) == 2
    assert "--device cuda" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # refused before anything was written
    pts = np.random.default_rng(0).uniform(-1, 1, (500, 3))
    np.save(tmp_path / "a.npy", pts)
    for args in (
        ["register", str(tmp_path / "a.npy"), str(tmp_path / "a.npy"), "--method", "surfel"],
        ["reconstruct-points", str(tmp_path / "a.npy"), "--out", str(tmp_path / "m.ply")],
    ):
        assert main([*args, "--device", "cuda"]) == 2
        assert "--device cuda" in capsys.readouterr().err


def test_register_and_focal_depth_run_on_the_cpu_when_asked(tmp_path, capsys):
    from offline_geometry.cli import main
    from tests.offline_geometry.test_registration_basics import _box

    box = _box(np.random.default_rng(1)) * np.array([1.0, 0.6, 0.3])  # unequal faces
    T = se3.make_T(se3.axis_angle_to_rotmat([0, 0, 1], math.radians(10)), [0.05, 0, 0])
    np.save(tmp_path / "t.npy", box)
    np.save(tmp_path / "s.npy", se3.transform(np.linalg.inv(T), box))
    rc = main(
        ["register", str(tmp_path / "s.npy"), str(tmp_path / "t.npy"), "--method", "surfel+icp",
         "--device", "cpu", "--json"]
    )  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["converged"]
    assert se3.rotation_error_deg(T[:3, :3], np.array(out["T"])[:3, :3]) < 1.0
    from tests.offline_geometry.test_focal_depth import _write_stack

    fd = _write_stack(tmp_path / "stack")
    (tmp_path / "f.txt").write_text("\n".join(f"{v:.6f}" for v in fd) + "\n")
    rc = main(
        ["focal-depth", str(tmp_path / "stack"), "--focus-distances", str(tmp_path / "f.txt"),
         "--method", "former", "--out", str(tmp_path / "D.png"), "--device", "cpu", "--json"]
    )  # fmt: skip
    assert rc == 0 and np.isfinite(np.load(tmp_path / "D.npy")).all()


def test_the_points_sdf_fit_takes_a_device(tmp_path, capsys):
    from offline_geometry.cli import main

    rng = np.random.default_rng(2)
    d = rng.normal(size=(800, 3))
    pts = d / np.linalg.norm(d, axis=1, keepdims=True) * 0.3  # a sphere, normals outward
    np.save(tmp_path / "s.npy", np.c_[pts, pts / 0.3])
    rc = main(
        ["reconstruct-points", str(tmp_path / "s.npy"), "--out", str(tmp_path / "m.ply"),
         "--iters", "30", "--resolution", "24", "--device", "cpu", "--json"]
    )  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["device"] == "cpu" and (tmp_path / "m.ply").exists()
