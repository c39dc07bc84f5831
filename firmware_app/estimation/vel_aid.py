"""Velocity aiding of the IMU level: the accelerometer of a turning vehicle reads gravity
plus the turn's centripetal acceleration, and Madgwick (like any gravity-vector AHRS)
takes that apparent vertical for the true one: in a coordinated turn at speed v and yaw
rate ω its level is off by atan(v·ω/g), the bank angle. ArduPilot's DCM removes the
vehicle's acceleration, from GPS velocity, before the accelerometer corrects the attitude;
here the velocity, heading and yaw rate come from the autopilot (MAVLink
AUTOPILOT_STATE_FOR_GIMBAL_DEVICE, which PX4 sends a gimbal device; the yaw rate from our
own gyro if it sends none):

    a_level = ω_z ẑ × v_level        (the centripetal acceleration of the flight path)
    f_aided = f − R_levelᵀ(roll, pitch) · a_level

v_level is the autopilot's ENU velocity in the level frame that shares the camera's
heading (a roll/pitch gimbal has no yaw joint: the camera looks along the vehicle
heading), ω_z the rate about the world vertical, R_level(roll, pitch) the current
estimate's body → level rotation. What it does not remove: along-track acceleration and
gusts (zero-mean, which the filter's low gain averages), and the lever arm of the gimbal
about the vehicle's centre.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_app.estimation.geometry import euler_zyx_to_rotmat


def centripetal_in_body(
    v_enu, heading_enu: float, roll: float, pitch: float, gyro_rad_s, yaw_rate: float | None
) -> np.ndarray:
    """The flight path's centripetal acceleration (m/s²) in the IMU's body (FLU) frame.
    `yaw_rate` (ENU, rad/s) is the autopilot's, whose EKF has removed its gyro's bias; None
    takes it from our gyro, whose vertical-axis offset no accelerometer can observe (a
    0.16 °/s offset at 25 m/s is 0.07 m/s², a 7 mrad roll error)."""
    c, s = math.cos(heading_enu), math.sin(heading_enu)
    vx, vy = float(v_enu[0]), float(v_enu[1])
    v_fwd, v_left = c * vx + s * vy, -s * vx + c * vy  # velocity in the level heading frame
    r_level_body = euler_zyx_to_rotmat(0.0, pitch, roll)
    if yaw_rate is None:
        wz = float((r_level_body @ np.asarray(gyro_rad_s, float))[2])
    else:
        wz = float(yaw_rate)
    a_level = np.array([-wz * v_left, wz * v_fwd, 0.0])
    return r_level_body.T @ a_level
