"""Loop runners for the hardware board (wall clock) and for replaying a log (lockstep).
The simulator's lockstep runner lives in sim/hil.py (it needs mujoco)."""

from __future__ import annotations

import gc
import signal
from pathlib import Path
from typing import Any

from firmware_app.app import GimbalApp
from firmware_app.board import BoardConfig, make_board
from firmware_app.clock import perf_ns
from firmware_app.flightlog import FlightLogWriter
from firmware_app.params import ParamTable
from firmware_app.scheduler import BASE_RATE_HZ

TICK_NS = 1_000_000_000 // BASE_RATE_HZ


def run_hw(
    params: ParamTable,
    cfg: BoardConfig,
    log_path: str | None,
    duration_s: float | None,
    mavlink=None,
    signing_key: bytes | None = None,
    config_path: str | None = None,
) -> dict:
    """Real-time loop on MonotonicClock. SIGTERM/SIGINT end it cleanly: the log is finalised
    and the servos' torque turned off. `mavlink` is an open telemetry transport."""
    board = make_board("hw", cfg)
    log = FlightLogWriter(log_path, metadata={"board": "hw"}) if log_path else None
    app = GimbalApp(board, params, log, timer=perf_ns)
    app.config_path = config_path
    if mavlink is not None:
        app.attach_mavlink(mavlink, signing_key)
    stop = {"flag": False}

    def _stop(signum: int, frame: Any) -> None:
        stop["flag"] = True

    old = {s: signal.signal(s, _stop) for s in (signal.SIGTERM, signal.SIGINT)}
    gc.freeze()  # start-up garbage is never collected again: fewer GC pauses in the loop
    clock = board.clock
    t0 = clock.now_ns()
    n = None if duration_s is None else int(duration_s * BASE_RATE_HZ)
    tick = 0
    try:
        while not stop["flag"] and (n is None or tick < n):
            due = t0 + tick * TICK_NS
            clock.sleep_until_ns(due)
            app.scheduler.record_jitter(clock.now_ns() - due)
            app.step(tick)
            tick += 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if board.servos is not None:
            board.servos.set_torque(False)
        app.close()
        board.close()
    st = app.scheduler.stats()
    return {"ticks": st.ticks, "overruns": st.overruns}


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
