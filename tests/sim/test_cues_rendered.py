"""Both vision cues on masks rendered by the simulator (MuJoCo's segmentation render: sky
is the pixels no geometry covers) at known camera attitudes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_app.estimation.geometry import PinholeCamera
from firmware_app.estimation.ground_plane import GroundParams, ground_observation
from firmware_app.estimation.skyline import SkylineTracker
from skyline_sim.hil import run_scenario
from skyline_sim.scenario import parse_scenario

POSES = [(0.0, 0.0), (12.0, 0.0), (-20.0, 4.0), (6.0, -5.0)]  # (roll, pitch) deg


def _render(terrain: str, alt: float):
    """Hold mode, the base stepping through POSES (2 s each); the GT mask and the true
    camera attitude at the end of each step."""
    kf = []
    for i, (r, p) in enumerate(POSES):
        kf += [[2.0 * i + 0.3, r, p, 0.0], [2.0 * i + 2.0, r, p, 0.0]]
    sc = parse_scenario(
        {
            "scenario": {"name": "cues", "duration_s": 2.0 * len(POSES), "seed": 3},
            "motion": {"keyframes": kf},
            "vehicle": {"altitude_m": alt},
            "world": {"terrain": terrain, "terrain_seed": 7, "clouds": 0.0, "haze": 0.2},
            "control": {"mode": "hold"},
            "camera": {"enabled": True, "width": 320, "height": 240, "rate_hz": 20},
            "params": {"FUS_VISION": 0},
        }
    )
    shots = []

    def grab(tick, app, world):
        if tick % 400 == 399:
            tr = world.truth_sample()
            shots.append((world.camera.sky_mask(), tr.cam_roll_rad, tr.cam_pitch_rad))

    run_scenario(sc, camera=True, on_tick=grab)
    return shots


@pytest.fixture(scope="module")
def mountain_shots():
    return _render("mountains", 400.0)


def test_skyline_cue_on_rendered_mountain_masks(mountain_shots):
    shots = mountain_shots
    cam = PinholeCamera.from_fovy(math.radians(48.8), 320, 240)
    trk = SkylineTracker(cam)
    rng = np.random.default_rng(0)
    ref_mask, r0, p0 = shots[0]
    trk.set_reference(trk.fit(0, ref_mask.astype(np.float32), None, rng), r0, p0, None)
    for k, (mask, r, p) in enumerate(shots[1:], 1):
        trk.state.history.clear()
        obs = trk.observe(k, mask.astype(np.float32), None, rng)
        assert obs.valid
        # Curved mountain skylines bias a straight-line fit: a rolled view sees another
        # part of the ridge. Within a degree on these poses (bench/skyline_bias.py).
        assert math.degrees(abs(obs.roll_rad - r)) < 1.0, (k, obs.roll_rad, r)
        assert math.degrees(abs(obs.pitch_rad - p)) < 1.0, (k, obs.pitch_rad, p)


def test_ground_cue_on_rendered_flat_world_masks():
    shots = _render("flat", 600.0)
    cam = PinholeCamera.from_fovy(math.radians(48.8), 320, 240)
    trk = SkylineTracker(cam)
    rng = np.random.default_rng(0)
    gp = GroundParams(dip_model=1)  # the simulator's world is a flat disk
    for mask, r, p in shots:
        fit = trk.fit(0, mask.astype(np.float32), None, rng)
        obs = ground_observation(0, fit, cam, 600.0, gp)
        assert obs.valid
        assert math.degrees(abs(obs.roll_rad - r)) < 0.3, (obs.roll_rad, r)
        assert math.degrees(abs(obs.pitch_rad - p)) < 0.3, (obs.pitch_rad, p)
    # Below GND_MIN_ALT the cue does not run.
    assert not ground_observation(0, fit, cam, 200.0, gp).valid


def test_ground_cue_refuses_a_mountain_skyline(mountain_shots):
    shots = mountain_shots
    cam = PinholeCamera.from_fovy(math.radians(48.8), 320, 240)
    trk = SkylineTracker(cam)
    rng = np.random.default_rng(0)
    refused = 0
    for mask, _r, _p in shots:
        fit = trk.fit(0, mask.astype(np.float32), None, rng)
        refused += not ground_observation(0, fit, cam, 400.0, GroundParams(dip_model=1)).valid
    assert refused >= len(shots) - 1  # curved boundary: not the flat horizon
