"""Vehicle state from the autopilot: its attitude (AUTOPILOT_STATE_FOR_GIMBAL_DEVICE 286,
old-dialect 286, or ATTITUDE as the fallback) and its motion, a record the app reads.

`VehicleState.motion_at` gives the IMU's velocity aiding the vehicle's ENU velocity and
heading from the last 286 with a velocity, while it is fresh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_app.estimation.geometry import (
    euler_zyx_to_quat,
    ned_to_enu,
    quat_to_euler_zyx,
    wrap_pi,
)
from firmware_app.telemetry.endpoint import MavEndpoint, mavlink

VEL_MAX_M_S = 150.0  # a 286 velocity faster than this is a corrupt field
VEL_AGE_MAX_US = 500_000  # a 286 velocity older than this is a bad delay field


@dataclass
class VehicleState:
    t_ns: int = -(1 << 62)
    q_ned: np.ndarray | None = None  # vehicle FRD in NED
    source: str = ""
    estimator_status: int = 0
    landed_state: int = 0
    # From the last 286 with a velocity: (velocity ENU m/s, heading ENU rad, yaw rate ENU
    # rad/s or None, the estimate's time ns), for the IMU's velocity aiding; None when it sent
    # NaN (unknown).
    motion: tuple[np.ndarray, float, float | None, int] | None = None
    motion_t_ns: int = -(1 << 62)

    def motion_at(
        self, now_ns: int, max_age_ns: int
    ) -> tuple[np.ndarray, float, float | None, int] | None:
        """(velocity ENU m/s, vehicle heading ENU rad, yaw rate ENU rad/s or None, the time
        it describes ns: its arrival less the 286's v_estimated_delay_us) from the
        autopilot's last 286, if it was received less than max_age_ns before now_ns with
        an attitude and a velocity; else None."""
        if self.motion is None or now_ns - self.motion_t_ns > max_age_ns:
            return None
        return self.motion

    def attitude_if_fresh(self, now_ns: int, max_age_ns: int) -> np.ndarray | None:
        if self.q_ned is not None and now_ns - self.t_ns < max_age_ns:
            return self.q_ned
        return None


class VehicleReceiver:
    """Fills a VehicleState from the messages the endpoint hands it."""

    def __init__(self, ep: MavEndpoint) -> None:
        self.ep = ep
        self.state = VehicleState()
        ep.handlers[mavlink.MAVLINK_MSG_ID_AUTOPILOT_STATE_FOR_GIMBAL_DEVICE] = self._on_286
        ep.handlers[mavlink.MAVLINK_MSG_ID_ATTITUDE] = self._on_attitude
        ep.on_legacy_286 = self._on_legacy_286

    def _on_legacy_286(self, f: tuple) -> None:
        q = np.array(f[1:5], dtype=float)
        self._set(q, "286-legacy", 0, 0)

    def _on_286(self, m: Any, src: tuple[int, int]) -> None:
        ep = self.ep
        if not ep.for_us(m.target_system, m.target_component):
            return
        q = np.array(m.q, dtype=float)
        if np.all(np.isfinite(q)) and abs(float(np.linalg.norm(q)) - 1.0) < 0.05:
            self._set(q, "286", m.estimator_status, m.landed_state)
        else:
            ep.counters.rx_invalid_fields += 1
            return
        # Velocity: NaN is the spec's "unknown"; beyond any airframe's speed is a bad field.
        # Velocity without heading is of no use (the aiding rotates it into the camera).
        v = np.array((m.vx, m.vy, m.vz), dtype=float)
        if not (np.all(np.isfinite(v)) and float(np.linalg.norm(v)) < VEL_MAX_M_S):
            if not np.all(np.isnan(v)):
                ep.counters.rx_invalid_fields += 1
            self.state.motion = None
            return
        # angular_velocity_z is a MAVLink 2 extension: a sender that predates it leaves it
        # zero-filled, so exactly 0.0 counts as unknown like NaN (a real rate never is).
        wz = float(getattr(m, "angular_velocity_z", math.nan))
        wz_enu = -wz if math.isfinite(wz) and wz != 0.0 and abs(wz) < 10.0 else None
        heading = wrap_pi(math.pi / 2 - quat_to_euler_zyx(self.state.q_ned)[0])
        # The velocity describes the autopilot's estimate of v_estimated_delay_us ago (its
        # EKF's delay horizon): stamped then, for the aiding's window (vel_aid.py). An age
        # beyond VEL_AGE_MAX_US is a bad field (counted), and the arrival stands.
        age = int(getattr(m, "v_estimated_delay_us", 0) or 0)
        if age > VEL_AGE_MAX_US:
            ep.counters.rx_invalid_fields += 1
        stamp = ep.t_ns - age * 1000 if 0 < age <= VEL_AGE_MAX_US else ep.t_ns
        self.state.motion = (ned_to_enu(v), heading, wz_enu, stamp)
        self.state.motion_t_ns = ep.t_ns

    def _on_attitude(self, m: Any, src: tuple[int, int]) -> None:
        ep, v = self.ep, self.state
        if ep.autopilot is not None and src != ep.autopilot:
            return
        if ep.t_ns - v.t_ns < 1e9 and v.source.startswith("286"):
            return  # 286 is fresher and richer; ATTITUDE is the fallback
        vals = (m.roll, m.pitch, m.yaw)
        if not all(math.isfinite(x) for x in vals):
            ep.counters.rx_invalid_fields += 1
            return
        self._set(euler_zyx_to_quat(m.yaw, m.pitch, m.roll), "ATTITUDE", 0, 0)

    def _set(self, q_ned: np.ndarray, source: str, est: int, landed: int) -> None:
        v = self.state
        v.t_ns, v.q_ned, v.source = self.ep.t_ns, q_ned / np.linalg.norm(q_ned), source
        v.estimator_status, v.landed_state = int(est), int(landed)
