"""systemd's notify protocol from the real wall-clock loop: READY after boot, watchdog pings
from the tick at the configured rate, none while the loop is frozen; status events to
stderr at their journal priority."""

from __future__ import annotations

import logging
import socket
import statistics
import threading
import time

import numpy as np

from firmware_app.board import Board, BoardConfig
from firmware_app.clock import MonotonicClock
from firmware_app.events import LOG, Severity, StatusEvent, log_event, stderr_logging
from firmware_app.param_table import build_param_table
from firmware_app.runner import run_hw
from firmware_app.sdnotify import SystemdNotifier


def _empty_board(cfg):
    """A wall-clock board with no devices: the loop, its scheduler and its health."""
    return Board("hw", MonotonicClock(), None, None, None, None, None, np.random.default_rng(0))


def test_ready_then_pings_at_the_rate_and_none_while_the_loop_is_frozen(tmp_path):
    path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)
    srv.settimeout(0.2)
    got: list[tuple[float, str]] = []
    done = threading.Event()

    def listen() -> None:
        while not done.is_set():
            try:
                data = srv.recv(4096)
            except TimeoutError:
                continue
            got.append((time.monotonic(), data.decode()))

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    notifier = SystemdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
    assert notifier.watchdog_ns == 100_000_000  # half of WatchdogSec, as systemd advises
    frozen: dict[str, float] = {}

    def on_stats(tick: int, app) -> None:
        if tick == 200:  # 1 s in: the loop hangs for 0.8 s
            frozen["t0"] = time.monotonic()
            time.sleep(0.8)
            frozen["t1"] = time.monotonic()

    res = run_hw(
        build_param_table(), BoardConfig(), None, 2.5, board_factory=_empty_board,
        on_stats=on_stats, notifier=notifier,
    )  # fmt: skip
    time.sleep(0.3)
    done.set()
    th.join(2)
    srv.close()
    msgs = [m for _, m in got]
    assert msgs[0].startswith("READY=1") and msgs[-1] == "STOPPING=1"
    pings = [t for t, m in got if m == "WATCHDOG=1"]
    assert res["watchdog"]["errors"] == 0 and res["watchdog"]["sent"] == len(got)
    before = [t for t in pings if t < frozen["t0"]]
    gaps = np.diff(before)
    assert len(before) >= 6 and 0.08 < statistics.median(gaps) < 0.13
    assert not [t for t in pings if frozen["t0"] + 0.05 < t < frozen["t1"] - 0.01]
    assert [t for t in pings if t > frozen["t1"] + 0.2]  # and back once it runs again


def test_without_notify_socket_nothing_is_sent():
    n = SystemdNotifier({})
    assert not n.enabled and not n.ready() and n.sent == 0
    n.tick(10**12)
    assert n.sent == 0 and n.errors == 0


def test_a_dead_manager_is_counted_not_raised(tmp_path):
    n = SystemdNotifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock"), "WATCHDOG_USEC": "1000"})
    assert n.enabled and not n.ready()
    n.tick(10**12)
    assert n.errors == 2 and n.sent == 0


def test_events_reach_stderr_at_their_journal_priority(capsys, caplog):
    h = stderr_logging(journal=True)
    try:
        log_event(StatusEvent(0, "servo", Severity.ERROR, "servo pitch: hardware error 0x20"))
        log_event(StatusEvent(0, "camera", Severity.NOTICE, "camera: frames changing again"))
    finally:
        LOG.removeHandler(h)
    err = capsys.readouterr().err.splitlines()
    assert err == ["<3>servo pitch: hardware error 0x20", "<5>camera: frames changing again"]
    levels = [r.levelno for r in caplog.records if r.name == "skyline_gimbal.events"]
    assert levels == [logging.ERROR, logging.INFO]


def test_asking_for_stderr_logging_twice_prints_each_event_once(capsys):
    stderr_logging(journal=False)
    h = stderr_logging(journal=False)
    try:
        log_event(StatusEvent(0, "camera", Severity.WARNING, "camera: frozen"))
    finally:
        LOG.removeHandler(h)
    assert capsys.readouterr().err.splitlines() == ["WARNING camera: frozen"]
