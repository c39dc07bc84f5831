import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_app.estimation.particle_filter import (
    ParticleFilter,
    PfParams,
    fuse_gaussians,
    gravity_distance,
    omegas,
)


def test_fused_mean_has_the_delta_f_factor():
    mu, var = fuse_gaussians(np.array([0.1, 0.0]), 0.01, np.array([0.3, 0.0]), 0.03)
    assert var == pytest.approx(0.0075)
    assert mu[0] == pytest.approx(0.0075 * (0.1 / 0.01 + 0.3 / 0.03))  # = 0.15
    assert mu[0] == pytest.approx(0.15)


def test_gravity_distance():
    d = gravity_distance(np.array([[0.0, 0.0], [0.1, 0.0], [0.0, -0.2]]), (0.0, 0.0))
    np.testing.assert_allclose(d, [0.0, 0.1, 0.2], atol=1e-12)


def _run(seed, steps=200, truth=(0.15, -0.08), imu_bias=(0.02, -0.01)):
    rng = np.random.default_rng(seed)
    pf = ParticleFilter(PfParams(n=300))
    pf.reset(0.0, 0.0, rng, spread=0.1)
    r, p = truth
    for k in range(steps):
        # Static camera, but the IMU increments drift (a biased gyro integral).
        pf.predict(imu_bias[0] * 0.01, imu_bias[1] * 0.01, 0.01, rng)
        if k % 5 == 0:  # vision at 20 Hz: two cues of different quality
            cues = [
                (r + rng.normal(0, 0.004), p + rng.normal(0, 0.004), 0.004**2),
                (r + rng.normal(0, 0.01), p + rng.normal(0, 0.01), 0.01**2),
            ]
            pf.update(cues, rng)
    return pf.estimate()


def test_known_case_converges_despite_a_drifting_imu():
    roll, pitch, cov = _run(0)
    assert roll == pytest.approx(0.15, abs=0.005) and pitch == pytest.approx(-0.08, abs=0.005)
    assert np.all(np.linalg.eigvalsh(cov) >= 0) and np.sqrt(np.trace(cov)) < 0.02


def test_fixed_seed_gives_identical_output():
    a, b, c = _run(7), _run(7), _run(8)
    assert a[0] == b[0] and a[1] == b[1] and np.array_equal(a[2], b[2])
    assert (a[0], a[1]) != (c[0], c[1])


def test_particles_are_born_on_their_cells_and_stay_within_limits():
    rng = np.random.default_rng(1)
    p = PfParams(n=200, lim=0.5, spawn=0.2)
    pf = ParticleFilter(p)
    pf.reset(0.45, -0.45, rng, spread=0.3)
    s = pf.state
    om = omegas(p)[s.level][:, None]
    np.testing.assert_allclose(s.x / om, np.round(s.x / om), atol=1e-6)  # Ω1 centres
    for _ in range(20):
        pf.predict(0.05, -0.05, 0.01, rng)
        pf.update([(0.6, -0.6, 1e-4)], rng)
        born = s.born_s == s.t_s  # children of this update: centres of Ω2 cells
        assert born.any() and np.all(s.level[born] == 2)  # (resampling may copy some)
        om = omegas(p)[s.level[born]][:, None]
        np.testing.assert_allclose(s.x[born] / om, np.round(s.x[born] / om), atol=1e-6)
    assert np.all(np.abs(s.x) <= 0.5 + 1e-12)
    assert set(np.unique(s.level)) <= {1, 2, 3}


finite = st.floats(-3.0, 3.0)


@given(
    st.lists(
        st.tuples(finite, finite, st.floats(1e-8, 1.0), finite, finite), min_size=1, max_size=30
    ),
    st.integers(0, 2**31),
)
@settings(max_examples=100, deadline=None)
def test_output_is_finite_with_psd_covariance_for_any_finite_input(seq, seed):
    rng = np.random.default_rng(seed)
    pf = ParticleFilter(PfParams(n=64))
    pf.reset(0.0, 0.0, rng)
    for r, p, var, dr, dp in seq:
        pf.predict(dr * 0.01, dp * 0.01, 0.01, rng)
        pf.update([(r, p, var)], rng)
        roll, pitch, cov = pf.estimate()
        assert math.isfinite(roll) and math.isfinite(pitch) and np.all(np.isfinite(cov))
        assert np.all(np.linalg.eigvalsh(cov) >= -1e-12)
