import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from firmware_app.flightlog import FlightLogWriter, read_log
from firmware_app.records import (
    AttitudeEstimate,
    Frame,
    ImuSample,
    LoopRecord,
    ParamEvent,
    ServoCommand,
    from_dict,
)


def _write(path, n=2000):
    recs = []
    with FlightLogWriter(path, metadata={"seed": 3}) as w:
        for i in range(n):
            t = i * 5_000_000
            imu = ImuSample(t, (0.01 * i, -0.5, 1e-3), (0.0, 0.1, 9.81), (1.0, 0.0, 0.0, 0.0), 255)
            lr = LoopRecord(
                i,
                t,
                ("imu", "control"),
                AttitudeEstimate(t, "imu", 0.1, -0.2),
                ServoCommand(t, 0.01, -0.02),
                None,
                0.0,
                0.0,
                0,
                "stabilize",
            )
            w.write("/imu", imu)
            w.write("/loop", lr)
            recs.append((imu, lr))
        w.write_param_event(ParamEvent(7, "CTL_SLEW", 4.0, 2.0, "test"))
    return recs


def test_records_round_trip_equal(tmp_path):
    p = tmp_path / "a.mcap"
    recs = _write(p, 500)
    res = read_log(p)
    assert res.complete and res.dropped_bytes == 0
    imus = [from_dict("ImuSample", m.data) for m in res.topic("/imu")]
    loops = [from_dict("LoopRecord", m.data) for m in res.topic("/loop")]
    assert imus == [r[0] for r in recs]
    assert loops == [r[1] for r in recs]
    ev = from_dict("ParamEvent", res.topic("/params/events")[0].data)
    assert ev == ParamEvent(7, "CTL_SLEW", 4.0, 2.0, "test")
    assert res.metadata["run"]["seed"] == "3"
    schemas = {m.schema for m in res.messages}
    assert {"ImuSample", "LoopRecord", "ParamEvent"} <= schemas


def test_frames_are_foxglove_compressed_images(tmp_path):
    p = tmp_path / "f.mcap"
    img = np.zeros((24, 32, 3), np.uint8)
    img[:, :16] = (255, 0, 0)
    with FlightLogWriter(p) as w:
        w.write_frame("/camera/image", Frame(1_500_000_000, img, 1))
    m = read_log(p).topic("/camera/image")[0]
    assert m.schema == "foxglove.CompressedImage"
    assert m.data["format"] == "jpeg" and m.data["timestamp"] == {"sec": 1, "nsec": 500_000_000}
    import base64

    import cv2

    dec = cv2.imdecode(np.frombuffer(base64.b64decode(m.data["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert dec.shape == (24, 32, 3) and dec[5, 5, 2] > 200  # red survived (BGR)


def test_cut_at_random_bytes_reads_every_complete_chunk(tmp_path):
    p = tmp_path / "full.mcap"
    _write(p, 2000)  # 10 s of log time: ~100 chunks of 0.1 s
    full = p.read_bytes()
    times_full = [m.log_time_ns for m in read_log(p).topic("/imu")]
    rng = np.random.default_rng(0)
    for cut in rng.integers(200, len(full) - 100, 25):
        q = tmp_path / "cut.mcap"
        q.write_bytes(full[:cut])
        res = read_log(q)
        assert not res.complete and res.dropped_bytes > 0 and res.problem
        got = [m.log_time_ns for m in res.topic("/imu")]
        assert got == times_full[: len(got)]  # a prefix, in order, nothing invented
        # Whatever precedes the cut by more than one flush interval (+1 chunk) is kept.
        kept_to = got[-1] if got else -1
        frac = cut / len(full)
        assert kept_to >= times_full[-1] * frac - 0.25e9 or frac < 0.05
        assert "dropped" in res.summary()


def test_sigkill_loses_at_most_the_last_chunk(tmp_path):
    p = tmp_path / "killed.mcap"
    code = textwrap.dedent(f"""
        import sys, time
        from firmware_app.flightlog import FlightLogWriter
        from firmware_app.records import ImuSample
        w = FlightLogWriter({str(p)!r})
        t0 = time.monotonic()
        i = 0
        while True:
            w.write("/imu", ImuSample(i * 5_000_000, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81)))
            print(i, flush=True)
            i += 1
            while time.monotonic() - t0 < i * 0.005:
                pass
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    last = -1
    for line in proc.stdout:
        last = int(line)
        if last >= 300:  # 1.5 s of log
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    res = read_log(p)
    got = res.topic("/imu")
    assert got, res.summary()
    lost_s = (last * 5_000_000 - got[-1].log_time_ns) * 1e-9
    assert 0 <= lost_s <= 0.2, f"lost {lost_s:.3f} s of log"
    assert [m.log_time_ns for m in got] == [i * 5_000_000 for i in range(len(got))]


def test_disk_full_degrades_without_crashing(tmp_path):
    if not os.path.exists("/dev/full"):
        pytest.skip("/dev/full is not available on this system")
    w = FlightLogWriter("/dev/full")
    for i in range(5000):
        w.write("/imu", ImuSample(i * 5_000_000, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81)))
    assert not w.ok and "No space left" in (w.error or "")
    w.close()


def test_not_an_mcap_file(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world")
    from firmware_app.flightlog import FlightLogError

    with pytest.raises(FlightLogError, match="not an MCAP file"):
        read_log(p)


def test_disk_full_then_freed_resumes_in_a_continuation_file(tmp_path):
    """ENOSPC mid-run: logging stops (error set, no exception); once writes succeed again the
    writer opens run.1.mcap, a complete MCAP whose metadata names the file it continues.
    Only what was written while the disk was full is lost."""
    import errno

    w = FlightLogWriter(tmp_path / "run.mcap", metadata={"scenario": "x"}, retry_ns=1_000_000_000)
    for i in range(2000):
        if i == 400:
            w._file.fail_errno = errno.ENOSPC
        if i == 800:
            w._file.fail_errno = None
        w.write("/imu", ImuSample(i * 5_000_000, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81)))
        if i == 500:
            assert not w.ok and "No space left" in w.error
    w.close()
    assert w.parts == 1 and w.path.name == "run.1.mcap"
    first, second = read_log(tmp_path / "run.mcap"), read_log(tmp_path / "run.1.mcap")
    assert not first.complete and second.complete
    t1 = [m.log_time_ns for m in first.topic("/imu")]
    t2 = [m.log_time_ns for m in second.topic("/imu")]
    assert t1 and t1[-1] <= 400 * 5_000_000
    assert t1[-1] >= 400 * 5_000_000 - 200_000_000  # at most one flush interval lost before
    assert t2[0] <= 805 * 5_000_000 + 1_000_000_000 and t2[-1] == 1999 * 5_000_000
    assert second.metadata["run"]["continues"] == "run.mcap"
    assert second.metadata["run"]["scenario"] == "x"


def test_a_driven_writer_flushes_on_flush_due_and_otherwise_only_as_a_backstop(tmp_path):
    """The loop times the flushes (its log_flush task, on the ticks the imu task leaves
    free): from the first flush_due on, a write never finishes a chunk before three
    intervals have passed, and flush_due finishes one once an interval has."""
    p = tmp_path / "d.mcap"
    w = FlightLogWriter(p, flush_interval_ns=100_000_000)

    def write(t_ms):
        w.write("/imu", ImuSample(t_ms * 1_000_000, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81)))

    write(0)
    w.flush_due(0)  # the caller takes over; nothing is due yet
    size0 = p.stat().st_size
    for t in range(5, 300, 5):  # 295 ms of writes: past one interval, short of three
        write(t)
    assert p.stat().st_size == size0  # no write flushed
    w.flush_due(295_000_000)
    size1 = p.stat().st_size
    assert size1 > size0  # an interval had passed: flushed
    w.flush_due(300_000_000)
    assert p.stat().st_size == size1  # not due again yet
    for t in range(300, 700, 5):  # the caller stops: the writes flush at three intervals
        write(t)
    assert p.stat().st_size > size1
    w.close()
    res = read_log(p)
    assert res.complete and len(res.topic("/imu")) == 1 + 59 + 80


def test_a_record_queue_writes_what_it_was_given_in_order_only_when_drained(tmp_path):
    from firmware_app.flightlog import RecordQueue

    p = tmp_path / "q.mcap"
    with FlightLogWriter(p) as w:
        q = RecordQueue(w)
        recs = [ImuSample(i * 10_000_000, (0.01 * i, 0.0, 0.0), (0.0, 0.0, 9.81)) for i in range(5)]
        for r in recs[:3]:
            q.write("/imu", r)
        q.write("/estimate/imu", AttitudeEstimate(7, "imu", 0.1, 0.2), log_time_ns=25_000_000)
        assert w.messages == 0  # nothing reaches the file before the drain
        q.drain()
        assert w.messages == 4 and not q.pending
        for r in recs[3:]:
            q.write("/imu", r)
        q.drain()
    res = read_log(p)
    assert [from_dict("ImuSample", m.data) for m in res.topic("/imu")] == recs
    (est,) = res.topic("/estimate/imu")
    assert est.log_time_ns == 25_000_000 and from_dict("AttitudeEstimate", est.data).t_ns == 7
