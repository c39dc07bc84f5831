"""Fixed-order, rate-divided task table at a 200 Hz base rate (ArduPilot SCHED_TASK style).

The table is data: one `Task(name, rate_hz, budget_us, phase)` a line. A task runs on the
ticks where ``tick % (base_hz // rate_hz) == phase``, in table order: two 100 Hz tasks of
phase 0 and 1 share no tick, which spreads the work over the ticks. Run time, budget overruns and
tick-start jitter are measured with an injected timer and never hidden.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from firmware_app.records import LoopStats, TaskStats

BASE_RATE_HZ = 200
TICK_NS = 1_000_000_000 // BASE_RATE_HZ  # one base tick
_WINDOW = 8192  # samples kept per task for medians and percentiles
_HIST_BIN_US = 10.0
_HIST_BINS = 10_000


class SchedulerError(ValueError):
    pass


@dataclass(frozen=True, slots=True)
class Task:
    name: str
    rate_hz: int
    budget_us: int
    phase: int = 0  # the tick, modulo base_hz // rate_hz, it runs on


class _Ring:
    __slots__ = ("buf", "n", "max")

    def __init__(self) -> None:
        self.buf = np.zeros(_WINDOW)
        self.n = 0
        self.max = 0.0

    def add(self, v: float) -> None:
        self.buf[self.n % _WINDOW] = v
        self.n += 1
        if v > self.max:
            self.max = v

    def values(self) -> np.ndarray:
        return self.buf[: min(self.n, _WINDOW)]


class Scheduler:
    def __init__(
        self,
        tasks: Sequence[Task],
        base_hz: int = BASE_RATE_HZ,
        timer: Callable[[], int] | None = None,
    ) -> None:
        problems = []
        seen: set[str] = set()
        for t in tasks:
            if t.name in seen:
                problems.append(f"task {t.name!r} appears twice")
            seen.add(t.name)
            if not isinstance(t.rate_hz, int) or t.rate_hz <= 0:
                problems.append(f"task {t.name!r}: rate {t.rate_hz!r} Hz must be a positive int")
            elif base_hz % t.rate_hz != 0:
                problems.append(
                    f"task {t.name!r}: rate {t.rate_hz} Hz does not divide the base rate "
                    f"{base_hz} Hz (allowed: {', '.join(map(str, _divisors(base_hz)))})"
                )
            if t.budget_us <= 0:
                problems.append(f"task {t.name!r}: budget must be > 0 us")
            if (
                isinstance(t.rate_hz, int)
                and t.rate_hz > 0
                and base_hz % t.rate_hz == 0
                and not 0 <= t.phase < base_hz // t.rate_hz
            ):
                problems.append(
                    f"task {t.name!r}: phase {t.phase} must be in [0, {base_hz // t.rate_hz})"
                )
        if problems:
            raise SchedulerError("bad task table: " + "; ".join(problems))
        self.tasks = tuple(tasks)
        self.base_hz = base_hz
        self.period_ns = 1_000_000_000 // base_hz
        self._div = [base_hz // t.rate_hz for t in tasks]
        self._phase = [t.phase for t in tasks]
        self._timer = timer
        # optional thread CPU clock: with it, each overrun is classed on-CPU or waiting
        self.cpu_timer: Callable[[], int] | None = None
        self._on_cpu = [0] * len(tasks)
        self._calls = [0] * len(tasks)
        self._overruns = [0] * len(tasks)
        self._run = [_Ring() for _ in tasks]
        self._jitter = _Ring()
        # Whole-run jitter histogram (10 µs bins to 100 ms, then one overflow bin): the
        # ring above keeps only the last _WINDOW ticks, a soak wants every tick.
        self._jitter_hist = [0] * (_HIST_BINS + 1)
        self.ticks = 0
        self.tick_overruns = 0

    def due(self, tick: int) -> tuple[str, ...]:
        return tuple(
            t.name for t, d, ph in zip(self.tasks, self._div, self._phase) if tick % d == ph
        )

    def run_tick(self, tick: int, handlers: Mapping[str, Callable[[], None]]) -> tuple[str, ...]:
        """Run the tasks due at `tick`, in table order; returns their names."""
        ran = []
        total_ns = 0
        timer, cpu = self._timer, self.cpu_timer
        for i, (task, div) in enumerate(zip(self.tasks, self._div)):
            if tick % div != self._phase[i]:
                continue
            c0 = cpu() if cpu else 0
            t0 = timer() if timer else 0
            handlers[task.name]()
            dt_ns = (timer() - t0) if timer else 0
            total_ns += dt_ns
            self._calls[i] += 1
            self._run[i].add(dt_ns / 1000.0)
            if dt_ns > task.budget_us * 1000:
                self._overruns[i] += 1
                if cpu and cpu() - c0 >= 0.8 * dt_ns:
                    self._on_cpu[i] += 1
            ran.append(task.name)
        self.ticks += 1
        if total_ns > self.period_ns:
            self.tick_overruns += 1
        return tuple(ran)

    def record_jitter(self, late_ns: int) -> None:
        """Tick start lateness against its schedule (hardware loop only)."""
        us = abs(late_ns) / 1000.0
        self._jitter.add(us)
        self._jitter_hist[min(int(us // _HIST_BIN_US), _HIST_BINS)] += 1

    def jitter_percentile_us(self, q: float) -> float:
        """Whole-run jitter percentile (upper edge of its 10 µs bin)."""
        n = sum(self._jitter_hist)
        if n == 0:
            return 0.0
        k, acc = q / 100.0 * n, 0
        for i, c in enumerate(self._jitter_hist):
            acc += c
            if acc >= k:
                return (i + 1) * _HIST_BIN_US
        return _HIST_BINS * _HIST_BIN_US

    def calls(self) -> dict[str, int]:
        return {t.name: c for t, c in zip(self.tasks, self._calls)}

    def stats(self) -> LoopStats:
        jit = self._jitter.values()
        j50, j99 = (
            (float(np.percentile(jit, 50)), float(np.percentile(jit, 99)))
            if len(jit)
            else (0.0, 0.0)
        )
        per_task = []
        for i, t in enumerate(self.tasks):
            run = self._run[i].values()
            per_task.append(
                TaskStats(
                    name=t.name,
                    rate_hz=t.rate_hz,
                    budget_us=t.budget_us,
                    calls=self._calls[i],
                    overruns=self._overruns[i],
                    overruns_on_cpu=self._on_cpu[i],
                    run_us_median=float(np.median(run)) if len(run) else 0.0,
                    run_us_max=float(self._run[i].max),
                    jitter_us_p50=j50,
                    jitter_us_p99=j99,
                    jitter_us_max=float(self._jitter.max),
                )
            )
        return LoopStats(ticks=self.ticks, overruns=self.tick_overruns, tasks=tuple(per_task))


def _divisors(n: int) -> list[int]:
    return [d for d in range(1, n + 1) if n % d == 0]
