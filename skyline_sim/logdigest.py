"""A flight log's records hashed per topic: two runs that agree byte for byte in what they
logged have the same digests. `/loop/stats` holds wall-clock timings and is left out, and
so is the log's metadata. The golden test and the campaign's equality check use it."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

SKIP_TOPICS = ("/loop/stats",)


def digest_log(path: str | Path) -> dict[str, str]:
    """{topic: "COUNT:sha256"} over (log time, canonical JSON of the record), in log order;
    RuntimeError for a log that is not complete."""
    from firmware_app.flightlog import read_log

    res = read_log(path)
    if not res.complete:
        raise RuntimeError(f"{path}: incomplete log ({res.summary()})")
    hashes: dict[str, hashlib._Hash] = {}
    counts: dict[str, int] = {}
    for m in res.messages:
        if m.topic in SKIP_TOPICS:
            continue
        h = hashes.setdefault(m.topic, hashlib.sha256())
        h.update(str(m.log_time_ns).encode())
        h.update(json.dumps(m.data, sort_keys=True, separators=(",", ":")).encode())
        counts[m.topic] = counts.get(m.topic, 0) + 1
    return {t: f"{counts[t]}:{h.hexdigest()}" for t, h in sorted(hashes.items())}


def overall(digests: dict[str, str]) -> str:
    """One digest of every topic's."""
    return hashlib.sha256(json.dumps(digests, sort_keys=True).encode()).hexdigest()
