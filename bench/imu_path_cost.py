"""What one IMU sample costs the imu task's estimators, outside the loop.

Times `ImuPath.on_sample` and `Fusion.on_imu` (the particle filter's prediction) over
3 000 samples after a boot in motion (the gyro calibration fails, so Madgwick's drift
compensation runs), and prints the mean per sample. With a path it imports that checkout
instead (another commit's code, for the ratio), e.g.

    python bench/imu_path_cost.py
    git worktree add /tmp/old 8a4d2e0 && python bench/imu_path_cost.py /tmp/old
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

ROOT = Path(sys.argv[1]).resolve() if len(sys.argv) > 1 else Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    import numpy as np

    from firmware_app.estimation import fusion as fusion_mod
    from firmware_app.estimation import gyro_cal
    from firmware_app.imu_path import ImuPath
    from firmware_app.records import ImuSample

    path = ImuPath(gyro_cal.PARAMS.snapshot_class(), lambda *a: None)
    fusion = fusion_mod.Fusion()
    rng = np.random.default_rng(0)
    t_imu = t_fus = 0.0
    for k in range(6000):
        wobble = 0.3 * math.sin(k) if k < 1200 else 0.0  # moving at boot
        s = ImuSample(int(k * 1e7), (0.01 * math.sin(k * 0.1) + wobble, 0.0, 0.0), (0.0, 0.0, 9.81))
        t0 = time.perf_counter()
        u = path.on_sample(s, None, None)
        t1 = time.perf_counter()
        e = u.estimate
        fusion.on_imu(
            u.t_ns, u.gyro, u.dt_s, e.roll_rad, e.pitch_rad, e.yaw_rad, rng, u.vel_aided, u.vel_sd
        )
        t2 = time.perf_counter()
        if k >= 3000:
            t_imu += t1 - t0
            t_fus += t2 - t1
    print(
        f"{ROOT}: gyro calibration failed {path.gyro_cal.failed}; per sample "
        f"ImuPath.on_sample {t_imu / 3000 * 1e6:.1f} us, Fusion.on_imu {t_fus / 3000 * 1e6:.1f} us"
    )


if __name__ == "__main__":
    main()
