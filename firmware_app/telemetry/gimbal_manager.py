"""The MAVLink gimbal manager beside our device: the manager's `gimbal_device_id` is our own
component id (154), so a ground station can drive us directly (MAVSDK's Gimbal plugin,
MAVProxy) with GIMBAL_MANAGER_SET_ATTITUDE (282), MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW and
MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, which chooses who has primary and secondary control.
Out: GIMBAL_MANAGER_STATUS at MAV_MGR_RATE, GIMBAL_MANAGER_INFORMATION on request.
"""

from __future__ import annotations

import math
from typing import Any

from firmware_app.events import Severity
from firmware_app.telemetry.endpoint import COMP_ID, MavEndpoint, mavlink
from firmware_app.telemetry.gimbal_device import CAP_FLAGS, GimbalDevice, _int_param, finite_or


class GimbalManager:
    def __init__(self, ep: MavEndpoint, device: GimbalDevice) -> None:
        self.ep = ep
        self.device = device
        self.primary: tuple[int, int] = (0, 0)
        self.secondary: tuple[int, int] = (0, 0)
        ep.handlers[mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_SET_ATTITUDE] = self._on_set_attitude
        ep.commands[mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW] = self._cmd_pitchyaw
        ep.commands[mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE] = self._cmd_configure
        device.senders[mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION] = self.send_information
        device.senders[mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS] = self.send_status

    def may_control(self, src: tuple[int, int]) -> bool:
        return self.primary == (0, 0) or src in (self.primary, self.secondary)

    def _on_set_attitude(self, m: Any, src: tuple[int, int]) -> None:
        if not self.ep.for_us(m.target_system, m.target_component):
            return
        if m.gimbal_device_id not in (0, COMP_ID) or not self.may_control(src):
            return
        flags = m.flags & 0xFFFF
        self.device.attitude_command(
            flags, m.q, m.angular_velocity_x, m.angular_velocity_y, f"282 from {src}"
        )

    def _cmd_pitchyaw(self, p: tuple, src: tuple[int, int]) -> int:
        """MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW: param1 pitch, param2 yaw (deg), param3/4 rates
        (deg/s), param5 GIMBAL_MANAGER_FLAGS, param7 gimbal device id. Yaw is ignored: there
        is no yaw axis."""
        if _int_param(finite_or(p[6], 0.0)) not in (0, COMP_ID):
            return mavlink.MAV_RESULT_DENIED
        if not self.may_control(src):
            return mavlink.MAV_RESULT_DENIED
        dev = self.device
        flags = _int_param(finite_or(p[4], 0.0))
        if flags & mavlink.GIMBAL_MANAGER_FLAGS_RETRACT:
            dev.command("retract", 0.0, 0.0, f"1000 from {src}")
            return mavlink.MAV_RESULT_ACCEPTED
        if flags & mavlink.GIMBAL_MANAGER_FLAGS_NEUTRAL:
            dev.command("neutral", 0.0, 0.0, f"1000 from {src}")
            return mavlink.MAV_RESULT_ACCEPTED
        lock = flags & mavlink.GIMBAL_MANAGER_FLAGS_PITCH_LOCK
        mode = "stabilize" if lock or flags == 0 else "hold"
        if math.isfinite(p[0]):
            dev.command(mode, 0.0, -math.radians(p[0]), f"1000 from {src}")
        elif math.isfinite(p[2]):
            dev.rate_command(mode, 0.0, -math.radians(p[2]), f"1000 from {src}")
        else:
            return mavlink.MAV_RESULT_DENIED
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_configure(self, p: tuple, src: tuple[int, int]) -> int:
        """MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE: params 1-4 primary/secondary sysid/compid;
        -1 leave, -2 the sender, -3 release; param7 gimbal device id."""
        if _int_param(finite_or(p[6], 0.0)) not in (0, COMP_ID):
            return mavlink.MAV_RESULT_DENIED

        def pick(cur: tuple[int, int], s: float, c: float) -> tuple[int, int]:
            s, c = finite_or(s, -1.0), finite_or(c, -1.0)
            if s == -1.0 or c == -1.0:
                return cur
            if s == -2.0 or c == -2.0:
                return src
            if s == -3.0 or c == -3.0:
                return (0, 0)
            if 0 <= s <= 255 and 0 <= c <= 255:
                return (int(s), int(c))
            raise ValueError("bad sysid/compid")

        new_primary = pick(self.primary, p[0], p[1])
        new_secondary = pick(self.secondary, p[2], p[3])
        holders = ((0, 0), src, self.ep.autopilot or (0, 0))
        if self.primary not in holders and new_primary != self.primary:
            return mavlink.MAV_RESULT_DENIED  # someone else holds primary control
        changed = (new_primary, new_secondary) != (self.primary, self.secondary)
        self.primary, self.secondary = new_primary, new_secondary
        if changed:
            self.ep.status(
                Severity.INFO, f"gimbal control: primary {new_primary[0]}/{new_primary[1]}"
            )
            self.send_status()
        return mavlink.MAV_RESULT_ACCEPTED

    def send_information(self) -> None:
        rmin, rmax, pmin, pmax = self.device.limits_ned()
        ep = self.ep
        ep.send(
            ep.mav.gimbal_manager_information_encode(
                ep.time_boot_ms(), CAP_FLAGS, COMP_ID, rmin, rmax, pmin, pmax, 0.0, 0.0
            )
        )

    def send_status(self) -> None:
        ep = self.ep
        ep.send(
            ep.mav.gimbal_manager_status_encode(
                ep.time_boot_ms(), self.device.device_flags(), COMP_ID,
                self.primary[0], self.primary[1], self.secondary[0], self.secondary[1],
            )
        )  # fmt: skip
