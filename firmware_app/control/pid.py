"""Single-axis PID: derivative on measurement, conditional-integration anti-windup,
output clamp, and an optional feed-forward term (PX4 `PID` / ArduPilot `AC_PID` style)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class PidParams:
    kp: float
    ki: float
    kd: float
    i_limit: float  # |integrator contribution| cap, output units
    out_limit: float  # |output| cap, output units


@dataclass(slots=True)
class PidState:
    integrator: float = 0.0
    last_output: float = 0.0


class Pid:
    def __init__(self, params: PidParams) -> None:
        self.params = params
        self.state = PidState()

    def reset(self) -> None:
        self.state = PidState()

    def update(self, error: float, meas_rate: float, dt_s: float, ff: float = 0.0) -> float:
        """error = setpoint − measurement; meas_rate = d(measurement)/dt (gyro), per s.

        Non-finite inputs return the last output unchanged (the caller flags the fault).
        """
        p = self.params
        if not (math.isfinite(error) and math.isfinite(meas_rate) and math.isfinite(ff)):
            return self.state.last_output
        if not math.isfinite(dt_s) or dt_s <= 0.0:
            return self.state.last_output
        unsat = p.kp * error - p.kd * meas_rate + self.state.integrator + ff
        # Integrate only when that does not push a saturated output further (anti-windup).
        saturated_same_way = abs(unsat) >= p.out_limit and (unsat * error) > 0.0
        if p.ki > 0.0 and not saturated_same_way:
            i = self.state.integrator + p.ki * error * dt_s
            self.state.integrator = max(-p.i_limit, min(p.i_limit, i))
        out = p.kp * error - p.kd * meas_rate + self.state.integrator + ff
        out = max(-p.out_limit, min(p.out_limit, out))
        self.state.last_output = out
        return out
