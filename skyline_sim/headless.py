"""Headless rendering: without a display MuJoCo renders through EGL (Mesa's llvmpipe on a
CPU, or the GPU's driver). Set before mujoco is first imported."""

from __future__ import annotations

import os


def headless_gl() -> None:
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
