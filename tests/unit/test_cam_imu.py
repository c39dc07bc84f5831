"""The online camera-IMU estimate (estimation/cam_imu.py) on synthetic motion with a known
stamp offset and camera yaw."""

from __future__ import annotations

import math

import numpy as np

from firmware_app.estimation.cam_imu import PARAMS, CameraImuEstimator, roll_pitch_from_up_vec
from firmware_app.estimation.geometry import euler_zyx_to_rotmat, rot_z
from firmware_app.estimation.gyro_history import GyroHistory


def _run(tau, yaw, amp=0.1, dur=60.0, seed=0, noise=0.05 * math.pi / 180):
    """IMU at 100 Hz on a body swinging in roll and pitch (amplitude `amp` rad per
    sinusoid), a camera at 20 Hz turned by `yaw` about the vertical, its frames stamped
    `tau` late with 2 ms jitter, the skyline's roll and pitch with `noise`."""
    rng = np.random.default_rng(seed)
    est = CameraImuEstimator(PARAMS.snapshot_class())
    hist = GyroHistory(2.0)
    f, ph = rng.uniform(0.05, 0.3, (2, 4)), rng.uniform(0, 2 * math.pi, (2, 4))

    def R(t):
        r, p = (sum(amp * math.sin(2 * math.pi * f[a, i] * t + ph[a, i]) for i in range(4))
                for a in (0, 1))  # fmt: skip
        return euler_zyx_to_rotmat(0.05 * t, p, r)

    E, dt, said = rot_z(yaw), 0.01, []
    for k in range(int(dur / dt)):
        t = k * dt
        W = R(t - dt).T @ R(t)  # the body rate over the sample
        hist.add(int(t * 1e9), np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0],
                                         W[1, 0] - W[0, 1]]) / (2 * dt), dt)  # fmt: skip
        if k % 5 == 0:
            r, p = roll_pitch_from_up_vec((R(t) @ E).T @ np.array([0.0, 0.0, 1.0]))
            stamp = int((t + tau + rng.normal(0, 0.002)) * 1e9)
            est.add_frame(stamp, r + rng.normal(0, noise), p + rng.normal(0, noise))
        if est.update(hist):
            said.append(t)
    return est, said


def test_stamp_offset_and_yaw_are_recovered_with_honest_uncertainty():
    for seed, (tau, yaw) in enumerate([(0.015, math.radians(0.8)), (-0.012, math.radians(-1.5))]):
        est, said = _run(tau, yaw, seed=seed)
        e = est.estimate()
        assert e.converged and len(said) == 1  # said once
        assert abs(e.dt_s - tau) < 2e-3 and abs(e.dt_s - tau) < 4 * e.dt_sd
        assert abs(e.yaw_rad - yaw) < math.radians(0.1)
        assert abs(e.yaw_rad - yaw) < 4 * e.yaw_sd
        # a cue through the estimate: the camera's roll and pitch in the IMU's axes
        u = rot_z(yaw) @ np.array([0.1, -0.05, 1.0])
        r, p = est.correct(*roll_pitch_from_up_vec(rot_z(yaw).T @ u))
        assert math.hypot(r - roll_pitch_from_up_vec(u)[0], p - roll_pitch_from_up_vec(u)[1]) < 1e-3


def test_a_still_camera_never_converges():
    est, said = _run(0.015, math.radians(0.8), amp=0.0)
    e = est.estimate()
    assert not e.converged and not said and e.dt_sd > 1e-3
