"""Six-position accelerometer calibration: per-axis offset and scale (ArduPilot's
INS_ACCOFFS / INS_ACCSCAL, PX4's CAL_ACC0_XOFF / XSCALE).

The BNO055 compensates its accelerometer with the offsets of its own calibration (the
chip's background calibration, or a profile the host restores at boot: drivers/bno055.py),
but that calibration leaves a residual of tens of mg (skyline_sim/realism.py), a tilt of the level
of up to a degree and a half, which changes with the camera's orientation, so a level trim
cannot take it out everywhere. The host's calibration removes it, as a flight controller's
does: the IMU is held still in six positions, each with one axis along gravity (level,
upside down, on each side, camera up, camera down), and the offset b and scale s that
make ‖s ⊙ (a − b)‖ = g in every position are solved for (six equations, six unknowns;
Gauss-Newton from the two-sided estimate).

Positions are found in the data, in any order: a still window (still.py) of FACE_S whose
mean has one axis within 25° of gravity is the position of that axis and sign; a position
already taken is ignored. The samples are the data registers with the chip's active
offsets added back (`chip_offset`, read by the procedure from the chip), so a change of
the chip's compensation in the middle of the procedure (its own calibration completing
when it has seen the six positions too) does not mix two references: the window restarts
whenever the chip's offset changes or is unknown, and a position's window is only taken
once the chip's offset, read again after it (`pending` → `confirm`), is still the one it
was measured with (the chip's status, which says it changed, is read only every 0.5 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from firmware_app.estimation.still import StillWindow
from firmware_app.params import Param, ParamGroup

G = 9.80665
FACE_S = 2.5  # still time averaged per position
ACCEL_MAX_S = 180.0  # the procedure gives up when the six positions take longer
AXIS_COS = math.cos(math.radians(25.0))  # a position: one axis within 25° of gravity
OFFSET_MAX = 0.2 * G  # a larger offset is a broken sensor (the BNO055: ±80 mg typ.)
SCALE_TOL = 0.05  # a scale further than 5 % from 1 is too
FIT_TOL = 0.005  # m/s²: the fit must make every position read g to this

# The positions, as the axis (FLU: x the optical axis, y left, z up) and sign along up.
FACES = {
    (2, 1): "level",
    (2, -1): "upside down",
    (1, 1): "on its right side (left side up)",
    (1, -1): "on its left side (right side up)",
    (0, 1): "camera pointing up",
    (0, -1): "camera pointing down",
}

PARAMS = ParamGroup(
    "INS_",
    [
        *(
            Param(
                f"ACCOFFS_{ax}",
                float,
                0.0,
                range=(-2.0, 2.0),
                units="m/s/s",
                doc=f"accelerometer offset, {ax} (IMU axes): removed from every sample, "
                "after the BNO055's own compensation (calibrate imu; estimation/accel_cal.py)",
            )
            for ax in "XYZ"
        ),
        *(
            Param(
                f"ACCSCAL_{ax}",
                float,
                1.0,
                range=(0.9, 1.1),
                units="",
                doc=f"accelerometer scale, {ax}: multiplies the offset-free sample (calibrate imu)",
            )
            for ax in "XYZ"
        ),
    ],
)


@dataclass
class AccelResult:
    ok: bool
    offset: tuple[float, float, float] = (math.nan,) * 3  # m/s², raw (chip offsets added back)
    scale: tuple[float, float, float] = (math.nan,) * 3
    residual: float = math.nan  # m/s², the largest |‖s ⊙ (a − b)‖ − g| over the positions
    reason: str = ""


@dataclass
class SixPositionCalibration:
    start_ns: int | None = None
    chip_offset: np.ndarray | None = None  # the chip's active accelerometer offsets (m/s²)
    faces: dict = field(default_factory=dict)  # (axis, sign) → mean raw accel
    result: AccelResult | None = None
    _still: StillWindow = field(default_factory=StillWindow)
    _window_offset: np.ndarray | None = None
    _taken_this_still: bool = False
    pending: tuple | None = None  # (key, mean, offset): a position awaiting confirm()

    def missing(self) -> list[str]:
        return [name for key, name in FACES.items() if key not in self.faces]

    def add(self, t_ns: int, gyro, accel) -> None:
        """One sample of the data registers (IMU axes, before any host correction). A
        still window that makes a new position sets `pending`; `result` is set once the
        procedure ends."""
        if self.result is not None:
            return None
        if self.start_ns is None:
            self.start_ns = t_ns
        if (t_ns - self.start_ns) * 1e-9 > ACCEL_MAX_S:
            self.result = AccelResult(
                False,
                reason=f"positions missing after {ACCEL_MAX_S:g} s: " + ", ".join(self.missing()),
            )
            return None
        g, a = np.asarray(gyro, float), np.asarray(accel, float)
        off = self.chip_offset
        if off is None or not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
            self._still.reset()
            return None
        if self._window_offset is None or not np.array_equal(off, self._window_offset):
            self._still.reset()  # the chip changed its compensation: a new reference
            self._window_offset = np.array(off, float)
        w = self._still
        if not w.add(t_ns, g, a + off):
            self._taken_this_still = False  # moved: the next still period is a new one
            return None
        if self._taken_this_still or w.held_s(t_ns) < FACE_S or len(w) < 20:
            return None
        self._taken_this_still = True
        m = w.mean_accel()
        k = int(np.argmax(np.abs(m)))
        n = float(np.linalg.norm(m))
        if not (0.7 * G < n < 1.3 * G) or abs(m[k]) < AXIS_COS * n:
            return None  # between positions, or not an accelerometer reading 1 g
        key = (k, 1 if m[k] > 0 else -1)
        if key in self.faces or self.pending is not None:
            return None
        self.pending = (key, m, self._window_offset)
        return None

    def confirm(self, chip_offset) -> tuple | None:
        """The chip's offset read after the pending position's window: the position is
        taken (returned) if it is the one the window was measured with, else dropped."""
        if self.pending is None:
            return None
        key, m, off = self.pending
        self.pending = None
        if not np.array_equal(np.asarray(chip_offset, float), off):
            self._taken_this_still = False  # measure it again against the new offset
            self.chip_offset = np.asarray(chip_offset, float)
            return None
        self.faces[key] = m
        if len(self.faces) == len(FACES):
            self.result = solve_six_position(self.faces)
        return key


def solve_six_position(faces: dict) -> AccelResult:
    """Offset b and scale s with ‖s ⊙ (a_i − b)‖ = g in each position."""
    a = np.array([faces[k] for k in FACES])
    b = np.zeros(3)
    s = np.ones(3)
    for k in range(3):  # two-sided start: the axis's own two positions
        up, down = faces[(k, 1)][k], faces[(k, -1)][k]
        b[k] = 0.5 * (up + down)
        s[k] = 2.0 * G / (up - down) if up - down > 0.5 * G else 1.0
    x = np.concatenate([b, s])
    for _ in range(20):
        d = a - x[:3]
        v = x[3:] * d
        n = np.linalg.norm(v, axis=1)
        r = n - G
        jb = -(v * x[3:]) / n[:, None]  # ∂n/∂b
        js = (v * d) / n[:, None]  # ∂n/∂s
        step, *_ = np.linalg.lstsq(np.hstack([jb, js]), -r, rcond=None)
        x = x + step
        if float(np.max(np.abs(step))) < 1e-9:
            break
    b, s = x[:3], x[3:]
    res = float(np.max(np.abs(np.linalg.norm(s * (a - b), axis=1) - G)))
    out = dict(offset=tuple(float(v) for v in b), scale=tuple(float(v) for v in s), residual=res)
    if not np.all(np.isfinite(x)) or res > FIT_TOL:
        return AccelResult(False, **out, reason=f"the fit does not converge (residual {res:.3f})")
    if np.any(np.abs(b) > OFFSET_MAX):
        mg = np.abs(b).max() / G * 1e3
        return AccelResult(False, **out, reason=f"offset {mg:.0f} mg: sensor broken or moved")
    if np.any(np.abs(s - 1.0) > SCALE_TOL):
        return AccelResult(False, **out, reason="scale more than 5 % off 1: sensor broken")
    return AccelResult(True, **out)
