"""Loop runners for the hardware board (wall clock) and for replaying a log (lockstep).
The simulator's lockstep runner lives in skyline_sim/hil.py (it needs mujoco)."""

from __future__ import annotations

import gc
import signal
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from firmware_app.app import GimbalApp
from firmware_app.board import BoardConfig, make_board
from firmware_app.calibration import start_procedure
from firmware_app.clock import perf_ns, thread_cpu_ns
from firmware_app.flightlog import FlightLogWriter, open_log
from firmware_app.params import ParamTable
from firmware_app.scheduler import BASE_RATE_HZ, TICK_NS
from firmware_app.sdnotify import SystemdNotifier

SWITCH_INTERVAL_S = 5e-4  # 2e-4 and 1e-4 measured no better on the soak (more switching)
# Garbage collection on the loop's terms (see run_hw): the young generations once a
# second, everything once a minute, each right after a tick's tasks (in its slack).
GC_YOUNG_TICKS = BASE_RATE_HZ
GC_FULL_TICKS = 60 * BASE_RATE_HZ


def apply_realtime(cpu: int | None, priority: int | None, io_threads: bool = False) -> list[str]:
    """Optional CPU affinity and SCHED_FIFO for the loop's thread; what could not be set
    is said, not raised (SCHED_FIFO needs CAP_SYS_NICE or an rtprio limit). With
    `io_threads` (SYS_RT_IO) the bus and camera threads get SCHED_FIFO one level below:
    they share the loop's GIL, and one preempted by an ordinary process while it holds
    the GIL holds the loop off (priority inversion)."""
    import os

    notes = []
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            notes.append(f"pinned to CPU {cpu}")
        except (OSError, ValueError) as e:
            notes.append(f"CPU affinity {cpu} refused: {e}")
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            notes.append(f"SCHED_FIFO priority {priority}")
        except (OSError, PermissionError) as e:
            notes.append(f"SCHED_FIFO {priority} refused ({e}); running SCHED_OTHER")
            return notes
        if io_threads:
            import threading

            low = os.sched_param(max(1, priority - 1))
            for t in threading.enumerate():
                if t.name in IO_THREAD_NAMES and t.native_id is not None:
                    try:
                        os.sched_setscheduler(t.native_id, os.SCHED_FIFO, low)
                    except OSError as e:
                        notes.append(f"SCHED_FIFO for thread {t.name} refused ({e})")
    return notes


IO_THREAD_NAMES = ("imu-io", "servo-io", "camera")


@contextmanager
def stop_on_signals():
    """SIGTERM and Ctrl-C (SIGINT) set `flag` in the yielded dict instead of ending the
    process, so a run ends cleanly: the log finalised, the servos' torque off."""
    stop = {"flag": False}

    def _stop(signum: int, frame: Any) -> None:
        stop["flag"] = True

    old = {s: signal.signal(s, _stop) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def run_hw(
    params: ParamTable,
    cfg: BoardConfig,
    log_path: str | None,
    duration_s: float | None,
    mavlink=None,
    signing_key: bytes | None = None,
    config_path: str | None = None,
    kind: str = "hw",
    cpu: int | None = None,
    rt_priority: int | None = None,
    on_stats=None,
    board_factory=None,
    notifier: SystemdNotifier | None = None,
    procedure: str | None = None,
    live=None,
) -> dict:
    """Real-time loop on MonotonicClock (`kind` hw, or hwsim: the same loop on emulated
    devices in wall-clock time). SIGTERM/SIGINT end it cleanly: the log is finalised and
    the servos' torque turned off. `mavlink` is an open telemetry transport.
    `on_stats(tick, app)` is called once a second (the soak samples memory with it).
    `board_factory(cfg)` builds the board (the simulator passes its hwsim board); by
    default `make_board(kind, cfg)`. Under systemd (`Type=notify`) the loop says READY
    once the board and the app are up and pings the watchdog from the tick (sdnotify.py);
    `notifier` replaces the one read from the environment. `procedure`: a calibration to
    run from the start ("level", calibration.py); the run ends with it. `live`: a
    telemetry.foxglove_live.LiveView that gets every logged message (`--foxglove`)."""
    notifier = notifier if notifier is not None else SystemdNotifier()
    board = board_factory(cfg) if board_factory is not None else make_board(kind, cfg)
    meta = {"board": kind}
    if getattr(cfg, "scenario_path", None):
        meta["scenario"] = cfg.scenario_path
    log = open_log(log_path, meta, live)
    app = GimbalApp(board, params, log, timer=perf_ns)
    app.scheduler.cpu_timer = thread_cpu_ns
    app.config_path = config_path
    if procedure is not None:
        start_procedure(app, procedure)
    for note in apply_realtime(cpu, rt_priority, bool(params.get("SYS_RT_IO"))):
        app.note(note)
    if mavlink is not None:
        app.attach_mavlink(mavlink, signing_key)
    if notifier.enabled:
        notifier.ready(f"{kind} board up, loop starting")
        if not notifier.watchdog_ns:
            app.note("systemd: notify socket without WATCHDOG_USEC: no watchdog pings")
    signals = stop_on_signals()
    stop = signals.__enter__()
    # The vision thread holds the GIL between its numpy calls: with CPython's default 5 ms
    # switch interval the loop thread would wake up to 5 ms late. 0.5 ms bounds that wait.
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    gc.collect()
    gc.freeze()  # start-up objects are never scanned again
    # CPython's automatic collector runs in whichever thread allocates past the
    # threshold, holding the GIL, at any moment of the tick. Off; the loop collects
    # itself below, between ticks (bench/soak.py: median 40 µs a pass, and 0 objects
    # ever freed: the firmware makes no reference cycles).
    gc_was_enabled = gc.isenabled()
    gc.disable()
    gc_ns: list[int] = []
    gc_found = 0
    clock = board.clock
    if hasattr(clock, "spin_ns"):
        # The busy-wait buys precision with CPU (1 ms of every 5 ms tick at the default).
        # On the 2-core soak 0, 0.2 and 1 ms gave p99 6.7, 5.3 and 4.1 ms: within the
        # run-to-run noise there, so the default stays; p50 is 100 µs without a spin.
        clock.spin_ns = params.get("SYS_SPIN_US") * 1000
    t0 = clock.now_ns()
    n = None if duration_s is None else int(duration_s * BASE_RATE_HZ)
    tick = 0
    try:
        while not stop["flag"] and not app.stop_requested and (n is None or tick < n):
            due = t0 + tick * TICK_NS
            clock.sleep_until_ns(due)
            late = clock.now_ns() - due
            if late > 50 * TICK_NS:  # a stall (suspend, debugger): re-anchor, do not burst
                t0 += (late // TICK_NS) * TICK_NS
                due = t0 + tick * TICK_NS
                late = clock.now_ns() - due
            app.scheduler.record_jitter(late)
            app.step(tick)
            notifier.tick(clock.now_ns())
            if tick % GC_YOUNG_TICKS == GC_YOUNG_TICKS // 2:
                g0 = perf_ns()
                gc_found += gc.collect(2 if tick % GC_FULL_TICKS == GC_YOUNG_TICKS // 2 else 1)
                gc_ns.append(perf_ns() - g0)
            if on_stats is not None and tick % BASE_RATE_HZ == 0:
                on_stats(tick, app)
            tick += 1
    finally:
        notifier.stopping()
        signals.__exit__(None, None, None)
        sys.setswitchinterval(old_switch)
        if gc_was_enabled:
            gc.enable()
        app.shutdown_servos()
        app.close()
        board.close()
        notifier.close()
    st = app.scheduler.stats()
    return {
        "watchdog": {"sent": notifier.sent, "errors": notifier.errors},
        "gc_us": _percentiles_us(gc_ns),
        "gc_collected": gc_found,
        "ticks": st.ticks,
        "overruns": st.overruns,
        "stats": st,
        "stopped_by_signal": stop["flag"],
        "jitter_p50_us": app.scheduler.jitter_percentile_us(50),
        "jitter_p99_us": app.scheduler.jitter_percentile_us(99),
        "messages": list(app.status.messages or []),
        "procedures": list(app.procedures.results),
    }


def _percentiles_us(ns: list[int]) -> dict[str, float] | None:
    if not ns:
        return None
    v = sorted(ns)
    at = lambda q: v[min(len(v) - 1, int(q * len(v)))] / 1000.0  # noqa: E731
    return {"n": len(v), "p50": at(0.5), "p99": at(0.99), "max": v[-1] / 1000.0}


def run_replay(params: ParamTable, in_log: str | Path, out_log: str | Path) -> dict:
    """Re-run the estimators and controller over a log's sensor records."""
    board = make_board("replay", BoardConfig(log_path=Path(in_log)))
    src = board.replay
    meta = dict(src.metadata.get("run", {}))
    meta["replay_of"] = str(in_log)
    log = FlightLogWriter(out_log, metadata=meta)
    app = GimbalApp(board, params, log, mode=meta.get("mode"))
    truth = iter(src.truth)
    nxt = next(truth, None)
    try:
        for tick in src.ticks:
            t = tick * TICK_NS
            board.clock.set_ns(max(t, board.clock.now_ns()))
            while nxt is not None and nxt.log_time_ns <= t:
                log.write_json("/sim/truth", "TruthSample", nxt.data, nxt.log_time_ns)
                nxt = next(truth, None)
            app.step(tick)
    finally:
        app.close()
    return {"ticks": len(src.ticks), "input_problem": src.problem, "log": str(out_log)}
