"""Record the fusion-contract test's inputs: the thesis's nine `hold` sequences and the
three turning scenarios of issue 33, each run in the simulator, its log reduced to the
fusion's inputs (`skyline_tools.fusion_replay.save_fixture`) in
`tests/data/fusion_contract/NAME.npz`.

    MUJOCO_GL=egl python bench/fusion_contract_record.py [--out DIR] [--only NAME ...]

Durations: the roll and pitch sequences 45 s (3 s static, then one full ±30° cycle at
3 °/s), the mixed ones their first 60 s, the turning scenarios their full 90 s; each at
its scenario's seed. Rerun it after a change to the simulator or the cues (not to the
fusion: the fixtures are the fusion's inputs, and the test replays the current fusion
over them). About 15 minutes on a 2-core machine.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RUNS = [
    *[(f"{k}_test0{i}_hold", 45.0) for k in ("roll", "pitch") for i in (1, 2, 3)],
    *[(f"mixed_test0{i}_hold", 60.0) for i in (1, 2, 3)],
    ("turning_yaw", None),
    ("turning_nofc", None),
    ("turning_plain", None),
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "tests/data/fusion_contract"))
    ap.add_argument("--only", nargs="+", help="these scenarios only")
    args = ap.parse_args()
    from firmware_app.param_table import build_param_table
    from skyline_sim.hil import run_scenario
    from skyline_sim.scenario import load_scenario
    from skyline_tools.fusion_replay import FusionTap, cue_rmse, load, replay, save_fixture

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = [r for r in RUNS if not args.only or r[0] in args.only]
    with tempfile.TemporaryDirectory() as tmp:
        for name, dur in runs:
            log = Path(tmp) / f"{name}.mcap"
            tap = FusionTap()
            summ = run_scenario(
                load_scenario(name), build_param_table(), log, duration_s=dur, on_tick=tap.on_tick
            )
            data = load(str(log), tap)
            save_fixture(data, out / f"{name}.npz")
            r, p, _ = replay(data)
            cues = cue_rmse(data)
            best = {c: f"{v[0]:.5f}/{v[1]:.5f}" for c, v in cues.items()}
            kb = (out / f"{name}.npz").stat().st_size / 1e3
            print(
                f"{name}: {summ.sim_s:.0f} s, fixture {kb:.0f} kB; "
                f"replayed fusion {r:.5f}/{p:.5f} rad; cues {best}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
