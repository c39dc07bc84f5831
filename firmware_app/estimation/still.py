"""A still window: the samples since the IMU last moved, for the calibrations that average
a still period (level_cal.py, accel_cal.py).

Still means: over the window (from its 10th sample on), the gyro's standard deviation
below `gyro_std` and the accelerometer's below `accel_std` on every axis. A sample that
breaks it starts the window again from that sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class StillWindow:
    gyro_std: float = math.radians(0.5)  # rad/s
    accel_std: float = 0.3  # m/s²
    _g: list = field(default_factory=list)
    _a: list = field(default_factory=list)
    t0_ns: int | None = None  # the window's first sample

    def add(self, t_ns: int, gyro: np.ndarray, accel: np.ndarray) -> bool:
        """One finite sample; False when it broke the window (which restarts at it)."""
        if self.t0_ns is None:
            self.t0_ns = t_ns
        self._g.append(gyro)
        self._a.append(accel)
        if len(self._g) >= 10 and (
            np.any(np.std(self._g, axis=0) > self.gyro_std)
            or np.any(np.std(self._a, axis=0) > self.accel_std)
        ):
            self.reset()
            return False
        return True

    def reset(self) -> None:
        self._g, self._a, self.t0_ns = [], [], None

    def held_s(self, t_ns: int) -> float:
        """How long it has been still (0 when the window is empty)."""
        return 0.0 if self.t0_ns is None else (t_ns - self.t0_ns) * 1e-9

    def __len__(self) -> int:
        return len(self._a)

    def mean_accel(self) -> np.ndarray:
        return np.mean(self._a, axis=0)
