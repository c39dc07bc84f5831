"""The MAVLink side of the firmware: a gimbal device (gimbal protocol v2) with a gimbal
manager beside it, on one transport endpoint.

The parts follow the protocol's lines, as PX4's `gimbal` module and ArduPilot's
`AP_Mount` divide it:
    endpoint.py        framing, signing, receive budget, dispatch, counters, link loss
    param_protocol.py  PARAM_REQUEST_LIST / _READ / PARAM_SET
    gimbal_device.py   HEARTBEAT, attitude status, 284, mount control, device information
    gimbal_manager.py  282, PITCHYAW, CONFIGURE, manager status and information
    vehicle_state.py   the autopilot's attitude and velocity (286, ATTITUDE)
`MavlinkGimbal` composes them; the app calls `tick(t_ns)` from its telemetry task.
Nothing here blocks, reads a clock or raises into the loop.

Messages, direction and rate (docs/mavlink.md lists which peer tested each):
    out HEARTBEAT 0                      1 Hz
    out GIMBAL_DEVICE_ATTITUDE_STATUS    MAV_ATT_RATE (20 Hz, 10..50), or SET_MESSAGE_INTERVAL
    out GIMBAL_MANAGER_STATUS 281        MAV_MGR_RATE (5 Hz)
    out GIMBAL_DEVICE_INFORMATION 283    on MAV_CMD_REQUEST_MESSAGE
    out GIMBAL_MANAGER_INFORMATION 280   on MAV_CMD_REQUEST_MESSAGE
    out AUTOPILOT_VERSION 148            on request (capabilities: MAVLink 2, C-cast params)
    out PARAM_VALUE 22                   on request, streamed MAV_PARAM_N per tick
    out STATUSTEXT 253                   every status event, at the event's severity
    out COMMAND_ACK 77                   for every COMMAND_LONG/INT addressed to us
    in  HEARTBEAT (sysid adoption from an autopilot), GIMBAL_DEVICE_SET_ATTITUDE 284,
        GIMBAL_MANAGER_SET_ATTITUDE 282, AUTOPILOT_STATE_FOR_GIMBAL_DEVICE 286 (both
        CRC-extras), ATTITUDE 30, COMMAND_LONG 76 / COMMAND_INT 75 (205, 511, 512, 1000,
        1001, 245, 241), PARAM_REQUEST_LIST 21, PARAM_REQUEST_READ 20, PARAM_SET 23.
"""

from __future__ import annotations

from typing import Any

from firmware_app.events import Severity
from firmware_app.telemetry.endpoint import (
    COMP_ID,
    PARAMS,
    MavCounters,
    MavEndpoint,
    _crc_extra,
    legacy_286_crc_extra,
    signing_key_from_config,
)
from firmware_app.telemetry.gimbal_device import GimbalDevice
from firmware_app.telemetry.gimbal_manager import GimbalManager
from firmware_app.telemetry.links import Transport
from firmware_app.telemetry.param_protocol import ParamProtocol
from firmware_app.telemetry.vehicle_state import VehicleReceiver

__all__ = [
    "COMP_ID",
    "MavlinkGimbal",
    "MavCounters",
    "PARAMS",
    "_crc_extra",
    "legacy_286_crc_extra",
    "signing_key_from_config",
]


class MavlinkGimbal:
    """`app` is duck-typed: params, status (with its EventLog), setpoint, command(),
    emit(), save_params(), last_gyro."""

    def __init__(
        self,
        transport: Transport,
        app: Any,
        signing_key: bytes | None = None,
        unix_time_s: float | None = None,
    ) -> None:
        self.app = app
        self.endpoint = ep = MavEndpoint(transport, app, signing_key, unix_time_s)
        self.vehicle_receiver = VehicleReceiver(ep)
        self.device = GimbalDevice(ep, self.vehicle_receiver.state)
        self.manager = GimbalManager(ep, self.device)
        self.param_protocol = ParamProtocol(ep)
        self._event_cursor = 0  # the next app event to send as STATUSTEXT

    # The record and counters the app, the log and the tests read.
    link = property(lambda self: self.endpoint.link)
    mav = property(lambda self: self.endpoint.mav)
    counters = property(lambda self: self.endpoint.counters)
    sysid = property(lambda self: self.endpoint.sysid)
    signing = property(lambda self: self.endpoint.signing)
    vehicle = property(lambda self: self.vehicle_receiver.state)
    cmd = property(lambda self: self.device.cmd)

    def vehicle_motion(self, now_ns: int, max_age_ns: int):
        return self.vehicle_receiver.state.motion_at(now_ns, max_age_ns)

    def failure_flags(self) -> int:
        return self.device.failure_flags()

    def attitude_ned(self):
        return self.device.attitude_ned()

    def tick(self, t_ns: int, unix_time_s: float | None = None) -> None:
        ep = self.endpoint
        if ep.begin_tick(t_ns, unix_time_s):
            self.device.params_changed()
        self.param_protocol.flush_echo()  # PARAM_SETs queued last tick are applied now
        ep.receive()
        ep.check_link()
        self.device.apply_rates()
        self._send_periodic()

    def _send_periodic(self) -> None:
        ep = self.endpoint
        if ep.every("hb", 1_000_000_000):
            self.device.send_heartbeat()
        if ep.every("att", self.device.att_period_ns):
            self.device.send_attitude_status()
        if ep.every("mgr", int(1e9 / ep.params.mgr_rate)):
            self.manager.send_status()
        self.param_protocol.stream(ep.params.param_n)
        self._send_events()

    def _send_events(self) -> None:
        """Every app event since the last tick as a STATUSTEXT at its severity (those the
        endpoint sent itself are already out)."""
        events, lost = self.app.status.events.since(self._event_cursor)
        self._event_cursor += lost + len(events)
        if lost:
            self.endpoint.statustext(
                int(Severity.WARNING), f"{lost} status messages dropped (link too slow)"
            )
        for ev in events:
            if ev.origin != "mavlink":
                self.endpoint.statustext(int(ev.severity), ev.text)

    def close(self) -> None:
        self.endpoint.close()
