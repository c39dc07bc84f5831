import math

import numpy as np
import pytest

from firmware_app.estimation.fusion import Fusion
from firmware_app.estimation.gyro_history import GyroHistory, carry_to_now
from firmware_app.estimation.particle_filter import PfParams
from firmware_app.records import SkyObservation


def test_gyro_history_delta_is_the_rotation_between_two_times():
    h = GyroHistory()
    for k in range(100):  # 0.5 rad/s about body x (roll) for 1 s
        h.add(k * 10_000_000, (0.5, 0.0, 0.0), 0.01)
    dR = h.delta(20_000_000, 70_000_000)
    ang = math.acos((np.trace(dR) - 1) / 2)
    assert ang == pytest.approx(0.5 * 0.05, abs=1e-9)  # 50 ms at 0.5 rad/s
    assert h.delta(-5_000_000_000, 70_000_000) is None  # older than the history


def test_late_measurement_is_carried_to_now():
    """A camera rolling at 0.3 rad/s; the frame was taken 150 ms ago at roll 0.10 rad.
    Carried by the gyro, the cue must say 0.10 + 0.3·0.15 = 0.145 rad now."""
    h = GyroHistory()
    for k in range(60):
        h.add(k * 5_000_000, (0.3, 0.0, 0.0), 0.005)
    t_now, t_frame = 59 * 5_000_000, 29 * 5_000_000
    r, p = carry_to_now(0.10, 0.02, 0.0, h.delta(t_frame, t_now))
    assert r == pytest.approx(0.10 + 0.3 * 0.15, abs=1e-6)
    assert p == pytest.approx(0.02, abs=2e-3)


def test_fusion_with_a_late_cue_tracks_a_rolling_camera():
    rng = np.random.default_rng(0)
    f = Fusion(PfParams(n=300))
    rate = 0.2  # rad/s, roll
    bias = 0.02  # the IMU estimate drifts by 0.02 rad/s
    lat = 20  # ticks of 5 ms: the cue describes the camera 100 ms ago
    for k in range(400):
        t = k * 5_000_000
        truth = rate * k * 0.005
        imu_roll = truth + bias * k * 0.005
        f.on_imu(t, (rate, 0.0, 0.0), 0.005, imu_roll, 0.0, 0.0, rng)
        if k % 10 == 0 and k >= lat:
            t_f = (k - lat) * 5_000_000
            obs = SkyObservation(t_f, "skyline", rate * (k - lat) * 0.005, 0.0, 0.003**2, True)
            f.on_cues([obs], rng)
    est = f.estimate()
    truth = rate * 399 * 0.005
    assert est.valid and est.roll_rad == pytest.approx(truth, abs=0.01)
    imu_err = bias * 399 * 0.005
    assert abs(est.roll_rad - truth) < 0.5 * imu_err  # better than the drifting IMU


def test_attitude_at_carries_the_estimate_back_to_a_frame_time():
    """A skyline re-reference takes the attitude of its frame's capture, not of now: a
    camera yawing at 0.14 rad/s (an 8 deg/s turn) and rolling at 0.1 rad/s was, 60 ms ago,
    at yaw - 0.0084 and roll - 0.006; beyond the gyro history there is no answer."""
    rng = np.random.default_rng(0)
    f = Fusion(PfParams(n=200))
    w = (0.1, 0.0, 0.14)
    for k in range(200):
        t = k * 5_000_000
        f.on_imu(t, w, 0.005, 0.0, 0.0, 0.14 * k * 0.005, rng)
    roll, pitch, _ = f.pf.estimate()
    r, p, y = f.attitude_at(f.t_ns - 60_000_000)
    assert y == pytest.approx(f.yaw - 0.14 * 0.06, abs=1e-3)
    assert r == pytest.approx(roll - 0.1 * 0.06, abs=1e-3)
    assert p == pytest.approx(pitch, abs=1e-3)
    assert f.attitude_at(f.t_ns - 10_000_000_000) is None


def test_imu_anchor_weakens_in_a_turn():
    """In a coordinated turn (yaw rate 0.14 rad/s at up to 25 m/s) the accelerometer's
    vertical is tilted by up to atan(v·w/g) ≈ 0.34 rad: the IMU's level, 0.3 rad off here,
    must not pull the fused roll off a skyline that says 0 (FUS_IMU_VMAX); with a fixed
    FUS_IMU_SIGMA it does, by σ_cue²/σ_imu² of the bank."""
    from firmware_app.estimation.fusion import FusionParams

    out = {}
    for vmax in (0.0, 25.0):
        rng = np.random.default_rng(1)
        f = Fusion(PfParams(n=300), FusionParams(imu_vmax=vmax))
        for k in range(600):
            t = k * 5_000_000
            f.on_imu(t, (0.0, 0.0, 0.14), 0.005, 0.3, 0.0, 0.14 * k * 0.005, rng)
            if k % 10 == 0 and k >= 20:
                f.on_cues(
                    [SkyObservation(t - 50_000_000, "skyline", 0.0, 0.0, 0.002**2, True)], rng
                )
        out[vmax] = abs(f.estimate().roll_rad)
    assert out[25.0] < 0.5e-3
    assert out[0.0] > 3 * out[25.0]


def test_innovation_gate_drops_an_outlier_and_restarts_on_persistent_disagreement():
    rng = np.random.default_rng(0)
    f = Fusion(PfParams(n=300))
    t = 0
    for k in range(200):  # a still camera at roll 0.1, skyline at 20 Hz
        t = k * 10_000_000
        f.on_imu(t, (0.0, 0.0, 0.0), 0.01, 0.1, 0.0, 0.0, rng)
        if k % 5 == 0:
            f.on_cues([SkyObservation(t, "skyline", 0.1, 0.0, 1e-6, True)], rng)
    f.on_cues([SkyObservation(t, "skyline", 0.14, 0.0, 1e-6, True)], rng)  # 2.3° off
    assert f.rejected == 1 and f.estimate().roll_rad == pytest.approx(0.1, abs=1e-3)
    for _ in range(f.params.gate_n):  # the world agrees on 0.14: restart there
        f.on_cues([SkyObservation(t, "skyline", 0.14, 0.0, 1e-6, True)], rng)
    assert f.restarts == 1 and f.estimate().roll_rad == pytest.approx(0.14, abs=3e-3)


def _lag_behind_cues(bias_tau: float, seed: int = 0):
    """A still camera whose gyro reads +2 mrad/s of pitch rate the calibration missed; the
    skyline (20 Hz, 60 ms late, 0.3 mrad noise) says level. Returns the fusion's mean pitch
    error over the last 20 s of 60 and its learnt bias."""
    from dataclasses import replace

    from firmware_app.estimation.fusion import FusionParams

    rng = np.random.default_rng(seed)
    f = Fusion(PfParams(), replace(FusionParams(), bias_tau=bias_tau))
    errs = []
    for k in range(12000):  # 5 ms ticks
        t = k * 5_000_000
        f.on_imu(t, (0.0, 0.002, 0.0), 0.005, 0.0, 0.0, 0.0, rng)
        if k % 10 == 0 and k >= 12:
            obs = SkyObservation(t - 60_000_000, "skyline", 0.0, rng.normal(0, 3e-4), 9e-8, True)
            f.on_cues([obs], rng)
        if k >= 8000:
            errs.append(f.estimate().pitch_rad)
    return float(np.mean(errs)), f.gyro_bias.copy()


def test_a_residual_gyro_bias_is_learnt_from_the_cues():
    """Without the integral term the filter sits behind the cues by bias × its response
    time; with it (FUS_BIAS_TAU) the bias is learnt and the mean error goes."""
    lag_off, b_off = _lag_behind_cues(0.0)
    lag_on, b_on = _lag_behind_cues(10.0)
    assert b_off[1] == 0.0
    assert b_on[1] == pytest.approx(0.002, rel=0.2)
    assert abs(lag_off) > 5e-5  # measurable without it ...
    assert abs(lag_on) < 0.3 * abs(lag_off)  # ... and mostly gone with it
