"""Wall time for the offline tools' reports (seconds per stage). The offline geometry runs
no real-time loop, so it keeps no deterministic clock of its own: only this counter."""

from __future__ import annotations

import time


def perf_ns() -> int:
    return time.perf_counter_ns()
