"""Loop runners for the hardware board (wall clock) and for replaying a log (lockstep).
The simulator's lockstep runner lives in sim/hil.py (it needs mujoco)."""

from __future__ import annotations

import gc
import signal
import sys
from pathlib import Path
from typing import Any

from firmware_app.app import GimbalApp
from firmware_app.board import BoardConfig, make_board
from firmware_app.clock import perf_ns
from firmware_app.flightlog import FlightLogWriter
from firmware_app.params import ParamTable
from firmware_app.scheduler import BASE_RATE_HZ

TICK_NS = 1_000_000_000 // BASE_RATE_HZ
SWITCH_INTERVAL_S = 5e-4


def apply_realtime(cpu: int | None, priority: int | None) -> list[str]:
    """Optional CPU affinity and SCHED_FIFO for the loop's process; what could not be set
    is said, not raised (SCHED_FIFO needs CAP_SYS_NICE or an rtprio limit)."""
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
) -> dict:
    """Real-time loop on MonotonicClock (`kind` hw, or hwsim: the same loop on emulated
    devices in wall-clock time). SIGTERM/SIGINT end it cleanly: the log is finalised and
    the servos' torque turned off. `mavlink` is an open telemetry transport.
    `on_stats(tick, app)` is called once a second (the soak samples memory with it)."""
    board = make_board(kind, cfg)
    meta = {"board": kind}
    if cfg.scenario_path:
        meta["scenario"] = cfg.scenario_path
    log = FlightLogWriter(log_path, metadata=meta) if log_path else None
    app = GimbalApp(board, params, log, timer=perf_ns)
    app.config_path = config_path
    for note in apply_realtime(cpu, rt_priority):
        app.note(note)
    if mavlink is not None:
        app.attach_mavlink(mavlink, signing_key)
    stop = {"flag": False}

    def _stop(signum: int, frame: Any) -> None:
        stop["flag"] = True

    old = {s: signal.signal(s, _stop) for s in (signal.SIGTERM, signal.SIGINT)}
    # The vision thread holds the GIL between its numpy calls: with CPython's default 5 ms
    # switch interval the loop thread would wake up to 5 ms late. 0.5 ms bounds that wait.
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    gc.collect()
    gc.freeze()  # start-up garbage is never collected again: fewer GC pauses in the loop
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
        while not stop["flag"] and (n is None or tick < n):
            due = t0 + tick * TICK_NS
            clock.sleep_until_ns(due)
            late = clock.now_ns() - due
            if late > 50 * TICK_NS:  # a stall (suspend, debugger): re-anchor, do not burst
                t0 += (late // TICK_NS) * TICK_NS
                due = t0 + tick * TICK_NS
                late = clock.now_ns() - due
            app.scheduler.record_jitter(late)
            app.step(tick)
            if on_stats is not None and tick % BASE_RATE_HZ == 0:
                on_stats(tick, app)
            tick += 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        sys.setswitchinterval(old_switch)
        app.shutdown_servos()
        app.close()
        board.close()
    st = app.scheduler.stats()
    return {
        "ticks": st.ticks,
        "overruns": st.overruns,
        "stats": st,
        "stopped_by_signal": stop["flag"],
        "jitter_p50_us": app.scheduler.jitter_percentile_us(50),
        "jitter_p99_us": app.scheduler.jitter_percentile_us(99),
        "messages": list(app.status.messages or []),
    }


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
