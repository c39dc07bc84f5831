"""Level calibration: the IMU's tilt on the camera, as a trim (ArduPilot's AHRS_TRIM_X/Y).

The BNO055 sits on the camera's pitch link, but not exactly square to the camera's optical
frame: the board is screwed to a bracket (a mounting tilt of up to a degree or two), and
the accelerometer's residual zero-g offset after the chip's own calibration (±80 mg
uncalibrated, datasheet table 0-2; tens of mg after) tilts its level by offset/g too. Both
show as a camera that the gimbal holds "level" a fixed angle off. A real gimbal removes
them with a level calibration, as a flight controller does with "calibrate level": with
the camera held level (on a level surface, or the gimbal in its jig), the accelerometer's
mean direction over a still window is the IMU's level; its roll and pitch are the trim.

`calibrate level` (command line) or MAV_CMD_PREFLIGHT_CALIBRATION with param5 = 2 (what
QGroundControl sends for "level horizon") runs it; the servos hold neutral meanwhile and
GIMBAL_DEVICE_ATTITUDE_STATUS says CALIBRATION_RUNNING. The result goes to AHRS_TRIM_X/Y
(saved with the parameters), the log and a STATUSTEXT. The trim is the rotation the IMU
path applies to every sample (imu_path.py), so the filters, the cues and the control all
see the camera's frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from firmware_app.estimation.geometry import euler_zyx_to_rotmat, roll_pitch_from_up
from firmware_app.estimation.still import StillWindow

LEVEL_S = 3.0  # still time averaged
LEVEL_MAX_S = 20.0  # give up when no still window of LEVEL_S comes within this
TRIM_MAX_RAD = math.radians(10.0)  # ArduPilot refuses trims beyond 10° as well
GYRO_STD = math.radians(0.5)  # still: rate std on every axis below this
ACCEL_STD = 0.3  # m/s², and accelerometer std below this


def trim_rotation(trim_x: float, trim_y: float) -> np.ndarray:
    """R_ci: IMU axes → camera axes, for an IMU that reads (roll, pitch) = (trim_x, trim_y)
    while the camera is level."""
    return euler_zyx_to_rotmat(0.0, trim_y, trim_x)


@dataclass
class LevelResult:
    ok: bool
    trim_x: float = math.nan
    trim_y: float = math.nan
    reason: str = ""  # why not, when not ok


@dataclass
class LevelCalibration:
    """Collects samples in the IMU's own frame (before any trim) until a still window of
    LEVEL_S gives the trim, or LEVEL_MAX_S passes without one."""

    start_ns: int | None = None  # the first sample's time, when not given
    _still: StillWindow = field(default_factory=lambda: StillWindow(GYRO_STD, ACCEL_STD))
    result: LevelResult | None = None

    def add(self, t_ns: int, gyro, accel) -> LevelResult | None:
        """One sample; the result on the sample that ends the procedure, else None."""
        if self.result is not None:
            return None
        g, a = np.asarray(gyro, float), np.asarray(accel, float)
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
            return None
        if self.start_ns is None:
            self.start_ns = t_ns
        w = self._still
        if w.add(t_ns, g, a) and w.held_s(t_ns) >= LEVEL_S and len(w) >= 20:
            self.result = self._solve()
            return self.result
        if (t_ns - self.start_ns) * 1e-9 > LEVEL_MAX_S:
            self.result = LevelResult(
                False, reason=f"never still for {LEVEL_S:g} s within {LEVEL_MAX_S:g} s"
            )
            return self.result
        return None

    def _solve(self) -> LevelResult:
        a = self._still.mean_accel()
        n = float(np.linalg.norm(a))
        if not 0.8 * 9.80665 < n < 1.2 * 9.80665:
            return LevelResult(False, reason=f"the accelerometer reads {n:.2f} m/s², not 1 g")
        roll, pitch = roll_pitch_from_up(a / n)
        if max(abs(roll), abs(pitch)) > TRIM_MAX_RAD:
            return LevelResult(
                False,
                roll,
                pitch,
                f"tilted {math.degrees(roll):+.1f}° / {math.degrees(pitch):+.1f}° "
                "(roll / pitch): put the camera level and run it again",
            )
        return LevelResult(True, roll, pitch)
