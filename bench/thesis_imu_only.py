"""IMU-only (Madgwick) RMSE on the 9 thesis sequences in `hold` mode, beside the thesis's
Madgwick column (the thesis). The camera is off: only the IMU cue is scored here
(`skyline-gimbal protocol` adds the vision cues)."""

from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

THESIS_IMU = {  # rad, thesis Table "Average RMSE of roll and pitch angles"
    "roll_test01": 0.0121,
    "roll_test02": 0.0147,
    "roll_test03": 0.0162,
    "pitch_test01": 0.0147,
    "pitch_test02": 0.0174,
    "pitch_test03": 0.0208,
    "mixed_test01": 0.386,
    "mixed_test02": 0.415,
    "mixed_test03": 0.491,
}


def run_one(name: str, out_dir: str, short: float | None) -> dict:
    from skyline_sim.evaluate import evaluate_log
    from skyline_sim.hil import run_scenario
    from skyline_sim.scenario import load_scenario

    sc = load_scenario(f"{name}_hold")
    log = Path(out_dir) / f"{name}_hold.mcap"
    s = run_scenario(sc, log_path=log, camera=False, duration_s=short)
    rep = evaluate_log(log)
    rep["realtime_factor"] = s.realtime_factor
    (Path(out_dir) / f"{name}_hold.json").write_text(json.dumps(rep, indent=1))
    return rep


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="runs/thesis_imu")
    ap.add_argument("--short", type=float, help="cap every sequence at this many seconds")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args()
    Path(a.out).mkdir(parents=True, exist_ok=True)
    with ProcessPoolExecutor(a.jobs) as ex:
        reps = dict(zip(THESIS_IMU, ex.map(run_one, THESIS_IMU, [a.out] * 9, [a.short] * 9)))
    print("| sequence | duration (s) | ours roll | ours pitch | ours mean | thesis IMU | ratio |")
    print("|---|---|---|---|---|---|---|")
    for name, rep in reps.items():
        imu = rep["estimation"]["imu"]
        # The thesis's table gives the average RMSE of roll and pitch per sequence.
        ours = 0.5 * (imu["roll_rmse_rad"] + imu["pitch_rmse_rad"])
        print(
            f"| {name} | {rep['duration_s']:.0f} | {imu['roll_rmse_rad']:.4f} | "
            f"{imu['pitch_rmse_rad']:.4f} | {ours:.4f} | {THESIS_IMU[name]:.4f} | "
            f"{ours / THESIS_IMU[name]:.2f} |"
        )


if __name__ == "__main__":
    main()
