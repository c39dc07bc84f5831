import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_app.estimation import geometry as g

angles = st.floats(-math.pi + 1e-3, math.pi - 1e-3)
pitches = st.floats(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3)


def test_elementary_rotations_hand_derived():
    # Rz(90°) maps x to y; Ry(90°) maps z to x; Rx(90°) maps y to z.
    np.testing.assert_allclose(g.rot_z(math.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(g.rot_y(math.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(g.rot_x(math.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-12)


def test_quaternion_of_known_rotation():
    q = g.quat_from_axis_angle([0, 0, 1], math.pi / 2)
    np.testing.assert_allclose(q, [math.sqrt(0.5), 0, 0, math.sqrt(0.5)], atol=1e-12)
    np.testing.assert_allclose(g.quat_to_rotmat(q), g.rot_z(math.pi / 2), atol=1e-12)


def test_quat_mul_composes_like_matrices():
    a = g.quat_from_axis_angle([1, 2, 3], 0.7)
    b = g.quat_from_axis_angle([-1, 0, 2], -1.1)
    np.testing.assert_allclose(
        g.quat_to_rotmat(g.quat_mul(a, b)), g.quat_to_rotmat(a) @ g.quat_to_rotmat(b), atol=1e-12
    )


@given(angles, pitches, angles)
@settings(max_examples=200, deadline=None)
def test_euler_round_trip(yaw, pitch, roll):
    R = g.euler_zyx_to_rotmat(yaw, pitch, roll)
    y2, p2, r2 = g.rotmat_to_euler_zyx(R)
    np.testing.assert_allclose(g.euler_zyx_to_rotmat(y2, p2, r2), R, atol=1e-9)
    assert abs(p2 - pitch) < 1e-9


@given(angles, pitches, angles)
@settings(max_examples=200, deadline=None)
def test_quat_matrix_round_trip(yaw, pitch, roll):
    R = g.euler_zyx_to_rotmat(yaw, pitch, roll)
    np.testing.assert_allclose(g.quat_to_rotmat(g.rotmat_to_quat(R)), R, atol=1e-9)


def test_euler_hand_values():
    # Pitch +30° (FLU, about y-left) tilts the forward axis down by 30°.
    R = g.euler_zyx_to_rotmat(0.0, math.radians(30), 0.0)
    np.testing.assert_allclose(R @ [1, 0, 0], [math.cos(math.radians(30)), 0, -0.5], atol=1e-12)
    # Roll +30° lowers the right side (−y): left axis rises.
    R = g.euler_zyx_to_rotmat(0.0, 0.0, math.radians(30))
    np.testing.assert_allclose(R @ [0, 1, 0], [0, math.cos(math.radians(30)), 0.5], atol=1e-12)


def test_axis_angle_round_trip_and_pi():
    for axis, ang in (([0, 0, 1], 0.3), ([1, 1, 0], math.pi), ([1, -2, 0.5], 2.9)):
        R = g.axis_angle_to_rotmat(axis, ang)
        a2, ang2 = g.rotmat_to_axis_angle(R)
        np.testing.assert_allclose(g.axis_angle_to_rotmat(a2, ang2), R, atol=1e-9)


def test_rotation_between_including_antiparallel():
    for a, b in (([1, 0, 0], [0, 1, 0]), ([0, 0, 1], [0, 0, -1]), ([1, 2, 3], [-3, 0.5, 1])):
        R = g.rotation_between(a, b)
        np.testing.assert_allclose(
            R @ (np.array(a) / np.linalg.norm(a)), np.array(b) / np.linalg.norm(b), atol=1e-9
        )
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)


@given(angles, st.floats(-1.5, 1.5))
def test_up_vector_round_trip(roll, pitch):
    r2, p2 = g.roll_pitch_from_up(g.up_in_body(roll, pitch))
    assert abs(g.wrap_pi(r2 - roll)) < 1e-9 and abs(p2 - pitch) < 1e-9
    # and it matches R(yaw, pitch, roll)ᵀ e_z for any yaw
    R = g.euler_zyx_to_rotmat(0.77, pitch, roll)
    np.testing.assert_allclose(R.T @ [0, 0, 1], g.up_in_body(roll, pitch), atol=1e-12)


def test_gravity_angle():
    assert g.gravity_angle(0.1, 0.0, 0.1, 0.0) == pytest.approx(0.0, abs=1e-7)
    assert g.gravity_angle(0.0, 0.0, 0.2, 0.0) == pytest.approx(0.2, abs=1e-12)
    assert g.gravity_angle(0.0, 0.0, 0.0, -0.3) == pytest.approx(0.3, abs=1e-12)


def test_enu_ned_and_flu_frd():
    np.testing.assert_allclose(g.enu_to_ned([1, 2, 3]), [2, 1, -3])
    np.testing.assert_allclose(g.ned_to_enu(g.enu_to_ned([1, 2, 3])), [1, 2, 3])
    # Level FLU body facing east (yaw 0 in ENU) is FRD facing east in NED: yaw +90°.
    q = g.enu_flu_to_ned_frd(np.array([1.0, 0, 0, 0]))
    yaw, pitch, roll = g.quat_to_euler_zyx(q)
    assert yaw == pytest.approx(math.pi / 2) and abs(pitch) < 1e-12 and abs(roll) < 1e-12
    # Nose down in FLU (+pitch) is nose down in FRD (−pitch); roll keeps its sign.
    q_enu = g.euler_zyx_to_quat(0.0, 0.2, 0.1)
    _, p_ned, r_ned = g.quat_to_euler_zyx(g.enu_flu_to_ned_frd(q_enu))
    assert p_ned == pytest.approx(-0.2) and r_ned == pytest.approx(0.1)
    np.testing.assert_allclose(g.ned_frd_to_enu_flu(g.enu_flu_to_ned_frd(q_enu)), q_enu, atol=1e-12)


def test_camera_frame_and_pinhole():
    # Optical axis (camera z) is body forward; camera x is body right; camera y body down.
    np.testing.assert_allclose(g.R_BODY_CAM @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_allclose(g.R_BODY_CAM @ [1, 0, 0], [0, -1, 0])
    np.testing.assert_allclose(g.R_BODY_CAM @ [0, 1, 0], [0, 0, -1])
    cam = g.PinholeCamera.from_fovy(math.radians(90), 640, 480)
    assert cam.fy == pytest.approx(240.0)
    uv = cam.project(np.array([[0.0, 1.0, 1.0]]))  # 45° down: bottom edge
    assert uv[0, 1] == pytest.approx(cam.cy + 240.0)
    rays = cam.unproject(uv)
    np.testing.assert_allclose(rays[0], np.array([0, 1, 1]) / math.sqrt(2), atol=1e-12)
    assert np.isnan(cam.project(np.array([[0.0, 0.0, -1.0]]))).all()
    with pytest.raises(ValueError):
        g.PinholeCamera.from_fovy(0.0, 10, 10)


def test_normalize_rejects_zero():
    with pytest.raises(ValueError):
        g.quat_normalize(np.zeros(4))
