import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def sim_cache(tmp_path_factory):
    """One texture/scene cache per test session (scenes are pure functions of their config)."""
    return tmp_path_factory.mktemp("simcache")
