"""The MAVLink gimbal device (gimbal protocol v2): what a gimbal device sends and obeys.

Out: HEARTBEAT (MAV_TYPE_GIMBAL), GIMBAL_DEVICE_ATTITUDE_STATUS at MAV_ATT_RATE (or as
SET_MESSAGE_INTERVAL asks), GIMBAL_DEVICE_INFORMATION and AUTOPILOT_VERSION on request.
In: GIMBAL_DEVICE_SET_ATTITUDE (284, from an autopilot that is the manager: PX4
`output_mavlink`, ArduPilot `AP_Mount_MAVLink`), MAV_CMD_DO_MOUNT_CONTROL,
MAV_CMD_REQUEST_MESSAGE, MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_PREFLIGHT_STORAGE.

Frames. The firmware is ENU/FLU throughout (estimation/geometry.py); MAVLink is NED/FRD:
roll is the same, pitch and yaw change sign (positive pitch is up). The conversion is
made in this package and nowhere else. Attitude status carries roll and pitch relative to
the horizon and yaw relative to the vehicle heading (GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME).
"""

from __future__ import annotations

import hashlib
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware_app.control.gimbal_controller import MODES
from firmware_app.estimation.geometry import (
    euler_zyx_to_quat,
    euler_zyx_to_rotmat,
    quat_to_euler_zyx,
    roll_pitch_from_up,
    rot_x,
    rot_y,
    rotmat_to_euler_zyx,
    up_in_base,
    wrap_pi,
)
from firmware_app.events import Severity
from firmware_app.health import CRITICAL
from firmware_app.records import HEALTH_ESTIMATOR, HEALTH_IMU, HEALTH_SERVO
from firmware_app.telemetry.endpoint import PARAMS, MavEndpoint, mavlink
from firmware_app.telemetry.vehicle_state import VehicleState

VENDOR = b"skyline-gimbal"
MODEL = b"SG-2AX Dynamixel"
FW_VERSION = (0 << 24) | (0 << 16) | (1 << 8) | 0  # dev.patch.minor.major = 0.1.0
_NAN4 = [math.nan] * 4
CAP_FLAGS = (
    mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_RETRACT
    | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_NEUTRAL
    | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_ROLL_AXIS
    | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_ROLL_FOLLOW
    | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_ROLL_LOCK
    | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_AXIS
    | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_FOLLOW
    | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_LOCK
)


@dataclass(frozen=True)
class MountLimits:
    """The MNT_ angle limits (FLU radians), the one place that applies them."""

    roll_min: float
    roll_max: float
    pit_min: float
    pit_max: float

    @classmethod
    def of(cls, params) -> MountLimits:
        m = params.snapshot("MNT_")
        return cls(m.roll_min, m.roll_max, m.pit_min, m.pit_max)

    def clamp(self, roll: float, pitch: float) -> tuple[float, float]:
        return (
            min(max(roll, self.roll_min), self.roll_max),
            min(max(pitch, self.pit_min), self.pit_max),
        )

    def at_limit(self, roll: float, pitch: float, margin: float = 1e-3) -> tuple[bool, bool]:
        return (
            not self.roll_min + margin < roll < self.roll_max - margin,
            not self.pit_min + margin < pitch < self.pit_max - margin,
        )

    def ned(self) -> tuple[float, float, float, float]:
        """(roll_min, roll_max, pitch_min, pitch_max) in MAVLink's sense (pitch up +)."""
        return self.roll_min, self.roll_max, -self.pit_max, -self.pit_min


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


def _int_param(v: float) -> int:
    if not math.isfinite(v):
        raise ValueError("not finite")
    return int(round(v))


def finite_or(v: float, default: float) -> float:
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else default


class GimbalDevice:
    """`ep.app` is duck-typed: params, status, setpoint, command(), save_params(),
    last_gyro."""

    def __init__(self, ep: MavEndpoint, vehicle: VehicleState) -> None:
        self.ep = ep
        self.app = ep.app
        self.vehicle = vehicle
        self.cmd = Command()
        self.att_period_ns = int(1e9 / ep.params.att_rate)
        # REQUEST_MESSAGE: message id -> sender (the manager adds its own)
        self.senders = {
            mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION: self.send_information,
            mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS: self.send_attitude_status,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.send_autopilot_version,
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self.send_heartbeat,
        }
        ep.handlers[mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_SET_ATTITUDE] = self._on_set_attitude
        ep.commands.update(
            {
                mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
                mavlink.MAV_CMD_DO_MOUNT_CONTROL: self._cmd_mount_control,
                mavlink.MAV_CMD_PREFLIGHT_STORAGE: self._cmd_preflight_storage,
                mavlink.MAV_CMD_PREFLIGHT_CALIBRATION: self._cmd_preflight_calibration,
            }
        )

    def params_changed(self) -> None:
        self.att_period_ns = int(1e9 / self.ep.params.att_rate)

    # ----- commands into the app ------------------------------------------------------------
    def _on_set_attitude(self, m: Any, src: tuple[int, int]) -> None:
        if not self.ep.for_us(m.target_system, m.target_component):
            return
        self.attitude_command(
            m.flags, m.q, m.angular_velocity_x, m.angular_velocity_y, f"284 from {src}"
        )

    def attitude_command(self, flags: int, q, wx: float, wy: float, source: str) -> None:
        """GIMBAL_DEVICE_FLAGS and a quaternion (or NaN and rates), as 284 and 282 carry."""
        if flags & mavlink.GIMBAL_DEVICE_FLAGS_RETRACT:
            self.command("retract", 0.0, 0.0, source)
            return
        if flags & mavlink.GIMBAL_DEVICE_FLAGS_NEUTRAL:
            self.command("neutral", 0.0, 0.0, source)
            return
        lock = flags & (
            mavlink.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | mavlink.GIMBAL_DEVICE_FLAGS_PITCH_LOCK
        )
        mode = "stabilize" if lock else "hold"
        q = [float(v) for v in q]
        if all(math.isnan(v) for v in q):
            if math.isnan(wx) and math.isnan(wy):
                return  # nothing asked
            self.rate_command(mode, wx, -wy, source)  # FRD y rate → FLU pitch rate sign
            return
        qa = np.array(q)
        n = float(np.linalg.norm(qa))
        if not np.all(np.isfinite(qa)) or abs(n - 1.0) > 0.05:
            self.ep.counters.rx_invalid_fields += 1
            return
        _yaw, pitch_ned, roll_ned = quat_to_euler_zyx(qa / n)
        self.command(mode, roll_ned, -pitch_ned, source)

    def command(self, mode: str, roll: float, pitch: float, source: str) -> None:
        if mode in ("stabilize", "hold"):
            roll, pitch = MountLimits.of(self.app.params).clamp(roll, pitch)
        c = self.cmd
        t = self.ep.t_ns
        c.mode, c.roll, c.pitch = mode, roll, pitch
        c.roll_rate = c.pitch_rate = math.nan
        c.t_ns, c.source = t, source
        c.history.append((t, mode, roll, pitch, source))
        self.app.command(mode, roll, pitch, source)

    def rate_command(self, mode: str, roll_rate: float, pitch_rate: float, source: str) -> None:
        c = self.cmd
        if c.mode != mode or not math.isfinite(c.pitch_rate):
            c.roll, c.pitch = self.app.setpoint
        c.mode = mode
        c.roll_rate = finite_or(roll_rate, 0.0)
        c.pitch_rate = finite_or(pitch_rate, 0.0)
        c.t_ns, c.source = self.ep.t_ns, source

    def apply_rates(self) -> None:
        """A rate command moves the setpoint each telemetry tick until MAV_CMD_TIMEOUT."""
        c = self.cmd
        if not math.isfinite(c.pitch_rate):
            return
        if self.ep.t_ns - c.t_ns > self.ep.params.cmd_timeout * 1e9:
            c.roll_rate = c.pitch_rate = math.nan  # stale: stop where we are
            return
        dt = 1.0 / 50.0
        lim = MountLimits.of(self.app.params)
        c.roll, c.pitch = lim.clamp(c.roll + c.roll_rate * dt, c.pitch + c.pitch_rate * dt)
        self.app.command(c.mode, c.roll, c.pitch, c.source)

    def _cmd_request_message(self, p: tuple, src: tuple[int, int]) -> int | None:
        fn = self.senders.get(_int_param(p[0]))
        if fn is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        self.ep.ack(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_RESULT_ACCEPTED, src)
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
            self.ep.status(Severity.WARNING, "attitude status cannot be disabled")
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
            self.command("retract", 0.0, 0.0, f"205 from {src}")
        elif mode == mavlink.MAV_MOUNT_MODE_NEUTRAL:
            self.command("neutral", 0.0, 0.0, f"205 from {src}")
        elif mode in (
            mavlink.MAV_MOUNT_MODE_MAVLINK_TARGETING,
            mavlink.MAV_MOUNT_MODE_RC_TARGETING,
        ):
            pitch, roll = finite_or(p[0], 0.0), finite_or(p[1], 0.0)
            self.command("stabilize", math.radians(roll), -math.radians(pitch), f"205 from {src}")
        else:
            return mavlink.MAV_RESULT_UNSUPPORTED  # GPS/ROI/SYSID targeting needs a position
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_preflight_storage(self, p: tuple, src: tuple[int, int]) -> int:
        action = _int_param(finite_or(p[0], -1.0))
        if action != 1:
            return mavlink.MAV_RESULT_UNSUPPORTED  # only "write" is supported
        try:
            path = self.app.save_params()
        except Exception as e:  # disk full, read-only: say so, keep running
            self.ep.status(Severity.ERROR, f"param save failed: {e}"[:200])
            return mavlink.MAV_RESULT_FAILED
        if path is None:
            self.ep.status(Severity.WARNING, "no config file to save to")
            return mavlink.MAV_RESULT_DENIED
        self.ep.status(Severity.INFO, f"params saved to {path}"[:200])
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_preflight_calibration(self, p: tuple, src: tuple[int, int]) -> int:
        """MAV_CMD_PREFLIGHT_CALIBRATION: param5 = 2 is the level calibration (PX4's and
        ArduPilot's "board level", QGroundControl's "level horizon"), param5 = 1 the
        accelerometer calibration (ArduPilot's six positions: here `calibrate imu`, with
        the BNO055's profile; calibration.py). Acked ACCEPTED when it starts (the
        positions are asked for in STATUSTEXT), its result a STATUSTEXT when it ends;
        TEMPORARILY_REJECTED while one runs, or for imu on a board without the chip. The
        other procedures (gyro: the boot calibration does it; compass, pressure, radio,
        simple accelerometer) are UNSUPPORTED."""
        ask = [_int_param(finite_or(v, 0.0)) for v in p[:7]]
        start = {1: self.app.procedures.start_imu, 2: self.app.procedures.start_level}
        if ask[4] not in start or any(v != 0 for i, v in enumerate(ask) if i != 4):
            return mavlink.MAV_RESULT_UNSUPPORTED
        if self.app.imu.level is not None or self.app.imu.accel_cal is not None:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # one is running
        if not start[ask[4]](f"241 from {src}"):
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        return mavlink.MAV_RESULT_ACCEPTED

    # ----- state out ------------------------------------------------------------------------
    def system_status(self) -> int:
        st = self.app.status
        if st.imu_estimate is None:
            return mavlink.MAV_STATE_BOOT
        if st.health & CRITICAL:
            return mavlink.MAV_STATE_CRITICAL
        return mavlink.MAV_STATE_ACTIVE

    def send_heartbeat(self) -> None:
        mode = self.app.status.mode
        ep = self.ep
        ep.send(
            ep.mav.heartbeat_encode(
                mavlink.MAV_TYPE_GIMBAL,
                mavlink.MAV_AUTOPILOT_INVALID,
                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                MODES.index(mode) if mode in MODES else 0,
                self.system_status(),
            )
        )

    def limits_ned(self) -> tuple[float, float, float, float]:
        return MountLimits.of(self.app.params).ned()

    def send_information(self) -> None:
        rmin, rmax, pmin, pmax = self.limits_ned()
        uid = int.from_bytes(hashlib.sha256(VENDOR + MODEL).digest()[:8], "little") >> 1
        ep = self.ep
        ep.send(
            ep.mav.gimbal_device_information_encode(
                ep.time_boot_ms(), VENDOR, MODEL, b"", FW_VERSION, 0, uid, CAP_FLAGS, 0,
                rmin, rmax, pmin, pmax, math.nan, math.nan, 0, CAP_FLAGS,
            )
        )  # fmt: skip

    def send_autopilot_version(self) -> None:
        caps = (
            mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        )
        self.ep.send(
            self.ep.mav.autopilot_version_encode(
                caps, FW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0
            )
        )

    def device_flags(self) -> int:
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
        st = self.app.status
        h = st.health
        f = 0
        if h & HEALTH_SERVO:
            f |= mavlink.GIMBAL_DEVICE_ERROR_FLAGS_MOTOR_ERROR
        if h & HEALTH_IMU:
            f |= mavlink.GIMBAL_DEVICE_ERROR_FLAGS_COMMS_ERROR  # the IMU is lost on its bus
        if h & HEALTH_ESTIMATOR:
            f |= mavlink.GIMBAL_DEVICE_ERROR_FLAGS_SOFTWARE_ERROR
        if st.calibrating:
            f |= mavlink.GIMBAL_DEVICE_ERROR_FLAGS_CALIBRATION_RUNNING
        cmd = st.command
        if cmd is not None:
            at_roll, at_pitch = MountLimits.of(self.app.params).at_limit(
                cmd.roll_rad, cmd.pitch_rad
            )
            if at_roll:
                f |= mavlink.GIMBAL_DEVICE_ERROR_FLAGS_AT_ROLL_LIMIT
            if at_pitch:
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
        q_ned = self.vehicle.attitude_if_fresh(self.ep.t_ns, 500_000_000)
        if q_ned is not None:
            yaw_v, pitch_v, roll_v = quat_to_euler_zyx(q_ned)
            r_world_base = euler_zyx_to_rotmat(0.0, -pitch_v, roll_v)
        else:
            rb, pb = roll_pitch_from_up(up_in_base(servo.roll_rad, servo.pitch_rad, roll, pitch))
            r_world_base = euler_zyx_to_rotmat(0.0, pb, rb)
        yaw, _, _ = rotmat_to_euler_zyx(r_world_base @ r_base_cam)
        return wrap_pi(yaw)

    def send_attitude_status(self) -> None:
        q, (wx, wy, wz) = self.attitude_ned()
        ep = self.ep
        ep.send(
            ep.mav.gimbal_device_attitude_status_encode(
                0, 0, ep.time_boot_ms(), self.device_flags(), [float(v) for v in q],
                wx, wy, wz, self.failure_flags(), math.nan, math.nan, 0,
            )
        )  # fmt: skip
