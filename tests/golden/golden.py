"""Golden digests: the log records of three lockstep runs, hashed per topic.

A refactor that must not change behaviour reproduces these digests byte for byte
(`tests/golden/test_golden.py`). A change of numbers made on purpose re-records them in a
commit of its own that says why:

    python -m tests.golden.golden --record

`/loop/stats` holds wall-clock timings and is left out; so is the log's metadata.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

HERE = Path(__file__).parent
DIGESTS = HERE / "digests.json"

# name -> (scenario, duration override in s)
RUNS = {
    "demo": ("demo", 6.0),
    "roll_test01_hold": ("roll_test01_hold", 6.0),
    "faults": (str(HERE / "faults.toml"), None),
}
SKIP_TOPICS = ("/loop/stats",)


def digest_log(path: str | Path) -> dict[str, str]:
    """sha256 per topic over (log time, canonical JSON of the record), in log order."""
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


def run_one(name: str, out_dir: Path) -> dict[str, str]:
    from sim.hil import run_scenario
    from sim.scenario import load_scenario

    scenario, duration = RUNS[name]
    log = out_dir / f"{name}.mcap"
    run_scenario(load_scenario(scenario), log_path=log, duration_s=duration)
    return digest_log(log)


def main(argv: list[str]) -> int:
    import os
    import tempfile

    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    with tempfile.TemporaryDirectory() as d:
        got = {name: run_one(name, Path(d)) for name in RUNS}
    if "--record" in argv:
        DIGESTS.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
        print(f"wrote {DIGESTS}")
    else:
        print(json.dumps(got, indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
