"""Online camera–IMU calibration: the time offset of the frame stamps against the IMU, and
the camera's rotation against the IMU about its vertical axis, from the gyro against the
skyline's rotation between frames.

The rotation part of hand-eye calibration, with what the skyline sees: a frame gives the
world's up vector in the camera's axes, u_c (the skyline cue's roll and pitch). Between a
frame k' and a frame k about CAMIMU_LAG_S later, the gyro's integration gives the IMU's
rotation ΔR = R(t_k')ᵀ R(t_k) (GyroHistory), so

    u_c(k) = Eᵀ ΔRᵀ E u_c(k'),   ΔR at the true capture times t − CAMIMU_DT

with E the IMU-path axes' rotation against the camera's. A stamp offset shifts the gyro
window (the residual grows with the rate's change over the pair), and a rotation of E
about the vertical turns a pitch of the IMU into a roll of the camera: both are solved for,
by recursive Gauss-Newton over every pair (information form, relinearised at the
current estimate), with the residuals' own scatter for the uncertainty. E's roll and pitch
parts are not: a constant tilt of E is indistinguishable, in relative rotations seen
through two-axis up vectors, from the skyline reference's own tilt, so they come from the
level calibration (level_cal.py, AHRS_TRIM_X/Y) and, where the absolute horizon is seen,
from the ground-plane cue.

The camera must move for either to be observable: the estimate is reported with its
standard deviations, and only once both are below CAMIMU_DT_SD and CAMIMU_YAW_SD (after
CAMIMU_MIN_N pairs) is it `converged` and used by the cues (vision/front.py: the cue's
stamp less the offset, its roll and pitch turned by the rotation). A stabilised camera on
a calm base may never get there; the estimate then says so and nothing is applied.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from firmware_app.estimation.geometry import rot_z
from firmware_app.params import Param, ParamGroup

PARAMS = ParamGroup(
    "CAMIMU_",
    [
        Param("ON", int, 1, range=(0, 1), doc="estimate the camera-IMU time offset and yaw"),
        Param(
            "LAG_S",
            float,
            0.4,
            range=(0.05, 1.5),
            units="s",
            doc="the frames paired are this far apart (long enough to turn, short enough "
            "for the gyro's drift)",
        ),
        Param(
            "MIN_N",
            int,
            300,
            range=(10, 100000),
            doc="pairs before the estimate may be used",
        ),
        Param(
            "DT_SD",
            float,
            0.001,
            range=(1e-5, 0.05),
            units="s",
            doc="the time offset's standard deviation below which it is used",
        ),
        Param(
            "YAW_SD",
            float,
            math.radians(0.04),
            range=(1e-5, 0.1),
            units="rad",
            doc="the rotation's standard deviation below which it is used",
        ),
    ],
)

DT_MAX_S = 0.05  # the offsets looked for: ±50 ms (frames stamped on arrival: tens of ms)
_GRID_S = np.arange(-0.06, 0.0601, 0.005)  # the gyro attitude kept around each frame
_H_DT, _H_YAW = 5e-4, 1e-4  # numeric derivative steps


def up_from_roll_pitch(roll: float, pitch: float) -> np.ndarray:
    """The world's up in FLU body axes at ZYX (roll, pitch)."""
    cp = math.cos(pitch)
    return np.array([-math.sin(pitch), math.sin(roll) * cp, math.cos(roll) * cp])


def roll_pitch_from_up_vec(u: np.ndarray) -> tuple[float, float]:
    return math.atan2(u[1], u[2]), math.atan2(-u[0], math.hypot(u[1], u[2]))


@dataclass(frozen=True)
class CamImuEstimate:
    dt_s: float  # frame stamp − true capture time
    yaw_rad: float  # E's rotation about the vertical
    dt_sd: float
    yaw_sd: float
    n: int  # pairs used
    residual_rad: float  # the residuals' RMS
    converged: bool


class CameraImuEstimator:
    def __init__(self, params) -> None:
        self.params = params
        self.x = np.zeros(2)  # dt (s), yaw (rad)
        # weak prior: 25 ms and 2° (so the first pairs do not swing it)
        self._prior = np.diag([1.0 / 0.025**2, 1.0 / math.radians(2.0) ** 2])
        self._A = np.zeros((2, 2))
        self._b = np.zeros(2)
        self._ss = 0.0  # Σ r² of the pairs' residuals (at the estimate of their time)
        self.n = 0
        self.rejected = 0  # pairs whose residual was beyond 5 σ
        self._pending: deque = deque()  # (t_ns, u_c) awaiting the gyro past t + 60 ms
        self._done: deque = deque()  # (t_ns, u_c, quats on _GRID_S) of the last LAG_S + 0.2 s
        self.converged = False

    def add_frame(self, t_ns: int, roll: float, pitch: float) -> None:
        """A valid skyline reading: the camera's roll and pitch at the frame's stamp."""
        if math.isfinite(roll) and math.isfinite(pitch):
            self._pending.append((t_ns, up_from_roll_pitch(roll, pitch)))

    def update(self, hist) -> bool:
        """Take the frames whose gyro window the history now covers (GyroHistory);
        True when the estimate has just converged."""
        if not hist.buf:
            return False
        t_end = hist.buf[-1][0]
        ts = qs = None
        was = self.converged
        while self._pending and self._pending[0][0] + 70_000_000 <= t_end:
            t, u = self._pending.popleft()
            if ts is None:  # the history's tail back to the oldest frame's window
                tail = []
                for e in reversed(hist.buf):
                    tail.append(e)
                    if e[0] < t - 80_000_000:
                        break
                tail.reverse()
                ts = np.array([e[0] for e in tail], np.int64)
                qs = np.array([e[1] for e in tail])
            grid = _interp_quats(ts, qs, t + (_GRID_S * 1e9).astype(np.int64))
            if grid is None:
                continue
            self._pair(t, u, grid)
            self._done.append((t, u, grid))
            while self._done and self._done[0][0] < t - (self.params.lag_s + 0.2) * 1e9:
                self._done.popleft()
        p = self.params
        if self.n >= p.min_n and not self.converged:  # once used, it stays (and refines)
            est = self.estimate()
            self.converged = est.dt_sd <= p.dt_sd and est.yaw_sd <= p.yaw_sd
        return self.converged and not was

    def _pair(self, t: int, u: np.ndarray, grid: np.ndarray) -> None:
        want = t - self.params.lag_s * 1e9
        best = None
        for e in self._done:
            if abs(e[0] - want) < 0.1e9 and (
                best is None or abs(e[0] - want) < abs(best[0] - want)
            ):
                best = e
        if best is None:
            return
        _, u0, g0 = best
        x = self.x
        r0 = _residual(x, u0, g0, u, grid)
        J = np.empty((2, 2))
        J[:, 0] = (_residual(x + [_H_DT, 0.0], u0, g0, u, grid) - r0) / _H_DT
        J[:, 1] = (_residual(x + [0.0, _H_YAW], u0, g0, u, grid) - r0) / _H_YAW
        if self.n >= 50 and float(r0 @ r0) > 25.0 * 2 * self._noise_var():
            self.rejected += 1  # a skyline re-reference or a bad fit between the two
            return
        y = J @ x - r0  # the linearised model: r ≈ r0 + J (x' − x) = 0
        self._A += J.T @ J
        self._b += J.T @ y
        self._ss += float(r0 @ r0)
        self.n += 1
        s2 = self._noise_var()
        info = self._A + self._prior * s2
        xn = np.linalg.solve(info, self._b)
        xn[0] = float(np.clip(xn[0], -DT_MAX_S, DT_MAX_S))
        self.x = xn

    def _noise_var(self) -> float:
        """The residual variance per component (2 a pair), floored at 0.1 mrad²."""
        return max(self._ss / max(2 * self.n - 2, 1), 1e-8)

    def estimate(self) -> CamImuEstimate:
        s2 = self._noise_var()
        info = self._A + self._prior * s2
        cov = np.linalg.inv(info) * s2
        return CamImuEstimate(
            float(self.x[0]),
            float(self.x[1]),
            float(math.sqrt(cov[0, 0])),
            float(math.sqrt(cov[1, 1])),
            self.n,
            math.sqrt(s2),
            self.converged,
        )

    def apply(self, ob):
        """A cue (records.SkyObservation) at its true capture time, in the IMU's axes."""
        if not ob.valid:
            return replace(ob, t_ns=ob.t_ns - int(round(self.x[0] * 1e9)))
        r, p = self.correct(ob.roll_rad, ob.pitch_rad)
        return replace(ob, t_ns=ob.t_ns - int(round(self.x[0] * 1e9)), roll_rad=r, pitch_rad=p)

    def correct(self, roll: float, pitch: float) -> tuple[float, float]:
        """A cue's camera (roll, pitch) into the IMU path's axes: u_i = E u_c."""
        u = rot_z(float(self.x[1])) @ up_from_roll_pitch(roll, pitch)
        return roll_pitch_from_up_vec(u)


def _interp_quats(ts: np.ndarray, qs: np.ndarray, at: np.ndarray) -> np.ndarray | None:
    """The history's attitude at the times `at` (linear between samples, normalised)."""
    if at[0] < ts[0] or at[-1] > ts[-1] or len(ts) < 2:
        return None
    i = np.clip(np.searchsorted(ts, at) - 1, 0, len(ts) - 2)
    w = ((at - ts[i]) / np.maximum(ts[i + 1] - ts[i], 1)).astype(float)[:, None]
    q1 = qs[i + 1] * np.sign(np.sum(qs[i] * qs[i + 1], axis=1))[:, None]
    q = (1.0 - w) * qs[i] + w * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _quat_at(grid: np.ndarray, dt: float) -> tuple[float, float, float, float]:
    """The gyro attitude at the frame's stamp − dt, from its grid (plain floats: the pair
    is solved on every frame, in the loop)."""
    f = min(max((-dt - _GRID_S[0]) / 0.005, 0.0), len(_GRID_S) - 1.000001)
    i = int(f)
    w = f - i
    a, b = grid[i], grid[i + 1]
    sgn = 1.0 if float(a @ b) >= 0.0 else -1.0
    q = [(1.0 - w) * float(a[k]) + w * sgn * float(b[k]) for k in range(4)]
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return q[0] / n, q[1] / n, q[2] / n, q[3] / n


def _rotate(q, v, inverse: bool = False) -> tuple[float, float, float]:
    """R(q) v (or R(q)ᵀ v): v + 2w (u × v) + 2 u × (u × v), u the vector part."""
    w, x, y, z = q
    if inverse:
        x, y, z = -x, -y, -z
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx))  # fmt: skip


def _residual(x, u0, g0, u1, g1) -> np.ndarray:
    """u_c(k) measured against Eᵀ ΔRᵀ E u_c(k'): the small rotation between them (camera
    x and y components, rad)."""
    dt, yaw = float(x[0]), float(x[1])
    c, s = math.cos(yaw), math.sin(yaw)
    v = (c * u0[0] - s * u0[1], s * u0[0] + c * u0[1], float(u0[2]))  # E u0
    v = _rotate(_quat_at(g1, dt), _rotate(_quat_at(g0, dt), v), inverse=True)  # R1ᵀ R0 v
    p = (c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2])  # Eᵀ v
    return np.array([p[1] * u1[2] - p[2] * u1[1], p[2] * u1[0] - p[0] * u1[2]])
