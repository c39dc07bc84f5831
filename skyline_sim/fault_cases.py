"""The fault cases: each fault the simulator can inject, what docs/faults.md says the
firmware does about it, and the check of that response (`skyline_sim/fault_suite.py` runs them)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_app.clock import perf_ns
from firmware_app.records import (
    HEALTH_BARO,
    HEALTH_CAMERA,
    HEALTH_ESTIMATOR,
    HEALTH_IMU,
    HEALTH_LOG,
    HEALTH_SERVO,
    HEALTH_VISION,
)


def perf_s() -> float:
    return perf_ns() * 1e-9


T_FAULT = 5.0  # s: after gyro calibration (still until 3 s), the skyline reference and rocking
SAMPLE_EVERY = 4  # ticks (50 Hz)


@dataclass(frozen=True)
class FaultCase:
    name: str
    kind: str  # a skyline_sim.faults kind, or "config_corrupt" / "model_missing"
    response: str  # what the firmware does (docs/faults.md)
    flags: int = 0  # health bits that must be raised during the fault
    text: str = ""  # a STATUSTEXT that must appear (substring)
    recovers_with: str = ""  # a STATUSTEXT that must appear after the fault
    camera: bool = False
    duration_s: float = 1.5
    after_s: float = 4.0  # run this long after the fault
    params: tuple[tuple[str, Any], ...] = ()
    check: Callable[[CaseRun], list[str]] | None = None


@dataclass
class CaseRun:
    case: FaultCase
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    health: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    err_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    source: list[str] = field(default_factory=list)
    torque: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), bool))
    cmd: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    messages: list[tuple[float, str]] = field(default_factory=list)
    peer_heard: list[float] = field(default_factory=list)
    log_dir: Path | None = None
    wall_s: float = 0.0
    crashed: str = ""

    @property
    def fault_end(self) -> float:
        return T_FAULT + self.case.duration_s

    def window(self, a: float, b: float) -> np.ndarray:
        return (self.t >= a) & (self.t <= b)


@dataclass
class CaseResult:
    name: str
    kind: str
    response: str
    flags_seen: str
    recovery_s: float | None  # None: did not recover within the run (or not applicable)
    max_err_deg: float | None
    crashed: bool
    problems: list[str]
    wall_s: float
    note: str = ""
    pre_health: int = 0  # health before the fault (a healthy run: 0)

    @property
    def passed(self) -> bool:
        return not self.crashed and not self.problems


def _held(run: CaseRun) -> list[str]:
    """The servos hold their last command while the estimator is invalid."""
    w = run.window(T_FAULT + 0.2, run.fault_end - 0.05)
    if not w.any():
        return ["no samples during the fault"]
    c = run.cmd[w]
    return [] if np.ptp(c, axis=0).max() < 1e-9 else ["servos moved with no valid estimate"]


def _on_imu(run: CaseRun) -> list[str]:
    """Control falls back to the IMU estimate once the fused one is stale (FUS_STALE_S,
    1 s: until then the filter coasts on the gyro)."""
    w = run.window(T_FAULT + 1.3, run.fault_end - 0.05)
    src = {s for s, k in zip(run.source, w, strict=True) if k}
    return [] if src == {"imu"} else [f"control on {sorted(src)} during the fault, not imu"]


def _torque_off_axis(axis: int) -> Callable[[CaseRun], list[str]]:
    def check(run: CaseRun) -> list[str]:
        w = run.window(T_FAULT + 0.05, T_FAULT + 0.5)
        out = []
        if run.torque[w, axis].any():
            out.append("the faulty axis kept its torque")
        if not run.torque[w, 1 - axis].all():
            out.append("the healthy axis lost its torque")
        if not run.torque[-1].all():
            out.append("torque not back on both axes at the end")
        return out

    return check


def _peer_hears_again(run: CaseRun) -> list[str]:
    before = [t for t in run.peer_heard if t < T_FAULT]
    during = [t for t in run.peer_heard if T_FAULT + 0.1 < t < run.fault_end - 0.1]
    after = [t for t in run.peer_heard if t > run.fault_end]
    out = []
    if not before:
        out.append("the peer never heard the gimbal before the loss")
    if during:
        out.append("the peer heard the gimbal during the loss")
    if not after or after[0] - run.fault_end > 0.1:
        out.append("the gimbal was not heard within 0.1 s of the link coming back")
    return out


def _log_resumed(run: CaseRun) -> list[str]:
    from firmware_app.flightlog import read_log

    out = []
    parts = sorted(p.name for p in run.log_dir.glob("run*.mcap")) if run.log_dir else []
    if parts != ["run.1.mcap", "run.mcap"]:
        return [f"expected run.mcap and run.1.mcap, found {parts}"]
    first, second = read_log(run.log_dir / "run.mcap"), read_log(run.log_dir / "run.1.mcap")
    t1 = [m.log_time_ns * 1e-9 for m in first.topic("/imu")]
    t2 = [m.log_time_ns * 1e-9 for m in second.topic("/imu")]
    if not t1 or T_FAULT - t1[-1] > 0.2:
        out.append("more than 0.2 s lost before the disk filled")
    if not second.complete or not t2 or t2[-1] < run.t[-1] - 0.1:
        out.append("the continuation file is not complete up to the end of the run")
    return out


CASES: tuple[FaultCase, ...] = (
    FaultCase(
        "imu_silent",
        "imu_silent",
        "estimator invalid after SYS_IMU_TIMEOUT: servos hold their last position; resumes "
        "on the next good sample",
        HEALTH_IMU | HEALTH_ESTIMATOR,
        "IMU: no valid sample",
        "IMU: back after",
        check=_held,
    ),
    FaultCase(
        "imu_stuck",
        "imu_stuck",
        "frozen data registers repeat the same sample: the driver drops repeats (a MEMS "
        "gyro's noise never repeats), so the IMU times out as if silent: servos hold",
        HEALTH_IMU | HEALTH_ESTIMATOR,
        "IMU: no valid sample",
        "IMU: back after",
        check=_held,
    ),
    FaultCase(
        "imu_garbage",
        "imu_garbage",
        "random bytes fail the quaternion-norm or the 4 g range check and are dropped: "
        "estimator invalid after SYS_IMU_TIMEOUT, servos hold",
        HEALTH_IMU | HEALTH_ESTIMATOR,
        "IMU: no valid sample",
        "IMU: back after",
        check=_held,
    ),
    FaultCase(
        "imu_reset",
        "imu_reset",
        "chip reset (650 ms silent, back in CONFIG mode): the driver sees the mode change "
        "and re-initialises without blocking; servos hold meanwhile",
        HEALTH_IMU | HEALTH_ESTIMATOR,
        "IMU: no valid sample",
        "IMU: back after",
        duration_s=0.0,
    ),
    FaultCase(
        "imu_gyro_bias",
        "imu_gyro_bias",
        "a 2 deg/s gyro bias step cannot be told from motion at once: the Madgwick accel "
        "correction bounds the tilt error; no flag",
        params=(("deg_s", 2.0),),
        duration_s=3.0,
    ),
    FaultCase(
        "imu_accel_saturation",
        "imu_accel_saturation",
        "vibration clips the ±4 g accelerometer: samples off 1 g by more than AHRS_ACC_REJ "
        "skip the accel correction, the gyro carries the attitude",
        duration_s=2.0,
    ),
    FaultCase(
        "i2c_errors",
        "i2c_errors",
        "every I2C transfer NACKs (OSError): IMU and barometer flagged, servos hold",
        HEALTH_IMU | HEALTH_ESTIMATOR | HEALTH_BARO,
        "IMU: no valid sample",
        "IMU: back after",
        check=_held,
    ),
    FaultCase(
        "baro_silent",
        "baro_silent",
        "barometer flagged; only the height compensation and the ground cue use it, so "
        "attitude control is unaffected",
        HEALTH_BARO,
        "+BARO",
    ),
    FaultCase(
        "baro_spike",
        "baro_spike",
        "a pressure jump faster than any climb is rejected for 5 reads, then accepted as "
        "the new level (weather); attitude unaffected, no flag",
        params=(("pa", 500.0),),
    ),
    FaultCase(
        "servo_overload",
        "servo_overload",
        "the servo's Shutdown turns its torque off; the firmware reports it, the other "
        "axis keeps stabilising, and the servo is rebooted after SRV_REBOOT_S (at most "
        "SRV_REBOOT_N times)",
        HEALTH_SERVO,
        "hardware error 0x20 (overload)",
        "back after reboot",
        duration_s=0.0,
        params=(("axis", 1),),
        check=_torque_off_axis(1),
    ),
    FaultCase(
        "servo_unplugged",
        "servo_unplugged",
        "the pitch servo stops answering: bus failures counted and reported, servo health "
        "flagged; commands keep going to both (the roll servo still obeys)",
        HEALTH_SERVO,
        "servo bus:",
        params=(("axis", 1),),
    ),
    FaultCase(
        "servo_crc",
        "servo_crc",
        "status packets with bad CRCs are rejected by the SDK: reads fail and are counted, "
        "servo health flagged; the goal writes (broadcast) still land",
        HEALTH_SERVO,
        "servo bus:",
        params=(("axis", 1),),
    ),
    FaultCase(
        "servo_timeout",
        "servo_timeout",
        "the servo's status packets time out: as CRC errors (the read is lost, the write "
        "lands); flagged and reported",
        HEALTH_SERVO,
        "servo bus:",
        params=(("axis", 1),),
    ),
    FaultCase(
        "camera_blackout",
        "camera_blackout",
        "black frames are flagged 'too dark' by the segmenter's frame check: vision "
        "invalid, control on the IMU estimate; the skyline is re-acquired afterwards",
        HEALTH_CAMERA | HEALTH_VISION,
        "control estimate: imu",
        "control estimate: fusion",
        camera=True,
        duration_s=2.5,
        check=_on_imu,
    ),
    FaultCase(
        "camera_frozen",
        "camera_frozen",
        "a repeated frame (bit for bit, SYS_FROZEN_N in a row) marks the camera frozen: "
        "frames are not used, control on the IMU estimate",
        HEALTH_CAMERA | HEALTH_VISION,
        "camera: frozen",
        "camera: frames changing again",
        camera=True,
        duration_s=2.5,
        check=_on_imu,
    ),
    FaultCase(
        "camera_overexposed",
        "camera_overexposed",
        "a sun-blinded frame (over SEG_SAT_FRAC saturated) is flagged 'saturated': vision "
        "invalid, control on the IMU estimate",
        HEALTH_CAMERA | HEALTH_VISION,
        "control estimate: imu",
        "control estimate: fusion",
        camera=True,
        duration_s=2.5,
        check=_on_imu,
    ),
    FaultCase(
        "camera_occlusion",
        "camera_occlusion",
        "a water drop blurs part of the view: the skyline fit's Huber weights and gates "
        "keep the cue or drop it, and the fusion's innovation gate rejects what is off; "
        "no flag",
        camera=True,
        duration_s=2.0,
    ),
    FaultCase(
        "segmenter_error",
        "segmenter_error",
        "an exception in inference is caught per frame and counted: vision invalid, "
        "control on the IMU estimate, STATUSTEXT at the 1st, 10th, 100th error",
        HEALTH_VISION,
        "vision error #1",
        "control estimate: fusion",
        camera=True,
        duration_s=2.5,
        check=_on_imu,
    ),
    FaultCase(
        "model_missing",
        "model_missing",
        "no model file at start: vision disabled with the reason, the gimbal runs IMU-only",
        HEALTH_VISION,
        "vision disabled",
        camera=True,
        duration_s=0.0,
        after_s=0.5,
    ),
    FaultCase(
        "mavlink_loss",
        "mavlink_loss",
        "nothing in or out: the gimbal keeps stabilising on its last setpoint, notes the "
        "loss after MAV_LOSS_S, and is heard again at the next message once the link is back",
        text="mavlink: link lost",
        recovers_with="mavlink: link back",
        duration_s=4.0,
        check=_peer_hears_again,
    ),
    FaultCase(
        "disk_full",
        "disk_full",
        "log writes fail (ENOSPC): STATUSTEXT, logging stops, the loop goes on; a "
        "continuation file (run.1.mcap) is tried every 5 s and logging resumes there",
        HEALTH_LOG,
        "No space left on device",
        "flight log resumed",
        after_s=7.0,
        check=_log_resumed,
    ),
    FaultCase(
        "config_corrupt",
        "config_corrupt",
        "the run refuses to start: one line per problem, exit code 2, servos never powered",
        duration_s=0.0,
    ),
)
