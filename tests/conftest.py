import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def sim_cache(tmp_path_factory):
    """One texture/scene cache per test session (scenes are pure functions of their config)."""
    return tmp_path_factory.mktemp("simcache")


@pytest.fixture
def tampered_copy(tmp_path):
    """copy(model_path) → a copy of the model, its `.json` manifest beside it, with one byte
    appended to the model: what a loader that checks the sha256 must refuse."""
    import shutil
    from pathlib import Path

    def copy(model: Path) -> Path:
        bad = tmp_path / f"tampered{model.suffix}"
        shutil.copy(model, bad)
        shutil.copy(model.with_suffix(".json"), bad.with_suffix(".json"))
        with open(bad, "ab") as f:
            f.write(b"\0")
        return bad

    return copy
