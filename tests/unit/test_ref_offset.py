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
