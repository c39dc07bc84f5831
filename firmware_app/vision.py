"""The vision pipeline of one frame (segmenter → skyline cue) and how it is scheduled.

On the wall-clock boards it runs in its own process by default (vision_proc.py,
SYS_VIS_PROC: in a thread its numpy phases held the GIL against the loop) or in a worker
thread here; its result is taken at the first tick after it completes. In sim and replay it
runs synchronously and its result is released FUS_LAT_TICKS ticks later, so a run stays a
pure function of
(scenario, seed, params). Either way each result keeps its frame's capture time.
"""

from __future__ import annotations

import math
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from firmware_app.estimation.geometry import PinholeCamera
from firmware_app.estimation.ground_plane import GroundParams, ground_observation
from firmware_app.estimation.segmenter import Segmenter
from firmware_app.estimation.skyline import LineFit, SkylineTracker
from firmware_app.params import Param, ParamGroup
from firmware_app.records import Frame, SkyObservation

CAM_PARAMS = ParamGroup(
    "CAM_",
    [
        Param(
            "FOVY",
            float,
            math.radians(48.8),
            range=(0.1, 3.0),
            units="rad",
            doc="vertical field of view (Raspberry Pi camera v2: 48.8 deg)",
            reboot=True,
        ),
        Param(
            "REF_LEVEL",
            float,
            math.radians(2.0),
            range=(0.0, 0.5),
            units="rad",
            doc="capture the skyline reference only while the IMU says |roll|,|pitch| < this",
        ),
        Param(
            "REF_AFTER_S",
            float,
            1.0,
            range=(0.0, 60.0),
            units="s",
            doc="capture the skyline reference no earlier than this after start",
        ),
        Param(
            "REF_IMU",
            int,
            0,
            range=(0, 1),
            units="",
            doc="reference attitude: 0 the start is level by procedure (thesis), 1 the IMU's",
        ),
    ],
)


@dataclass(frozen=True, slots=True)
class VisionResult:
    t_ns: int  # frame capture time
    skyline: SkyObservation
    fit: LineFit | None
    seg_reason: str = ""
    ground: SkyObservation | None = None
    mask: np.ndarray | None = None  # the sky probability map (kept for the overlay video)


class VisionPipeline:
    def __init__(
        self,
        segmenter: Segmenter,
        tracker_params,
        fovy_rad: float,
        ground_params: GroundParams | None = None,
        keep_mask: bool = False,
    ) -> None:
        self.seg = segmenter
        self.tracker_params = tracker_params
        self.ground_params = ground_params or GroundParams()
        self.fovy = fovy_rad
        self.keep_mask = keep_mask
        self.tracker: SkylineTracker | None = None

    def apply_params(self, table) -> None:
        """Live tunables from a ParamTable (SKY_, SEG_, GND_), at a frame boundary."""
        self.tracker_params = table.snapshot("SKY_")
        if self.tracker is not None:
            self.tracker.params = self.tracker_params
        self.seg.params = table.snapshot("SEG_")
        self.ground_params = table.snapshot("GND_")

    def _tracker(self, frame: Frame) -> SkylineTracker:
        h, w = frame.image.shape[:2]
        if self.tracker is None or (self.tracker.cam.width, self.tracker.cam.height) != (w, h):
            self.tracker = SkylineTracker(
                PinholeCamera.from_fovy(self.fovy, w, h), self.tracker_params
            )
        return self.tracker

    def process(
        self,
        frame: Frame,
        rng: np.random.Generator,
        alt_m: float | None,
        yaw_rad: float | None = None,
    ) -> VisionResult:
        import cv2

        trk = self._tracker(frame)
        mask = self.seg.segment(frame)
        if not mask.valid:
            obs = SkyObservation(frame.t_ns, "skyline", math.nan, math.nan, math.inf, False)
            gnd = SkyObservation(frame.t_ns, "ground", math.nan, math.nan, math.inf, False)
            return VisionResult(frame.t_ns, obs, None, mask.reason, gnd)
        gray = cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY)
        obs = trk.observe(frame.t_ns, mask.prob, gray, rng, alt_m, yaw_rad)
        gnd = ground_observation(
            frame.t_ns, trk.state.frame_fit, trk.cam, alt_m, self.ground_params
        )
        return VisionResult(
            frame.t_ns,
            obs,
            trk.state.frame_fit,
            ground=gnd,
            mask=mask.prob if self.keep_mask else None,
        )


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

    def submit(
        self,
        tick: int,
        frame: Frame,
        rng: np.random.Generator,
        alt_m: float | None,
        yaw_rad: float | None = None,
    ) -> None:
        if self._pool is not None:
            # Busy, or finished with its result not taken yet (it completed between this
            # tick's IMU task and this camera task): skip this frame. Replacing the future
            # here would lose that result.
            if self._future is not None:
                self.dropped += 1
                return
            self._future = self._pool.submit(self.pipeline.process, frame, rng, alt_m, yaw_rad)
            return
        try:
            res = self.pipeline.process(frame, rng, alt_m, yaw_rad)
        except Exception as e:  # a vision failure degrades to IMU-only, never stops the loop
            self.errors += 1
            self.last_error = f"{type(e).__name__}: {e}"
            return
        self._pending.append((tick + self.latency_ticks, res))

    def apply_params(self, table) -> None:
        self.pipeline.apply_params(table)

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
