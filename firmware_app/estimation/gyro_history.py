"""The gyro's rotation over the last seconds, to carry a late measurement to now.

A vision result describes its frame's capture time t_f, several ticks ago. The gyro
integrated since then gives the body rotation ΔR(t_f → now), and the cue's attitude at
t_f becomes today's: R(now) = R(t_f) · ΔR.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from firmware_app.estimation.geometry import (
    euler_zyx_to_rotmat,
    quat_mul,
    quat_to_rotmat,
    rotmat_to_euler_zyx,
)


class GyroHistory:
    """Pure gyro integration q(t) (body frame), to rotate late measurements to now."""

    def __init__(self, keep_s: float = 2.0) -> None:
        self.keep_ns = int(keep_s * 1e9)
        self.buf: deque[tuple[int, np.ndarray]] = deque()
        self.q = np.array([1.0, 0.0, 0.0, 0.0])

    def add(self, t_ns: int, gyro_rad_s, dt_s: float) -> None:
        # In scalars: one sample a run of the imu task, and numpy's per-call cost was
        # most of this one's.
        wx, wy, wz = (float(v) for v in gyro_rad_s)
        n = math.sqrt(wx * wx + wy * wy + wz * wz)
        ang = n * dt_s
        if ang > 0 and math.isfinite(ang):
            h = math.sin(ang / 2) / n
            q = quat_mul(self.q, (math.cos(ang / 2), h * wx, h * wy, h * wz))
            self.q = q / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        self.buf.append((t_ns, self.q))  # (a new array each step: stored as it is)
        while self.buf and self.buf[0][0] < t_ns - self.keep_ns:
            self.buf.popleft()

    def _at(self, t_ns: int) -> np.ndarray | None:
        buf = self.buf
        if not buf or t_ns < buf[0][0] - 20_000_000:
            return None
        # The stamps increase: bisect for the nearest (the earlier one on a tie).
        lo, hi = 0, len(buf)
        while lo < hi:
            mid = (lo + hi) // 2
            if buf[mid][0] < t_ns:
                lo = mid + 1
            else:
                hi = mid
        if lo == len(buf) or (lo > 0 and t_ns - buf[lo - 1][0] <= buf[lo][0] - t_ns):
            lo -= 1
        return buf[lo][1]

    def delta(self, t_from: int, t_to: int) -> np.ndarray | None:
        """ΔR (3×3) with R(t_to) = R(t_from) · ΔR, or None if t_from is too old."""
        a, b = self._at(t_from), self._at(t_to)
        if a is None or b is None:
            return None
        return quat_to_rotmat(a).T @ quat_to_rotmat(b)


def euler_rates(roll: float, pitch: float, gyro_rad_s) -> tuple[float, float]:
    """ZYX roll and pitch rates from body rates (R = Rz Ry Rx, ω in the body frame)."""
    wx, wy, wz = (float(v) for v in gyro_rad_s)
    if not (math.isfinite(roll) and math.isfinite(pitch)):
        return wx, wy
    sr, cr = math.sin(roll), math.cos(roll)
    cp = max(math.cos(pitch), 1e-3)
    return wx + (wy * sr + wz * cr) * math.sin(pitch) / cp, wy * cr - wz * sr


def carry_to_now(roll: float, pitch: float, yaw: float, dR: np.ndarray) -> tuple[float, float]:
    R = euler_zyx_to_rotmat(yaw, pitch, roll) @ dR
    _, p, r = rotmat_to_euler_zyx(R)
    return r, p
