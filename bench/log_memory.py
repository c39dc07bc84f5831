"""The flight log writer's memory over a flight: `FlightLogWriter` alone, fed the loop's
rates (a 200 Hz record and six 100 Hz ones, chunks flushed every 100 ms as the log_flush
task does), traced with tracemalloc from 30 s of log time to the end. The mcap package
keeps each chunk's index (and its per-channel message-index offsets) until the file
closes, so this grows with the flight, not with the data in flight.

    python bench/log_memory.py [--seconds 300]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from firmware_app.flightlog import FlightLogWriter  # noqa: E402


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=300.0, help="log time to write")
    a = ap.parse_args(argv)
    ticks = int(a.seconds * 200)
    with tempfile.TemporaryDirectory() as d:
        w = FlightLogWriter(Path(d) / "m.mcap")
        tracemalloc.start()
        snap = cur0 = None
        for tick in range(ticks):
            t = tick * 5_000_000
            w.write_json("/loop", "L", {"t": t, "a": 1.0, "b": [1, 2, 3]}, t)
            if tick % 2 == 0:
                for k in range(6):
                    w.write_json(f"/t{k}", "X", {"t": t, "v": 0.5}, t)
            else:
                w.flush_due(t)
            if tick == 200 * 30:
                snap, cur0 = tracemalloc.take_snapshot(), tracemalloc.get_traced_memory()[0]
        cur1 = tracemalloc.get_traced_memory()[0]
        top = tracemalloc.take_snapshot().compare_to(snap, "filename")[:4]
        w.close()
    span = a.seconds - 30
    grown = (cur1 - cur0) / 1e6
    print(f"log writer: {grown:.2f} MB grown over {span:.0f} s of log time "
          f"({grown * 1e3 / span:.1f} KB/s, {grown / span * 3600:.0f} MB an hour)")  # fmt: skip
    for s in top:
        print(f"  {s}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
