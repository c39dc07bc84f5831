"""Golden digests: the log records of three lockstep runs, hashed per topic.

A refactor that must not change behaviour reproduces these digests byte for byte
(`tests/golden/test_golden.py`). A change of numbers made on purpose re-records them in a
commit of its own that says why:

    python -m tests.golden.golden --record

(skyline_sim/logdigest.py says what is hashed.)
"""

from __future__ import annotations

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


def run_one(name: str, out_dir: Path) -> dict[str, str]:
    from skyline_sim.hil import run_scenario
    from skyline_sim.logdigest import digest_log
    from skyline_sim.scenario import load_scenario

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
