"""`make bench`: every benchmark, each printing its numbers and its ratio to its peer
(`make bench SOAK_MINUTES=10` for the full real-time soak; 1 minute by default)."""

import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent
BENCHES = [
    "skyline_real.py",
    "hil_realtime.py",
    "segmenter_latency.py",
    "vision_speed.py",
    "fusion_fine.py",
    "skyline_bias.py",
    "broad_inclination.py",
    "mavlink_flood.py",
    "servo_port.py",
    "focal_depth.py",
    "registration.py",
    "register_cases.py",
    "sdf_step_time.py",
    "campaign_scaling.py",
    f"soak.py --minutes {os.environ.get('SOAK_MINUTES') or 1}",
    "soak.py --minutes 1 --foxglove",
    "evaluate_memory.py",
]

if __name__ == "__main__":
    rc = 0
    for b in BENCHES:
        print(f"== {b}", flush=True)
        script, *args = b.split()
        rc |= subprocess.call([sys.executable, str(HERE / script), *args])
    sys.exit(rc)
