"""Frozen record types passed between drivers, algorithms, the log and telemetry.

SI units, the unit in each field name, and `t_ns` is always the *capture* time of the data
(not the time it was read), on the board's clock.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

Vec3 = tuple[float, float, float]


# Health bits (LoopRecord.health, the MAVLink failure flags).
HEALTH_IMU = 1 << 0
HEALTH_BARO = 1 << 1
HEALTH_CAMERA = 1 << 2
HEALTH_SERVO = 1 << 3
HEALTH_LOG = 1 << 4
HEALTH_ESTIMATOR = 1 << 5
HEALTH_VISION = 1 << 6  # vision unavailable or stale: control on the IMU estimate


@dataclass(frozen=True, slots=True)
class ImuSample:
    t_ns: int
    gyro_rad_s: Vec3  # body (FLU) angular rate
    accel_m_s2: Vec3  # body specific force (reads +g up when at rest)
    quat_wxyz: tuple[float, float, float, float] | None = None  # chip fusion, if any
    calib: int = 0  # BNO055 CALIB_STAT byte (sys|gyr|acc|mag, 2 bits each)
    temperature_c: float | None = None


@dataclass(frozen=True, slots=True)
class BaroSample:
    t_ns: int
    pressure_pa: float
    temperature_c: float
    alt_m: float  # ISA pressure altitude above the configured sea-level pressure


@dataclass(frozen=True, slots=True, eq=False)
class Frame:
    t_ns: int  # mid-exposure
    image: np.ndarray  # H×W×3 uint8, RGB
    seq: int
    exposure_s: float = 0.0


@dataclass(frozen=True, slots=True)
class SkyObservation:
    t_ns: int  # capture time of the frame the cue came from
    cue: str  # "skyline" | "ground"
    roll_rad: float
    pitch_rad: float
    var_rad2: float
    valid: bool
    n_points: int = 0


@dataclass(frozen=True, slots=True)
class AttitudeEstimate:
    t_ns: int
    source: str  # "imu" | "skyline" | "ground" | "fusion"
    roll_rad: float
    pitch_rad: float
    yaw_rad: float = 0.0
    var_rad2: float = 0.0
    valid: bool = True


@dataclass(frozen=True, slots=True)
class FlowScaleEstimate:
    """The optical flow's speed scale (true ground speed / the flow's) that the
    accelerometer measures in turns (estimation/vel_aid.py FlowScale)."""

    t_ns: int
    k: float
    k_sd: float
    applied: bool  # FLOW_SCALE: the IMU's velocity aiding uses it
    # the body-fixed horizontal acceleration estimated beside it (the accelerometer's
    # offset, the gyro's vertical offset times the speed), m/s² in the body's x and y
    c_x_m_s2: float = 0.0
    c_y_m_s2: float = 0.0


@dataclass(frozen=True, slots=True)
class ServoCommand:
    t_ns: int
    roll_rad: float  # joint angles
    pitch_rad: float
    torque_on: bool = True
    mode: str = "stabilize"


@dataclass(frozen=True, slots=True)
class ServoState:
    t_ns: int
    roll_rad: float
    pitch_rad: float
    roll_vel_rad_s: float = 0.0
    pitch_vel_rad_s: float = 0.0
    hw_error: int = 0  # OR of both servos' Hardware Error Status (XM430 addr 70)
    voltage_v: float = 0.0


@dataclass(frozen=True, slots=True)
class TruthSample:
    """Simulator ground truth; only sim boards produce it. Never used by the firmware."""

    t_ns: int
    cam_roll_rad: float
    cam_pitch_rad: float
    cam_yaw_rad: float
    base_roll_rad: float
    base_pitch_rad: float
    base_yaw_rad: float
    alt_m: float
    joint_roll_rad: float
    joint_pitch_rad: float


@dataclass(frozen=True, slots=True)
class LoopRecord:
    tick: int
    t_ns: int
    tasks: tuple[str, ...]
    estimate: AttitudeEstimate | None = None
    command: ServoCommand | None = None
    servo: ServoState | None = None
    setpoint_roll_rad: float = 0.0
    setpoint_pitch_rad: float = 0.0
    health: int = 0
    mode: str = "stabilize"


@dataclass(frozen=True, slots=True)
class ParamEvent:
    t_ns: int
    name: str
    old: float | int
    new: float | int
    source: str  # "config" | "mavlink" | "cli" | ...
    accepted: bool = True
    message: str = ""


@dataclass(frozen=True, slots=True)
class TaskStats:
    name: str
    rate_hz: int
    budget_us: int
    calls: int = 0
    overruns: int = 0
    run_us_median: float = 0.0
    run_us_max: float = 0.0
    jitter_us_p50: float = 0.0
    jitter_us_p99: float = 0.0
    jitter_us_max: float = 0.0
    # of the overruns, those whose thread CPU time was >= 80 % of their wall time (the
    # thread "ran" throughout: more work, or time taken from it unseen, e.g. hypervisor
    # steal); the rest waited (GIL, a lock, preemption). Wall-clock loop only.
    overruns_on_cpu: int = 0


@dataclass(frozen=True, slots=True)
class LoopStats:
    ticks: int
    overruns: int
    tasks: tuple[TaskStats, ...] = field(default_factory=tuple)


_FIELD_NAMES: dict[type, tuple[str, ...]] = {}  # a record class's fields, looked up once
_SCALARS = (float, int, bool, str, type(None))


def to_dict(rec: Any) -> dict[str, Any]:
    """Record → JSON-ready dict (tuples become lists, numpy scalars become Python numbers).
    On the loop's hot path (several records a tick): the field names are cached per class
    and plain scalars pass through untouched."""
    cls = type(rec)
    names = _FIELD_NAMES.get(cls)
    if names is None:
        if not dataclasses.is_dataclass(rec) or isinstance(rec, type):
            raise TypeError(f"not a record: {cls.__name__}")
        names = _FIELD_NAMES[cls] = tuple(f.name for f in dataclasses.fields(rec))
    out: dict[str, Any] = {}
    for name in names:
        v = getattr(rec, name)
        if type(v) in _SCALARS:
            out[name] = v
        elif isinstance(v, np.ndarray):
            continue  # images travel separately (flightlog CompressedImage channel)
        else:
            out[name] = _plain(v)
    return out


def _plain(v: Any) -> Any:
    if type(v) in _SCALARS:
        return v
    if dataclasses.is_dataclass(v):
        return to_dict(v)
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


RECORD_TYPES: dict[str, type] = {
    t.__name__: t
    for t in (
        ImuSample,
        BaroSample,
        SkyObservation,
        AttitudeEstimate,
        FlowScaleEstimate,
        ServoCommand,
        ServoState,
        TruthSample,
        LoopRecord,
        ParamEvent,
        TaskStats,
        LoopStats,
    )
}

_NESTED = {
    "estimate": AttitudeEstimate,
    "command": ServoCommand,
    "servo": ServoState,
}


def from_dict(type_name: str, d: dict[str, Any]) -> Any:
    """Inverse of `to_dict` for the record types above."""
    cls = RECORD_TYPES.get(type_name)
    if cls is None:
        raise KeyError(f"unknown record type {type_name!r}")
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name not in d:
            continue
        v = d[f.name]
        if cls is LoopRecord and f.name in _NESTED and v is not None:
            v = _NESTED[f.name](**_tuples(v))
        elif cls is LoopStats and f.name == "tasks":
            v = tuple(TaskStats(**t) for t in v)
        elif isinstance(v, list):
            v = tuple(v)
        kwargs[f.name] = v
    return cls(**kwargs)


def _tuples(d: dict[str, Any]) -> dict[str, Any]:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
