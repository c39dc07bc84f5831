"""The skyline panorama (firmware_app/estimation/panorama.py): loop closure on the stored
references, its parallax gate and its odometry."""

import math

import numpy as np
import pytest

from firmware_app.estimation.fusion import Fusion, FusionParams
from firmware_app.estimation.panorama import (
    Odometer,
    PanoramaParams,
    SkylinePanorama,
    skyline_elevation,
)
from firmware_app.estimation.particle_filter import PfParams
from firmware_app.estimation.skyline import SkylineTracker
from tests.unit.test_skyline import CAM, ridge_mask

S = 1_000_000_000
MAX_YAW = math.radians(5.0)
CAMERA = (CAM.fy, CAM.cx, CAM.cy, CAM.width)


class _Fit:
    """What the panorama reads of a skyline.LineFit: its boundary points (here near the
    image's centre column, where a row of pixels is one elevation)."""

    def __init__(self, elev_deg: float) -> None:
        v = CAM.cy - CAM.fy * math.tan(math.radians(elev_deg))
        self.boundary = np.c_[np.linspace(CAM.cx - 0.5, CAM.cx + 0.5, 21), np.full(21, v)]
        self.points = self.boundary


def _moving(pano: SkylinePanorama, t0: float, t1: float, v=(0.0, 0.0), sd=0.05) -> None:
    """Velocities at 2 Hz (the flow's keyframe interval) over [t0, t1] s."""
    for a in np.arange(t0, t1, 0.5):
        pano.velocity(int(a * S), int((a + 0.5) * S), v, sd)


def test_the_skyline_elevation_of_a_level_camera():
    assert skyline_elevation(CAMERA, _Fit(5.0).boundary, 0.0, 0.0) == pytest.approx(
        math.radians(5.0), abs=1e-6
    )
    # Pitched 2° nose down (FLU: positive about the left axis), the same pixels look 2° lower.
    assert skyline_elevation(CAMERA, _Fit(5.0).boundary, 0.0, math.radians(2.0)) == pytest.approx(
        math.radians(3.0), abs=1e-4
    )


def test_the_odometer_counts_each_interval_once():
    odo = Odometer()
    odo.advance(0, 1 * S, (2.0, 0.0), 0.1)
    odo.advance(S // 2, 2 * S, (2.0, 0.0), 0.1)  # overlaps the first half: only [1, 2] s
    assert odo.pos == pytest.approx([4.0, 0.0])
    assert odo.var == pytest.approx(2 * 0.1**2)
    odo.advance(0, S, (float("nan"), 0.0), 0.1)  # not a velocity: ignored
    assert odo.covered_ns == 2 * S and odo.fresh(3 * S, 1.5) and not odo.fresh(4 * S, 1.5)


def test_a_stored_reference_is_found_at_its_heading_and_the_chain_start_is_preferred():
    pano = SkylinePanorama()
    _moving(pano, 0.0, 1.0)
    first = pano.add(CAMERA, _Fit(3.0), 0.0, 0.0, 0.0, 100.0, 0, S, MAX_YAW)
    later = pano.add(CAMERA, _Fit(3.0), 0.01, 0.0, math.radians(6.0), 100.0, 1, S, MAX_YAW)
    _moving(pano, 1.0, 5.0)
    assert pano.find(math.radians(1.0), 5 * S, MAX_YAW) is first
    assert pano.find(math.radians(5.5), 5 * S, MAX_YAW) is later
    assert pano.find(math.radians(3.2), 5 * S, MAX_YAW) is None  # no stored view within 2.5°
    # The same bin: the lower depth stays.
    deeper = pano.add(CAMERA, _Fit(3.0), 0.02, 0.0, math.radians(0.5), 100.0, 4, 5 * S, MAX_YAW)
    assert pano.find(math.radians(0.4), 5 * S, MAX_YAW) is first
    assert deeper is not None  # still the current reference's entry, though not kept


def test_the_parallax_gate_follows_the_distance_flown_and_the_skyline_elevation():
    """tan|ε|·d/D ≤ PANO_PARALLAX: a 5° skyline is usable within ~34 m (1 mrad, 3 km), a
    0.5° sea horizon ten times as far."""
    pano = SkylinePanorama(PanoramaParams(parallax=0.001, dist_m=3000.0))
    _moving(pano, 0.0, 1.0)
    ridge = pano.add(CAMERA, _Fit(5.0), 0.0, 0.0, 0.0, 100.0, 0, S, MAX_YAW)
    sea = pano.add(CAMERA, _Fit(-0.5), 0.0, 0.0, math.radians(90.0), 100.0, 0, S, MAX_YAW)
    _moving(pano, 1.0, 3.0, v=(10.0, 0.0), sd=0.0)  # 20 m east
    assert pano.find(0.0, 3 * S, MAX_YAW) is ridge
    _moving(pano, 3.0, 5.0, v=(10.0, 0.0), sd=0.0)  # 40 m: past the ridge's 34 m
    assert pano.find(0.0, 5 * S, MAX_YAW) is None
    assert pano.parallax(ridge) == pytest.approx(math.tan(math.radians(5.0)) * 40 / 3000)
    assert pano.find(math.radians(90.0), 5 * S, MAX_YAW) is sea
    # The odometer's own uncertainty counts: a noisy velocity closes the gate sooner.
    noisy = SkylinePanorama(PanoramaParams(parallax=0.001, dist_m=3000.0))
    _moving(noisy, 0.0, 1.0)
    e = noisy.add(CAMERA, _Fit(5.0), 0.0, 0.0, 0.0, 100.0, 0, S, MAX_YAW)
    _moving(noisy, 1.0, 41.0, sd=5.0)  # standing still, by a velocity good to 5 m/s
    assert noisy.find(0.0, 41 * S, MAX_YAW) is None and noisy.parallax(e) > 0.001


def test_without_a_velocity_the_stored_references_are_dropped():
    """No velocity for longer than PANO_GAP_S: the position is unknown, nothing stored is
    used again (and nothing is stored until velocities come back); PANO_ON 2, a base that
    does not translate, needs none; PANO_ON 0 stores nothing."""
    pano = SkylinePanorama(PanoramaParams(gap_s=1.5))
    assert pano.add(CAMERA, _Fit(3.0), 0.0, 0.0, 0.0, None, 0, 0, MAX_YAW) is None
    _moving(pano, 0.0, 1.0)
    assert pano.add(CAMERA, _Fit(3.0), 0.0, 0.0, 0.0, None, 0, S, MAX_YAW) is not None
    assert pano.find(0.0, 2 * S, MAX_YAW) is not None
    assert pano.find(0.0, 3 * S, MAX_YAW) is None and pano.dropped == 1 and not pano.bins
    still = SkylinePanorama(PanoramaParams(on=2))
    e = still.add(CAMERA, _Fit(3.0), 0.0, 0.0, 0.0, None, 0, 0, MAX_YAW)
    assert still.find(0.0, 600 * S, MAX_YAW) is e
    off = SkylinePanorama(PanoramaParams(on=0))
    _moving(off, 0.0, 1.0)
    assert off.add(CAMERA, _Fit(3.0), 0.0, 0.0, 0.0, None, 0, S, MAX_YAW) is None


def test_returning_to_a_stored_reference_removes_the_chain_error():
    """A hover that turns out and back: the first reference is exact, the hand-over at 6°
    inherits a 0.5° roll error of the fused estimate. Back at 0°, registering against the
    new hand-over keeps that error; the panorama's stored first reference does not."""
    rng = np.random.default_rng(0)
    pano = SkylinePanorama(PanoramaParams(on=2))
    trk = SkylineTracker(CAM)
    fit0 = trk.fit(0, ridge_mask(0.0, 0.0, 0.0), None, rng)
    trk.set_reference(fit0, 0.0, 0.0, None, 0.0)
    pano.add(CAMERA, fit0, 0.0, 0.0, 0.0, None, 0, 0, MAX_YAW)
    err = math.radians(0.5)
    yaw1 = math.radians(6.0)
    trk.state.history.clear()
    fit1 = trk.fit(S, ridge_mask(0.0, 0.0, yaw1), None, rng)
    trk.set_reference(fit1, err, 0.0, None, yaw1)  # the fused roll was 0.5° off
    pano.add(CAMERA, fit1, err, 0.0, yaw1, None, 1, S, MAX_YAW)
    back = math.radians(2.0)
    truth = (math.radians(2.0), math.radians(-1.0))
    trk.state.history.clear()
    chained = trk.observe(2 * S, ridge_mask(*truth, back), None, rng, None, back)
    assert chained.valid and abs(chained.roll_rad - truth[0]) > math.radians(0.4)
    e = pano.find(back, 2 * S, MAX_YAW)
    assert e is not None and e.depth == 0
    trk.set_reference(e.fit, e.roll, e.pitch, e.alt_m, e.yaw)
    trk.state.history.clear()
    closed = trk.observe(2 * S, ridge_mask(*truth, back), None, rng, None, back)
    assert closed.valid
    assert abs(closed.roll_rad - truth[0]) < math.radians(0.05)
    assert abs(closed.pitch_rad - truth[1]) < math.radians(0.05)


def test_the_fusion_resumes_a_stored_references_offset():
    f = Fusion(PfParams(), FusionParams())
    f.ref.offset[:] = (0.01, -0.02)
    f.ref.drift[:] = (1e-4, 0.0)
    f.ref.var, f.ref.chained = 4e-6, True
    kept = f.ref.snapshot()
    f.new_reference("heading")
    assert np.all(f.ref.offset == 0.0)
    f.new_reference("panorama", kept)
    assert f.ref.offset == pytest.approx([0.01, -0.02])
    assert f.ref.drift == pytest.approx([1e-4, 0.0])
    assert f.ref.var == 4e-6 and f.ref.chained and f.ref.last_ns is None
    kept[0][0] = 9.0  # the snapshot is a copy, not the loop's arrays
    assert f.ref.offset[0] == pytest.approx(0.01)
