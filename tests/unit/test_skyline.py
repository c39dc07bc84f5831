import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from firmware_app.estimation.geometry import PinholeCamera
from firmware_app.estimation.skyline import SkylineTracker, clean_mask

CAM = PinholeCamera.from_fovy(math.radians(48.8), 320, 240)
SHARED = Path(__file__).resolve().parents[3] / "shared" / "data" / "horizon_uav"


def horizon_mask(roll, pitch, eps=0.0, cam=CAM, ss=4):
    """Sky where the pixel ray points above elevation eps (supersampled, so soft edges)."""
    h, w = cam.height * ss, cam.width * ss
    v, u = np.mgrid[0:h, 0:w]
    u = (u + 0.5) / ss - 0.5
    v = (v + 0.5) / ss - 0.5
    # line: (v - cy) = -tan φ (u - cx) - f tan(θ + ε) / cos φ ; sky above it
    line = -math.tan(roll) * (u - cam.cx) - cam.fy * math.tan(pitch + eps) / math.cos(roll)
    sky = (v - cam.cy) < line
    return cv2.resize(sky.astype(np.float32), (cam.width, cam.height), interpolation=cv2.INTER_AREA)


def _prob(full, hw=(128, 128)):
    return cv2.resize(full, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def test_analytic_masks_give_back_roll_and_pitch():
    rng = np.random.default_rng(0)
    trk = SkylineTracker(CAM)
    ref = trk.fit(0, _prob(horizon_mask(0.0, 0.0)), None, rng)
    trk.set_reference(ref, 0.0, 0.0, None)
    for k, (r, p) in enumerate([(10, 5), (-25, -8), (40, 12), (3, -15)]):
        obs = trk.observe(
            (k + 1) * 50_000_000, _prob(horizon_mask(math.radians(r), math.radians(p))), None, rng
        )
        assert obs.valid
        assert math.degrees(obs.roll_rad) == pytest.approx(r, abs=0.15)
        assert math.degrees(obs.pitch_rad) == pytest.approx(p, abs=0.15)
        assert 0 < obs.var_rad2 < 1e-3
        trk.state.history.clear()  # large jumps between test frames: no prediction


def test_clouds_aircraft_and_dark_corners_do_not_break_it():
    rng = np.random.default_rng(1)
    trk = SkylineTracker(CAM)
    trk.set_reference(trk.fit(0, _prob(horizon_mask(0.0, 0.0)), None, rng), 0.0, 0.0, None)
    full = horizon_mask(math.radians(12), math.radians(4))
    full[20:40, 150:190] = 0.0  # a dark cloud / aircraft in the sky
    full[0:15, 0:25] = 0.0  # vignetted corner touching the top edge
    full[200:215, 60:100] = 1.0  # a bright lake in the ground
    obs = trk.observe(1, _prob(full), None, rng)
    assert obs.valid
    assert math.degrees(obs.roll_rad) == pytest.approx(12, abs=0.3)
    assert math.degrees(obs.pitch_rad) == pytest.approx(4, abs=0.3)


def test_clean_mask_keeps_top_sky_and_main_ground():
    m = np.zeros((50, 50), bool)
    m[:20] = True
    m[5:8, 10:15] = False  # hole in the sky
    m[40:45, 5:10] = True  # sky blob inside the ground
    c = clean_mask(m)
    assert c[:20].all() and not c[20:].any()


def test_prediction_band_rejects_a_jump_and_baro_compensation():
    rng = np.random.default_rng(2)
    trk = SkylineTracker(CAM)
    trk.set_reference(
        trk.fit(0, _prob(horizon_mask(0.0, 0.0, eps=0.02)), None, rng), 0.0, 0.0, 100.0
    )
    # The camera climbs 250 m: a skyline at D = 5 km drops by atan(250/5000).
    drop = math.atan(250.0 / trk.params.dist_m)
    obs = trk.observe(1, _prob(horizon_mask(0.0, 0.0, eps=0.02 - drop)), None, rng, alt_m=350.0)
    assert abs(obs.pitch_rad) < 2e-3  # compensated: the camera did not pitch
    # Frames at a steady 2°/s roll; then a mask whose line jumps by 30° is outside the band.
    for k in range(3):
        trk.observe(10 + k, _prob(horizon_mask(math.radians(0.1 * k), 0.0, eps=0.02)), None, rng)
    bad = trk.observe(13, _prob(horizon_mask(math.radians(30.0), 0.0, eps=0.02)), None, rng)
    assert not bad.valid


def test_no_horizon_is_invalid():
    rng = np.random.default_rng(3)
    trk = SkylineTracker(CAM)
    trk.set_reference(trk.fit(0, _prob(horizon_mask(0.0, 0.0)), None, rng), 0.0, 0.0, None)
    assert not trk.observe(1, np.ones((128, 128), np.float32), None, rng).valid
    assert not trk.observe(2, np.zeros((128, 128), np.float32), None, rng).valid


def test_refinement_on_the_full_resolution_image():
    rng = np.random.default_rng(4)
    trk = SkylineTracker(CAM)
    full = horizon_mask(math.radians(7), math.radians(3))
    gray = (60 + 150 * full).astype(np.uint8)  # bright sky, dark ground
    coarse = _prob(full, (32, 32))  # a very coarse mask
    f1 = trk.fit(0, coarse, None, rng)
    f2 = trk.fit(0, coarse, gray, rng)
    truth = -math.tan(math.radians(7))
    assert abs(f2.m - truth) <= abs(f1.m - truth) + 1e-3
    assert abs(math.degrees(math.atan(f2.m) - math.atan(truth))) < 0.3


@pytest.mark.skipif(not SHARED.exists(), reason="../shared/data/horizon_uav is absent")
def test_real_horizon_uav_skyline_roll_on_gt_and_segmenter_masks():
    """Skyline roll on the real test split against atan(slope): median ≤ 0.3° on the
    ground-truth masks (geometry), ≤ 1.0° on the shipped segmenter's masks."""
    from firmware_app.estimation.segmenter import Segmenter
    from skyline_tools.horizon_skyline import roll_errors, summary

    gt = summary(roll_errors(SHARED))
    assert gt["n"] == 381 and gt["median_deg"] <= 0.3, gt
    seg = summary(roll_errors(SHARED, Segmenter()))
    assert seg["median_deg"] <= 1.0, seg


def ridge_mask(roll, pitch, yaw=0.0, cam=CAM, ss=2):
    """A mountain ridge at infinity: sky where the ray's elevation is above
    ε(azimuth) = 2° + 1.5° sin 3α + 0.8° sin(7α + 1) (pure geometry, no renderer)."""
    from firmware_app.estimation.geometry import R_BODY_CAM, euler_zyx_to_rotmat

    h, w = cam.height * ss, cam.width * ss
    v, u = np.mgrid[0:h, 0:w]
    u = (u + 0.5) / ss - 0.5
    v = (v + 0.5) / ss - 0.5
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)
    d = rays @ (euler_zyx_to_rotmat(yaw, pitch, roll) @ R_BODY_CAM).T  # world (ENU)
    az = np.arctan2(d[..., 1], d[..., 0])
    el = np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1]))
    ridge = np.radians(2.0 + 1.5 * np.sin(3 * az) + 0.8 * np.sin(7 * az + 1.0))
    sky = (el > ridge).astype(np.float32)
    return cv2.resize(sky, (cam.width, cam.height), interpolation=cv2.INTER_AREA)


@pytest.mark.parametrize("roll_deg,pitch_deg", [(10.0, 0.0), (-25.0, 3.0), (5.0, -4.0)])
def test_curve_registration_removes_the_ridge_bias_of_the_line_model(roll_deg, pitch_deg):
    """Registering the skyline curve (SKY_MODE 1) recovers the attitude on a curved ridge,
    where the thesis's straight-line model (SKY_MODE 0) can be biased."""
    from firmware_app.estimation.skyline import SkylineParams

    rng = np.random.default_rng(0)
    r, p = math.radians(roll_deg), math.radians(pitch_deg)
    errs = {}
    for mode in (0, 1):
        trk = SkylineTracker(CAM, SkylineParams(mode=mode))
        trk.set_reference(trk.fit(0, ridge_mask(0.0, 0.0), None, rng), 0.0, 0.0, None)
        obs = trk.observe(1, ridge_mask(r, p), None, rng)
        assert obs.valid
        errs[mode] = max(abs(obs.roll_rad - r), abs(obs.pitch_rad - p))
    assert math.degrees(errs[1]) < 0.05, math.degrees(errs[1])
    # (The line model's error here depends on which part of this ridge the pose sees;
    # bench/skyline_bias.py compares the two on rendered mountains: 0.22-0.32° vs 0.03°.)


def test_the_skyline_is_reacquired_after_leaving_the_view():
    """Pitched until the skyline left the image for a second, then back: the constant-rate
    prediction must not lock it out."""
    rng = np.random.default_rng(0)
    trk = SkylineTracker(CAM)
    trk.set_reference(trk.fit(0, _prob(horizon_mask(0.0, 0.0)), None, rng), 0.0, 0.0, None)
    ms = 1_000_000
    for k, pitch in enumerate([0.0, 0.05, 0.10]):  # moving at 1 rad/s: a steep prediction
        assert trk.observe(k * 50 * ms, _prob(horizon_mask(0.0, pitch)), None, rng).valid
    gone = np.ones((128, 128), np.float32)  # all sky: no boundary
    assert not trk.observe(200 * ms, gone, None, rng).valid
    back = trk.observe(1200 * ms, _prob(horizon_mask(0.0, -0.05)), None, rng)
    assert back.valid and back.pitch_rad == pytest.approx(-0.05, abs=2e-3)


def test_a_short_piece_of_skyline_is_not_a_fit():
    """A skyline leaving the top of the view leaves a short piece: refused (SKY_MIN_SPAN)."""
    m = horizon_mask(0.0, 0.0)
    m[:, int(0.4 * m.shape[1]) :] = 0.0  # ground (or no sky at the top) right of 40 %
    assert SkylineTracker(CAM).fit(0, _prob(m), None, np.random.default_rng(0)) is None


def test_the_registration_measures_the_heading_change_the_imu_misses():
    """The IMU's heading drifts (no magnetometer): here it reports 40 % of a 9° turn. The
    registration's own heading change (heading_since_reference) follows the view, so the
    roll and pitch stay right, and the reference is handed over once the view, not the
    IMU, has turned past SKY_MAX_YAW."""
    from firmware_app.estimation.skyline import SkylineParams, heading_since_reference

    rng = np.random.default_rng(0)
    trk = SkylineTracker(CAM, SkylineParams(mode=1, max_yaw=math.radians(5.0)))
    trk.set_reference(trk.fit(0, ridge_mask(0.0, 0.0), None, rng), 0.0, 0.0, None, 0.0)
    ms = 1_000_000
    turned_at = None
    for k in range(1, 10):
        yaw = math.radians(1.0 * k)  # the view's true heading change
        roll, pitch = math.radians(3.0) * math.sin(k), math.radians(2.0) * math.cos(k)
        imu_yaw = 0.4 * yaw
        obs = trk.observe(k * 50 * ms, ridge_mask(roll, pitch, yaw), None, rng, None, imu_yaw)
        if not obs.valid:
            turned_at = k
            break
        assert abs(obs.roll_rad - roll) < math.radians(0.05), (k, obs.roll_rad, roll)
        assert abs(obs.pitch_rad - pitch) < math.radians(0.05), (k, obs.pitch_rad, pitch)
        dpsi = heading_since_reference(trk.state, imu_yaw)
        assert dpsi == pytest.approx(yaw, abs=math.radians(0.3))
    assert turned_at == 6  # the view at 6°, while the IMU said 2.4°
