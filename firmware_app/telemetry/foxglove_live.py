"""`--foxglove [PORT]`: a live Foxglove WebSocket server (the `foxglove-sdk` package) that
sends the flight log's channels as they are written, in sim and on hardware.

The loop never waits for it. The log hands each message (topic, schema, the payload dict
it built anyway) to `LiveView.offer`. A topic faster than `max_hz` (MAX_HZ, 20 Hz: what a
screen shows; the IMU and the loop run at 100–200 Hz) is decimated there, by log time, so
the sender's serialising stays a small share of a 2-core CPU. The rest goes on a bounded
queue without blocking;
when the queue is full the message is dropped and counted (`dropped`). A thread of its
own serialises the messages and passes them to the SDK, whose per-client buffer
(`message_backlog_size`) drops the oldest data message for a slow client in turn. So a
slow or stalled viewer costs frames, never ticks, and memory stays bounded.

The channels, schemas and payloads are the log's own (flightlog.py; Foxglove's schemas
in foxglove.py), so a live session and a log opened later look the same. JSON has no
NaN: non-finite numbers are sent as null.
"""

from __future__ import annotations

import json
import math
import queue
import threading
from typing import Any

DEFAULT_PORT = 8765
QUEUE_LEN = 512  # messages waiting for the sender thread (a few seconds of the view's rate)
MAX_HZ = 20.0  # per topic
CLIENT_BACKLOG = 256  # the SDK's per-client buffer


class FoxgloveUnavailable(RuntimeError):
    pass


def _finite(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def encode(payload: dict[str, Any]) -> bytes:
    try:
        return json.dumps(payload, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:  # a NaN or an infinity somewhere
        return json.dumps(_finite(payload), separators=(",", ":")).encode()


class LiveView:
    def __init__(
        self,
        port: int = DEFAULT_PORT,
        host: str = "127.0.0.1",
        queue_len: int = QUEUE_LEN,
        name: str = "skyline-gimbal",
        max_hz: float = MAX_HZ,
    ) -> None:
        try:
            import foxglove
        except ImportError as e:
            raise FoxgloveUnavailable(
                f"--foxglove needs the foxglove-sdk package ({e}): "
                "pip install 'skyline-gimbal[foxglove]'"
            ) from None
        self._fx = foxglove
        self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name=name,
                host=host,
                port=port,
                context=self._ctx,
                message_backlog_size=CLIENT_BACKLOG,
            )
        except Exception as e:  # the SDK raises its own error for a port in use
            raise FoxgloveUnavailable(f"--foxglove: cannot listen on {host}:{port}: {e}") from None
        self.host, self.port = host, int(self.server.port)
        self._q: queue.Queue = queue.Queue(maxsize=queue_len)
        self._channels: dict[str, Any] = {}
        self._min_dt_ns = int(1e9 / max_hz) if max_hz > 0 else 0
        self._last_ns: dict[str, int] = {}
        self.offered = self.sent = self.dropped = self.decimated = 0
        self.errors = 0
        self.last_error = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def offer(self, topic: str, schema_name: str, schema: Any, payload: dict, t_ns: int) -> None:
        """Called from the loop: O(1), never blocks. `schema` is a dict or a callable
        returning one (called on the sender thread, once per topic)."""
        self.offered += 1
        last = self._last_ns.get(topic)
        if last is not None and 0 <= t_ns - last < self._min_dt_ns:
            self.decimated += 1
            return
        self._last_ns[topic] = t_ns
        try:
            self._q.put_nowait((topic, schema_name, schema, payload, int(t_ns)))
        except queue.Full:
            self.dropped += 1

    def _channel(self, topic: str, schema_name: str, schema: Any):
        ch = self._channels.get(topic)
        if ch is None:
            body = schema() if callable(schema) else schema
            sch = self._fx.Schema(
                name=schema_name, encoding="jsonschema", data=json.dumps(body).encode()
            )
            ch = self._fx.Channel(topic, schema=sch, message_encoding="json", context=self._ctx)
            self._channels[topic] = ch
        return ch

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._q.get(timeout=0.1)
            except queue.Empty:
                continue
            if item is None:
                break
            topic, schema_name, schema, payload, t_ns = item
            try:
                self._channel(topic, schema_name, schema).log(encode(payload), log_time=t_ns)
                self.sent += 1
            except Exception as e:  # one bad message never stops the view
                self.errors += 1
                self.last_error = f"{topic}: {e}"

    def close(self) -> None:
        self._stop.set()
        try:
            self._q.put_nowait(None)
        except queue.Full:
            pass
        self._thread.join(timeout=2.0)
        for ch in self._channels.values():
            ch.close()
        self.server.stop()

    def summary(self) -> str:
        return (
            f"foxglove live view {self.url}: {self.sent} messages sent, "
            f"{self.decimated} decimated (over {1e9 / max(self._min_dt_ns, 1):.0f} Hz a topic), "
            f"{self.dropped} dropped (queue full), {self.errors} errors"
        )
