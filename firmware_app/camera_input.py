"""The camera task's input side: new frames only, a frozen camera detected, frames logged."""

from __future__ import annotations

import zlib

from firmware_app.events import Emit, Severity


class CameraInput:
    def __init__(self, emit: Emit) -> None:
        self._emit = emit
        self.frames = 0
        self.last_frame_ns: int | None = None
        self.problem = ""  # "frozen" while the same frame repeats
        self._last_seq: int | None = None
        self._digest: int | None = None
        self._same = 0

    def poll(self, cam, realtime: bool, t_ns: int, sys, log):
        """The next frame not seen before, if usable (None: none, or the camera is
        frozen). One in SYS_FRAME_LOG_N frames goes to the log."""
        f = cam.poll() if hasattr(cam, "poll") and not realtime else cam.latest()
        if f is None or f.seq == self._last_seq:
            return None  # no frame, or the threaded driver's latest one was seen already
        self._last_seq = f.seq
        self.frames += 1
        self.last_frame_ns = t_ns
        # A stalled driver hands out the same buffer again: real sensor noise never repeats
        # a frame bit for bit (a black or uniform frame is the segmenter's to judge).
        img = f.image
        digest = zlib.crc32(img[::8, ::8].tobytes()) if img is not None else None
        self._same = self._same + 1 if digest == self._digest else 1
        self._digest = digest
        frozen = self._same >= sys.frozen_n and img is not None and img.std() > 2.0
        if frozen != (self.problem == "frozen"):
            self.problem = "frozen" if frozen else ""
            if frozen:
                self._emit(
                    "camera",
                    Severity.WARNING,
                    f"camera: frozen ({self._same} identical frames): vision off",
                )
            else:
                self._emit("camera", Severity.NOTICE, "camera: frames changing again")
        n = sys.frame_log_n
        if log is not None and n and self.frames % n == 1 % n:
            log.write_frame("/camera/image", f)
        return None if frozen else f
