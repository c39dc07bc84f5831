"""`make bench`: every benchmark, each printing its numbers and its ratio to its peer."""

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent
BENCHES = [
    "skyline_real.py",
    "hil_realtime.py",
    "segmenter_latency.py",
    "vision_speed.py",
    "skyline_bias.py",
    "broad_inclination.py",
    "mavlink_flood.py",
]

if __name__ == "__main__":
    rc = 0
    for b in BENCHES:
        print(f"== {b}", flush=True)
        rc |= subprocess.call([sys.executable, str(HERE / b)])
    sys.exit(rc)
