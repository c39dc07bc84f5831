"""Camera driver over an OpenCV VideoCapture-like source.

`OpenCvCamera(source)` takes a V4L2 index, a file, a GStreamer pipeline string (Jetson:
``nvarguscamerasrc ! ... ! appsink``) or any object with `read() -> (ok, bgr)`. On hardware
it reads in its own thread and `latest()` returns the newest frame; in lockstep (sim,
replay) `threaded=False` makes `poll()` read synchronously so a run stays deterministic.
Frames are stamped at mid-exposure: the source's own capture time when it offers one
(`capture_time_ns()`), else the read time minus half the exposure.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from firmware_app.clock import Clock
from firmware_app.records import Frame


class CameraError(RuntimeError):
    pass


class OpenCvCamera:
    def __init__(
        self,
        source: Any,
        *,
        clock: Clock,
        threaded: bool = True,
        exposure_s: float = 0.01,
        width: int | None = None,
        height: int | None = None,
    ) -> None:
        self.clock = clock
        self.exposure_s = exposure_s
        if isinstance(source, (int, str)):
            import cv2

            api = cv2.CAP_GSTREAMER if isinstance(source, str) and "!" in source else cv2.CAP_ANY
            cap = cv2.VideoCapture(source, api)
            if not cap.isOpened():
                raise CameraError(f"cannot open camera source {source!r}")
            if width and height:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
            self.cap = cap
        else:
            self.cap = source
        self._latest: Frame | None = None
        self._seq = 0
        self.errors = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="camera", daemon=True)
            self._thread.start()

    def _grab(self) -> Frame | None:
        ok, bgr = self.cap.read()
        if not ok or bgr is None:
            return None
        if not isinstance(bgr, np.ndarray) or bgr.ndim != 3 or bgr.shape[2] != 3:
            self.errors += 1
            return None
        if hasattr(self.cap, "capture_time_ns"):
            t_ns = int(self.cap.capture_time_ns())
        else:
            t_ns = self.clock.now_ns() - int(self.exposure_s * 0.5e9)
        self._seq += 1
        return Frame(t_ns, np.ascontiguousarray(bgr[..., ::-1]), self._seq, self.exposure_s)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                f = self._grab()
            except Exception:  # a driver must survive a bad source; count it
                self.errors += 1
                f = None
            if f is None:
                self._stop.wait(0.005)
                continue
            self._latest = f  # one reference assignment: atomic, no lock for the loop to wait on

    def poll(self) -> Frame | None:
        """Synchronous read (lockstep). Returns the new frame, or None if none is ready."""
        f = self._grab()
        if f is not None:
            self._latest = f
        return f

    def latest(self) -> Frame | None:
        return self._latest

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if hasattr(self.cap, "release"):
            self.cap.release()
