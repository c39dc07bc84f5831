"""MCAP flight log: JSON-encoded records, parameter events and decimated camera frames.

Channels are Foxglove-compatible (JSON message encoding, JSON Schema per record type, frames
as ``foxglove.CompressedImage``). The writer closes a chunk and flushes it to the OS every
`flush_interval_ns` of *log* time (default 0.1 s), so a SIGKILL loses at most that much plus
the chunk in progress, and the bytes depend only on the logged data (determinism).
The reader (logread.py, re-exported here) recovers from a truncated or corrupt tail and
says how much it dropped.
"""

from __future__ import annotations

import abc
import base64
import dataclasses
import functools
import json
import os
from collections import deque
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.writer import CompressionType, Writer

from firmware_app.logread import (  # noqa: F401 (the reader, re-exported)
    MCAP_MAGIC,
    FlightLogError,
    LogMessage,
    LogReadResult,
    iter_records,
    read_log,
)
from firmware_app.records import Frame, ParamEvent, to_dict

PROFILE = ""  # Foxglove treats a custom-JSON log as the empty profile
LIBRARY = "skyline-gimbal flightlog 1"

_COMPRESSED_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}


def _json_type(annotation: str) -> dict[str, Any]:
    a = str(annotation)
    if a.startswith(("tuple", "list")):
        return {"type": "array"}
    for key, js in (
        ("bool", "boolean"),
        ("int", "integer"),
        ("float", "number"),
        ("str", "string"),
    ):
        if a.split(" ")[0].startswith(key):
            return {"type": [js, "null"]} if "None" in a else {"type": js}
    return {}


@functools.cache
def record_schema(cls: type) -> dict[str, Any]:
    """JSON Schema of a record dataclass (for Foxglove's message browser)."""
    props = {f.name: _json_type(f.type) for f in dataclasses.fields(cls) if f.name != "image"}
    return {"title": cls.__name__, "type": "object", "properties": props}


def frame_payload(frame: Frame, jpeg_quality: int = 80) -> dict[str, Any] | None:
    """A camera frame as foxglove.CompressedImage (JPEG, base64 in JSON); None when the
    encoder refuses the image."""
    import cv2

    img = np.ascontiguousarray(frame.image[..., ::-1])  # RGB → BGR for OpenCV
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:
        return None
    return {
        "timestamp": {"sec": frame.t_ns // 1_000_000_000, "nsec": frame.t_ns % 1_000_000_000},
        "frame_id": "camera",
        "data": base64.b64encode(buf.tobytes()).decode("ascii"),
        "format": "jpeg",
    }


class LogSink(abc.ABC):
    """The write API every log target shares (the MCAP file, the live view): records,
    JSON payloads, parameter events and frames, each as (topic, schema, payload, time) to
    `_emit`. `mirror` (a telemetry.foxglove_live.LiveView, or None) gets a copy of each
    message without blocking. `frame_stamps`: the capture times of the last frames
    written, so annotations are written for those frames only."""

    mirror = None

    @abc.abstractmethod
    def _emit(self, topic: str, schema_name: str, schema: Any, payload: dict, t_ns: int) -> None:
        """Write one message: the target's only duty (the file, the live view)."""

    def flush_due(self, t_ns: int) -> None:
        """The loop's log task, on a tick it chooses: write out what is buffered if the
        target's flush interval has passed by `t_ns`. Nothing to do for most targets."""
        return None

    def write(self, topic: str, record: Any, log_time_ns: int | None = None) -> None:
        """Log a record dataclass as JSON on `topic` (log time defaults to record.t_ns)."""
        cls = type(record)
        t = int(record.t_ns if log_time_ns is None else log_time_ns)
        self._emit(topic, cls.__name__, record_schema(cls), to_dict(record), t)

    def write_json(
        self,
        topic: str,
        schema_name: str,
        payload: dict[str, Any],
        t_ns: int,
        schema: dict[str, Any] | None = None,
    ) -> None:
        """A payload under `schema_name`; `schema` its JSON Schema (Foxglove's schemas,
        foxglove.py), by default an untyped object."""
        body = schema if schema is not None else {"title": schema_name, "type": "object"}
        self._emit(topic, schema_name, body, payload, int(t_ns))

    def write_param_event(self, ev: ParamEvent) -> None:
        self.write("/params/events", ev)

    def write_frame(self, topic: str, frame: Frame, jpeg_quality: int = 80) -> None:
        """A camera frame as foxglove.CompressedImage (JPEG, base64 in JSON)."""
        payload = frame_payload(frame, jpeg_quality)
        if payload is None:
            return
        self._emit(topic, "foxglove.CompressedImage", _COMPRESSED_IMAGE_SCHEMA, payload, frame.t_ns)
        self.frame_stamps.append(frame.t_ns)

    @functools.cached_property
    def frame_stamps(self) -> deque:
        return deque(maxlen=32)


class LiveOnlyLog(LogSink):
    """`--foxglove` without `--log`: the same messages to the live view only."""

    def __init__(self, mirror) -> None:
        self.mirror = mirror
        self.messages = 0
        self.error: str | None = None

    @property
    def ok(self) -> bool:
        return True

    def _emit(self, topic: str, schema_name: str, schema: Any, payload: dict, t_ns: int) -> None:
        self.messages += 1
        self.mirror.offer(topic, schema_name, schema, payload, t_ns)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


class RecordQueue:
    """Records the imu task hands over for the log task of the same tick to write (three
    a sample: `/imu`, `/estimate/imu`, `/estimate/fusion`, 25–55 µs each to encode and add,
    and the chunk's flush when one falls due). The imu task's deadline is the sensor's;
    the log's is not. `drain()` writes them in the order they came, each at its own log
    time, so the file holds the same records; the app drains before its own close."""

    def __init__(self, log: LogSink) -> None:
        self.log = log
        self.pending: list[tuple[str, Any, int | None]] = []

    def write(self, topic: str, record: Any, log_time_ns: int | None = None) -> None:
        self.pending.append((topic, record, log_time_ns))

    def drain(self) -> None:
        pending, self.pending = self.pending, []
        write = self.log.write
        for topic, record, t in pending:
            write(topic, record, t)


def open_log(path: str | Path | None, metadata: dict[str, str] | None = None, live=None):
    """The run's log: the MCAP file at `path` (mirrored to `live`, a LiveView, when given),
    the live view alone when there is no file, or None."""
    if path:
        w = FlightLogWriter(path, metadata=metadata)
        w.mirror = live
        return w
    return LiveOnlyLog(live) if live is not None else None


class LogFile:
    """The log's file. `fail_errno` makes every write fail as the OS would (the sim's
    disk-full fault sets it: PX4-style in-firmware failure injection)."""

    def __init__(self, path: Path) -> None:
        self._f: BinaryIO = open(path, "wb")  # noqa: SIM115 (closed in close())
        self.fail_errno: int | None = None

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:
        if self.fail_errno is not None:
            raise OSError(self.fail_errno, os.strerror(self.fail_errno))
        return self._f.write(b)

    def flush(self) -> None:
        if self.fail_errno is not None:
            raise OSError(self.fail_errno, os.strerror(self.fail_errno))
        self._f.flush()

    def tell(self) -> int:
        return self._f.tell()

    def close(self) -> None:
        self._f.close()


class FlightLogWriter(LogSink):
    """Append-only MCAP writer. Not thread-safe: call it from the loop thread only.

    Buffered messages are written out (a chunk finished, compressed and flushed: 0.3–0.6 ms
    of Python) every `flush_interval_ns` of log time, by the write that crosses it, unless
    a caller drives the flushes with `flush_due` (the loop does, on the ticks the imu task
    leaves free); from its first call the writer flushes on its own only as a backstop, at
    three intervals, should the calls stop.

    When a write fails (disk full, I/O error) logging stops and `error` says why; the loop
    goes on. Every `retry_ns` of log time after that the writer tries a continuation file
    (`run.1.mcap`, `run.2.mcap`, ... beside `run.mcap`, each a complete MCAP with the same
    metadata and `continues` naming the one before), so logging resumes once space is
    freed. What was being written when the disk filled is lost, nothing before it."""

    def __init__(
        self,
        path: str | Path,
        flush_interval_ns: int = 100_000_000,
        metadata: dict[str, str] | None = None,
        compression: str = "zstd",
        retry_ns: int = 5_000_000_000,
    ) -> None:
        self.path = Path(path)
        self.first_path = self.path
        self.flush_interval_ns = int(flush_interval_ns)
        self.retry_ns = int(retry_ns)
        self._compression = {
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE,
        }[compression]
        self._metadata = {k: str(v) for k, v in (metadata or {}).items()}
        self.messages = 0
        self.error: str | None = None  # set when the disk fails; logging then stops
        self.parts = 0  # continuation files opened after a failure
        self._error_ns: int | None = None
        self._closed = False
        self._driven = False  # flush_due has been called: the caller times the flushes
        self._open(self.path, self._metadata)
        # Continuation files only beside a regular file (never for /dev/full or a pipe).
        self._can_continue = self.path.is_file()

    def _open(self, path: Path, metadata: dict[str, str]) -> None:
        self._file = LogFile(path)
        self._w = Writer(self._file, chunk_size=64 * 1024 * 1024, compression=self._compression)
        self._w.start(profile=PROFILE, library=LIBRARY)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._last_flush_ns: int | None = None
        if metadata:
            self._w.add_metadata("run", metadata)

    def _fail(self, what: str, e: OSError, log_time_ns: int | None) -> None:
        self.error = f"flight log {what} failed: {e.strerror or e}"
        self._error_ns = log_time_ns

    def _retry(self, log_time_ns: int) -> None:
        """After a failure: try a continuation file every retry_ns of log time."""
        if not self._can_continue:
            return
        if self._error_ns is None:
            self._error_ns = log_time_ns
        if log_time_ns - self._error_ns < self.retry_ns:
            return
        self._error_ns = log_time_ns
        old = self._file
        fail = old.fail_errno
        try:
            old.close()
        except OSError:
            pass
        nxt = self.first_path.with_suffix(f".{self.parts + 1}{self.first_path.suffix}")
        meta = dict(self._metadata, continues=self.path.name)
        try:
            self._open(nxt, meta)
            self._file.fail_errno = fail
            self._w.flush()
        except OSError:
            return
        self.parts += 1
        self.path = nxt
        self.error = None

    @property
    def ok(self) -> bool:
        return self.error is None and not self._closed

    def _channel(self, topic: str, schema_name: str, schema: Any) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                body = schema() if callable(schema) else schema
                sid = self._w.register_schema(
                    name=schema_name, encoding="jsonschema", data=json.dumps(body).encode()
                )
                self._schemas[schema_name] = sid
            ch = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = ch
        return ch

    def _add(self, ch: int, log_time_ns: int, payload: dict[str, Any]) -> None:
        if self.error is not None and not self._closed:
            self._retry(log_time_ns)
            if self.error is None:
                return  # channels are registered anew in the continuation file
        if not self.ok:
            return
        data = json.dumps(payload, separators=(",", ":"), allow_nan=True).encode()
        try:
            self._w.add_message(ch, log_time=log_time_ns, data=data, publish_time=log_time_ns)
            self.messages += 1
            if self._last_flush_ns is None:
                self._last_flush_ns = log_time_ns
            elif log_time_ns - self._last_flush_ns >= self.flush_interval_ns * (
                3 if self._driven else 1
            ):
                self._w.flush()
                self._last_flush_ns = log_time_ns
        except OSError as e:  # disk full, I/O error: degrade to no logging, never crash
            self._fail("write", e, log_time_ns)

    def flush_due(self, t_ns: int) -> None:
        self._driven = True
        last = self._last_flush_ns
        if last is not None and t_ns - last >= self.flush_interval_ns:
            self.flush()
            self._last_flush_ns = t_ns

    def _emit(self, topic: str, schema_name: str, schema: Any, payload: dict, t_ns: int) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channel(topic, schema_name, schema)
        self._add(ch, t_ns, payload)
        if self.mirror is not None:
            self.mirror.offer(topic, schema_name, schema, payload, t_ns)

    def flush(self) -> None:
        if self.ok:
            try:
                self._w.flush()
            except OSError as e:
                self._fail("write", e, None)

    def close(self) -> None:
        if self._closed:
            return
        try:
            if self.error is None:
                self._w.finish()
        except OSError as e:
            self.error = f"flight log finish failed: {e.strerror or e}"
        finally:
            self._closed = True
            try:
                self._file.close()
            except OSError:
                pass

    def __enter__(self) -> FlightLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
