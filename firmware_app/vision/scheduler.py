"""In-process vision: synchronous in lockstep, or in one worker thread on wall-clock boards.

In sim and replay the pipeline runs in the tick and its result is released FUS_LAT_TICKS
ticks later, so a run stays a pure function of (scenario, seed, params). In the threaded
variant a result is taken at the first tick after it completes. On wall-clock boards the
default is the vision process (`process.py`, SYS_VIS_PROC 1): in a thread the numpy
phases hold the GIL against the loop.

The skyline tracker lives in the pipeline. A new reference is applied at once in
lockstep; in the threaded variant it waits for the next `submit`, when the worker is idle
(it never changes the tracker under a running frame).
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from firmware_app.records import Frame
from firmware_app.vision.pipeline import VisionPipeline, VisionResult, pending_view


class VisionScheduler:
    """Lockstep (declared latency) or threaded (first tick after completion)."""

    def __init__(self, pipeline: VisionPipeline, threaded: bool, latency_ticks: int) -> None:
        self.pipeline = pipeline
        self.threaded = threaded
        self.latency_ticks = latency_ticks
        self._pending: list[tuple[int, VisionResult]] = []
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="vision") if threaded else None
        self._future: Future | None = None
        self.dropped = 0
        self.errors = 0
        self.last_error = ""
        self._queued_ref: tuple | None = None

    def submit(
        self,
        tick: int,
        frame: Frame,
        rng: np.random.Generator,
        alt_m: float | None,
        yaw_rad: float | None = None,
        att: tuple[float, float, float] | None = None,
    ) -> None:
        if self._queued_ref is not None and self.pipeline.tracker is not None:
            self.pipeline.tracker.set_reference(*self._queued_ref)
            self._queued_ref = None
        if self._pool is not None:
            # Busy, or finished with its result not taken yet (it completed between this
            # tick's IMU task and this camera task): skip this frame. Replacing the future
            # here would lose that result.
            if self._future is not None:
                self.dropped += 1
                return
            self._future = self._pool.submit(self.pipeline.process, frame, rng, alt_m, yaw_rad, att)
            return
        try:
            res = self.pipeline.process(frame, rng, alt_m, yaw_rad, att)
        except Exception as e:  # a vision failure degrades to IMU-only, never stops the loop
            self.errors += 1
            self.last_error = f"{type(e).__name__}: {e}"
            return
        self._pending.append((tick + self.latency_ticks, res))

    def apply_params(self, table) -> None:
        self.pipeline.apply_params(table)

    def reference_view(self):
        """The tracker's state (SkylineState), or None before the first frame."""
        t = self.pipeline.tracker
        if t is None:
            return None
        if self._queued_ref is not None:
            return pending_view(t.state, self._queued_ref[4])
        return t.state

    def set_reference(self, fit, roll_rad, pitch_rad, alt_m, yaw_rad=None) -> None:
        ref = (fit, roll_rad, pitch_rad, alt_m, yaw_rad)
        if self._pool is None:
            self.pipeline.tracker.set_reference(*ref)
        else:
            self._queued_ref = ref

    def take_notice(self) -> str | None:
        return None

    def released(self, tick: int) -> list[VisionResult]:
        if self._pool is not None:
            f = self._future
            if f is None or not f.done():
                return []
            self._future = None
            try:
                return [f.result()]
            except Exception as e:
                self.errors += 1
                self.last_error = f"{type(e).__name__}: {e}"
            return []
        out = [r for t, r in self._pending if t <= tick]
        self._pending = [(t, r) for t, r in self._pending if t > tick]
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
