"""The MAVLink parameter protocol: PARAM_REQUEST_LIST, PARAM_REQUEST_READ, PARAM_SET.

Values travel C-cast (a float holding the integer, as ArduPilot does; AUTOPILOT_VERSION
advertises MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST); every integer parameter we
declare fits a float32 exactly. A PARAM_SET is applied at the next tick boundary and
answered with its PARAM_VALUE then; a list request streams MAV_PARAM_N values a tick.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

from firmware_app.events import Severity
from firmware_app.params import MAV_PARAM_TYPE_INT32
from firmware_app.telemetry.endpoint import MavEndpoint, mavlink

_INT_TYPES = (1, 2, 3, 4, 5, 6, 7, 8)  # MAV_PARAM_TYPE_UINT8 .. INT64


def param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\0", 1)[0].strip().upper()


class ParamProtocol:
    def __init__(self, ep: MavEndpoint) -> None:
        self.ep = ep
        self.table = ep.app.params
        self._queue: deque[int] = deque()
        self._echo: list[str] = []
        ep.handlers[mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST] = self._on_request_list
        ep.handlers[mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ] = self._on_request_read
        ep.handlers[mavlink.MAVLINK_MSG_ID_PARAM_SET] = self._on_set

    def flush_echo(self) -> None:
        """The PARAM_SETs queued last tick have been applied: answer them now."""
        for name in self._echo:
            self.send(name)
        self._echo.clear()

    def stream(self, n: int) -> None:
        """Up to n values of a list request in progress."""
        for _ in range(min(n, len(self._queue))):
            self.send(self.table.name_at(self._queue.popleft()))

    def _on_request_list(self, m: Any, src: tuple[int, int]) -> None:
        if not self.ep.for_us(m.target_system, m.target_component):
            return
        self._queue = deque(range(len(self.table)))

    def _on_request_read(self, m: Any, src: tuple[int, int]) -> None:
        if not self.ep.for_us(m.target_system, m.target_component):
            return
        table = self.table
        if m.param_index >= 0:
            if m.param_index >= len(table):
                self.ep.status(Severity.WARNING, f"no parameter #{m.param_index}")
                return
            self.send(table.name_at(m.param_index))
            return
        name = param_name(m.param_id)
        if name not in table:
            self.ep.status(Severity.WARNING, f"unknown parameter {name}")
            return
        self.send(name)

    def _on_set(self, m: Any, src: tuple[int, int]) -> None:
        if not self.ep.for_us(m.target_system, m.target_component):
            return
        table = self.table
        name = param_name(m.param_id)
        if name not in table:
            self.ep.counters.param_rejects += 1
            self.ep.status(Severity.WARNING, f"unknown parameter {name}"[:50])
            return
        want = table.mavlink_type(name)
        if m.param_type not in (want, 0) and not (
            want == MAV_PARAM_TYPE_INT32 and m.param_type in _INT_TYPES
        ):
            self.ep.counters.param_rejects += 1
            self.ep.status(Severity.WARNING, f"{name}: wrong type {m.param_type}")
            self.send(name)
            return
        value: Any = float(m.param_value)
        spec = table.spec(name)
        if spec.type is not float:
            value = int(value) if math.isfinite(value) and value == int(value) else value
        elif math.isfinite(value):
            value = float(f"{value:.7g}")  # the decimal the sender meant, not float32 noise
        try:
            table.request_set(name, value, "mavlink")
        except ValueError as e:  # ParamError: out of range, wrong type, not finite
            self.ep.counters.param_rejects += 1
            self.ep.status(Severity.WARNING, str(e)[:200])
            self.send(name)
            return
        self.ep.counters.param_sets += 1
        if spec.reboot:
            self.ep.status(Severity.NOTICE, f"{name} takes effect after a reboot")
        self._echo.append(name)  # answered once applied, at the next tick boundary

    def send(self, name: str) -> None:
        table = self.table
        v = table.get(name)
        ptype = table.mavlink_type(name)
        self.ep.send(
            self.ep.mav.param_value_encode(
                name.encode("ascii"), float(v), ptype, len(table), table.index(name)
            )
        )
