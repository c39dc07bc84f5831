"""The skyline reference's offset, estimated like a bias.

The skyline cue is relative: it says how the view has turned since its reference, whose
attitude was the fused estimate of the moment it was taken. That reference's error is
common to every later skyline observation (and drifts slowly with parallax: a ridge a few
km away rises as the vehicle flies toward it), so it is not white noise the particle filter
could average. It is a state of its own: the offset b = skyline − true level.

An absolute measurement of the level z_a (variance R_a) makes b observable through the
difference d = skyline − z_a. Two absolute sources exist:

- the ground-plane cue (above GND_MIN_ALT over flat land or sea: the true horizon), a
  few mrad per frame;
- the IMU's level: absolute when velocity-aided; otherwise only on average (vehicle
  accelerations) and, in a coordinated turn, off by the bank (FUS_IMU_VMAX widens its
  variance by atan(v·ω/g)²).

They are combined by inverse variance. The offset is tracked by a critically damped
second-order loop (it follows the parallax's ramp without lag), whose time constant is
the base one (FUS_REF_TAU aided, FUS_CHAIN_TAU otherwise) scaled by (R_a / σ_imu²)^¼: the
steady-state bandwidth of a constant-velocity Kalman filter goes as (Q/R)^¼, so a ground
cue 30× better than the IMU corrects the reference about 2.3× faster. A measurement whose
σ exceeds FUS_REF_ABS_MAX is not used (a cue that is unsure is not used): in a turn
without aiding or a ground cue the offset is frozen, not pulled to the bank.

`var` is the offset's own variance: at a hand-over the fused estimate's variance (the
reference inherits that error), propagated through each tracking step as the gain's
update does, var ← (1−k)²·var + k²·R_a. The fusion adds it to each skyline observation's
line-fit variance, so a reference that is not yet confirmed weighs less than its fit
suggests.
"""

from __future__ import annotations

import math

import numpy as np

# The longest interval one measurement stands for in the tracking loop's gain (a 10 Hz
# camera's frame; 20 Hz is the default).
STEP_MAX_S = 0.1


class ReferenceOffset:
    def __init__(self) -> None:
        self.offset = np.zeros(2)  # skyline reference − true level (roll, pitch), rad
        self.drift = np.zeros(2)  # its rate, rad/s
        self.var = 0.0  # the offset's variance, rad²
        self.chained = False  # the reference is a hand-over, not the level start
        self.last_ns: int | None = None

    def restart(self, var: float = 0.0, chained: bool = False) -> None:
        self.offset = np.zeros(2)
        self.drift = np.zeros(2)
        self.var = max(float(var), 0.0) if math.isfinite(var) else 0.0
        self.chained = chained
        self.last_ns = None

    def snapshot(self) -> tuple:
        """The loop's state, to resume when the view returns to this reference (panorama)."""
        return (self.offset.copy(), self.drift.copy(), self.var, self.chained)

    def resume(self, state: tuple) -> None:
        """Take up a stored reference's offset where it was left (panorama.py)."""
        offset, drift, var, chained = state
        self.offset, self.drift = np.array(offset, float), np.array(drift, float)
        self.var, self.chained = float(var), bool(chained)
        self.last_ns = None

    def reseat(self, offset: tuple[float, float], var: float) -> None:
        """Set the offset outright (an absolute cue overruled the chain: fusion's gate)."""
        self.offset = np.array(offset, float)
        self.drift = np.zeros(2)
        self.var = float(var)
        self.last_ns = None

    def track(
        self,
        t_ns: int,
        sky: tuple[float, float],
        absolute: tuple[float, float, float],
        tau: float,
        corr_s: float = 0.0,
    ) -> None:
        """One step of the loop towards d = sky − absolute, time constant `tau` (s).

        `corr_s` > 0: the gain is at least the Kalman gain of a constant offset of variance
        `var` measured with the absolute level's variance R, whose errors last about
        `corr_s` (so one frame of them counts as R·corr_s/dt): a reference known to be
        unsure (taken at the IMU's level in a turn) is corrected in a few seconds, not the
        loop's tens; once its variance is down to what the loop's gain gives, the loop
        takes over."""
        if tau <= 0:
            return
        if self.last_ns is not None:
            dt = min((t_ns - self.last_ns) * 1e-9, tau)
            wn = 1.0 / tau
            d = np.array([sky[0] - absolute[0], sky[1] - absolute[1]])
            self.offset = self.offset + self.drift * dt
            e = d - self.offset
            # One measurement is one frame's worth of evidence, however long ago the last
            # one was: after a gap (the skyline out of view) the drift carries the offset
            # over it, but the step toward this measurement stays a frame's.
            dt_k = min(dt, STEP_MAX_S)
            k = min(2.0 * wn * dt_k, 1.0)
            r_eff = absolute[2] * corr_s / dt_k if corr_s > 0 else 0.0
            k_kf = self.var / (self.var + r_eff) if r_eff > 0 and self.var > 0 else 0.0
            if k_kf > k:  # the Kalman gain's variance update, (1 − K)·P
                k, self.var = k_kf, (1.0 - k_kf) * self.var
            else:
                self.var = (1.0 - k) ** 2 * self.var + k * k * absolute[2]
            self.offset = self.offset + k * e
            self.drift = self.drift + wn * wn * dt_k * e
        self.last_ns = t_ns

    def remove(self, r: float, p: float) -> tuple[float, float]:
        return r - float(self.offset[0]), p - float(self.offset[1])


def combine(measurements: list[tuple[float, float, float]]) -> tuple[float, float, float] | None:
    """Inverse-variance mean of (roll, pitch, var) measurements, or None."""
    good = [m for m in measurements if all(math.isfinite(v) for v in m) and m[2] > 0]
    if not good:
        return None
    w = [1.0 / m[2] for m in good]
    s = sum(w)
    r = sum(wi * m[0] for wi, m in zip(w, good)) / s
    p = sum(wi * m[1] for wi, m in zip(w, good)) / s
    return r, p, 1.0 / s
