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


class _Backend:
    """A vision backend whose results are released as given (VisionScheduler's interface)."""

    providers, missing, errors, last_error = ("cpu",), (), 0, ""

    def __init__(self) -> None:
        self.out: list = []

    def take_notice(self):
        return None

    def released(self, tick: int) -> list:
        out, self.out = self.out, []
        return out


def _result(frame_ns: int):
    from types import SimpleNamespace

    from firmware_app.records import SkyObservation

    sky = SkyObservation(frame_ns, "skyline", 0.0, 0.0, 1e-6, True, 50)
    return SimpleNamespace(
        seg_reason="", camera=None, flow=None, skyline=sky, ground=None, fit=None, t_ns=frame_ns
    )


def test_results_older_than_the_gyro_history_are_said_when_they_start_and_stop():
    said = []
    table = build_param_table()
    backend = _Backend()
    front = VisionFrontEnd(backend, table, np.random.default_rng(0), lambda *a: said.append(a))
    fusion = Fusion()
    rng = np.random.default_rng(0)
    keep = fusion.hist.keep_ns
    for k in range(400):  # 4 s of IMU
        fusion.on_imu(k * 10_000_000, (0.0, 0.0, 0.0), 0.01, 0.0, 0.0, 0.0, rng)
    now = 399 * 10_000_000
    backend.out = [_result(now - keep // 2)]
    front.update(0, now, fusion, rng, None)
    assert front.too_old == 0 and not said
    backend.out = [_result(now - keep - 300_000_000), _result(now - keep - 250_000_000)]
    front.update(1, now, fusion, rng, None)
    assert front.too_old == 2
    assert len(said) == 1 and said[0][1].name == "WARNING"
    assert "2.30 s old" in said[0][2] and "not fused" in said[0][2]
    backend.out = [_result(now - 100_000_000)]
    front.update(2, now, fusion, rng, None)
    assert len(said) == 2 and said[1][1].name == "NOTICE" and "fused again" in said[1][2]
