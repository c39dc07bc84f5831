"""Bus I/O off the control tick, for the wall-clock boards (hw, hwsim).

A BNO055 read over UART takes ~3.3 ms at 115200 baud (32 data bytes + framing), ~0.9 ms
on 400 kHz I2C, and a Dynamixel Sync Read waits for two status packets: done inside the
200 Hz tick, each transaction's latency, and its tail when the bus or the other end is
slow, becomes tick jitter and task overruns. PX4 runs each driver on its own work queue
and ArduPilot its drivers in bus threads for the same reason. Here:

- `ImuReader` polls the IMU driver in its own thread at the IMU rate, half a tick out of
  phase with the loop, and queues the samples; the IMU task drains the queue (`drain()`),
  so none is lost when the two clocks slip against each other. The estimator stays in
  the tick: run in this thread it contended for the GIL with the loop (more control
  overruns on the soak, not fewer).
- `ServoWorker` does the servo bus transactions in its own thread: the control task posts
  the command (`write`, never blocks) and takes the newest state (`read_state`, `None`
  when nothing new came: the app keeps the last one). Each posted command is written,
  then the state is read back, so the state the control task sees is one transaction
  (one control period, 5 ms) old; on the lockstep boards (sim, replay) the drivers are
  called directly and a run stays deterministic.

The loop's side of each hand-over takes no lock a worker can hold (a `SimpleQueue`
put never blocks; states come back as one reference assignment): with a SCHED_FIFO loop,
a shared lock held by a preempted ordinary-priority worker is a priority inversion.

Blocking I/O and an exception in the worker are counted (`errors`, `last_error`), never
raised into the loop; the wrapped driver's own failure counters (`stats`, `healthy`,
`hw_error_axes`, `fault_message`, ...) are forwarded unchanged, so the health logic is
the same on every board. The threads release the GIL while they wait on the bus.
"""

from __future__ import annotations

import queue
import threading
from typing import Any

from firmware_app.clock import MonotonicClock
from firmware_app.records import ImuSample, ServoCommand, ServoState


class ImuReader:
    """The IMU driver's `read()` in a thread at `rate_hz`; `drain()` returns the samples
    since the last call, oldest first (at most `maxlen`: older ones are dropped and
    counted, which only happens when the loop stalls)."""

    def __init__(
        self, imu: Any, rate_hz: float = 100.0, phase_ns: int = 2_500_000, maxlen: int = 16
    ) -> None:
        self.imu = imu
        self.period_ns = int(1e9 / rate_hz)
        self.phase_ns = int(phase_ns)
        self.errors = 0
        self.dropped = 0
        self.last_error: str | None = None
        self._q: queue.SimpleQueue[ImuSample] = queue.SimpleQueue()
        self._maxlen = maxlen
        self._stop = threading.Event()
        self._clock = MonotonicClock(spin_ns=0)  # a busy-wait here would hold the GIL
        self._thread = threading.Thread(target=self._run, name="imu-io", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        clock, period = self._clock, self.period_ns
        t0 = clock.now_ns() + self.phase_ns
        k = 0
        while not self._stop.is_set():
            due = t0 + k * period
            now = clock.now_ns()
            if now - due > 10 * period:  # a stall: re-anchor rather than burst
                k = (now - t0) // period + 1
                due = t0 + k * period
            clock.sleep_until_ns(due)
            k += 1
            try:
                s = self.imu.read()
            except Exception as e:  # a driver bug must not kill the thread silently
                self.errors += 1
                self.last_error = f"{type(e).__name__}: {e}"
                continue
            if s is None:
                continue
            while self._q.qsize() >= self._maxlen:  # the loop stalled: keep the newest
                try:
                    self._q.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    break
            self._q.put(s)

    def drain(self) -> list[ImuSample]:
        out = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out

    def __getattr__(self, name: str) -> Any:  # stats, healthy, calib_status, ...
        return getattr(self.__dict__["imu"], name)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)


class ServoWorker:
    """Servo bus transactions in a thread: write the posted command, read the state back.

    The loop's side takes no lock the worker can hold: a command goes through a
    `queue.SimpleQueue` (its `put` never blocks) and the state comes back as one
    reference assignment. A lock shared with a thread of ordinary priority is a priority
    inversion for a SCHED_FIFO loop: the worker preempted inside it stalled the loop's
    `read_state` for 2.3 ms on the soak."""

    def __init__(self, bus: Any, idle_s: float = 0.1) -> None:
        self.bus = bus
        self.errors = 0
        self.last_error: str | None = None
        self.transactions = 0
        self._idle_s = idle_s
        # (epoch, command); a torque-off starts a new epoch and older commands are stale
        self._q: queue.SimpleQueue[tuple[int, ServoCommand] | None] = queue.SimpleQueue()
        self._epoch = 0
        self._bus_lock = threading.Lock()  # one transaction at a time on the wire
        self._box: tuple[int, ServoState | None] = (0, None)  # (serial, newest state)
        self._seen = 0
        self._held = False  # set_torque(False) from outside: commands ignored until on
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="servo-io", daemon=True)
        self._thread.start()

    def _newest(self, cmd: tuple | None) -> tuple | None:
        while True:  # a command not yet sent is replaced by the newer one
            try:
                nxt = self._q.get_nowait()
            except queue.Empty:
                return cmd
            if nxt is not None:
                cmd = nxt

    def _run(self) -> None:
        while not self._stop:
            try:
                cmd = self._q.get(timeout=self._idle_s)
            except queue.Empty:
                continue
            item = self._newest(cmd)
            if item is None or self._stop:
                continue
            try:
                with self._bus_lock:
                    epoch, cmd = item
                    if self._held or epoch != self._epoch:
                        continue
                    self.bus.write(cmd)
                    st = self.bus.read_state()
            except Exception as e:  # counted and said by the app, never raised in the loop
                self.errors += 1
                self.last_error = f"{type(e).__name__}: {e}"
                continue
            self.transactions += 1
            if st is not None:
                self._box = (self._box[0] + 1, st)

    def write(self, cmd: ServoCommand) -> None:
        """Post the command (never blocks); dropped while the torque is held off."""
        if not self._held:
            self._q.put((self._epoch, cmd))

    def read_state(self) -> ServoState | None:
        """The newest state read back since the last call, else None."""
        n, st = self._box
        if n == self._seen:
            return None
        self._seen = n
        return st

    def _direct(self, name: str, *args: Any) -> Any:
        with self._bus_lock:
            return getattr(self.bus, name)(*args)

    def set_torque(self, on: bool) -> bool:
        """Torque off (shutdown) drops the queued commands and holds the bus there until
        a torque on: a command posted before it would otherwise turn the torque back on.
        (A command the worker already holds may go out first; never after.)"""
        with self._bus_lock:
            self._held = not on
            if not on:
                self._epoch += 1
            self._newest(None)
            return self.bus.set_torque(on)

    def reboot(self, axis: int) -> bool:
        return self._direct("reboot", axis)

    def restore(self, axis: int) -> bool:
        return self._direct("restore", axis)

    def __getattr__(self, name: str) -> Any:  # stats, healthy, hw_error_axes, ...
        return getattr(self.__dict__["bus"], name)

    def stop(self) -> None:
        self._stop = True
        self._q.put(None)
        self._thread.join(timeout=1.0)

    def close(self) -> None:
        self.stop()
        with self._bus_lock:
            self.bus.close()
