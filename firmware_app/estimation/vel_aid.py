"""Velocity aiding of the IMU level: the accelerometer of a turning vehicle reads gravity
plus the flight path's acceleration, and Madgwick (like any gravity-vector AHRS) takes that
apparent vertical for the true one: in a coordinated turn at speed v and turn rate ω its
level is off by atan(v·ω/g), the bank angle. ArduPilot's DCM removes the vehicle's
acceleration, the derivative of the GPS velocity, before the accelerometer corrects the
attitude. Here the velocity and heading come from the autopilot (MAVLink
AUTOPILOT_STATE_FOR_GIMBAL_DEVICE, which PX4 sends a gimbal device):

    f_aided = f − R_levelᵀ(roll, pitch) · Rz(heading)ᵀ · a_path

a_path (ENU) is the path's acceleration. Differentiating a velocity that carries the
EKF's noise (0.1 m/s at 50 Hz is 7 m/s² sample to sample) needs a window, and a window
lags: in an S-turn the acceleration changes by 0.5 m/s³, so half a second of lag is a
30 mrad error. `PathAcceleration` takes the best of both: the turn-rate model
ω_z ẑ × v, which has no lag, plus the velocity derivative's low-frequency correction of
it, the slope over AHRS_VEL_ACC_S of v − ∫ω_z ẑ × v dt. The model alone is right only
while the body keeps its heading along the track: a multicopter that yaws relative to its
track at rate ψ̇_c (orbiting while it turns its camera) has ω_z = ω_track + ψ̇_c, and
ψ̇_c ẑ × v is its error (2 m/s² at 25 m/s and 4.5 °/s). The derivative removes that,
and along-track acceleration and climbs too. The correction is kept in the track frame
(a turn-rate term δω ẑ × v, an along-track and a vertical one): a steady crab's error
turns with the track, and in ENU the window's lag would leave |δω·v|·ω·window/2 of it.

v is the autopilot's ENU velocity, the heading the vehicle's (a roll/pitch gimbal has no
yaw joint: the camera looks along the vehicle heading), ω_z the autopilot's yaw rate (its
EKF has removed its gyro's bias) or our gyro's about the vertical. What it does not
remove: gusts faster than the window (zero-mean, which the filter's low gain averages)
and the lever arm of the gimbal about the vehicle's centre.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from firmware_app.estimation.geometry import euler_zyx_to_rotmat

MIN_TRACK_SPEED = 1.0  # m/s: below this the correction is kept in ENU, not along a track


def enu_in_body(a_enu, heading_enu: float, roll: float, pitch: float) -> np.ndarray:
    """An ENU vector in the IMU's body (FLU) frame, for a body at (roll, pitch) whose
    heading is the vehicle's."""
    c, s = math.cos(heading_enu), math.sin(heading_enu)
    ax, ay, az = (float(x) for x in a_enu)
    a_level = np.array([c * ax + s * ay, -s * ax + c * ay, az])  # the level heading frame
    return euler_zyx_to_rotmat(0.0, pitch, roll).T @ a_level


def turn_rate_up(roll: float, pitch: float, gyro_rad_s) -> float:
    """Our gyro's rate about the world vertical (rad/s, ENU): the turn rate when the
    autopilot sends none. Its vertical-axis offset no accelerometer can observe (a
    0.16 °/s offset at 25 m/s is 0.07 m/s², 7 mrad), so the autopilot's, whose EKF has
    removed its gyro's bias, is preferred."""
    return float((euler_zyx_to_rotmat(0.0, pitch, roll) @ np.asarray(gyro_rad_s, float))[2])


def turn_acceleration(v_enu, wz: float) -> np.ndarray:
    """ω_z ẑ × v: the acceleration of a path that turns at the body's yaw rate (ENU)."""
    return np.array([-wz * float(v_enu[1]), wz * float(v_enu[0]), 0.0])


class PathAcceleration:
    """The path's acceleration (ENU): the turn-rate model corrected at low frequency by the
    velocity's derivative (see the module's text). Feed `model(dt, a_model)` every IMU
    sample and `velocity(t_ns, v)` every new autopilot velocity."""

    def __init__(self, window_s: float = 1.0) -> None:
        self.window_ns = int(window_s * 1e9)
        self.u = np.zeros(3)  # ∫ a_model dt since the start
        self.samples: deque[tuple[int, np.ndarray, np.ndarray]] = deque()  # (t, v, v − u)
        # The correction in the track frame: (turn rate, along-track, vertical) m/s², or
        # in ENU when the vehicle is nearly still (no track to speak of).
        self.correction: tuple[str, np.ndarray] | None = None
        self._last_t: int | None = None

    def reset(self) -> None:
        self.__init__(self.window_ns * 1e-9)

    def model(self, dt_s: float, a_model: np.ndarray) -> None:
        self.u = self.u + np.asarray(a_model, float) * dt_s

    def velocity(self, t_ns: int, v_enu) -> None:
        if self._last_t is not None and t_ns <= self._last_t:
            return  # the same sample again (it is read every IMU tick)
        if self._last_t is not None and t_ns - self._last_t > self.window_ns:
            self.samples.clear()  # a gap: the old samples describe another flight
            self.correction = None
        self._last_t = t_ns
        v = np.asarray(v_enu, float)
        self.samples.append((t_ns, v, v - self.u))
        while self.samples and self.samples[0][0] < t_ns - self.window_ns:
            self.samples.popleft()
        n = len(self.samples)
        t = np.array([s[0] for s in self.samples], float) * 1e-9
        if n < 5 or t[-1] - t[0] < 0.9 * self.window_ns * 1e-9:
            return
        r = np.array([s[2] for s in self.samples])
        tc = t - t.mean()
        c = (tc @ (r - r.mean(axis=0))) / float(tc @ tc)  # least-squares slope, ENU
        # The slope describes the window's centre, where the track pointed elsewhere: in a
        # steady turn a constant error of the model (a steady crab rate) rotates with the
        # track, so it is kept in the track frame, as a turn-rate and an along-track term.
        vc = np.mean([s[1] for s in self.samples], axis=0)
        speed = math.hypot(vc[0], vc[1])
        if speed < MIN_TRACK_SPEED:
            self.correction = ("enu", c)
            return
        along = vc[:2] / speed
        left = np.array([-along[1], along[0]])
        self.correction = ("track", np.array([c[:2] @ left / speed, c[:2] @ along, c[2]]))

    def accel(self, a_model: np.ndarray) -> np.ndarray | None:
        """The corrected path acceleration, or None until the window has filled."""
        if self.correction is None:
            return None
        kind, c = self.correction
        if kind == "enu" or not self.samples:
            return np.asarray(a_model, float) + c
        v = self.samples[-1][1]
        speed = math.hypot(v[0], v[1])
        if speed < MIN_TRACK_SPEED:
            return np.asarray(a_model, float)
        along = v[:2] / speed
        dw, da, dz = c
        corr = np.array(
            [-dw * v[1] + da * along[0], dw * v[0] + da * along[1], dz]
        )  # δω ẑ × v + a_t v̂ + a_z ẑ
        return np.asarray(a_model, float) + corr
