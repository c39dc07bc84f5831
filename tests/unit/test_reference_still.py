"""The first skyline reference is "level by procedure" only while the camera is still."""

from __future__ import annotations

import numpy as np

from firmware_app.estimation.fusion import Fusion
from firmware_app.param_table import build_param_table
from firmware_app.vision.front import VisionFrontEnd


def _front_and_fusion(rate_rad_s: float, seconds: float = 1.0):
    table = build_param_table()
    front = VisionFrontEnd(None, table, np.random.default_rng(0), lambda *a: None)
    fusion = Fusion()
    rng = np.random.default_rng(0)
    for k in range(int(seconds * 100)):
        fusion.on_imu(k * 10_000_000, (rate_rad_s, 0.0, 0.0), 0.01, 0.0, 0.0, 0.0, rng)
    return front, fusion


def test_a_camera_turning_at_the_first_reference_is_not_taken_for_level():
    # the thesis's 3 deg/s ramp (0.052 rad/s) and a mixed sequence's 0.1 rad/s: turning
    for rate in (0.052, 0.1):
        front, fusion = _front_and_fusion(rate)
        assert front._turning(fusion)
    # still: the gyro's noise and an uncalibrated offset of 1.3 deg/s (0.023 rad/s)
    for rate in (0.0, 0.023):
        front, fusion = _front_and_fusion(rate)
        assert not front._turning(fusion)
    # less than 0.5 s of history: the boot, taken as still
    front, fusion = _front_and_fusion(0.1, seconds=0.3)
    assert not front._turning(fusion)
