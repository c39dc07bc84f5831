import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_app.control.gimbal_controller import ControllerParams, GimbalController, solve_joints
from firmware_app.control.pid import Pid, PidParams
from firmware_app.estimation.geometry import euler_zyx_to_rotmat, rot_x, rot_y, rotmat_to_euler_zyx


@given(
    st.floats(-0.6, 0.6),
    st.floats(-0.6, 0.6),
    st.floats(-3, 3),
    st.floats(-0.3, 0.3),
    st.floats(-0.3, 0.3),
)
@settings(max_examples=300, deadline=None)
def test_inverse_kinematics_puts_the_camera_on_the_setpoint(b_roll, b_pitch, b_yaw, sp_r, sp_p):
    R_wb = euler_zyx_to_rotmat(b_yaw, b_pitch, b_roll)
    up_b = R_wb.T @ [0, 0, 1]
    qr, qp = solve_joints(up_b, sp_r, sp_p)
    _, cam_pitch, cam_roll = rotmat_to_euler_zyx(R_wb @ rot_x(qr) @ rot_y(qp))
    assert cam_roll == pytest.approx(sp_r, abs=1e-9)
    assert cam_pitch == pytest.approx(sp_p, abs=1e-9)


def test_pid_anti_windup_and_derivative_on_measurement():
    pid = Pid(PidParams(kp=1.0, ki=10.0, kd=0.5, i_limit=0.2, out_limit=0.3))
    for _ in range(1000):
        out = pid.update(5.0, 0.0, 0.01)
    assert out == pytest.approx(0.3) and pid.state.integrator <= 0.2 + 1e-12
    # A setpoint step has no derivative kick: D acts on the measured rate only.
    pid.reset()
    assert pid.update(0.1, 0.0, 0.01) == pytest.approx(0.1 + 0.01)
    assert pid.update(0.1, 2.0, 0.01) == pytest.approx(-0.3)  # 0.1 + 0.02 - 1.0, clamped
    pid.reset()
    assert pid.update(0.0, 0.2, 0.01) == pytest.approx(-0.1)


def test_hold_and_retract_modes():
    c = GimbalController()
    for _ in range(400):
        cmd = c.step(0, 0.005, "retract", 0.0, 0.0, (0, 0, 0), 0.0, 0.0)
    assert cmd.pitch_rad == pytest.approx(c.params.retract_pitch) and cmd.roll_rad == 0.0
    for _ in range(400):
        cmd = c.step(0, 0.005, "hold", 0.3, 0.3, (0, 0, 0), 0.2, 0.2)
    assert (cmd.roll_rad, cmd.pitch_rad) == (0.0, 0.0)


finite_or_not = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-10, 10))


@given(
    st.lists(
        st.tuples(
            finite_or_not,
            finite_or_not,
            finite_or_not,
            finite_or_not,
            finite_or_not,
            finite_or_not,
            st.sampled_from(["stabilize", "hold", "neutral", "retract", "bogus"]),
        ),
        min_size=1,
        max_size=40,
    ),
    st.floats(0.05, 0.785),
    st.floats(0.1, 20.0),
)
@settings(max_examples=300, deadline=None)
def test_commands_never_leave_limits_or_exceed_slew(seq, lim, slew):
    p = ControllerParams(
        roll_min=-lim,
        roll_max=lim,
        pitch_min=-lim,
        pitch_max=lim,
        retract_pitch=min(lim, 0.5),
        slew_rad_s=slew,
    )
    c = GimbalController(p)
    dt = 0.005
    last = None
    for er, ep, g, jr, jp, sp, mode in seq:
        cmd = c.step(0, dt, mode, er, ep, (g, g, g), jr, jp, sp, sp)
        for v in (cmd.roll_rad, cmd.pitch_rad):
            assert math.isfinite(v) and -lim - 1e-12 <= v <= lim + 1e-12
        if last is not None:
            assert abs(cmd.roll_rad - last[0]) <= slew * dt + 1e-9
            assert abs(cmd.pitch_rad - last[1]) <= slew * dt + 1e-9
        last = (cmd.roll_rad, cmd.pitch_rad)


def test_stabilize_counter_rotates_a_tilted_base():
    c = GimbalController()
    R_wb = euler_zyx_to_rotmat(0.0, 0.1, 0.25)
    jr = jp = 0.0
    for _ in range(600):
        R_wc = R_wb @ rot_x(jr) @ rot_y(jp)
        _, cp, cr = rotmat_to_euler_zyx(R_wc)
        cmd = c.step(0, 0.005, "stabilize", cr, cp, (0, 0, 0), jr, jp)
        jr, jp = cmd.roll_rad, cmd.pitch_rad  # ideal servos
    _, cp, cr = rotmat_to_euler_zyx(R_wb @ rot_x(jr) @ rot_y(jp))
    assert abs(cr) < 1e-3 and abs(cp) < 1e-3
    assert np.isclose(jr, -0.25, atol=0.02)
