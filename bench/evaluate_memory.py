"""Peak memory of `evaluate` on a one-hour flight log (issue 36).

A 20 s HIL run of the demo scenario (camera on, the firmware's own logging rates) is tiled
180 times, its times shifted, into a one-hour MCAP log written by the firmware's
FlightLogWriter (the same channels, schemas, chunking and compression). Then, each in a
fresh process, with its peak RSS (ru_maxrss) and wall time:
- `skyline-gimbal evaluate LOG --json`: the report, read through the log's index
  (flightlog.read_log with the report's topics);
- the peer: the whole-file recovery reader the report used before (read_log with every
  topic, the file read into memory), which damaged files still take.

    python bench/evaluate_memory.py [--minutes 60] [--keep runs/hour.mcap]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

PIECE_S = 20.0

MEASURE = """
import json, resource, sys, time
t0 = time.perf_counter()
{body}
print(json.dumps({{"wall_s": time.perf_counter() - t0,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""
EVALUATE = """
from skyline_sim.evaluate import evaluate_log
rep = evaluate_log(sys.argv[1])
assert rep["estimation"]["fusion"] is not None
"""
WHOLE = """
from firmware_app.flightlog import read_log
res = read_log(sys.argv[1])
assert res.complete and res.messages
"""


def tile(piece: Path, out: Path, minutes: float) -> int:
    """Write `piece` again and again, times shifted, into one log of `minutes`."""
    from mcap.reader import make_reader

    from firmware_app.flightlog import FlightLogWriter

    with open(piece, "rb") as f:
        r = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        msgs = [
            (ch.topic, sc.name, json.loads(sc.data), m.log_time, json.loads(m.data))
            for sc, ch, m in r.iter_messages(log_time_order=False)
        ]
    span = int(PIECE_S * 1e9)
    n = 0
    w = FlightLogWriter(out, metadata=meta.get("run"))
    for k in range(int(round(minutes * 60.0 / PIECE_S))):
        off = k * span
        for topic, name, schema, t, payload in msgs:
            if topic == "/params/initial" and k:
                continue
            p = dict(payload)
            if isinstance(p.get("t_ns"), int):
                p["t_ns"] += off
            w._emit(topic, name, schema, p, t + off)
            n += 1
    w.close()
    return n


def measure(body: str, log: Path) -> dict:
    code = MEASURE.format(body=body.strip())
    r = subprocess.run(
        [sys.executable, "-c", code, str(log)], cwd=ROOT, capture_output=True, text=True
    )
    if r.returncode != 0:
        raise SystemExit(f"measurement failed: {r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--keep", help="write the long log here (default: a temporary file)")
    a = ap.parse_args()
    from skyline_sim.hil import run_scenario
    from skyline_sim.scenario import load_scenario

    tmp = tempfile.TemporaryDirectory()
    piece = Path(tmp.name) / "piece.mcap"
    # demo on the ideal rig, as in the published figure (docs/results/realtime.md); the
    # shipped demo flies the field rig, whose log has the same channels at the same rates
    sc = load_scenario("demo")
    sc = replace(sc, realism=replace(sc.realism, profile="ideal", calibrated=False))
    run_scenario(sc, log_path=piece, duration_s=PIECE_S)
    log = Path(a.keep) if a.keep else Path(tmp.name) / "long.mcap"
    t0 = time.perf_counter()
    n = tile(piece, log, a.minutes)
    size_mb = log.stat().st_size / 1e6
    print(
        f"{a.minutes:.0f}-minute log: {n} messages, {size_mb:.0f} MB "
        f"(written in {time.perf_counter() - t0:.0f} s)"
    )
    ours = measure(EVALUATE, log)
    peer = measure(WHOLE, log)
    print(
        f"evaluate (indexed, report topics): peak RSS {ours['peak_rss_mb']:.0f} MB, "
        f"{ours['wall_s']:.1f} s"
    )
    print(
        f"whole-file reader (the peer):      peak RSS {peer['peak_rss_mb']:.0f} MB, "
        f"{peer['wall_s']:.1f} s"
    )
    print(
        f"ratio (evaluate / whole-file): memory {ours['peak_rss_mb'] / peer['peak_rss_mb']:.2f}, "
        f"time {ours['wall_s'] / peer['wall_s']:.2f}"
    )
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
