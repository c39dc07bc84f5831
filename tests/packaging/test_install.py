"""What a user installs: the wheel's top-level packages, and fresh virtual environments
with the `cpu` and `geometry` extras (issue 36).

The wheel is built once (without build isolation: setuptools is in the test venv) and
installed, with its extras, into a new venv that sees none of the project's checkout: the
commands run from a temporary directory, so nothing imports the source tree by accident.
Dependencies come from pip's usual sources (its cache after `make test`'s install).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]

TOP_LEVEL = {
    "skyline_gimbal",
    "skyline_common",
    "firmware_app",
    "skyline_sim",
    "skyline_tools",
    "offline_geometry",
}
DATA_FILES = (
    "firmware_app/models/skyseg_fp16.onnx",
    "skyline_sim/mujoco_gimbal.xml",
    "skyline_sim/scenarios/demo.toml",
    "skyline_sim/campaigns/protocol.toml",
    "skyline_tools/train_seg/configs/shipped.toml",
)
SCRIPTS = {
    "skyline-gimbal",
    "skyline-firmware",
    "skyline-sim",
    "skyline-geometry",
    "skyline-train-seg",
}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    had_build = (ROOT / "build").exists()
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(out),
            str(ROOT),
        ],
        capture_output=True,
        text=True,
    )
    if not had_build:  # setuptools builds in the checkout: leave it as it was
        shutil.rmtree(ROOT / "build", ignore_errors=True)
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = out.glob("skyline_gimbal-*.whl")
    return whl


def test_the_wheel_has_only_project_named_top_level_packages(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
        assert tops == TOP_LEVEL, tops  # no `sim`, `tools`, `tests` or `bench`
        (top_level,) = [n for n in names if n.endswith(".dist-info/top_level.txt")] or [None]
        if top_level:
            assert set(z.read(top_level).decode().split()) == TOP_LEVEL
        for f in DATA_FILES:
            assert f in names, f
        (ep,) = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
        scripts = {
            line.split("=")[0].strip() for line in z.read(ep).decode().splitlines() if "=" in line
        }
        assert SCRIPTS <= scripts, scripts


def _run(cmd: list[str], cwd: Path, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_fresh_venv_with_cpu_then_geometry_extras(wheel, tmp_path):
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py, bindir = env_dir / "bin" / "python", env_dir / "bin"
    work = tmp_path / "work"
    work.mkdir()

    r = _run([str(py), "-m", "pip", "install", "--quiet", f"{wheel}[cpu]"], work)
    assert r.returncode == 0, r.stderr[-3000:]
    r = _run([str(bindir / "skyline-gimbal"), "--version"], work, 120)
    assert r.returncode == 0 and r.stdout.startswith("skyline-gimbal "), r.stdout + r.stderr
    r = _run([str(bindir / "skyline-gimbal"), "run", "--board", "hw", "--help"], work, 120)
    assert r.returncode == 0 and "--board" in r.stdout, r.stdout + r.stderr
    # the firmware's runtime is importable without the simulator's extras (no mujoco)
    r = _run([str(py), "-c", "import firmware_app.app, onnxruntime, cv2; import mujoco"], work)
    assert r.returncode != 0 and "No module named 'mujoco'" in r.stderr, r.stderr

    r = _run([str(py), "-m", "pip", "install", "--quiet", f"{wheel}[geometry]"], work)
    assert r.returncode == 0, r.stderr[-3000:]
    rng = np.random.default_rng(3)
    # a small, non-symmetric surface: a bumpy patch and a wall, 0.3 m across
    u = rng.uniform(-0.15, 0.15, (3000, 2))
    floor = np.c_[u, 0.02 * np.sin(20 * u[:, 0]) * np.cos(13 * u[:, 1])]
    wall = np.c_[u[:1500, 0], np.full(1500, 0.15), 0.1 + 0.5 * u[:1500, 1]]
    src = np.r_[floor, wall]
    a = np.deg2rad(8.0)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    t = np.array([0.01, -0.005, 0.004])
    tgt = src @ R.T + t
    np.save(work / "src.npy", src.astype(np.float32))
    np.save(work / "tgt.npy", tgt.astype(np.float32))
    r = _run(
        [
            str(bindir / "skyline-geometry"),
            "register",
            "src.npy",
            "tgt.npy",
            "--method",
            "surfel+icp",  # the learned model: torch from the extra
            "--json",
        ],
        work,
        300,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    out = json.loads(r.stdout)
    assert out["converged"], out
    T = np.array(out["T"])
    assert np.abs(T[:3, :3] - R).max() < 0.02 and np.abs(T[:3, 3] - t).max() < 0.01, T
