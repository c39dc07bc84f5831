"""Clocks. This is the only module that reads time (ruff TID251 enforces it).

`MonotonicClock` paces the hardware loop; `SimClock` is set explicitly by the simulator so
that a run is a pure function of (scenario, seed, params).
"""

from __future__ import annotations

import time
from typing import Protocol

# Sleeping with the OS scheduler overshoots by up to ~1 ms on Linux (timer slack, HZ);
# the last part of the wait is spun, as PX4's hrt and ArduPilot's Linux scheduler do.
_SPIN_NS = 1_000_000


class Clock(Protocol):
    def now_ns(self) -> int: ...

    def sleep_until_ns(self, t_ns: int) -> None: ...


class MonotonicClock:
    """Wall-clock monotonic time (CLOCK_MONOTONIC), with a precise sleep."""

    def __init__(self, spin_ns: int = _SPIN_NS) -> None:
        self._spin_ns = int(spin_ns)

    @property
    def spin_ns(self) -> int:
        """The last part of each sleep that is busy-waited (precision against CPU)."""
        return self._spin_ns

    @spin_ns.setter
    def spin_ns(self, v: int) -> None:
        self._spin_ns = max(0, int(v))

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until_ns(self, t_ns: int) -> None:
        remaining = t_ns - time.monotonic_ns()
        if remaining > self._spin_ns:
            time.sleep((remaining - self._spin_ns) * 1e-9)
        while time.monotonic_ns() < t_ns:
            pass


class SimClock:
    """Simulated time, advanced only by the simulator (lockstep)."""

    def __init__(self, t0_ns: int = 0) -> None:
        self._t_ns = int(t0_ns)

    def now_ns(self) -> int:
        return self._t_ns

    def set_ns(self, t_ns: int) -> None:
        t_ns = int(t_ns)
        if t_ns < self._t_ns:
            raise ValueError(f"SimClock cannot go backwards ({t_ns} < {self._t_ns} ns)")
        self._t_ns = t_ns

    def sleep_until_ns(self, t_ns: int) -> None:
        # In lockstep nothing waits: the simulator owns time. Sleeping jumps the clock.
        if t_ns > self._t_ns:
            self._t_ns = int(t_ns)


def perf_ns() -> int:
    """Wall-clock performance counter for measuring run time (never for logic)."""
    return time.perf_counter_ns()


def thread_cpu_ns() -> int:
    """CPU time of the calling thread (CLOCK_THREAD_CPUTIME_ID), for attributing overruns."""
    return time.thread_time_ns()


def wall_time_s() -> float:
    """Unix time in seconds, for file metadata only."""
    return time.time()
