"""The skyline reference's offset loop (estimation/ref_offset.py)."""

from __future__ import annotations

import numpy as np

from firmware_app.estimation.ref_offset import ReferenceOffset


def test_a_gap_in_the_frames_is_not_a_full_step_toward_one_measurement():
    """20 Hz frames with the absolute level reading a constant offset of 10 mrad, then the
    skyline out of view for 2 s, then one frame 40 mrad off (a gust in the IMU's level).
    That one frame moves the offset by one frame's share, as any other frame would; it
    used to move it all the way (the gain grew with the gap, up to 1)."""
    ref = ReferenceOffset()
    tau = 3.0
    t = 0
    for _ in range(800):  # 40 s: the loop has settled on 10 mrad
        ref.track(t, (0.010, 0.0), (0.0, 0.0, 1e-4), tau)
        t += 50_000_000
    assert abs(ref.offset[0] - 0.010) < 1e-4
    t += 2_000_000_000  # out of view
    before = ref.offset.copy()
    ref.track(t, (0.050, 0.0), (0.0, 0.0, 1e-4), tau)
    step = abs(ref.offset[0] - before[0])
    assert step < 0.04 * 0.1  # one frame of a 3 s loop: 2·dt/τ of the 40 mrad, not all of it
    assert np.all(np.isfinite(ref.offset)) and ref.var >= 0.0


def test_the_loop_follows_a_ramp_without_lag():
    """A reference drifting by parallax (0.1 mrad/s) is followed with no steady lag."""
    ref = ReferenceOffset()
    for k in range(1200):  # 60 s at 20 Hz
        t = k * 50_000_000
        ref.track(t, (1e-4 * t * 1e-9, 0.0), (0.0, 0.0, 1e-4), 3.0)
    assert abs(ref.offset[0] - 1e-4 * 59.95) < 2e-5
    assert abs(ref.drift[0] - 1e-4) < 1e-5


def _frames(ref: ReferenceOffset, seconds: float, tau: float, corr_s: float, noise, t0=0):
    """20 Hz frames: the skyline reads its reference's true offset, 60 mrad (the bank an
    unaided IMU's level held when the reference was taken), against an absolute level
    with white noise of 20 mrad."""
    t = t0
    for k in range(int(seconds * 20)):
        ref.track(t, (0.060, 0.0), (noise[k], 0.0, 0.02**2), tau, corr_s)
        t += 50_000_000
    return t


def test_an_unsure_reference_is_corrected_at_its_kalman_gain():
    """A reference 60 mrad off whose variance says so (0.064²): with REF_CORR_S the
    offset is within 10 mrad of the truth after 2 s; the loop alone (τ 20 s) has removed
    less than a fifth of it. A reference whose variance is small (a hand-over at a sure
    estimate) goes at the loop's pace either way."""
    noise = np.random.default_rng(3).normal(0.0, 0.02, 200)
    kf, loop, sure = ReferenceOffset(), ReferenceOffset(), ReferenceOffset()
    for r, var in ((kf, 0.064**2), (loop, 0.064**2), (sure, 1e-8)):
        r.restart(var, chained=True)
    _frames(kf, 2.0, 20.0, 1.0, noise)
    _frames(loop, 2.0, 20.0, 0.0, noise)
    _frames(sure, 2.0, 20.0, 1.0, noise)
    assert abs(kf.offset[0] - 0.060) < 0.010
    assert loop.offset[0] < 0.2 * 0.060
    assert sure.offset[0] < 0.2 * 0.060
    # the variance came down with the evidence, and says so
    assert kf.var < 0.1 * 0.064**2 and np.isfinite(kf.var)


def test_the_kalman_gain_hands_back_to_the_loop():
    """Once the offset's variance is down to what the loop's gain stands for, the loop
    takes over: after 60 s with REF_CORR_S the offset steps no more than the loop's gain
    (2·dt/τ) of a measurement's error."""
    noise = np.random.default_rng(4).normal(0.0, 0.02, 1201)
    ref = ReferenceOffset()
    ref.restart(0.064**2, chained=True)
    t = _frames(ref, 60.0, 20.0, 1.0, noise)
    before = ref.offset.copy()
    ref.track(t, (0.060 + 0.05, 0.0), (0.0, 0.0, 0.02**2), 20.0, 1.0)
    assert abs(ref.offset[0] - before[0]) <= 2 * 0.05 / 20.0 * 0.05 + 1e-4
