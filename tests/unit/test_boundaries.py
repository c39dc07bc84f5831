"""Architecture guards: firmware never imports mujoco; algorithms never import I/O."""

import ast
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def _files(sub: str):
    return sorted((ROOT / sub).rglob("*.py"))


def test_firmware_never_imports_mujoco():
    bad = {
        str(f): m
        for f in _files("firmware_app")
        for m in _imports(f)
        if m.split(".")[0] == "mujoco"
    }
    assert not bad, bad


@pytest.mark.parametrize("pkg", ["firmware_app/estimation", "firmware_app/control"])
def test_algorithms_import_no_io(pkg):
    banned = (
        "firmware_app.drivers",
        "firmware_app.telemetry",
        "pymavlink",
        "mujoco",
        "sim",
        "serial",
        "smbus2",
        "dynamixel_sdk",
        "cv2",
        "onnxruntime",
    )
    allowed_cv2 = {"segmenter.py", "skyline.py", "ground_plane.py"}  # image processing (issues 4-5)
    bad = {}
    for f in _files(pkg):
        for m in _imports(f):
            if any(m == b or m.startswith(b + ".") for b in banned):
                if m in ("cv2", "onnxruntime") and f.name in allowed_cv2:
                    continue
                bad[str(f)] = m
    assert not bad, bad


def test_ruff_banned_time_and_random_apis():
    ruff = shutil.which("ruff") or str(ROOT / ".venv" / "bin" / "ruff")
    if not Path(ruff).exists():
        pytest.skip("ruff is not installed")
    r = subprocess.run(
        [ruff, "check", "--select", "TID251", "--output-format", "concise", str(ROOT)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_ruff_catches_a_banned_call(tmp_path):
    """The rule is live: a time.sleep in firmware code is flagged."""
    ruff = shutil.which("ruff") or str(ROOT / ".venv" / "bin" / "ruff")
    if not Path(ruff).exists():
        pytest.skip("ruff is not installed")
    f = ROOT / "firmware_app" / "_tmp_banned_probe.py"
    f.write_text("import time\n\ntime.sleep(1)\n")
    try:
        r = subprocess.run(
            [ruff, "check", "--select", "TID251", "--output-format", "concise", str(f)],
            capture_output=True,
            text=True,
            cwd=ROOT,
        )
    finally:
        f.unlink()
    assert r.returncode != 0 and "TID251" in r.stdout
