"""MAVLink 2 gimbal device (gimbal protocol v2), with a minimal gimbal manager beside it.

One `MavlinkGimbal` is the whole MAVLink side of the firmware. The app calls `tick(t_ns)`
from its telemetry task; nothing here blocks, reads a clock or raises into the loop.

Component MAV_COMP_ID_GIMBAL (154), MAV_TYPE_GIMBAL, MAV_AUTOPILOT_INVALID. We act as
gimbal device *and* as its gimbal manager (the manager's `gimbal_device_id` is our own
component id, 154), so a ground station can drive us directly (MAVSDK's Gimbal plugin,
MAVProxy) and an autopilot that is itself the manager (PX4 `output_mavlink`, ArduPilot
`AP_Mount_MAVLink`) can drive us with GIMBAL_DEVICE_SET_ATTITUDE.

Frames. The firmware is ENU/FLU throughout (estimation/geometry.py). MAVLink is NED/FRD:
roll is the same, pitch and yaw change sign (positive pitch is up). The conversion is
made here and nowhere else. Attitude status carries roll and pitch relative to the
horizon and yaw relative to the vehicle heading (GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME).

Messages, direction and rate (the note lists which peer tested each):
    out HEARTBEAT 0                      1 Hz
    out GIMBAL_DEVICE_ATTITUDE_STATUS    MAV_ATT_RATE (20 Hz, 10..50), or SET_MESSAGE_INTERVAL
    out GIMBAL_MANAGER_STATUS 281        MAV_MGR_RATE (5 Hz)
    out GIMBAL_DEVICE_INFORMATION 283    on MAV_CMD_REQUEST_MESSAGE
    out GIMBAL_MANAGER_INFORMATION 280   on MAV_CMD_REQUEST_MESSAGE
    out AUTOPILOT_VERSION 148            on request (capabilities: MAVLink 2, C-cast params)
    out PARAM_VALUE 22                   on request, streamed MAV_PARAM_N per tick
    out STATUSTEXT 253                   on faults, mode changes, rejected requests
    out COMMAND_ACK 77                   for every COMMAND_LONG/INT addressed to us
    in  HEARTBEAT (sysid adoption from an autopilot), GIMBAL_DEVICE_SET_ATTITUDE 284,
        GIMBAL_MANAGER_SET_ATTITUDE 282, AUTOPILOT_STATE_FOR_GIMBAL_DEVICE 286 (both
        CRC-extras), ATTITUDE 30, COMMAND_LONG 76 / COMMAND_INT 75 (205, 511, 512, 1000,
        1001, 245), PARAM_REQUEST_LIST 21, PARAM_REQUEST_READ 20, PARAM_SET 23.

Parameter values travel C-cast (a float holding the integer, as ArduPilot does;
AUTOPILOT_VERSION advertises MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST). Every integer
parameter we declare fits a float32 exactly.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware_app.estimation.geometry import (
    euler_zyx_to_quat,
    euler_zyx_to_rotmat,
    ned_to_enu,
    quat_to_euler_zyx,
    roll_pitch_from_up,
    rot_x,
    rot_y,
    rotmat_to_euler_zyx,
    up_in_body,
    wrap_pi,
)
from firmware_app.params import MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32, Param, ParamGroup
from firmware_app.records import HEALTH_ESTIMATOR, HEALTH_IMU, HEALTH_SERVO
from firmware_app.telemetry.links import Transport

try:  # the generated dialect; pymavlink is a core dependency
    from pymavlink.dialects.v20 import common as mavlink
    from pymavlink.generator.mavcrc import x25crc
except ImportError as e:  # pragma: no cover - packaging error
    raise ImportError("firmware_app.telemetry needs pymavlink >= 2.4.40") from e

COMP_ID = mavlink.MAV_COMP_ID_GIMBAL  # 154
VEL_MAX_M_S = 150.0  # a 286 velocity faster than this is a corrupt field
VENDOR = b"skyline-gimbal"
MODEL = b"SG-2AX Dynamixel"
FW_VERSION = (0 << 24) | (0 << 16) | (1 << 8) | 0  # dev.patch.minor.major = 0.1.0
SIGN_EPOCH_S = 1420070400  # MAVLink signing timestamps count 10 us from 2015-01-01

PARAMS = ParamGroup(
    "MAV_",
    [
        Param(
            "ATT_RATE",
            int,
            20,
            range=(10, 50),
            units="Hz",
            doc="GIMBAL_DEVICE_ATTITUDE_STATUS rate (never below 10 Hz)",
        ),
        Param("MGR_RATE", int, 5, range=(1, 10), units="Hz", doc="GIMBAL_MANAGER_STATUS rate"),
        Param(
            "PARAM_N",
            int,
            5,
            range=(1, 50),
            units="",
            doc="PARAM_VALUEs streamed per telemetry tick during a list request",
        ),
        Param(
            "RX_MAX",
            int,
            16,
            range=(1, 200),
            units="",
            doc="messages handled per telemetry tick (the rest wait, then drop)",
        ),
        Param(
            "RX_BYTES",
            int,
            4096,
            range=(280, 65536),
            units="B",
            doc="bytes read from the link per telemetry tick",
        ),
        Param(
            "ADOPT_SYSID",
            bool,
            True,
            units="",
            doc="take the system id of the first autopilot heartbeat seen",
        ),
        Param(
            "CMD_TIMEOUT",
            float,
            0.25,
            range=(0.05, 5.0),
            units="s",
            doc="a rate command older than this stops the motion",
        ),
        Param(
            "LOSS_S",
            float,
            3.0,
            range=(0.5, 60.0),
            units="s",
            doc="nothing heard this long after a peer was: link lost (hold the setpoint)",
        ),
    ],
    name="MavParams",
)

_CRITICAL = HEALTH_IMU | HEALTH_SERVO | HEALTH_ESTIMATOR  # → MAV_STATE_CRITICAL
_NAN4 = [math.nan] * 4
_MAX_PARSER_BACKLOG = 8192  # bytes held in the parser between ticks before dropping


def legacy_286_crc_extra() -> int:
    """CRC-extra of AUTOPILOT_STATE_FOR_GIMBAL_DEVICE before mavlink/mavlink#1399 (2020)
    added estimator_status and landed_state to its base fields. Old dialects still send
    it; computed the way mavgen does (name, then each wire-order base field's type and
    name, arrays with their length)."""
    fields = [  # wire order: sorted by type size, as mavgen lays it out
        ("uint64_t", "time_boot_us", 0),
        ("float", "q", 4),
        ("uint32_t", "q_estimated_delay_us", 0),
        ("float", "vx", 0),
        ("float", "vy", 0),
        ("float", "vz", 0),
        ("uint32_t", "v_estimated_delay_us", 0),
        ("float", "feed_forward_angular_velocity_z", 0),
        ("uint8_t", "target_system", 0),
        ("uint8_t", "target_component", 0),
    ]
    return _crc_extra("AUTOPILOT_STATE_FOR_GIMBAL_DEVICE", fields)


def _crc_extra(name: str, fields: list[tuple[str, str, int]]) -> int:
    crc = x25crc()
    crc.accumulate_str(name + " ")
    for ftype, fname, alen in fields:
        crc.accumulate_str(ftype + " ")
        crc.accumulate_str(fname + " ")
        if alen:
            crc.accumulate([alen])
    return (crc.crc & 0xFF) ^ (crc.crc >> 8)


_LEGACY_286 = struct.Struct("<Q4fIfffIfBB")


@dataclass
class MavCounters:
    rx_msgs: int = 0
    rx_bad_crc: int = 0
    rx_bad_frame: int = 0  # bad prefix, length, flags or payload
    rx_unknown_id: int = 0
    rx_rejected_signature: int = 0  # unsigned or badly signed while signing is on
    rx_not_for_us: int = 0
    rx_invalid_fields: int = 0  # NaN/inf/out-of-range values in an otherwise good message
    rx_legacy_286: int = 0
    rx_deferred_ticks: int = 0  # ticks that hit MAV_RX_MAX with data still waiting
    rx_dropped_bytes: int = 0
    tx_msgs: int = 0
    param_sets: int = 0
    param_rejects: int = 0
    commands: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class VehicleState:
    t_ns: int = -(1 << 62)
    q_ned: np.ndarray | None = None  # vehicle FRD in NED
    source: str = ""
    estimator_status: int = 0
    landed_state: int = 0
    # From the last 286 with a velocity: (velocity ENU m/s, heading ENU rad, yaw rate ENU
    # rad/s or None), for the IMU's velocity aiding; None when it sent NaN (unknown).
    motion: tuple[np.ndarray, float, float | None] | None = None
    motion_t_ns: int = -(1 << 62)


@dataclass
class ManagerState:
    primary: tuple[int, int] = (0, 0)
    secondary: tuple[int, int] = (0, 0)


@dataclass
class Command:
    """What the last accepted command asks for, in FLU radians."""

    mode: str = ""
    roll: float = 0.0
    pitch: float = 0.0
    roll_rate: float = math.nan
    pitch_rate: float = math.nan
    t_ns: int = 0
    source: str = ""
    history: deque = field(default_factory=lambda: deque(maxlen=64))


def signing_key_from_config(value: str) -> bytes:
    """64 hex digits are the key itself; anything else is a passphrase, hashed with SHA-256
    (what MAVProxy's `signing setup PASSPHRASE` does)."""
    s = value.strip()
    if not s:
        raise ValueError("empty MAVLink signing key")
    if len(s) == 64:
        try:
            return bytes.fromhex(s)
        except ValueError:
            pass
    return hashlib.sha256(s.encode("utf-8")).digest()


class MavlinkGimbal:
    """The MAVLink endpoint. `app` is the GimbalApp (duck-typed: params, status, setpoint,
    set_mode, set_setpoint, save_params, last_gyro)."""

    def __init__(
        self,
        transport: Transport,
        app: Any,
        signing_key: bytes | None = None,
        unix_time_s: float | None = None,
    ) -> None:
        self.link = transport
        self.app = app
        self.params = app.params.snapshot("MAV_")
        self.sysid = int(app.params.get("SYS_SYSID"))
        self.mav = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=COMP_ID)
        self.mav.robust_parsing = True
        self.counters = MavCounters()
        self.vehicle = VehicleState()
        self.manager = ManagerState()
        self.cmd = Command()
        self.adopted = False
        self.autopilot: tuple[int, int] | None = None
        self._legacy_crc = legacy_286_crc_extra()
        self._t_ns = 0
        self._boot_ns: int | None = None
        self._due: dict[str, int] = {}
        self._att_period_ns = int(1e9 / self.params.att_rate)
        self._param_queue: deque[int] = deque()
        self._param_echo: list[str] = []
        self._msg_index = 0
        self._param_version = app.params.version
        self._statustext_id = 0
        self._last_rx_ns: int | None = None  # last valid message from a peer
        self.link_lost_since: int | None = None
        self.signing = signing_key is not None
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError("MAVLink signing key must be 32 bytes")
            s = self.mav.signing
            s.secret_key = bytes(signing_key)
            s.sign_outgoing = True
            s.link_id = 0
            # RADIO_STATUS is the one message the signing spec lets through unsigned.
            s.allow_unsigned_callback = _allow_unsigned
            if unix_time_s is not None:
                s.timestamp = max(0, int((unix_time_s - SIGN_EPOCH_S) * 1e5))

    # ----- the per-tick entry point ---------------------------------------------------------
    def tick(self, t_ns: int, unix_time_s: float | None = None) -> None:
        self._t_ns = t_ns
        if self._boot_ns is None:
            self._boot_ns = t_ns
        if self.app.params.version != self._param_version:
            self._param_version = self.app.params.version
            self.params = self.app.params.snapshot("MAV_")
            self._att_period_ns = int(1e9 / self.params.att_rate)
        if self.signing and unix_time_s is not None:
            s = self.mav.signing
            s.timestamp = max(s.timestamp, int((unix_time_s - SIGN_EPOCH_S) * 1e5))
        for name in self._param_echo:  # PARAM_SETs queued last tick are applied now
            self._send_param(name)
        self._param_echo.clear()
        self._receive()
        self._check_link()
        self._apply_rates()
        self._send_periodic()

    def _check_link(self) -> None:
        """Link loss: the gimbal keeps stabilising on its last setpoint (rate commands stop
        after MAV_CMD_TIMEOUT anyway) and says so; when a peer is heard again, for how long
        it was gone. Both notes go to the log and, once the link is back, to the GCS."""
        last = self._last_rx_ns
        if last is None:
            return
        gap = self._t_ns - last
        if self.link_lost_since is None and gap > self.params.loss_s * 1e9:
            self.link_lost_since = last
            self.app.note(
                f"mavlink: link lost (nothing heard for {self.params.loss_s:.1f} s); "
                "holding the last setpoint"
            )
        elif self.link_lost_since is not None and gap == 0:
            lost = (self._t_ns - self.link_lost_since) * 1e-9
            self.link_lost_since = None
            self.app.note(f"mavlink: link back after {lost:.1f} s")

    def close(self) -> None:
        self.link.close()

    # ----- receive --------------------------------------------------------------------------
    def _receive(self) -> None:
        p = self.params
        mav = self.mav
        # Read only what the parser can hold: the rest waits in the link (a socket's
        # kernel buffer, which drops on overflow), so a flood costs no more per tick.
        backlog = mav.buf_len()
        data = self.link.read(max(0, p.rx_bytes - backlog))
        if backlog + len(data) > max(_MAX_PARSER_BACKLOG, p.rx_bytes):
            # A flood we cannot keep up with: keep the newest bytes, count the rest.
            drop = backlog + len(data) - max(_MAX_PARSER_BACKLOG, p.rx_bytes)
            self.counters.rx_dropped_bytes += drop
            buf = bytes(mav.buf[mav.buf_index :]) + data
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink.HEADER_LEN_V1 + 2
            data = buf[drop:]
        handled = 0
        chunk = data
        while handled < p.rx_max:
            try:
                m = mav.parse_char(chunk)
            except Exception:  # robust_parsing should catch all; count, never crash
                m = None
                self.counters.rx_bad_frame += 1
                mav.buf = bytearray()
                mav.buf_index = 0
            chunk = b""
            if m is None:
                break
            handled += 1
            self._dispatch(m)
        else:
            if mav.buf_len() > 0:
                self.counters.rx_deferred_ticks += 1

    def _dispatch(self, m: Any) -> None:
        c = self.counters
        t = m.get_type()
        if t == "BAD_DATA":
            reason = str(getattr(m, "reason", ""))
            if "CRC" in reason:
                if " 286 " in reason + " " and self._try_legacy_286(bytes(m.data)):
                    return
                c.rx_bad_crc += 1
            elif "signature" in reason:
                c.rx_rejected_signature += 1
            else:
                c.rx_bad_frame += 1
            return
        if t == "UNKNOWN" or m.get_msgId() < 0:
            c.rx_unknown_id += 1
            return
        c.rx_msgs += 1
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src == (self.sysid, COMP_ID):
            return  # our own echo (a broadcast link)
        self._last_rx_ns = self._t_ns
        handler = _HANDLERS.get(m.get_msgId())
        if handler is None:
            return
        try:
            handler(self, m, src)
        except (ValueError, TypeError, OverflowError, ArithmeticError):
            c.rx_invalid_fields += 1

    def _for_us(self, target_system: int, target_component: int) -> bool:
        ok = target_system in (0, self.sysid) and target_component in (0, COMP_ID)
        if not ok:
            self.counters.rx_not_for_us += 1
        return ok

    def _try_legacy_286(self, frame: bytes) -> bool:
        """A 286 whose CRC fails with today's extra: check it against the pre-2020 one."""
        if len(frame) < 12 or frame[0] != mavlink.PROTOCOL_MARKER_V2:
            return False
        plen = frame[1]
        signed = frame[2] & mavlink.MAVLINK_IFLAG_SIGNED
        end = 10 + plen
        if len(frame) < end + 2 + (13 if signed else 0):
            return False
        crc = x25crc(frame[1:end])
        crc.accumulate([self._legacy_crc])
        if crc.crc != struct.unpack("<H", frame[end : end + 2])[0]:
            return False
        if self.signing:  # a legacy frame still has to pass signing
            if not signed or not self.mav.check_signature(
                bytearray(frame[: end + 2 + 13]), frame[5], frame[6]
            ):
                self.counters.rx_rejected_signature += 1
                return True
        payload = frame[10:end].ljust(_LEGACY_286.size, b"\0")[: _LEGACY_286.size]
        f = _LEGACY_286.unpack(payload)
        self.counters.rx_legacy_286 += 1
        self.counters.rx_msgs += 1
        if not self._for_us(f[11], f[12]):
            return True
        q = np.array(f[1:5], dtype=float)
        self._set_vehicle(q, "286-legacy", 0, 0)
        return True

    # ----- handlers -------------------------------------------------------------------------
    def _on_heartbeat(self, m: Any, src: tuple[int, int]) -> None:
        is_autopilot = m.autopilot != mavlink.MAV_AUTOPILOT_INVALID and m.type not in (
            mavlink.MAV_TYPE_GCS,
            mavlink.MAV_TYPE_GIMBAL,
        )
        if not is_autopilot:
            return
        self.autopilot = src
        if self.params.adopt_sysid and not self.adopted and src[0] != self.sysid:
            self.adopted = True
            old, self.sysid = self.sysid, src[0]
            self.mav.srcSystem = self.sysid
            self._status(mavlink.MAV_SEVERITY_INFO, f"sysid {old} -> {self.sysid} (autopilot)")
        self.adopted = True

    def _on_device_set_attitude(self, m: Any, src: tuple[int, int]) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        self._attitude_command(
            m.flags, m.q, m.angular_velocity_x, m.angular_velocity_y, f"284 from {src}"
        )

    def _on_manager_set_attitude(self, m: Any, src: tuple[int, int]) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        if m.gimbal_device_id not in (0, COMP_ID) or not self._may_control(src):
            return
        flags = m.flags & 0xFFFF
        self._attitude_command(
            flags, m.q, m.angular_velocity_x, m.angular_velocity_y, f"282 from {src}"
        )

    def _attitude_command(self, flags: int, q, wx: float, wy: float, source: str) -> None:
        if flags & mavlink.GIMBAL_DEVICE_FLAGS_RETRACT:
            self._command("retract", 0.0, 0.0, source)
            return
        if flags & mavlink.GIMBAL_DEVICE_FLAGS_NEUTRAL:
            self._command("neutral", 0.0, 0.0, source)
            return
        lock = flags & (
            mavlink.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | mavlink.GIMBAL_DEVICE_FLAGS_PITCH_LOCK
        )
        mode = "stabilize" if lock else "hold"
        q = [float(v) for v in q]
        if all(math.isnan(v) for v in q):
            if math.isnan(wx) and math.isnan(wy):
                return  # nothing asked
            self._rate_command(mode, wx, -wy, source)  # FRD y rate → FLU pitch rate sign
            return
        qa = np.array(q)
        n = float(np.linalg.norm(qa))
        if not np.all(np.isfinite(qa)) or abs(n - 1.0) > 0.05:
            self.counters.rx_invalid_fields += 1
            return
        _yaw, pitch_ned, roll_ned = quat_to_euler_zyx(qa / n)
        self._command(mode, roll_ned, -pitch_ned, source)

    def _on_autopilot_state(self, m: Any, src: tuple[int, int]) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        q = np.array(m.q, dtype=float)
        if np.all(np.isfinite(q)) and abs(float(np.linalg.norm(q)) - 1.0) < 0.05:
            self._set_vehicle(q, "286", m.estimator_status, m.landed_state)
        else:
            self.counters.rx_invalid_fields += 1
            return
        # Velocity: NaN is the spec's "unknown"; beyond any airframe's speed is a bad field.
        # Velocity without heading is of no use (the aiding rotates it into the camera).
        v = np.array((m.vx, m.vy, m.vz), dtype=float)
        if not (np.all(np.isfinite(v)) and float(np.linalg.norm(v)) < VEL_MAX_M_S):
            if not np.all(np.isnan(v)):
                self.counters.rx_invalid_fields += 1
            self.vehicle.motion = None
            return
        # angular_velocity_z is a MAVLink 2 extension: a sender that predates it leaves it
        # zero-filled, so exactly 0.0 counts as unknown like NaN (a real rate never is).
        wz = float(getattr(m, "angular_velocity_z", math.nan))
        wz_enu = -wz if math.isfinite(wz) and wz != 0.0 and abs(wz) < 10.0 else None
        heading = wrap_pi(math.pi / 2 - quat_to_euler_zyx(self.vehicle.q_ned)[0])
        self.vehicle.motion = (ned_to_enu(v), heading, wz_enu)
        self.vehicle.motion_t_ns = self._t_ns

    def vehicle_motion(
        self, now_ns: int, max_age_ns: int
    ) -> tuple[np.ndarray, float, float | None] | None:
        """(velocity ENU m/s, vehicle heading ENU rad, yaw rate ENU rad/s or None) from
        the autopilot's last 286, if it was received less than max_age_ns before now_ns
        with an attitude and a velocity; else None."""
        v = self.vehicle
        if v.motion is None or now_ns - v.motion_t_ns > max_age_ns:
            return None
        return v.motion

    def _on_attitude(self, m: Any, src: tuple[int, int]) -> None:
        if self.autopilot is not None and src != self.autopilot:
            return
        if self._t_ns - self.vehicle.t_ns < 1e9 and self.vehicle.source.startswith("286"):
            return  # 286 is fresher and richer; ATTITUDE is the fallback
        vals = (m.roll, m.pitch, m.yaw)
        if not all(math.isfinite(v) for v in vals):
            self.counters.rx_invalid_fields += 1
            return
        self._set_vehicle(euler_zyx_to_quat(m.yaw, m.pitch, m.roll), "ATTITUDE", 0, 0)

    def _set_vehicle(self, q_ned: np.ndarray, source: str, est: int, landed: int) -> None:
        v = self.vehicle
        v.t_ns, v.q_ned, v.source = self._t_ns, q_ned / np.linalg.norm(q_ned), source
        v.estimator_status, v.landed_state = int(est), int(landed)

    def _on_command_long(self, m: Any, src: tuple[int, int]) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._command_in(m.command, p, src)

    def _on_command_int(self, m: Any, src: tuple[int, int]) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        p = (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z)
        self._command_in(m.command, p, src)

    def _command_in(self, command: int, p: tuple, src: tuple[int, int]) -> None:
        self.counters.commands += 1
        fn = _COMMANDS.get(command)
        if fn is None:
            self._ack(command, mavlink.MAV_RESULT_UNSUPPORTED, src)
            return
        try:
            result = fn(self, p, src)
        except (ValueError, TypeError, OverflowError, ArithmeticError):
            self.counters.rx_invalid_fields += 1
            result = mavlink.MAV_RESULT_DENIED
        if result is not None:
            self._ack(command, result, src)

    def _cmd_request_message(self, p: tuple, src: tuple[int, int]) -> int | None:
        msg_id = _int_param(p[0])
        senders = {
            mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION: self._send_device_information,
            mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION: self._send_manager_information,
            mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS: self._send_manager_status,
            mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS: self._send_attitude_status,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._send_autopilot_version,
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._send_heartbeat,
        }
        fn = senders.get(msg_id)
        if fn is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        self._ack(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_RESULT_ACCEPTED, src)
        fn()
        return None

    def _cmd_set_message_interval(self, p: tuple, src: tuple[int, int]) -> int:
        msg_id, interval_us = _int_param(p[0]), p[1]
        if msg_id != mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if not math.isfinite(interval_us):
            return mavlink.MAV_RESULT_DENIED
        if interval_us == 0:  # default
            hz = PARAMS.params[0].default
        elif interval_us < 0:
            self._status(mavlink.MAV_SEVERITY_WARNING, "attitude status cannot be disabled")
            return mavlink.MAV_RESULT_DENIED
        else:
            hz = min(50, max(10, round(1e6 / interval_us)))
        self.app.params.request_set("MAV_ATT_RATE", int(hz), "mavlink")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_mount_control(self, p: tuple, src: tuple[int, int]) -> int:
        """MAV_CMD_DO_MOUNT_CONTROL: param1 pitch, param2 roll, param3 yaw (deg), param7
        MAV_MOUNT_MODE. Angles are earth-frame (ArduPilot's reading), so: stabilise."""
        mode = _int_param(p[6]) if math.isfinite(p[6]) else mavlink.MAV_MOUNT_MODE_MAVLINK_TARGETING
        if mode == mavlink.MAV_MOUNT_MODE_RETRACT:
            self._command("retract", 0.0, 0.0, f"205 from {src}")
        elif mode == mavlink.MAV_MOUNT_MODE_NEUTRAL:
            self._command("neutral", 0.0, 0.0, f"205 from {src}")
        elif mode in (
            mavlink.MAV_MOUNT_MODE_MAVLINK_TARGETING,
            mavlink.MAV_MOUNT_MODE_RC_TARGETING,
        ):
            pitch, roll = _finite_or(p[0], 0.0), _finite_or(p[1], 0.0)
            self._command("stabilize", math.radians(roll), -math.radians(pitch), f"205 from {src}")
        else:
            return mavlink.MAV_RESULT_UNSUPPORTED  # GPS/ROI/SYSID targeting needs a position
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_manager_pitchyaw(self, p: tuple, src: tuple[int, int]) -> int:
        """MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW: param1 pitch, param2 yaw (deg), param3/4 rates
        (deg/s), param5 GIMBAL_MANAGER_FLAGS, param7 gimbal device id. Yaw is ignored: there
        is no yaw axis."""
        if _int_param(_finite_or(p[6], 0.0)) not in (0, COMP_ID):
            return mavlink.MAV_RESULT_DENIED
        if not self._may_control(src):
            return mavlink.MAV_RESULT_DENIED
        flags = _int_param(_finite_or(p[4], 0.0))
        if flags & mavlink.GIMBAL_MANAGER_FLAGS_RETRACT:
            self._command("retract", 0.0, 0.0, f"1000 from {src}")
            return mavlink.MAV_RESULT_ACCEPTED
        if flags & mavlink.GIMBAL_MANAGER_FLAGS_NEUTRAL:
            self._command("neutral", 0.0, 0.0, f"1000 from {src}")
            return mavlink.MAV_RESULT_ACCEPTED
        lock = flags & mavlink.GIMBAL_MANAGER_FLAGS_PITCH_LOCK
        mode = "stabilize" if lock or flags == 0 else "hold"
        if math.isfinite(p[0]):
            self._command(mode, 0.0, -math.radians(p[0]), f"1000 from {src}")
        elif math.isfinite(p[2]):
            self._rate_command(mode, 0.0, -math.radians(p[2]), f"1000 from {src}")
        else:
            return mavlink.MAV_RESULT_DENIED
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_manager_configure(self, p: tuple, src: tuple[int, int]) -> int:
        """MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE: params 1-4 primary/secondary sysid/compid;
        -1 leave, -2 the sender, -3 release; param7 gimbal device id."""
        if _int_param(_finite_or(p[6], 0.0)) not in (0, COMP_ID):
            return mavlink.MAV_RESULT_DENIED

        def pick(cur: tuple[int, int], s: float, c: float) -> tuple[int, int]:
            s, c = _finite_or(s, -1.0), _finite_or(c, -1.0)
            if s == -1.0 or c == -1.0:
                return cur
            if s == -2.0 or c == -2.0:
                return src
            if s == -3.0 or c == -3.0:
                return (0, 0)
            if 0 <= s <= 255 and 0 <= c <= 255:
                return (int(s), int(c))
            raise ValueError("bad sysid/compid")

        mgr = self.manager
        new_primary = pick(mgr.primary, p[0], p[1])
        new_secondary = pick(mgr.secondary, p[2], p[3])
        if (
            mgr.primary not in ((0, 0), src, self.autopilot or (0, 0))
            and new_primary != mgr.primary
        ):
            return mavlink.MAV_RESULT_DENIED  # someone else holds primary control
        changed = (new_primary, new_secondary) != (mgr.primary, mgr.secondary)
        mgr.primary, mgr.secondary = new_primary, new_secondary
        if changed:
            self._status(
                mavlink.MAV_SEVERITY_INFO,
                f"gimbal control: primary {new_primary[0]}/{new_primary[1]}",
            )
            self._send_manager_status()
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_preflight_storage(self, p: tuple, src: tuple[int, int]) -> int:
        action = _int_param(_finite_or(p[0], -1.0))
        if action != 1:
            return mavlink.MAV_RESULT_UNSUPPORTED  # only "write" is supported
        try:
            path = self.app.save_params()
        except Exception as e:  # disk full, read-only: say so, keep running
            self._status(mavlink.MAV_SEVERITY_ERROR, f"param save failed: {e}"[:200])
            return mavlink.MAV_RESULT_FAILED
        if path is None:
            self._status(mavlink.MAV_SEVERITY_WARNING, "no config file to save to")
            return mavlink.MAV_RESULT_DENIED
        self._status(mavlink.MAV_SEVERITY_INFO, f"params saved to {path}"[:200])
        return mavlink.MAV_RESULT_ACCEPTED

    def _may_control(self, src: tuple[int, int]) -> bool:
        prim = self.manager.primary
        return prim == (0, 0) or src in (prim, self.manager.secondary)

    # ----- parameters -----------------------------------------------------------------------
    def _on_param_request_list(self, m: Any, src: tuple[int, int]) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        self._param_queue = deque(range(len(self.app.params)))

    def _on_param_request_read(self, m: Any, src: tuple[int, int]) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        table = self.app.params
        if m.param_index >= 0:
            if m.param_index >= len(table):
                self._status(mavlink.MAV_SEVERITY_WARNING, f"no parameter #{m.param_index}")
                return
            self._send_param(table.name_at(m.param_index))
            return
        name = _param_name(m.param_id)
        if name not in table:
            self._status(mavlink.MAV_SEVERITY_WARNING, f"unknown parameter {name}")
            return
        self._send_param(name)

    def _on_param_set(self, m: Any, src: tuple[int, int]) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        table = self.app.params
        name = _param_name(m.param_id)
        if name not in table:
            self.counters.param_rejects += 1
            self._status(mavlink.MAV_SEVERITY_WARNING, f"unknown parameter {name}"[:50])
            return
        want = table.mavlink_type(name)
        if m.param_type not in (want, 0) and not (
            want == MAV_PARAM_TYPE_INT32 and m.param_type in _INT_TYPES
        ):
            self.counters.param_rejects += 1
            self._status(mavlink.MAV_SEVERITY_WARNING, f"{name}: wrong type {m.param_type}")
            self._send_param(name)
            return
        value: Any = float(m.param_value)
        spec = table.spec(name)
        if spec.type is not float:
            value = int(value) if math.isfinite(value) and value == int(value) else value
        elif math.isfinite(value):
            value = float(f"{value:.7g}")  # the decimal the sender meant, not float32 noise
        try:
            table.request_set(name, value, "mavlink")
        except ValueError as e:  # ParamError: out of range, wrong type, not finite
            self.counters.param_rejects += 1
            self._status(mavlink.MAV_SEVERITY_WARNING, str(e)[:200])
            self._send_param(name)
            return
        self.counters.param_sets += 1
        if spec.reboot:
            self._status(mavlink.MAV_SEVERITY_NOTICE, f"{name} takes effect after a reboot")
        self._param_echo.append(name)  # answered once applied, at the next tick boundary

    def _send_param(self, name: str) -> None:
        table = self.app.params
        v = table.get(name)
        ptype = table.mavlink_type(name)
        self._send(
            self.mav.param_value_encode(
                name.encode("ascii"), float(v), ptype, len(table), table.index(name)
            )
        )

    # ----- commands into the app ------------------------------------------------------------
    def _command(self, mode: str, roll: float, pitch: float, source: str) -> None:
        lim = self.app.params.snapshot("MNT_")
        if mode in ("stabilize", "hold"):
            roll = min(max(roll, lim.roll_min), lim.roll_max)
            pitch = min(max(pitch, lim.pit_min), lim.pit_max)
        c = self.cmd
        c.mode, c.roll, c.pitch = mode, roll, pitch
        c.roll_rate = c.pitch_rate = math.nan
        c.t_ns, c.source = self._t_ns, source
        c.history.append((self._t_ns, mode, roll, pitch, source))
        self.app.command(mode, roll, pitch, source)

    def _rate_command(self, mode: str, roll_rate: float, pitch_rate: float, source: str) -> None:
        c = self.cmd
        if c.mode != mode or not math.isfinite(c.pitch_rate):
            c.roll, c.pitch = self.app.setpoint
        c.mode = mode
        c.roll_rate = _finite_or(roll_rate, 0.0)
        c.pitch_rate = _finite_or(pitch_rate, 0.0)
        c.t_ns, c.source = self._t_ns, source

    def _apply_rates(self) -> None:
        c = self.cmd
        if not math.isfinite(c.pitch_rate):
            return
        if self._t_ns - c.t_ns > self.params.cmd_timeout * 1e9:
            c.roll_rate = c.pitch_rate = math.nan  # stale: stop where we are
            return
        dt = 1.0 / 50.0
        lim = self.app.params.snapshot("MNT_")
        c.roll = min(max(c.roll + c.roll_rate * dt, lim.roll_min), lim.roll_max)
        c.pitch = min(max(c.pitch + c.pitch_rate * dt, lim.pit_min), lim.pit_max)
        self.app.command(c.mode, c.roll, c.pitch, c.source)

    # ----- transmit -------------------------------------------------------------------------
    def _send(self, msg: Any) -> None:
        try:
            buf = msg.pack(self.mav)
        except Exception:  # a value that cannot be packed is a bug; count it, go on
            self.counters.rx_invalid_fields += 1
            return
        self.mav.seq = (self.mav.seq + 1) % 256
        self.counters.tx_msgs += 1
        self.link.write(buf)

    def _every(self, key: str, period_ns: int) -> bool:
        due = self._due.get(key)
        if due is None or self._t_ns >= due:
            nxt = (due if due is not None else self._t_ns) + period_ns
            self._due[key] = nxt if nxt > self._t_ns else self._t_ns + period_ns
            return True
        return False

    def _send_periodic(self) -> None:
        if self._every("hb", 1_000_000_000):
            self._send_heartbeat()
        if self._every("att", self._att_period_ns):
            self._send_attitude_status()
        if self._every("mgr", int(1e9 / self.params.mgr_rate)):
            self._send_manager_status()
        for _ in range(min(self.params.param_n, len(self._param_queue))):
            self._send_param(self.app.params.name_at(self._param_queue.popleft()))
        msgs = self.app.status.messages
        while self._msg_index < len(msgs):
            text = msgs[self._msg_index]
            self._msg_index += 1
            sev = mavlink.MAV_SEVERITY_INFO
            if text.startswith(("health", "vision error", "vision disabled")):
                sev = mavlink.MAV_SEVERITY_WARNING
            if text.startswith("health") and self.app.status.health & _CRITICAL:
                sev = mavlink.MAV_SEVERITY_CRITICAL
            self._statustext(sev, text)

    def _status(self, severity: int, text: str) -> None:
        """A STATUSTEXT of our own (not an app message): also logged by the app."""
        self.app.note(text)
        self._msg_index = len(self.app.status.messages)
        self._statustext(severity, text)

    def _statustext(self, severity: int, text: str) -> None:
        raw = text.encode("ascii", "replace")
        if len(raw) <= 50:
            self._send(self.mav.statustext_encode(severity, raw, 0, 0))
            return
        self._statustext_id = self._statustext_id % 65535 + 1
        for seq, i in enumerate(range(0, len(raw), 50)):
            self._send(
                self.mav.statustext_encode(severity, raw[i : i + 50], self._statustext_id, seq)
            )

    def _ack(self, command: int, result: int, src: tuple[int, int]) -> None:
        self._send(self.mav.command_ack_encode(command, result, 0, 0, src[0], src[1]))

    def system_status(self) -> int:
        st = self.app.status
        if st.imu_estimate is None:
            return mavlink.MAV_STATE_BOOT
        if st.health & _CRITICAL:
            return mavlink.MAV_STATE_CRITICAL
        return mavlink.MAV_STATE_ACTIVE

    def _send_heartbeat(self) -> None:
        from firmware_app.control.gimbal_controller import MODES

        mode = self.app.status.mode
        self._send(
            self.mav.heartbeat_encode(
                mavlink.MAV_TYPE_GIMBAL,
                mavlink.MAV_AUTOPILOT_INVALID,
                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                MODES.index(mode) if mode in MODES else 0,
                self.system_status(),
            )
        )

    def _time_boot_ms(self) -> int:
        return int((self._t_ns - (self._boot_ns or 0)) // 1_000_000) & 0xFFFFFFFF

    def _cap_flags(self) -> int:
        return (
            mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_RETRACT
            | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_NEUTRAL
            | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_ROLL_AXIS
            | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_ROLL_FOLLOW
            | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_ROLL_LOCK
            | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_AXIS
            | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_FOLLOW
            | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_LOCK
        )

    def limits_ned(self) -> tuple[float, float, float, float]:
        """(roll_min, roll_max, pitch_min, pitch_max) in MAVLink's sense (pitch up +)."""
        lim = self.app.params.snapshot("MNT_")
        return lim.roll_min, lim.roll_max, -lim.pit_max, -lim.pit_min

    def _send_device_information(self) -> None:
        rmin, rmax, pmin, pmax = self.limits_ned()
        uid = int.from_bytes(hashlib.sha256(VENDOR + MODEL).digest()[:8], "little") >> 1
        self._send(
            self.mav.gimbal_device_information_encode(
                self._time_boot_ms(),
                VENDOR,
                MODEL,
                b"",
                FW_VERSION,
                0,
                uid,
                self._cap_flags(),
                0,
                rmin,
                rmax,
                pmin,
                pmax,
                math.nan,
                math.nan,
                0,
                self._cap_flags(),
            )
        )

    def _send_manager_information(self) -> None:
        rmin, rmax, pmin, pmax = self.limits_ned()
        self._send(
            self.mav.gimbal_manager_information_encode(
                self._time_boot_ms(), self._cap_flags(), COMP_ID, rmin, rmax, pmin, pmax, 0.0, 0.0
            )
        )

    def _send_manager_status(self) -> None:
        mgr = self.manager
        self._send(
            self.mav.gimbal_manager_status_encode(
                self._time_boot_ms(),
                self._device_flags(),
                COMP_ID,
                mgr.primary[0],
                mgr.primary[1],
                mgr.secondary[0],
                mgr.secondary[1],
            )
        )

    def _send_autopilot_version(self) -> None:
        caps = (
            mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        )
        self._send(
            self.mav.autopilot_version_encode(
                caps, FW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0
            )
        )

    def _device_flags(self) -> int:
        mode = self.app.status.mode
        f = mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME
        if mode == "retract":
            f |= mavlink.GIMBAL_DEVICE_FLAGS_RETRACT
        elif mode == "neutral":
            f |= mavlink.GIMBAL_DEVICE_FLAGS_NEUTRAL
        elif mode == "stabilize":
            f |= mavlink.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | mavlink.GIMBAL_DEVICE_FLAGS_PITCH_LOCK
        return f

    def failure_flags(self) -> int:
        h = self.app.status.health
        f = 0
        if h & HEALTH_SERVO:
            f |= mavlink.GIMBAL_DEVICE_ERROR_FLAGS_MOTOR_ERROR
        if h & HEALTH_IMU:
            f |= mavlink.GIMBAL_DEVICE_ERROR_FLAGS_COMMS_ERROR  # the IMU is lost on its bus
        if h & HEALTH_ESTIMATOR:
            f |= mavlink.GIMBAL_DEVICE_ERROR_FLAGS_SOFTWARE_ERROR
        if getattr(self.app.status, "calibrating", False):
            f |= mavlink.GIMBAL_DEVICE_ERROR_FLAGS_CALIBRATION_RUNNING
        cmd = self.app.status.command
        if cmd is not None:
            lim = self.app.params.snapshot("MNT_")
            if not lim.roll_min + 1e-3 < cmd.roll_rad < lim.roll_max - 1e-3:
                f |= mavlink.GIMBAL_DEVICE_ERROR_FLAGS_AT_ROLL_LIMIT
            if not lim.pit_min + 1e-3 < cmd.pitch_rad < lim.pit_max - 1e-3:
                f |= mavlink.GIMBAL_DEVICE_ERROR_FLAGS_AT_PITCH_LIMIT
        return f

    def attitude_ned(self) -> tuple[np.ndarray, tuple[float, float, float]]:
        """The estimated camera attitude as MAVLink wants it: q (w, x, y, z) FRD, roll and
        pitch to the horizon, yaw to the vehicle heading; and the FRD body rates."""
        st = self.app.status
        est = st.fused if st.fused is not None and st.fused.valid else st.imu_estimate
        if est is None:
            return np.array(_NAN4), (math.nan, math.nan, math.nan)
        roll, pitch = est.roll_rad, est.pitch_rad
        yaw_rel = self._yaw_in_vehicle(roll, pitch)
        q = euler_zyx_to_quat(-yaw_rel, -pitch, roll)
        gx, gy, gz = self.app.last_gyro
        return q, (gx, -gy, -gz)

    def _yaw_in_vehicle(self, roll: float, pitch: float) -> float:
        """Camera yaw relative to the vehicle heading (FLU sign). A roll/pitch gimbal has no
        yaw joint, but a tilted base makes the camera heading differ from the vehicle's.
        The base attitude comes from the autopilot (286/ATTITUDE, if fresh) or else from
        our camera estimate and the measured joints."""
        servo = self.app.status.servo
        if servo is None or not (math.isfinite(servo.roll_rad) and math.isfinite(servo.pitch_rad)):
            return 0.0
        r_base_cam = rot_x(servo.roll_rad) @ rot_y(servo.pitch_rad)
        v = self.vehicle
        if v.q_ned is not None and self._t_ns - v.t_ns < 500_000_000:
            yaw_v, pitch_v, roll_v = quat_to_euler_zyx(v.q_ned)
            r_world_base = euler_zyx_to_rotmat(0.0, -pitch_v, roll_v)
        else:
            up_base = r_base_cam @ up_in_body(roll, pitch)
            rb, pb = roll_pitch_from_up(up_base)
            r_world_base = euler_zyx_to_rotmat(0.0, pb, rb)
        yaw, _, _ = rotmat_to_euler_zyx(r_world_base @ r_base_cam)
        return wrap_pi(yaw)

    def _send_attitude_status(self) -> None:
        q, (wx, wy, wz) = self.attitude_ned()
        self._send(
            self.mav.gimbal_device_attitude_status_encode(
                0,
                0,
                self._time_boot_ms(),
                self._device_flags(),
                [float(v) for v in q],
                wx,
                wy,
                wz,
                self.failure_flags(),
                math.nan,
                math.nan,
                0,
            )
        )


def _allow_unsigned(mav: Any, msg_id: int) -> bool:
    return msg_id == mavlink.MAVLINK_MSG_ID_RADIO_STATUS


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\0", 1)[0].strip().upper()


def _int_param(v: float) -> int:
    if not math.isfinite(v):
        raise ValueError("not finite")
    return int(round(v))


def _finite_or(v: float, default: float) -> float:
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else default


_INT_TYPES = (1, 2, 3, 4, 5, 6, 7, 8)  # MAV_PARAM_TYPE_UINT8 .. INT64
_ = MAV_PARAM_TYPE_REAL32

_HANDLERS = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: MavlinkGimbal._on_heartbeat,
    mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_SET_ATTITUDE: MavlinkGimbal._on_device_set_attitude,
    mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_SET_ATTITUDE: MavlinkGimbal._on_manager_set_attitude,
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_STATE_FOR_GIMBAL_DEVICE: MavlinkGimbal._on_autopilot_state,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: MavlinkGimbal._on_attitude,
    mavlink.MAVLINK_MSG_ID_COMMAND_LONG: MavlinkGimbal._on_command_long,
    mavlink.MAVLINK_MSG_ID_COMMAND_INT: MavlinkGimbal._on_command_int,
    mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: MavlinkGimbal._on_param_request_list,
    mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ: MavlinkGimbal._on_param_request_read,
    mavlink.MAVLINK_MSG_ID_PARAM_SET: MavlinkGimbal._on_param_set,
}

_COMMANDS = {
    mavlink.MAV_CMD_REQUEST_MESSAGE: MavlinkGimbal._cmd_request_message,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: MavlinkGimbal._cmd_set_message_interval,
    mavlink.MAV_CMD_DO_MOUNT_CONTROL: MavlinkGimbal._cmd_mount_control,
    mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW: MavlinkGimbal._cmd_manager_pitchyaw,
    mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE: MavlinkGimbal._cmd_manager_configure,
    mavlink.MAV_CMD_PREFLIGHT_STORAGE: MavlinkGimbal._cmd_preflight_storage,
}

__all__ = [
    "COMP_ID",
    "MavlinkGimbal",
    "MavCounters",
    "PARAMS",
    "legacy_286_crc_extra",
    "signing_key_from_config",
]
