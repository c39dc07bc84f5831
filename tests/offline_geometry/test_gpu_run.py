"""bench/gpu_run.sh, dry-run on the CPU with tiny settings (issue 37): every stage runs
(surfels, registration training, FocDepthFormer training, the thesis-scale photometric
SDF fits), and the results land in one folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data"


def _gpu_run(out: Path, timeout: float, **env) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", str(ROOT / "bench" / "gpu_run.sh"), str(out)],
        cwd=ROOT,
        env=dict(os.environ, PY=sys.executable, DATA=str(DATA), **env),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.slow
def test_gpu_run_dry_run_on_the_cpu(tmp_path):
    r = _gpu_run(tmp_path / "out", 900, TINY="1", DEVICE="cpu")
    log = (
        (tmp_path / "out" / "run.log").read_text()
        if (tmp_path / "out" / "run.log").exists()
        else ""
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:] + log[-3000:]
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    for stage in ("registration", "focal_depth", "sdf"):
        assert res[stage].get("steps", 0) >= 1, (stage, res[stage], log[-3000:])
        assert res[stage].get("device") == "cpu", res[stage]
    for fit in ("wavelet_sdf", "sdf"):  # the photometric fits, scored against the mesh
        assert res["sdf"][fit]["iters"] == 2 and "chamfer" in res["sdf"][fit], res["sdf"][fit]
    assert "failed" not in log


def test_gpu_run_refuses_a_device_the_machine_lacks(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is visible")
    r = _gpu_run(tmp_path / "out", 120, DEVICE="cuda")
    assert r.returncode == 2 and "--device cuda" in r.stderr
