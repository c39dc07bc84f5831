import pytest

from firmware_app.clock import SimClock
from firmware_app.scheduler import Scheduler, SchedulerError, Task

TABLE = [
    Task("imu", 100, 500),
    Task("baro", 25, 300),
    Task("camera", 20, 1000),
    Task("control", 200, 800),
    Task("telemetry", 50, 300),
]


def test_ten_thousand_ticks_exact_order_and_counts():
    clock = SimClock()
    calls: list[tuple[int, str]] = []
    sched = Scheduler(TABLE, timer=clock.now_ns)
    tick = {"n": 0}
    handlers = {t.name: (lambda name=t.name: calls.append((tick["n"], name))) for t in TABLE}
    for k in range(10_000):
        tick["n"] = k
        clock.set_ns(k * 5_000_000)
        ran = sched.run_tick(k, handlers)
        expected = [t.name for t in TABLE if k % (200 // t.rate_hz) == 0]
        assert list(ran) == expected
    counts = sched.calls()
    assert counts == {
        "imu": 5000,
        "baro": 1250,
        "camera": 1000,
        "control": 10000,
        "telemetry": 2500,
    }
    # Order within every tick is the table order.
    order = {t.name: i for i, t in enumerate(TABLE)}
    by_tick: dict[int, list[str]] = {}
    for k, name in calls:
        by_tick.setdefault(k, []).append(name)
    assert all(
        [order[n] for n in names] == sorted(order[n] for n in names) for names in by_tick.values()
    )
    assert by_tick[0] == ["imu", "baro", "camera", "control", "telemetry"]
    assert by_tick[1] == ["control"]
    stats = sched.stats()
    assert stats.ticks == 10_000 and stats.overruns == 0


def test_a_phased_task_runs_on_the_ticks_the_other_leaves_free():
    """imu at phase 0 and fusion at phase 1, both 100 Hz: never in the same tick, each on
    every other tick; a phase outside the task's divisor is refused."""
    sched = Scheduler([Task("imu", 100, 500), Task("fusion", 100, 500, phase=1)])
    seen = {k: sched.run_tick(k, {"imu": lambda: None, "fusion": lambda: None}) for k in range(8)}
    assert [seen[k] for k in range(4)] == [("imu",), ("fusion",), ("imu",), ("fusion",)]
    assert sched.calls() == {"imu": 4, "fusion": 4}
    with pytest.raises(SchedulerError, match=r"phase 2 must be in \[0, 2\)"):
        Scheduler([Task("fusion", 100, 500, phase=2)])


def test_bad_rate_table_refused_with_clear_message():
    with pytest.raises(SchedulerError, match=r"rate 30 Hz does not divide the base rate 200 Hz"):
        Scheduler([Task("vision", 30, 1000)])
    with pytest.raises(SchedulerError, match="appears twice"):
        Scheduler([Task("a", 100, 1), Task("a", 50, 1)])
    with pytest.raises(SchedulerError, match="positive"):
        Scheduler([Task("a", 0, 1)])


def test_overruns_and_run_time_are_measured():
    clock = SimClock()

    def slow():
        clock.set_ns(clock.now_ns() + 2_000_000)  # 2 ms "work" in a 500 µs budget

    sched = Scheduler([Task("slow", 200, 500), Task("fast", 200, 500)], timer=clock.now_ns)
    for k in range(10):
        sched.run_tick(k, {"slow": slow, "fast": lambda: None})
    st = {t.name: t for t in sched.stats().tasks}
    assert st["slow"].overruns == 10 and st["slow"].run_us_median == pytest.approx(2000.0)
    assert st["fast"].overruns == 0
    sched.record_jitter(150_000)
    assert sched.stats().tasks[0].jitter_us_max == pytest.approx(150.0)


def test_sim_clock_is_monotonic_and_sleep_jumps():
    c = SimClock(10)
    c.sleep_until_ns(50)
    assert c.now_ns() == 50
    with pytest.raises(ValueError):
        c.set_ns(40)


def test_whole_run_jitter_percentiles_count_every_tick():
    s = Scheduler([Task("control", 200, 800)])
    for i in range(20_000):  # more than the ring keeps: the histogram sees all of them
        s.record_jitter(5_000_000 if i < 300 else 20_000)  # 1.5 % late by 5 ms
    assert s.jitter_percentile_us(50) == 30.0  # 20 µs falls in the [20, 30) bin
    assert s.jitter_percentile_us(99) == 5010.0
    assert Scheduler([Task("control", 200, 800)]).jitter_percentile_us(99) == 0.0


def test_overruns_are_classed_on_cpu_or_waiting_with_a_thread_cpu_clock():
    wall, cpu = SimClock(), SimClock()

    def worked():  # 2 ms of wall time, all of it on the CPU
        wall.set_ns(wall.now_ns() + 2_000_000)
        cpu.set_ns(cpu.now_ns() + 2_000_000)

    def waited():  # 2 ms of wall time, 0.1 ms on the CPU (GIL, a lock, preempted)
        wall.set_ns(wall.now_ns() + 2_000_000)
        cpu.set_ns(cpu.now_ns() + 100_000)

    sched = Scheduler([Task("w", 200, 500), Task("z", 200, 500)], timer=wall.now_ns)
    sched.cpu_timer = cpu.now_ns
    for k in range(4):
        sched.run_tick(k, {"w": worked, "z": waited})
    st = {t.name: t for t in sched.stats().tasks}
    assert st["w"].overruns == 4 and st["w"].overruns_on_cpu == 4
    assert st["z"].overruns == 4 and st["z"].overruns_on_cpu == 0
