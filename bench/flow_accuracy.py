"""Optical-flow ground velocity against the simulator's truth (issue 33).

Runs the HIL loop (the real pipeline: segmenter, fused attitude at capture, barometer)
over flat textured land at several heights, S-turns at 25 m/s, no flight controller, and
compares each valid `/vision/flow` velocity with the truth: the vehicle's displacement
over the same keyframe interval divided by its length. Prints, per height, the median and
p90 of |v − v_true| / |v_true| over all intervals and seeds, the fraction of intervals
with a valid velocity, and the ratio of the median to the issue's 10 % goal.

    python bench/flow_accuracy.py                 # 60, 120, 250, 400 m; seeds 0-2; 30 s
    python bench/flow_accuracy.py --heights 400 --seeds 0 1 2 3 4 --ground snow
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
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def one_run(height: float, seed: int, duration: float, ground: str, scenario: str):
    import tomllib

    from firmware_app.flightlog import read_log
    from sim.hil import run_scenario
    from sim.scenario import parse_scenario

    data = tomllib.loads((ROOT / "sim" / "scenarios" / f"{scenario}.toml").read_text())
    data["vehicle"]["altitude_m"] = height
    data["world"]["ground"] = ground
    data["scenario"]["duration_s"] = duration
    sc = parse_scenario(data, f"{scenario} at {height:g} m")
    ts, pos = [], []

    def on_tick(tick, app, world):
        tr = world.physics.truth()
        ts.append(tr.t_ns)
        pos.append(tr.pos_m[:2].copy())

    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "run.mcap"
        run_scenario(sc, log_path=log, seed=seed, on_tick=on_tick)
        flows = [m.data for m in read_log(log).topic("/vision/flow")]
    t = np.array(ts, float)
    p = np.array(pos)
    errs, n_valid = [], 0
    for f in flows:
        if not f["valid"]:
            continue
        n_valid += 1
        i0, i1 = np.searchsorted(t, f["t0_ns"]), np.searchsorted(t, f["t1_ns"])
        if i1 >= len(t) or i1 <= i0:
            continue
        v_true = (p[i1] - p[i0]) / ((t[i1] - t[i0]) * 1e-9)
        err = math.hypot(f["ve_m_s"] - v_true[0], f["vn_m_s"] - v_true[1])
        errs.append(err / max(float(np.hypot(*v_true)), 1e-6))
    return errs, n_valid, len(flows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--heights", type=float, nargs="+", default=[60.0, 120.0, 250.0, 400.0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--ground", default="grass", choices=["grass", "desert", "snow"])
    ap.add_argument("--scenario", default="turning_plain", help="a flat-land scenario")
    ap.add_argument("--json", help="write the table here as JSON too")
    a = ap.parse_args()
    rows = []
    for h in a.heights:
        errs, valid, total = [], 0, 0
        for s in a.seeds:
            e, v, n = one_run(h, s, a.duration, a.ground, a.scenario)
            errs += e
            valid += v
            total += n
        med = float(np.median(errs)) if errs else math.nan
        p90 = float(np.percentile(errs, 90)) if errs else math.nan
        rows.append(
            {
                "height_m": h,
                "ground": a.ground,
                "seeds": a.seeds,
                "intervals": total,
                "valid": valid,
                "median_rel_err": med,
                "p90_rel_err": p90,
            }
        )
        print(
            f"{h:6.0f} m {a.ground}: median |v-v_true|/|v_true| {med * 100:.1f} % "
            f"(p90 {p90 * 100:.1f} %), valid {valid}/{total} intervals, seeds {a.seeds}; "
            f"ratio to the 10 % goal {med / 0.10:.2f}",
            flush=True,
        )
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
