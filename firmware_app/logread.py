"""Reading an MCAP flight log (flightlog.py writes it): through its index, topic by topic,
when the file is complete; by a recovery scan of its complete records when it is not, so a
truncated or corrupt tail is dropped and reported, never raised."""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import EndOfFile
from mcap.stream_reader import StreamReader

MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER = 0x02


class FlightLogError(RuntimeError):
    pass


@dataclass(frozen=True, slots=True)
class LogMessage:
    topic: str
    schema: str
    log_time_ns: int
    data: dict[str, Any]


@dataclass
class LogReadResult:
    messages: list[LogMessage] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    total_bytes: int = 0
    read_bytes: int = 0  # bytes up to the end of the last complete record
    complete: bool = False  # footer and closing magic present
    problem: str | None = None
    count: int = 0  # messages read (kept in `messages`, or handed to `on_message`)

    @property
    def dropped_bytes(self) -> int:
        return self.total_bytes - self.read_bytes

    def topic(self, name: str) -> list[LogMessage]:
        """The messages of one topic, in file order (grouped once, on the first call)."""
        by = self.__dict__.get("_by_topic")
        if by is None or by[0] != len(self.messages):
            groups: dict[str, list[LogMessage]] = {}
            for m in self.messages:
                groups.setdefault(m.topic, []).append(m)
            by = self.__dict__["_by_topic"] = (len(self.messages), groups)
        return list(by[1].get(name, ()))

    def summary(self) -> str:
        if self.complete:
            return f"{self.count} messages, complete"
        return (
            f"{self.count} messages recovered; dropped {self.dropped_bytes} of "
            f"{self.total_bytes} bytes at the tail ({self.problem or 'truncated'})"
        )


def _complete_prefix(buf: bytes) -> tuple[int, bool, str | None]:
    """Length of the longest prefix made of whole records; whether the file is complete."""
    if not buf.startswith(MCAP_MAGIC):
        raise FlightLogError("not an MCAP file (bad magic)")
    off = len(MCAP_MAGIC)
    n = len(buf)
    while off + 9 <= n:
        op = buf[off]
        (length,) = struct.unpack_from("<Q", buf, off + 1)
        end = off + 9 + length
        if end > n:
            return off, False, f"record at byte {off} cut after {n - off} of {9 + length} bytes"
        off = end
        if op == _OP_FOOTER:
            return off, buf[off : off + 8] == MCAP_MAGIC, None
    return off, False, "file ends between records" if off < n else "no footer"


def read_log(path: str | Path, topics=None, on_message=None) -> LogReadResult:
    """Read every complete record; a damaged tail is dropped and reported, not raised.

    `topics`: keep only the messages of these. A complete file is then read through its
    summary and chunk index, one chunk at a time (never the whole file; chunks without
    those topics are not read), in log-time order: what `evaluate` does. A damaged file
    (no footer, no summary, a bad CRC) falls back to the recovery scan below, which reads
    it whole, in file order.
    `on_message(LogMessage)`: each message goes there instead of into `messages` (a
    reader that keeps columns, not dicts: evaluate on an hour-long log). If the index
    fails a check part-way, `on_message(None)` says to forget what it got: the recovery
    scan then delivers the file from its start."""
    if topics is not None:
        res = _read_indexed(Path(path), set(topics), on_message)
        if res is not None:
            return res
    keep = None if topics is None else set(topics)
    buf = Path(path).read_bytes()
    res = LogReadResult(total_bytes=len(buf))
    add = res.messages.append if on_message is None else on_message
    good, complete, problem = _complete_prefix(buf)
    res.complete, res.problem = complete, problem
    # Feed the complete records only; then the stream reader cannot hit a torn chunk.
    stream = io.BytesIO(buf[:good])
    channels: dict[int, tuple[str, str]] = {}
    schemas: dict[int, str] = {}
    consumed = len(MCAP_MAGIC)
    try:
        for rec in StreamReader(stream, validate_crcs=True).records:
            name = type(rec).__name__
            if name == "Schema":
                schemas[rec.id] = rec.name
            elif name == "Channel":
                channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
            elif name == "Message":
                topic, schema = channels.get(rec.channel_id, ("?", "?"))
                if keep is not None and topic not in keep:
                    consumed = stream.tell()
                    continue
                add(LogMessage(topic, schema, rec.log_time, json.loads(rec.data.decode())))
                res.count += 1
            elif name == "Metadata":
                res.metadata[rec.name] = dict(rec.metadata)
            elif name == "Footer":
                break
            consumed = stream.tell()
    except EndOfFile:  # no footer: the prefix ended cleanly between records
        pass
    except Exception as e:  # corrupt chunk (CRC), bad JSON: keep what came before it
        res.problem = f"{type(e).__name__}: {e}"
        res.complete = False
        res.read_bytes = consumed
        return res
    res.read_bytes = len(buf) if complete else good
    return res


def _read_indexed(path: Path, topics: set[str], on_message=None) -> LogReadResult | None:
    """The messages of `topics` through the MCAP summary and chunk index; None when the
    file has no usable index (damaged, truncated) or anything in it fails a check."""
    from mcap.reader import make_reader

    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            r = make_reader(f, validate_crcs=True)
            summary = r.get_summary()
            if summary is None or not summary.chunk_indexes:
                return None
            res = LogReadResult(total_bytes=size, read_bytes=size, complete=True)
            add = res.messages.append if on_message is None else on_message
            for m in r.iter_metadata():
                res.metadata[m.name] = dict(m.metadata)
            # in log-time order: the reader then holds about one chunk at a time (in file
            # order it reads every chunk before it yields the first message)
            msgs = r.iter_messages(topics=sorted(topics), log_time_order=True)
            for schema, ch, msg in msgs:
                name = schema.name if schema is not None else ""
                add(LogMessage(ch.topic, name, msg.log_time, json.loads(msg.data)))
                res.count += 1
            return res
    except Exception:  # a bad CRC, a torn chunk, bad JSON: the recovery scan decides
        if on_message is not None:
            on_message(None)
        return None


def iter_records(result: LogReadResult, topic: str) -> Iterator[dict[str, Any]]:
    for m in result.messages:
        if m.topic == topic:
            yield m.data
