"""Optical-flow ground velocity (estimation/ground_flow.py) on frames of a textured plane
rendered exactly by homography: a camera looking at the horizon, flying and turning."""

from __future__ import annotations

import math

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from firmware_app.estimation.geometry import PinholeCamera  # noqa: E402
from firmware_app.estimation.ground_flow import (  # noqa: E402
    FlowParams,
    GroundFlow,
    camera_to_world,
)

W, H = 320, 240
CAM = PinholeCamera.from_fovy(math.radians(48.8), W, H)
TEX_M = 2.0  # m per texel
TEX_N = 3000  # texels a side: ±3 km


def _texture(flat: bool = False) -> np.ndarray:
    rng = np.random.default_rng(5)
    if flat:
        return np.full((TEX_N, TEX_N), 120, np.uint8)
    t = np.zeros((TEX_N, TEX_N), np.float32)
    for cells, amp in ((30, 60.0), (150, 40.0), (750, 25.0)):  # blobs of 100, 20, 4 m
        small = rng.random((cells, cells)).astype(np.float32)
        t += amp * cv2.resize(small, (TEX_N, TEX_N), interpolation=cv2.INTER_CUBIC)
    return np.clip(t, 0, 255).astype(np.uint8)


def _render(tex, pos, att):
    """The image of the ground plane z = 0 (texture centred on the origin) and its mask."""
    R_wc = camera_to_world(*att)
    A = np.array([[1.0, 0.0, -pos[0]], [0.0, 1.0, -pos[1]], [0.0, 0.0, -pos[2]]])
    T = np.array([[TEX_M, 0.0, -TEX_M * TEX_N / 2], [0.0, -TEX_M, TEX_M * TEX_N / 2], [0, 0, 1]])
    Hm = CAM.K @ R_wc.T @ A @ T
    img = cv2.warpPerspective(tex, Hm, (W, H), flags=cv2.INTER_LINEAR)
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones(u.shape)], -1)
    ground = (rays @ R_wc[2]) < -0.01
    img = np.where(ground, img, 200).astype(np.uint8)
    noise = np.random.default_rng(int(pos[0] * 10) % 1000).normal(0, 2.0, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8), ground


def _fly(tex, h=100.0, speed=20.0, turn=0.08, n=41, alt_m=None, rate=20.0):
    flow = GroundFlow(CAM, FlowParams())
    pos = np.array([-0.0, 0.0, h])
    heading, out, path = 0.3, [], []
    for k in range(n):
        t_ns = int(k * 1e9 / rate)
        att = (0.02 * math.sin(k / 5), -0.05 + 0.01 * math.cos(k / 7), heading)
        img, ground = _render(tex, pos, att)
        r = flow.observe(t_ns, img, ground, att, h if alt_m is None else alt_m)
        if r is not None:
            out.append(r)
        path.append((t_ns, pos[:2].copy()))
        pos[:2] += speed / rate * np.array([math.cos(heading), math.sin(heading)])
        heading += turn / rate
    return out, path


def _truth(path, r):
    t = np.array([p[0] for p in path])
    i0, i1 = np.searchsorted(t, r.t0_ns), np.searchsorted(t, r.t1_ns)
    return (path[i1][1] - path[i0][1]) / ((t[i1] - t[i0]) * 1e-9)


@pytest.mark.parametrize("h, median_max", [(60.0, 0.05), (200.0, 0.08)])
def test_flow_velocity_of_a_turning_flight_over_textured_ground(h, median_max):
    """20 m/s, turning 4.6 deg/s, the camera rolling and pitching a little, 4 s: each
    keyframe interval's velocity against the true mean velocity of the interval. The
    error grows with the height (the ground moves less in the image); 320×240."""
    res, path = _fly(_texture(), h=h, n=81)
    assert len(res) >= 7 and all(r.valid for r in res), [r.reason for r in res]
    errs = []
    for r in res:
        vt = _truth(path, r)
        errs.append(math.hypot(r.v_enu[0] - vt[0], r.v_enu[1] - vt[1]) / np.hypot(*vt))
        assert 0 < r.sd_m_s < 2.0 and r.n >= FlowParams().min_pts
        assert abs(r.heading_rad - math.atan2(vt[1], vt[0])) < 0.1  # along the track
    assert float(np.median(errs)) < median_max and max(errs) < 0.15, errs


def test_a_hovering_camera_that_only_rotates_measures_no_velocity():
    """Yawing at 17 deg/s in a hover at 100 m: the rotation is not taken for a translation
    (under 1.5 m/s, below FLOW_MIN_V: the level is not aided by it)."""
    res, _ = _fly(_texture(), speed=0.0, turn=0.3)
    assert res and all(r.valid for r in res)
    assert all(math.hypot(r.v_enu[0], r.v_enu[1]) < 1.5 for r in res)
    assert FlowParams().min_v >= 2.0


def test_no_texture_or_no_height_gives_no_velocity_and_says_why():
    res, _ = _fly(_texture(flat=True))
    assert res and not any(r.valid for r in res)
    assert all("corners" in r.reason for r in res)
    assert all(math.isnan(r.v_enu[0]) for r in res)
    flow = GroundFlow(CAM, FlowParams())
    img, ground = _render(_texture(), (0.0, 0.0, 100.0), (0.0, -0.05, 0.0))
    assert flow.observe(0, img, ground, (0.0, -0.05, 0.0), 100.0) is None  # the keyframe
    r = flow.observe(50_000_000, img, ground, (0.0, -0.05, 0.0), None)
    assert r is not None and not r.valid and "height" in r.reason
    assert flow.observe(100_000_000, img, ground, (0.0, -0.05, 0.0), 2.0) is None
    r = flow.observe(150_000_000, img, ground, (0.0, -0.05, 0.0), 2.0)
    assert r is None  # below FLOW_MIN_AGL with no interval open: nothing to report


def test_a_wrong_ground_height_is_refused_or_scales_the_velocity():
    """The barometer says 100 m over a ground that is 50 m lower: the flat-ground scale
    is off by the height ratio; a velocity that comes is scaled, never silently right."""
    res, path = _fly(_texture(), h=150.0, alt_m=100.0)
    valid = [r for r in res if r.valid]
    for r in valid:
        ratio = math.hypot(*r.v_enu[:2]) / np.hypot(*_truth(path, r))
        assert 0.55 < ratio < 0.8
