"""The vehicle's flight controller, as the gimbal sees it: a MAVLink peer on the gimbal's
link that sends what PX4 sends a gimbal device (gimbal protocol v2).

- HEARTBEAT at 1 Hz (a fixed-wing, PX4 autopilot), so the gimbal adopts it;
- AUTOPILOT_STATE_FOR_GIMBAL_DEVICE (286) at `rate_hz`: the vehicle attitude (FRD in NED),
  its NED velocity and yaw rate (`angular_velocity_z`), with the EKF's age in
  `q_estimated_delay_us` / `v_estimated_delay_us`.

The EKF is modelled as the truth (the vehicle joints' reference motion and the vehicle
body's attitude), delayed by `delay_ms`, with white noise on velocity, heading and yaw
rate. It
runs in lockstep in sim time, so a run stays deterministic for its (scenario, seed).
Only the gimbal's velocity aiding (AHRS_VEL_AID) uses what it sends; see
firmware_app/estimation/vel_aid.py.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from firmware_app.estimation.geometry import (
    enu_flu_to_ned_frd,
    enu_to_ned,
    euler_zyx_to_quat,
    quat_to_euler_zyx,
)
from skyline_sim.scenario import AutopilotConfig

AUTOPILOT_SYSID = 1
AUTOPILOT_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1


class VirtualAutopilot:
    """`transport` is the autopilot's end of the gimbal's link (a MemoryTransport); call
    `tick(world)` once per 200 Hz loop tick, after the physics advanced."""

    def __init__(
        self,
        transport,
        cfg: AutopilotConfig,
        rng: np.random.Generator,
        gimbal_sysid: int = 1,
        gimbal_compid: int = mavlink.MAV_COMP_ID_GIMBAL,
    ) -> None:
        self.link = transport
        self.cfg = cfg
        self.rng = rng
        self.target = (gimbal_sysid, gimbal_compid)
        self.mav = mavlink.MAVLink(None, srcSystem=AUTOPILOT_SYSID, srcComponent=AUTOPILOT_COMPID)
        self.every = 200 // cfg.rate_hz
        self.ticks = 0
        self.sent = 0
        self._past: deque = deque()

    def _send(self, msg) -> None:
        self.link.write(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256  # pack() does not count, as send() would

    def tick(self, world) -> None:
        t_ns = world.t_ns
        phys = world.physics
        _q, qd, _qdd = phys.profile.at(phys.steps)
        yaw, pitch, roll = quat_to_euler_zyx(phys.sensor("vehicle_quat"))
        self._past.append((t_ns, np.array(qd[:3], float), (yaw, pitch, roll), float(qd[3])))
        delay_ns = int(self.cfg.delay_ms * 1e6)
        while len(self._past) > 1 and self._past[1][0] <= t_ns - delay_ns:
            self._past.popleft()
        if self.ticks % 200 == 0:
            self._send(
                self.mav.heartbeat_encode(
                    mavlink.MAV_TYPE_FIXED_WING,
                    mavlink.MAV_AUTOPILOT_PX4,
                    mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                    0,
                    mavlink.MAV_STATE_ACTIVE,
                )
            )
        if self.ticks % self.every == 0:
            t0, v_enu, (y, p, r), yaw_rate = self._past[0]
            v = v_enu + self.rng.normal(0.0, self.cfg.vel_noise_m_s, 3)
            y = y + self.rng.normal(0.0, math.radians(self.cfg.yaw_noise_deg))
            wz = yaw_rate + self.rng.normal(0.0, self.cfg.rate_noise_rad_s)
            q_ned = enu_flu_to_ned_frd(euler_zyx_to_quat(y, p, r))
            vn = enu_to_ned(v)
            age_us = int((t_ns - t0) // 1000)
            self._send(
                self.mav.autopilot_state_for_gimbal_device_encode(
                    *self.target,
                    t_ns // 1000,
                    [float(c) for c in q_ned],
                    age_us,
                    float(vn[0]),
                    float(vn[1]),
                    float(vn[2]),
                    age_us,
                    -yaw_rate,  # FRD z is down: an ENU yaw rate has the other sign
                    mavlink.ESTIMATOR_ATTITUDE
                    | mavlink.ESTIMATOR_VELOCITY_HORIZ
                    | mavlink.ESTIMATOR_VELOCITY_VERT,
                    mavlink.MAV_LANDED_STATE_IN_AIR,
                    -wz,
                )
            )
            self.sent += 1
        self.ticks += 1
