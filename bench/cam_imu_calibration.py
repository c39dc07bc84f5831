"""The online camera-IMU calibration against the simulator's injected truth, over seeds
(docs/results/calibration.md).

Runs `skyline_sim/scenarios/camimu_field.toml` (field profile, documented calibration, the camera
turning with the base for a minute) for each seed and prints, per seed, the injected
stamp offset and the estimate (firmware_app/estimation/cam_imu.py) with its standard
deviation, and the injected IMU mounting rotation against the one the firmware ends with
(the level trim's tilt and the online estimate's rotation about the vertical), per axis.
Then the medians of the absolute errors with a bootstrap 95 % interval, and how many
seeds converged.

    python bench/cam_imu_calibration.py --seeds 5
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def one(seed: int, scenario: str) -> dict:
    from firmware_app.estimation.geometry import rot_z, rotmat_to_euler_zyx
    from firmware_app.estimation.level_cal import trim_rotation
    from skyline_sim.hil import run_scenario
    from skyline_sim.scenario import load_scenario

    seen = {}

    def keep(tick, app, world):
        seen["app"], seen["world"] = app, world

    run_scenario(load_scenario(scenario), None, None, seed=seed, on_tick=keep)
    app, world = seen["app"], seen["world"]
    e = world.errors
    est = app.vision.cam_imu.estimate()
    trim = trim_rotation(app.params.get("AHRS_TRIM_X"), app.params.get("AHRS_TRIM_Y"))
    R_ci_true = e.imu_mount_rotation  # IMU axes → camera axes
    # the firmware's model: v_path = R_trim v_imu, v_cam = Eᵀ v_path
    R_ci_est = rot_z(est.yaw_rad).T @ trim
    yaw, pitch, roll = rotmat_to_euler_zyx(R_ci_est @ R_ci_true.T)
    return {
        "seed": seed,
        "dt_true_ms": e.time_offset_ms,
        "dt_ms": est.dt_s * 1e3,
        "dt_sd_ms": est.dt_sd * 1e3,
        "mount_deg": e.imu_mount_deg,
        "yaw_est_deg": math.degrees(est.yaw_rad),
        "yaw_sd_deg": math.degrees(est.yaw_sd),
        "mount_err_deg": (math.degrees(roll), math.degrees(pitch), math.degrees(yaw)),
        "n": est.n,
        "rejected": app.vision.cam_imu.rejected,
        "converged": est.converged,
    }


def _median_ci(x: np.ndarray, rng: np.random.Generator) -> tuple[float, float, float]:
    boot = [np.median(rng.choice(x, len(x))) for _ in range(2000)]
    return float(np.median(x)), float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--scenario", default="camimu_field")
    a = ap.parse_args()
    rows = []
    for s in range(a.first_seed, a.first_seed + a.seeds):
        r = one(s, a.scenario)
        rows.append(r)
        m = r["mount_err_deg"]
        print(
            f"seed {s}: stamps {r['dt_true_ms']:+6.2f} ms injected, {r['dt_ms']:+6.2f} ± "
            f"{r['dt_sd_ms']:.2f} estimated; mount {np.round(r['mount_deg'], 2)} deg injected, "
            f"yaw {r['yaw_est_deg']:+.3f} ± {r['yaw_sd_deg']:.3f} estimated; mounting error "
            f"roll {m[0]:+.3f} pitch {m[1]:+.3f} yaw {m[2]:+.3f} deg; pairs {r['n']} "
            f"(rejected {r['rejected']}), converged {r['converged']}",
            flush=True,
        )
    rng = np.random.default_rng(0)
    dt_err = np.array([abs(r["dt_ms"] - r["dt_true_ms"]) for r in rows])
    ax_err = np.abs(np.array([r["mount_err_deg"] for r in rows]))
    print(f"\n{len(rows)} seeds, {sum(r['converged'] for r in rows)} converged")
    med, lo, hi = _median_ci(dt_err, rng)
    print(f"|stamp offset error|: median {med:.2f} ms [{lo:.2f}, {hi:.2f}], max {dt_err.max():.2f}")
    for i, name in enumerate(("roll", "pitch", "yaw")):
        med, lo, hi = _median_ci(ax_err[:, i], rng)
        print(
            f"|mounting error| {name}: median {med:.3f} deg [{lo:.3f}, {hi:.3f}], "
            f"max {ax_err[:, i].max():.3f}"
        )


if __name__ == "__main__":
    main()
