"""Typed status events: what the firmware tells its operator, with a severity.

Every component reports through one `emit(kind, severity, text)` callable that the app
gives it. The app writes each event to the flight log (`/status/text`, with its severity
and kind) and keeps the recent ones in an `EventLog`, which the MAVLink endpoint reads
with its own cursor and sends as STATUSTEXT at the event's severity. Nothing downstream
parses the text: the severity and the kind travel with it.

Severities are MAVLink's MAV_SEVERITY values (RFC 5424), so they map one to one onto
STATUSTEXT and onto Python's logging levels.
"""

from __future__ import annotations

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
