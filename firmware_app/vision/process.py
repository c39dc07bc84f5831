"""The vision pipeline in its own process (wall-clock boards, SYS_VIS_PROC 1).

Why a process and not the worker thread of vision.py: ONNX Runtime releases the GIL, but
the rest of a frame (mask clean-up, boundary sampling, the robust fit and the curve
registration: ~8 ms of numpy calls at 320×240) holds it in 0.1-0.5 ms slices, and every
slice the loop thread has to wait out is tick jitter. Measured on the 2-core soak
(bench/soak.py, 30 s, SCHED_FIFO loop): vision off p99 0.28 ms, vision in the thread
p99 1.6-2.8 ms. In a process the pipeline shares no GIL with the loop.

Protocol: one frame in flight. `submit` copies the frame into a shared-memory slot and
sends its header with the commands queued since the last frame (a new skyline reference,
new parameter values); the child applies them, runs `VisionPipeline.process` and sends the
`VisionResult` back with a `TrackerView` of the tracker's state (reference set, last fit,
this frame's fit, reference heading), which the reference policy reads between frames. `released`
takes a finished result at the first call after it arrived. The tracker lives only in
the child, so the app's `set_reference` is applied before the next frame, never during
one (the thread version had that race). A dead child is reported through `errors` and
vision stays off (the app falls back to IMU-only and says so).
"""

from __future__ import annotations

import multiprocessing as mp
import os
from multiprocessing import shared_memory

import numpy as np

from firmware_app.records import Frame
from firmware_app.vision.pipeline import TrackerView, pending_view


def _vision_main(cmd_conn, res_conn, values: dict, seed: int, nice: int, calibration=None) -> None:
    """The child: its own segmenter session and tracker; frames from shared memory."""
    if nice:
        try:
            os.nice(nice)
        except OSError:
            pass
    from firmware_app.estimation import segmenter as seg_mod
    from firmware_app.param_table import build_param_table
    from firmware_app.vision.pipeline import pipeline_from_table

    table = build_param_table()

    def apply(vals: dict) -> None:
        table.apply_mapping(vals, "vision process", "loop")

    try:
        apply(values)
        seg = seg_mod.Segmenter(params=table.snapshot("SEG_"))
        pipe = pipeline_from_table(seg, table, calibration)
    except Exception as e:
        res_conn.send(("fatal", f"{type(e).__name__}: {e}"))
        return
    rng = np.random.default_rng(seed)
    res_conn.send(("ready", (list(seg.providers), list(seg.missing))))
    shm = None
    try:
        while True:
            try:
                msg = cmd_conn.recv()
            except EOFError:
                return
            if msg[0] == "stop":
                return
            _, shm_name, shape, t_ns, seq, exposure, alt, yaw, att, cmds = msg
            for c in cmds:
                if c[0] == "params":
                    apply(c[1])
                    pipe.apply_params(table)
                elif c[0] == "ref" and pipe.tracker is not None:
                    pipe.tracker.set_reference(*c[1:])
            if shm is None or shm.name != shm_name:
                if shm is not None:
                    shm.close()
                shm = shared_memory.SharedMemory(name=shm_name)
            img = np.ndarray(shape, np.uint8, buffer=shm.buf).copy()
            try:
                res = pipe.process(Frame(t_ns, img, seq, exposure), rng, alt, yaw, att)
            except Exception as e:
                res_conn.send(("error", f"{type(e).__name__}: {e}", _mirror(pipe)))
                continue
            res_conn.send(("result", res, _mirror(pipe)))
    finally:
        if shm is not None:
            shm.close()


def _mirror(pipe) -> TrackerView:
    t = pipe.tracker
    return TrackerView() if t is None else TrackerView.of(t.state)


class VisionProcess:
    """VisionScheduler's interface (submit / released / errors / close) over a process."""

    threaded = True

    def __init__(
        self,
        values: dict,
        seed: int,
        nice: int = 0,
        wait_s: float | None = None,
        calibration=None,
    ) -> None:
        """Starts the child. With `wait_s` it waits that long for the segmenter to load
        and raises RuntimeError with the child's reason if it fails; without, it returns
        at once and the loop runs on the IMU until the child is ready (a TensorRT engine
        build takes minutes on a Jetson's first run): `notice` then says so, and a failed
        start comes back through `errors` / `last_error` like any vision failure."""
        ctx = mp.get_context("spawn")  # never fork a threaded parent
        self._cmd_r, self._cmd_w = ctx.Pipe(duplex=False)
        self._res_r, self._res_w = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(
            target=_vision_main,
            args=(self._cmd_r, self._res_w, values, seed, nice, calibration),
            name="skyline-vision",
            daemon=True,
        )
        self.proc.start()
        self._view = TrackerView()
        self._cmds: list[tuple] = []
        self._shm: shared_memory.SharedMemory | None = None
        self._busy = False
        self._dead = False
        self.dropped = 0
        self.errors = 0
        self.last_error = ""
        self.ready = False
        self.providers: list[str] = []
        self.missing: list[str] = []
        self.notice: str | None = None  # one message for the app when the child is ready
        if wait_s is None:
            return
        if not self._res_r.poll(wait_s):
            self.close()
            raise RuntimeError(f"the vision process did not start within {wait_s:.0f} s")
        kind, info = self._res_r.recv()
        if kind != "ready":
            self.close()
            raise RuntimeError(f"the vision process failed: {info}")
        self._ready(info)

    def _ready(self, info) -> None:
        self.providers, self.missing = info  # as Segmenter chose them, in the child
        self.ready = True

    def _check_start(self) -> None:
        if self.ready or self._dead:
            return
        try:
            if not self._res_r.poll():
                if not self.proc.is_alive():
                    self._died(f"exited at start (code {self.proc.exitcode})")
                return
            kind, info = self._res_r.recv()
        except (EOFError, OSError) as e:
            self._died(f"failed at start ({e})")
            return
        if kind == "ready":
            self._ready(info)
            self.notice = "ready"
        else:
            self._died(f"failed at start ({info})")

    def apply_params(self, table) -> None:
        """Live tunables: the child applies them before its next frame."""
        self._cmds.append(("params", table.values()))

    def reference_view(self) -> TrackerView:
        """The child's tracker state as of its last result (or a reference pending)."""
        return self._view

    def set_reference(self, fit, roll_rad, pitch_rad, alt_m, yaw_rad=None) -> None:
        """Sent to the child with the next frame; until it confirms, the view says a
        reference is pending, so the policy does not take it again."""
        self._cmds.append(("ref", fit, roll_rad, pitch_rad, alt_m, yaw_rad))
        self._view = pending_view(self._view, yaw_rad)

    def take_notice(self) -> str | None:
        """Once, when the child has loaded the segmenter: which providers it runs on."""
        if self.notice is None:
            return None
        self.notice = None
        return "ready"

    def submit(self, tick: int, frame: Frame, rng, alt_m, yaw_rad=None, att=None) -> None:
        self._check_start()
        if self._busy or self._dead or not self.ready:
            self.dropped += 1
            return
        img = np.ascontiguousarray(frame.image, np.uint8)
        if self._shm is None or self._shm.size < img.nbytes:
            self._release_shm()
            self._shm = shared_memory.SharedMemory(create=True, size=img.nbytes)
        np.ndarray(img.shape, np.uint8, buffer=self._shm.buf)[...] = img
        cmds, self._cmds = self._cmds, []
        try:
            self._cmd_w.send(
                (
                    "frame",
                    self._shm.name,
                    img.shape,
                    frame.t_ns,
                    frame.seq,
                    frame.exposure_s,
                    alt_m,
                    yaw_rad,
                    att,
                    cmds,
                )
            )
        except OSError as e:
            self._died(f"send failed ({e})")
            return
        self._busy = True

    def released(self, tick: int) -> list:
        self._check_start()
        if not self.ready:
            return []
        out = []
        try:
            while self._res_r.poll():
                msg = self._res_r.recv()
                self._busy = False
                mirror = msg[2]
                queued = [c for c in self._cmds if c[0] == "ref"]
                if queued:  # a reference the child gets with the next frame
                    mirror.ref, mirror.ref_yaw = ("pending",), queued[-1][5]
                self._view = mirror
                if msg[0] == "result":
                    out.append(msg[1])
                else:
                    self.errors += 1
                    self.last_error = msg[1]
        except (EOFError, OSError) as e:
            self._died(f"result pipe closed ({e})")
        if self._busy and not self.proc.is_alive():
            self._died(f"exited with code {self.proc.exitcode}")
        return out

    def _died(self, why: str) -> None:
        if not self._dead:
            self._dead = True
            self._busy = False
            self.errors += 1
            self.last_error = f"vision process {why}: vision off"

    def _release_shm(self) -> None:
        if self._shm is not None:
            self._shm.close()
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass
            self._shm = None

    def close(self) -> None:
        stop_child(self.proc, self._cmd_w, ("stop",), 2.0)
        self._release_shm()


def stop_child(proc, conn, message, join_s: float) -> None:
    """Ask a child process to stop (`message` on `conn`), wait `join_s`, then kill it: a
    child that hangs must not keep the parent from exiting."""
    try:
        conn.send(message)
    except (OSError, EOFError, ValueError):
        pass  # the child is gone already, or the pipe closed
    proc.join(timeout=join_s)
    if proc.is_alive():
        proc.kill()
        proc.join(timeout=2.0)
