"""The IMU path: one sample through the gyro calibration, Madgwick and the velocity aiding.

The estimate the gimbal uses is velocity-aided when a fresh vehicle velocity is known
(`vel_aid.py`: the accelerometer less the turn's centripetal acceleration). From the first
aided sample on, the plain Madgwick of the thesis runs beside it, so the log's
`/estimate/imu` column stays the unaided filter and `/estimate/imu_vel` is the aided one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from firmware_app.estimation import gyro_cal as gcal_mod
from firmware_app.estimation.geometry import quat_to_euler_zyx
from firmware_app.estimation.madgwick import Madgwick
from firmware_app.estimation.vel_aid import centripetal_in_body
from firmware_app.events import Emit, Severity
from firmware_app.records import AttitudeEstimate

# (now_ns, max_age_ns) -> (velocity ENU m/s, heading ENU rad, yaw rate ENU rad/s or None)
MotionSource = Callable[[int, int], "tuple[np.ndarray, float, float | None] | None"]


@dataclass(frozen=True, slots=True)
class ImuUpdate:
    """What one accepted sample gives the rest of the tick."""

    t_ns: int
    dt_s: float
    gyro: tuple[float, float, float]  # calibrated, less the in-flight bias (FLU rad/s)
    estimate: AttitudeEstimate  # the estimate the gimbal uses
    vel_aided: bool


class ImuPath:
    def __init__(self, gcal_params, emit: Emit) -> None:
        self.madgwick = Madgwick()  # the estimate the gimbal uses (velocity-aided if it can)
        self.madgwick_raw: Madgwick | None = None  # the thesis's plain Madgwick, once aided
        self.gyro_cal = gcal_mod.GyroCalibrator(gcal_params)
        self.vel_aided = False
        self.rejected = 0
        self._last_t: int | None = None
        self._emit = emit

    def set_params(self, ahrs) -> None:
        self.madgwick.params = ahrs
        if self.madgwick_raw is not None:
            self.madgwick_raw.params = ahrs

    def on_sample(self, s, motion: MotionSource | None, log) -> ImuUpdate | None:
        """One sample; None when it was rejected (non-finite values)."""
        if not all(math.isfinite(v) for v in (*s.gyro_rad_s, *s.accel_m_s2)):
            self.rejected += 1  # never from the registers (int16); a bad driver or log
            if self.rejected in (1, 10, 100) or self.rejected % 1000 == 0:
                self._emit(
                    "imu", Severity.WARNING, f"IMU: non-finite sample rejected (#{self.rejected})"
                )
            return None
        dt = 0.01 if self._last_t is None else (s.t_ns - self._last_t) * 1e-9
        self._last_t = s.t_ns
        if dt <= 0.0 or dt > 0.5:
            dt = 0.01
            self.madgwick.init_from_accel(np.asarray(s.accel_m_s2))
            if self.madgwick_raw is not None:
                self.madgwick_raw.init_from_accel(np.asarray(s.accel_m_s2))
        cal = self.gyro_cal
        if not (cal.done or cal.failed):
            if cal.add(s.t_ns, s.gyro_rad_s, s.accel_m_s2):
                b = np.degrees(cal.bias)
                self._emit(
                    "calibration",
                    Severity.INFO,
                    f"gyro offset {b[0]:+.3f} {b[1]:+.3f} {b[2]:+.3f} deg/s removed",
                )
            elif cal.failed:
                self._emit(
                    "calibration",
                    Severity.WARNING,
                    "gyro calibration: never still; offset not removed",
                )
        gyro = np.asarray(s.gyro_rad_s) - cal.bias
        accel = np.asarray(s.accel_m_s2)
        aided = self._aided_accel(s.t_ns, gyro - self.madgwick.state.gyro_bias, accel, motion)
        if aided is not None and self.madgwick_raw is None:
            # From the first velocity on, the plain filter runs beside the aided one, for
            # the log's IMU-only column (the thesis's Madgwick); until then they are one.
            self.madgwick_raw = Madgwick(self.madgwick.params)
            self.madgwick_raw.reset(self.madgwick.state.q.copy())
        if self.madgwick_raw is not None:
            self.madgwick_raw.update(gyro, accel, dt)
        if (aided is not None) != self.vel_aided:
            self.vel_aided = aided is not None
            self._emit(
                "imu",
                Severity.INFO,
                "IMU level: velocity-aided (autopilot 286)"
                if self.vel_aided
                else "IMU level: not velocity-aided (no fresh autopilot velocity)",
            )
        if aided is None:
            self.madgwick.update(gyro, accel, dt)
        else:
            self.madgwick.update(gyro, aided, dt, self.madgwick.params.zeta)
        # The in-flight gyro bias estimate (zero unless it was ever aided) for the filter's
        # prediction and the rate damping too.
        gyro = gyro - self.madgwick.state.gyro_bias
        roll, pitch = self.madgwick.roll_pitch()
        yaw = quat_to_euler_zyx(self.madgwick.state.q)[0]
        est = AttitudeEstimate(s.t_ns, "imu+vel" if self.vel_aided else "imu", roll, pitch, yaw)
        if log is not None:
            log.write("/imu", s)
            if self.madgwick_raw is None:
                log.write("/estimate/imu", est)
            else:
                r0, p0 = self.madgwick_raw.roll_pitch()
                y0 = quat_to_euler_zyx(self.madgwick_raw.state.q)[0]
                log.write("/estimate/imu", AttitudeEstimate(s.t_ns, "imu", r0, p0, y0))
                log.write("/estimate/imu_vel", est)
        g = (float(gyro[0]), float(gyro[1]), float(gyro[2]))
        return ImuUpdate(s.t_ns, dt, g, est, self.vel_aided)

    def _aided_accel(
        self, t_ns: int, gyro: np.ndarray, accel: np.ndarray, motion: MotionSource | None
    ) -> np.ndarray | None:
        """The accelerometer less the turn's centripetal acceleration (vel_aid.py), when
        the vehicle's velocity and heading are fresh and AHRS_VEL_AID is on; else None."""
        a = self.madgwick.params
        if not a.vel_aid or motion is None or not self.madgwick.state.initialised:
            return None
        mot = motion(t_ns, int(a.vel_to * 1e9))
        if mot is None:
            return None
        roll, pitch = self.madgwick.roll_pitch()
        return accel - centripetal_in_body(mot[0], mot[1], roll, pitch, gyro, mot[2])
