import math

import numpy as np
import pytest

from firmware_app.estimation.geometry import euler_zyx_to_rotmat, quat_to_euler_zyx
from firmware_app.estimation.madgwick import Madgwick, MadgwickParams

G = 9.80665


def test_static_tilt_converges_from_a_wrong_start():
    f = Madgwick(MadgwickParams(beta=0.1))
    f.reset(np.array([1.0, 0.0, 0.0, 0.0]))
    R = euler_zyx_to_rotmat(0.0, math.radians(12.0), math.radians(-20.0))
    acc = R.T @ [0, 0, G]
    for _ in range(3000):
        f.update(np.zeros(3), acc, 0.01)
    roll, pitch = f.roll_pitch()
    assert roll == pytest.approx(math.radians(-20.0), abs=1e-3)
    assert pitch == pytest.approx(math.radians(12.0), abs=1e-3)


def test_first_sample_levels_the_filter():
    f = Madgwick()
    R = euler_zyx_to_rotmat(0.0, -0.3, 0.4)
    f.update(np.zeros(3), R.T @ [0, 0, G], 0.01)
    roll, pitch = f.roll_pitch()
    assert roll == pytest.approx(0.4, abs=2e-3) and pitch == pytest.approx(-0.3, abs=2e-3)


def test_pure_gyro_integration_matches_the_rotation():
    f = Madgwick(MadgwickParams(beta=0.0))
    f.reset(np.array([1.0, 0.0, 0.0, 0.0]))
    for _ in range(100):
        f.update(np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, G]), 0.01)  # 0.5 rad/s yaw, 1 s
    yaw, _, _ = quat_to_euler_zyx(f.state.q)
    assert yaw == pytest.approx(0.5, abs=1e-4)


def test_non_finite_input_is_skipped():
    f = Madgwick()
    f.update(np.zeros(3), np.array([0, 0, G]), 0.01)
    q = f.state.q.copy()
    f.update(np.array([np.nan, 0, 0]), np.array([0, 0, G]), 0.01)
    f.update(np.zeros(3), np.array([0, 0, G]), -1.0)
    np.testing.assert_array_equal(f.state.q, q)


def test_acceleration_rejection_gate():
    f = Madgwick(MadgwickParams(beta=0.5, acc_rej=1.0))
    f.reset(np.array([1.0, 0.0, 0.0, 0.0]))
    for _ in range(100):  # a 2 g lateral kick would tilt the estimate; the gate ignores it
        f.update(np.zeros(3), np.array([2 * G, 0.0, G]), 0.01)
    roll, pitch = f.roll_pitch()
    assert abs(roll) < 1e-9 and abs(pitch) < 1e-9
