"""The machine's floor for a 200 Hz job: a process that does nothing but the control law.

A child process one SCHED_FIFO level above the loop wakes every 5 ms and runs
`GimbalController.step` a fixed number of times (calibrated once so that the job takes
about as long as the firmware's control task, ~0.1 ms), and times each job against the
control task's budget (1.2 ms) with the thread's CPU clock beside the wall clock. It has
one thread, no bus I/O and shares no GIL: it is the best case of "the control task in its
own process". Whatever overruns it sees come from the machine (the hypervisor's steal, the
kernel), and no Python-level design can remove them. bench/soak.py runs it beside the
firmware for the whole soak; alone: `python bench/canary.py --minutes 1`.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

PERIOD_NS = 5_000_000
BUDGET_US = 1200  # the control task's (firmware_app/app.py TASKS)
JOB_US = 100  # the control task's median on the soak (90-110 µs)


def _job(ctl, n: int) -> None:
    for i in range(n):
        ctl.step(i * PERIOD_NS, 0.005, "stabilize", 0.01, -0.02, (0.01, 0.02, 0.0), 0.0, 0.0)


def _canary(prio: int, stop, conn) -> None:
    from firmware_app.control.gimbal_controller import GimbalController

    note = "SCHED_OTHER"
    if prio:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            note = f"SCHED_FIFO {prio}"
        except (OSError, AttributeError) as e:
            note = f"SCHED_FIFO refused ({e})"
    ctl = GimbalController()
    _job(ctl, 500)  # warm-up
    per = []
    for _ in range(5):
        t0 = time.perf_counter_ns()
        _job(ctl, 100)
        per.append((time.perf_counter_ns() - t0) / 100)
    n = max(1, round(JOB_US * 1000 / statistics.median(per)))
    wall, over, on_cpu = [], 0, 0
    late_max = 0
    start = time.monotonic_ns()
    k = 0
    while not stop.is_set():
        k += 1
        due = start + k * PERIOD_NS
        rem = due - time.monotonic_ns()
        if rem > 0:
            time.sleep(rem * 1e-9)
        late_max = max(late_max, time.monotonic_ns() - due)
        c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
        _job(ctl, n)
        dw = time.perf_counter_ns() - w0
        wall.append(dw)
        if k == 200:  # re-calibrate in the sleeping regime (a job right after a wake-up
            # is slower than back to back), then count from scratch
            n = max(1, round(n * JOB_US * 1000 / statistics.median(wall)))
            wall, over, on_cpu, late_max = [], 0, 0, 0
            continue
        if dw > BUDGET_US * 1000:
            over += 1
            if time.thread_time_ns() - c0 >= 0.8 * dw:
                on_cpu += 1
    wall.sort()
    conn.send(
        {
            "policy": note,
            "steps_per_job": n,
            "jobs": len(wall),
            "job_us_median": statistics.median(wall) / 1e3 if wall else math.nan,
            "job_us_p99": wall[int(0.99 * (len(wall) - 1))] / 1e3 if wall else math.nan,
            "job_us_max": wall[-1] / 1e3 if wall else math.nan,
            "overruns": over,
            "overruns_on_cpu": on_cpu,
            "wake_late_max_us": late_max / 1e3,
        }
    )


class Canary:
    """Start beside a run; `stop()` returns its figures."""

    def __init__(self, prio: int) -> None:
        ctx = mp.get_context("spawn")
        self._stop = ctx.Event()
        self._rx, tx = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=_canary, args=(prio, self._stop, tx), daemon=True)
        self.proc.start()

    def stop(self) -> dict:
        self._stop.set()
        out = self._rx.recv() if self._rx.poll(10.0) else {"error": "the canary did not answer"}
        self.proc.join(timeout=2.0)
        return out


def report(c: dict) -> str:
    if "error" in c:
        return f"  canary: {c['error']}"
    return (
        f"  canary (control law alone in its own process, {c['policy']}): {c['jobs']} jobs, "
        f"median {c['job_us_median']:.0f} us, p99 {c['job_us_p99']:.0f} us, max "
        f"{c['job_us_max']:.0f} us; over {BUDGET_US} us: {c['overruns']} "
        f"({c['overruns_on_cpu']} on the CPU throughout)"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=1.0)
    ap.add_argument("--rt", type=int, default=50)
    a = ap.parse_args()
    c = Canary(a.rt)
    time.sleep(a.minutes * 60.0)
    print(report(c.stop()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
