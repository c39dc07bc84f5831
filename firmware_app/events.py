"""Typed status events: what the firmware tells its operator, with a severity.

Every component reports through one `emit(kind, severity, text)` callable that the app
gives it. The app writes each event to the flight log (`/status/text`, with its severity
and kind) and keeps the recent ones in an `EventLog`, which the MAVLink endpoint reads
with its own cursor and sends as STATUSTEXT at the event's severity. Nothing downstream
parses the text: the severity and the kind travel with it.

Severities are MAVLink's MAV_SEVERITY values (RFC 5424, the syslog levels), so they map
one to one onto STATUSTEXT, onto the journal's priorities and onto Python's logging
levels: every event also goes to the `skyline_gimbal.events` logger, and the wall-clock
runs (`run --board hw|hwsim`) send that logger to stderr (`stderr_logging`), where
journald files each line at its event's priority.
"""

from __future__ import annotations

import logging
import os
import sys
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum


class Severity(IntEnum):
    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


@dataclass(frozen=True, slots=True)
class StatusEvent:
    t_ns: int
    kind: str  # the component: imu, vision, camera, servo, health, log, mavlink, control, ...
    severity: Severity
    text: str
    origin: str = "app"  # "mavlink": the endpoint sent it as STATUSTEXT itself already


Emit = Callable[[str, Severity, str], None]

LOG = logging.getLogger("skyline_gimbal.events")
logging.getLogger("skyline_gimbal").addHandler(logging.NullHandler())  # a library: silent
LEVELS = {
    Severity.EMERGENCY: logging.CRITICAL,
    Severity.ALERT: logging.CRITICAL,
    Severity.CRITICAL: logging.CRITICAL,
    Severity.ERROR: logging.ERROR,
    Severity.WARNING: logging.WARNING,
    Severity.NOTICE: logging.INFO,
    Severity.INFO: logging.INFO,
    Severity.DEBUG: logging.DEBUG,
}


def log_event(ev: StatusEvent) -> None:
    LOG.log(LEVELS[ev.severity], ev.text, extra={"severity": int(ev.severity), "kind": ev.kind})


def stderr_logging(journal: bool | None = None) -> logging.Handler:
    """Status events to stderr from now on. Under systemd (`JOURNAL_STREAM` set, or
    `journal=True`) each line starts with `<N>`, the syslog priority journald reads;
    elsewhere with the level's name."""
    journal = bool(os.environ.get("JOURNAL_STREAM")) if journal is None else journal
    for old in [h for h in LOG.handlers if getattr(h, "_skyline_stderr", False)]:
        LOG.removeHandler(old)  # one handler, however many runs a process makes
    h = logging.StreamHandler(sys.stderr)
    h._skyline_stderr = True
    fmt = "<%(severity)d>%(message)s" if journal else "%(levelname)s %(message)s"
    h.setFormatter(logging.Formatter(fmt))
    LOG.addHandler(h)
    LOG.setLevel(logging.DEBUG)
    return h


class EventLog:
    """The last `keep` events, numbered from 0 in the order they were emitted.

    Readers keep a cursor (the number of the next event they want): `since(cursor)`
    returns what they have not seen and how many fell out of the window before they
    read them, so a slow reader knows it missed some instead of silently skipping."""

    def __init__(self, keep: int = 1000) -> None:
        self._events: deque[StatusEvent] = deque(maxlen=keep)
        self.count = 0  # events ever emitted

    def append(self, ev: StatusEvent) -> None:
        self._events.append(ev)
        self.count += 1

    def since(self, cursor: int) -> tuple[list[StatusEvent], int]:
        """(events numbered >= cursor still kept, how many of those were dropped)."""
        first = self.count - len(self._events)
        lost = max(0, first - cursor)
        start = max(cursor, first) - first
        return list(self._events)[start:], lost

    def texts(self) -> list[str]:
        return [e.text for e in self._events]

    def __len__(self) -> int:
        return len(self._events)

    def __iter__(self):
        return iter(self._events)
