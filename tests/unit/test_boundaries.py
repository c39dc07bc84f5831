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
        "skyline_sim",
        "serial",
        "smbus2",
        "dynamixel_sdk",
        "cv2",
        "onnxruntime",
    )
    # image processing (issues 4-5; the optical flow, issue 33)
    allowed_cv2 = {"segmenter.py", "skyline.py", "ground_plane.py", "ground_flow.py"}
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


# ----- layers and cycles (docs/architecture.md, "Layers") --------------------------------
from tests.unit.import_graph import build_graph, cycles, layer_violations  # noqa: E402


def test_layers_import_one_way():
    """The firmware imports nothing from the simulator, the tools, the offline geometry or
    the benchmarks; the offline geometry nothing from the firmware; the simulator composes
    the firmware and nothing above it."""
    assert layer_violations(build_graph(ROOT)) == []


def test_the_project_has_no_import_cycle():
    assert cycles(build_graph(ROOT)) == []


def test_the_rules_catch_an_added_import_and_a_cycle(tmp_path):
    """The guards are live: a firmware module that imports the simulator, and two modules
    that import each other, are both reported."""
    for pkg in ("firmware_app", "skyline_sim", "offline_geometry"):
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "firmware_app" / "board.py").write_text("from skyline_sim.world import SimWorld\n")
    (tmp_path / "skyline_sim" / "world.py").write_text("import numpy\n")
    (tmp_path / "offline_geometry" / "a.py").write_text("from offline_geometry import b\n")
    (tmp_path / "offline_geometry" / "b.py").write_text(
        "def f():\n    from offline_geometry.a import g\n"
    )
    g = build_graph(tmp_path, ("firmware_app", "skyline_sim", "offline_geometry"))
    assert layer_violations(g) == ["firmware_app.board -> skyline_sim.world"]
    assert cycles(g) == [["offline_geometry.a", "offline_geometry.b"]]
