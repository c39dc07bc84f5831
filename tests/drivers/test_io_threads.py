"""Bus I/O off the tick (firmware_app/drivers/io_threads.py), the threaded vision
scheduler's hand-over and the particle filter's cached estimate. No timing is asserted:
waits are bounded polls."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from firmware_app.drivers.io_threads import ImuReader, ServoWorker
from firmware_app.estimation.particle_filter import ParticleFilter
from firmware_app.records import ImuSample, ServoCommand, ServoState


def _until(cond, timeout_s=10.0):
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError("condition not reached")
        time.sleep(0.002)


class FakeImu:
    def __init__(self, fail_every=0, raise_at=()):
        self.n = 0
        self.fail_every = fail_every
        self.raise_at = set(raise_at)
        self.stats = "driver stats"

    def read(self):
        self.n += 1
        if self.n in self.raise_at:
            raise RuntimeError("driver bug")
        if self.fail_every and self.n % self.fail_every == 0:
            return None  # a failed read (the driver counts it)
        return ImuSample(self.n, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81))


def test_imu_reader_queues_every_sample_in_order_and_forwards_the_driver():
    imu = FakeImu(fail_every=5, raise_at=(7,))
    r = ImuReader(imu, rate_hz=1000.0, phase_ns=0)
    got = []
    try:
        _until(lambda: got.extend(r.drain()) or len(got) >= 40)
    finally:
        r.close()
    got.extend(r.drain())
    ids = [s.t_ns for s in got]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    assert 5 not in ids and 7 not in ids  # the failed read and the exception
    assert r.errors == 1 and "driver bug" in r.last_error
    assert r.stats == "driver stats"  # the health logic sees the driver's counters


def test_imu_reader_bounded_queue_counts_what_it_drops():
    r = ImuReader(FakeImu(), rate_hz=2000.0, phase_ns=0, maxlen=4)
    try:
        _until(lambda: r.dropped > 0)
    finally:
        r.close()
    assert len(r.drain()) <= 4


class FakeBus:
    def __init__(self):
        self.log = []
        self.torque_on = True
        self.hw_error_axes = [0, 0]
        self.fault_message = None
        self.raise_next = False
        self.closed = False
        self.gate = threading.Event()
        self.gate.set()
        self.entered = []

    def write(self, cmd):
        self.entered.append(cmd.t_ns)
        self.gate.wait(10.0)
        if self.raise_next:
            self.raise_next = False
            raise OSError("port gone")
        self.log.append(("write", cmd.t_ns, cmd.torque_on))

    def read_state(self):
        self.log.append(("read",))
        return ServoState(0, 0.1 * len(self.log), 0.0)

    def set_torque(self, on):
        self.log.append(("torque", on))
        self.torque_on = on
        return True

    def reboot(self, axis):
        self.log.append(("reboot", axis))
        return True

    def restore(self, axis):
        self.log.append(("restore", axis))
        return True

    def close(self):
        self.closed = True


def test_servo_worker_writes_then_reads_and_hands_each_state_over_once():
    bus = FakeBus()
    w = ServoWorker(bus)
    try:
        assert w.read_state() is None  # nothing yet
        w.write(ServoCommand(1, 0.0, 0.0))
        _until(lambda: w.transactions == 1)
        st = w.read_state()
        assert st is not None and w.read_state() is None  # once
        assert bus.log[:2] == [("write", 1, True), ("read",)]
        assert w.hw_error_axes == [0, 0] and w.fault_message is None  # forwarded
        assert w.reboot(1) and w.restore(1)
        assert ("reboot", 1) in bus.log and ("restore", 1) in bus.log
    finally:
        w.close()
    assert bus.closed


def test_servo_worker_keeps_only_the_newest_command_and_torque_off_drops_it():
    bus = FakeBus()
    bus.gate.clear()  # the bus is busy with the first command
    w = ServoWorker(bus)
    try:
        w.write(ServoCommand(1, 0.0, 0.0))
        _until(lambda: bus.entered == [1])  # the worker took it and waits on the bus
        w.write(ServoCommand(2, 0.0, 0.0))
        w.write(ServoCommand(3, 0.0, 0.0))  # replaces 2
        bus.gate.set()
        _until(lambda: w.transactions == 2)
        assert [e[1] for e in bus.log if e[0] == "write"] == [1, 3]
        bus.gate.clear()
        w.write(ServoCommand(4, 0.0, 0.0))
        _until(lambda: bus.entered[-1] == 4)
        w.write(ServoCommand(5, 0.0, 0.0))  # queued behind the busy bus ...
        threading.Timer(0.05, bus.gate.set).start()
        assert w.set_torque(False)  # ... sent before it or dropped, never after it
        off_at = bus.log.index(("torque", False))
        w.write(ServoCommand(6, 0.0, 0.0))  # while the torque is held off: dropped
        assert w.set_torque(True)  # an explicit torque on releases the hold
        w.write(ServoCommand(7, 0.0, 0.0))
        _until(lambda: ("write", 7, True) in bus.log)
        writes = [e[1] for e in bus.log if e[0] == "write"]
        assert 6 not in writes and writes[-1] == 7
        assert all(e[0] != "write" or e[1] == 7 for e in bus.log[off_at:])
    finally:
        w.close()


def test_servo_worker_counts_an_exception_and_goes_on():
    bus = FakeBus()
    bus.raise_next = True
    w = ServoWorker(bus)
    try:
        w.write(ServoCommand(1, 0.0, 0.0))
        _until(lambda: w.errors == 1)
        assert "port gone" in w.last_error
        w.write(ServoCommand(2, 0.0, 0.0))
        _until(lambda: w.transactions == 1)
    finally:
        w.close()


def test_particle_filter_cached_estimate_equals_a_fresh_one():
    rng = np.random.default_rng(0)
    pf = ParticleFilter()
    pf.reset(0.1, -0.05, rng)
    for step in range(20):
        pf.predict(0.001, -0.002, 0.01, rng)
        if step % 5 == 0:
            pf.update([(0.11, -0.06, 1e-4)], rng)
        a = pf.estimate()
        b = pf.estimate()  # cached
        pf._est = None
        c = pf.estimate()  # recomputed
        assert a[0] == b[0] == c[0] and a[1] == b[1] == c[1]
        np.testing.assert_array_equal(a[2], c[2])
        a[2][0, 0] = 99.0  # a caller's copy: the cache is not changed through it
        assert pf.estimate()[2][0, 0] != 99.0


@pytest.mark.parametrize("ready", [True, False])
def test_threaded_vision_does_not_lose_a_finished_result(ready):
    from firmware_app.vision import VisionScheduler

    done = threading.Event()

    class Pipe:
        def process(self, frame, rng, alt, yaw, att=None):
            done.wait(10.0)
            return frame

    v = VisionScheduler(Pipe(), threaded=True, latency_ticks=0)
    try:
        v.submit(0, "f1", None, None)
        if ready:
            done.set()
            _until(lambda: v._future.done())
        v.submit(1, "f2", None, None)  # busy, or finished but not taken: skipped
        assert v.dropped == 1
        done.set()
        _until(lambda: v._future.done())
        assert v.released(2) == ["f1"]
        assert v.released(3) == []
    finally:
        v.close()


def test_realtime_raises_the_bus_threads_below_the_loop_or_says_why():
    """SYS_RT_IO: run in a subprocess, so the test session's own thread keeps its policy."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(
        """
        import os, threading, json
        from firmware_app.runner import apply_realtime
        stop = threading.Event()
        t = threading.Thread(target=stop.wait, name="servo-io", daemon=True)
        other = threading.Thread(target=stop.wait, name="vision_0", daemon=True)
        t.start(); other.start()
        notes = apply_realtime(None, 10, io_threads=True)
        pol = lambda tid: (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority)
        print(json.dumps({"notes": notes, "loop": pol(0), "io": pol(t.native_id),
                          "other": pol(other.native_id), "fifo": os.SCHED_FIFO}))
        stop.set()
        """
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    import json

    r = json.loads(p.stdout.strip().splitlines()[-1])
    if any("refused" in n for n in r["notes"]):  # no CAP_SYS_NICE / rtprio here: said so
        assert r["io"][0] != r["fifo"]
        return
    assert r["loop"] == [r["fifo"], 10]
    assert r["io"] == [r["fifo"], 9]  # one below the loop
    assert r["other"][0] != r["fifo"]  # the vision worker is not raised
