"""The fused level's fine stage (estimation/refine.py) and its place in the fusion."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from firmware_app.estimation.fusion import Fusion, FusionParams
from firmware_app.estimation.refine import FineLevel
from firmware_app.records import SkyObservation

DT = 0.01  # the fusion's IMU rate, 100 Hz
Q, QB = 0.004, 0.001


def _run_static(fine_level: FineLevel, offset, steps: int, cue_sd: float, rng, learn=True):
    """A still camera at (0, 0) whose gyro reads `offset` (rad/s, roll and pitch), with a
    cue every 5th step of standard deviation cue_sd, reported as 1 mrad."""
    for k in range(steps):
        fine_level.predict(offset[0] * DT, offset[1] * DT, DT, Q * Q * DT, QB * QB * DT)
        if k % 5 == 4:
            z = rng.normal(0.0, cue_sd, 2)
            fine_level.update(float(z[0]), float(z[1]), 1e-6, offsets=learn)


def test_a_gyro_offset_is_learnt_and_no_longer_moves_the_estimate():
    rng = np.random.default_rng(1)
    f = FineLevel()
    f.seed(0.0, 0.0, 1e-6, 0.005**2)
    _run_static(f, (0.004, -0.003), 6000, 2e-4, rng)  # 60 s
    assert abs(f.b_roll - 0.004) < 4e-4 and abs(f.b_pitch + 0.003) < 4e-4
    assert abs(f.roll) < 5e-4 and abs(f.pitch) < 5e-4
    (paa, pab), (pba, pbb) = f.p
    assert pab == pba and paa > 0 and pbb > 0 and paa * pbb - pab * pab > 0


def test_a_cue_that_may_not_teach_the_offsets_leaves_them_alone():
    """A chained skyline's error changes as its offset is tracked: a consider update moves
    the angles, not the offsets, and the covariance stays a covariance."""
    rng = np.random.default_rng(2)
    f = FineLevel()
    f.seed(0.0, 0.0, 1e-6, 0.005**2)
    _run_static(f, (0.004, 0.0), 3000, 2e-4, rng, learn=False)
    assert f.b_roll == 0.0 and f.b_pitch == 0.0
    assert abs(f.roll) < 2e-3  # the cues hold the angle against the uncorrected drift
    (paa, pab), (_, pbb) = f.p
    assert paa > 0 and pbb > 0 and paa * pbb - pab * pab > 0


def test_forgetting_the_offsets_starts_them_again_and_a_seed_keeps_them():
    rng = np.random.default_rng(3)
    f = FineLevel()
    f.seed(0.0, 0.0, 1e-6, 0.005**2)
    _run_static(f, (0.004, 0.0), 3000, 2e-4, rng)
    learnt = f.b_roll
    assert learnt > 0.003
    f.seed(0.01, 0.0, 1e-5, 0.005**2)  # the particles disagreed: the angles start again
    assert f.b_roll == learnt and f.roll == 0.01
    f.forget_offsets(0.005**2)  # the boot calibration removed a new offset
    assert f.b_roll == 0.0 and f.p[1][1] == 0.005**2 and f.p[0][1] == 0.0


def test_non_finite_inputs_change_nothing():
    f = FineLevel()
    f.update(0.0, 0.0, 1e-6)  # not seeded: ignored
    assert not f.ready
    f.seed(0.0, 0.0, 1e-6, 1e-6)
    before = (f.roll, f.pitch, [r[:] for r in f.p])
    f.update(math.nan, 0.0, 1e-6)
    f.update(0.0, 0.0, 0.0)
    f.predict(math.inf, 0.0, DT, 1e-8, 1e-8)
    assert (f.roll, f.pitch, f.p) == before
    f.seed(math.nan, 0.0, 1e-6, 1e-6)
    assert not f.ready


def _fusion_run(fine: int, seed: int = 0):
    """A still camera 20 mrad rolled, a gyro with a 3 mrad/s residual offset from 2 s on
    (the boot calibration done, gyro_epoch 1), a skyline good to 0.2 mrad at 20 Hz that
    reports 1 mrad; 30 s. The fused roll's RMSE over the last 20 s."""
    fu = dataclasses.replace(FusionParams(), fine=fine)
    f = Fusion(params=fu)
    rng = np.random.default_rng(seed)
    noise = np.random.default_rng(seed + 100)
    err = []
    for k in range(3000):
        t = k * 10_000_000
        epoch = int(k >= 200)
        off = 0.012 if epoch == 0 else 0.003  # the boot offset, then the residual
        gyro = (off + noise.normal(0, 2.4e-4 / math.sqrt(DT)), noise.normal(0, 1e-4), 0.0)
        f.on_imu(t, gyro, DT, 0.02, 0.0, 0.0, rng, gyro_epoch=epoch)
        if k % 5 == 0 and k >= 100:
            t_f = t - 60_000_000
            z = 0.02 + noise.normal(0, 2e-4)
            f.on_cues([SkyObservation(t_f, "skyline", z, 0.0, 1e-6, True)], rng)
        if k >= 1000:
            err.append(f.estimate().roll_rad - 0.02)
    return math.sqrt(np.mean(np.square(err)))


def test_the_fine_stage_beats_the_particles_and_the_cue_on_a_sharp_cue():
    """Where the cue is sharper than the particles' cells the particles' mean is noisier
    than the cue it fuses; the fine stage is not (docs/results/fusion_contract.md)."""
    pf = np.median([_fusion_run(0, s) for s in range(3)])
    fine = np.median([_fusion_run(1, s) for s in range(3)])
    assert fine < 2e-4  # the cue's own error
    assert fine < 0.7 * pf, (fine, pf)
