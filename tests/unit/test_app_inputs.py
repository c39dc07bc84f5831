"""The app never lets a non-finite IMU sample into the estimator (the BNO055's int16
registers cannot hold one, but a replayed log or another driver can)."""

from __future__ import annotations

import math

import numpy as np

from firmware_app.app import GimbalApp, build_param_table, health_change_text
from firmware_app.board import Board
from firmware_app.clock import SimClock
from firmware_app.records import HEALTH_IMU, ImuSample


class _Imu:
    def __init__(self, clock, bad):
        self.clock, self.bad = clock, bad

    def read(self):
        t = self.clock.now_ns()
        if self.bad(t):
            return ImuSample(t, (math.nan, 0.0, 0.0), (0.0, math.inf, 9.81))
        return ImuSample(t, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81))


def test_non_finite_imu_samples_are_rejected_and_reported():
    clock = SimClock(0)
    imu = _Imu(clock, lambda t: 1e9 <= t < 2e9)
    board = Board("replay", clock, imu, None, None, None, None, np.random.default_rng(0))
    app = GimbalApp(board, build_param_table())
    for tick in range(600):
        clock.set_ns(tick * 5_000_000)
        rec = app.step(tick)
        if 1.2e9 < tick * 5_000_000 < 2e9:
            assert rec.health & HEALTH_IMU  # no valid sample: estimator invalid
        if rec.estimate is not None:
            assert math.isfinite(rec.estimate.roll_rad) and math.isfinite(rec.estimate.pitch_rad)
    assert any("non-finite sample rejected" in m for m in app.status.messages)
    assert not app.status.health & HEALTH_IMU  # good samples again: recovered
    assert health_change_text(0x00, 0x21) == "+IMU +ESTIMATOR"
    assert health_change_text(0x61, 0x40) == "-IMU -ESTIMATOR"
