"""Where a stabilising gimbal's level error comes from, on one run (docs/results/calibration.md).

Runs a scenario in the HIL simulator and prints, per cue, the mean and RMS of its roll and
pitch error against the true camera attitude (a mean is a bias some calibration or
reference removes, the rest is noise), the true camera attitude at the moment the skyline
took its reference (what "level by procedure" assumed was level), the camera's level RMS,
and the emulated IMU's injected offsets as the level tilt they make. One run is one seed:
an explanation, not a figure; the campaign `skyline_sim/campaigns/level_field.toml` measures.

    python bench/level_diagnosis.py gentle_field --seed 4242
    python bench/level_diagnosis.py gentle_field --seed 4242 --set realism.calibrated=true
    python bench/level_diagnosis.py gentle_field --seed 4242 --param CAM_REF_IMU=1
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main() -> None:
    from firmware_app.flightlog import read_log
    from skyline_sim.evaluate import _truth, cue_errors, evaluate_log
    from skyline_sim.hil import run_scenario
    from skyline_sim.scenario import parse_scenario, read_scenario_file

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenario")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--duration", type=float)
    ap.add_argument("--set", action="append", default=[], help="scenario key: SECTION.KEY=VALUE")
    ap.add_argument("--param", action="append", default=[], help="firmware parameter NAME=VALUE")
    a = ap.parse_args()
    path, data = read_scenario_file(a.scenario)
    for kv in a.set:
        key, v = kv.split("=", 1)
        sec, k = key.split(".", 1)
        data.setdefault(sec, {})[k] = _value(v)
    for kv in a.param:
        k, v = kv.split("=", 1)
        data.setdefault("params", {})[k] = _value(v)
    sc = parse_scenario(data, str(path))
    seen = {}

    def keep(tick, app, world):
        seen["world"] = world

    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "run.mcap"
        run_scenario(sc, None, log, seed=a.seed, duration_s=a.duration, on_tick=keep)
        res = read_log(log)
        truth = _truth(res)
        rep = evaluate_log(log)
    print(f"{sc.name}, seed {a.seed if a.seed is not None else sc.seed}: degrees")
    for cue in ("imu", "imu_vel", "skyline", "ground", "fusion"):
        e = cue_errors(res, cue, truth)
        if e is None:
            continue
        _, er, ep = (np.degrees(x) if i else x for i, x in enumerate(e))
        print(
            f"  {cue:8s} roll mean {er.mean():+.3f} rms {np.sqrt(np.mean(er**2)):.3f}   "
            f"pitch mean {ep.mean():+.3f} rms {np.sqrt(np.mean(ep**2)):.3f}"
        )
    for m in res.topic("/vision/reference"):
        t_ref = m.data.get("frame_t_ns") or m.data["t_ns"]  # the frame it was taken on
        i = min(int(np.searchsorted(truth["t_ns"], t_ref)), len(truth["t_ns"]) - 1)
        print(
            f"  reference ({m.data.get('why')}) on the frame of {t_ref * 1e-9:.2f} s: taken as "
            f"roll {math.degrees(m.data['roll_rad']):+.3f} pitch "
            f"{math.degrees(m.data['pitch_rad']):+.3f}; the camera was at roll "
            f"{math.degrees(truth['cam_roll_rad'][i]):+.3f} pitch "
            f"{math.degrees(truth['cam_pitch_rad'][i]):+.3f}"
        )
        break
    st = rep["stabilization"]
    print(
        f"  camera level RMS: roll {math.degrees(st['roll_rms_rad']):.3f}, pitch "
        f"{math.degrees(st['pitch_rms_rad']):.3f}"
    )
    w = seen["world"]
    g = 9.80665
    off = np.degrees(w.bno.accel_offset / g)
    print(
        f"  injected: accelerometer offset {np.round(w.bno.accel_offset / g * 1e3, 2)} mg "
        f"(level tilt ~ roll {off[1]:+.3f}, pitch {-off[0]:+.3f}); gyro offset "
        f"{np.round(np.degrees(w.bno.gyro_offset), 3)} deg/s; IMU mount "
        f"{w.errors.imu_mount_deg} deg"
    )


if __name__ == "__main__":
    main()
