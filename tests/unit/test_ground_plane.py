import math

import numpy as np
import pytest

from firmware_app.estimation.ground_plane import (
    GroundParams,
    attitude_from_line,
    ground_observation,
    horizon_dip,
)
from firmware_app.estimation.skyline import SkylineTracker
from tests.unit.test_skyline import CAM, _prob, horizon_mask


def test_dip_hand_values():
    assert horizon_dip(300.0) == pytest.approx(math.sqrt(2 * 300 / 6_371_000), rel=1e-3)
    assert horizon_dip(300.0) == pytest.approx(0.0097, abs=1e-4)
    assert horizon_dip(500.0, model=1, flat_r_m=150_000) == pytest.approx(math.atan(500 / 150_000))


@pytest.mark.parametrize(
    "roll_deg, pitch_deg, h", [(0, 0, 400), (12, 4, 800), (-20, -6, 1500), (30, 10, 350)]
)
def test_absolute_attitude_from_a_dipped_horizon(roll_deg, pitch_deg, h):
    rng = np.random.default_rng(0)
    roll, pitch = math.radians(roll_deg), math.radians(pitch_deg)
    dip = horizon_dip(h)
    prob = _prob(horizon_mask(roll, pitch, eps=-dip))  # the visible horizon, below horizontal
    fit = SkylineTracker(CAM).fit(0, prob, None, rng)
    r, p = attitude_from_line(fit, CAM, dip)
    assert math.degrees(r) == pytest.approx(roll_deg, abs=0.15)
    assert math.degrees(p) == pytest.approx(pitch_deg, abs=0.15)
    r0, p0 = attitude_from_line(fit, CAM, 0.0)  # without the dip correction: pitch biased
    assert abs(math.degrees(p0 - pitch) + math.degrees(dip)) < 0.2


def test_gated_below_min_altitude_and_without_a_line():
    rng = np.random.default_rng(1)
    fit = SkylineTracker(CAM).fit(0, _prob(horizon_mask(0.0, 0.0)), None, rng)
    assert not ground_observation(0, fit, CAM, 100.0).valid
    assert not ground_observation(0, None, CAM, 900.0).valid
    obs = ground_observation(0, fit, CAM, 900.0, GroundParams(dip_model=1))
    assert obs.valid and obs.var_rad2 >= GroundParams().var_floor
