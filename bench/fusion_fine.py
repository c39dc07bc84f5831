"""The fusion contract with and without the Gaussian fine stage (`FUS_FINE`,
firmware_app/estimation/refine.py): per fixture and axis, the best single cue's RMSE and
the fused estimate's ratio to it for the particles' mean (FUS_FINE 0), the fine stage
where its cues' errors are steady (1) and the fine stage throughout (2), at each process
noise FUS_FINE_Q asked for, and the ratios of 1 and 2 to the particles.

    python bench/fusion_fine.py [--fine-q 0.0033] [--fine-k 3] [FIXTURE.npz ...]

The fixtures are the contract test's (tests/data/fusion_contract/); a replay each, about
15 s per setting for all twelve. Last, the replays' time with the fine stage against
without it (the whole fusion, per IMU sample; the fine stage adds a few scalar steps).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from firmware_app.estimation.fusion import FusionParams  # noqa: E402
from skyline_tools.fusion_replay import contract, load_fixture  # noqa: E402

LIMIT_THESIS, LIMIT_TURNING = 1.1, 1.5


def ratios(data, fu: FusionParams) -> dict[str, tuple[str, float, float]]:
    """Per axis: (best cue, its RMSE, the fusion's ratio to it)."""
    res = contract(data, fu=fu)
    out = {}
    for axis in ("roll", "pitch"):
        best = min(res, key=lambda c: res[c][f"cue_{axis}"])
        cue = res[best][f"cue_{axis}"]
        out[axis] = (best, cue, res[best][f"fusion_{axis}"] / cue)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fine-q", type=float, nargs="+", default=[0.0033])
    ap.add_argument("--fine-k", type=float, default=3.0)
    ap.add_argument("fixtures", nargs="*")
    a = ap.parse_args()
    paths = [Path(p) for p in a.fixtures] or sorted(
        (ROOT / "tests/data/fusion_contract").glob("*.npz")
    )
    base = FusionParams()
    names = ["particles"] + [f"FINE {m} q={q:g}" for q in a.fine_q for m in (1, 2)]
    settings = [dataclasses.replace(base, fine=0)] + [
        dataclasses.replace(base, fine=m, fine_q=q, fine_k=a.fine_k)
        for q in a.fine_q
        for m in (1, 2)
    ]
    head = " | ".join(names[1:])
    print(f"| run | axis | best cue | cue (mrad) | particles | {head} | each / particles |")
    print("|---|---|---|---|---|" + "---|" * (len(settings) - 1) + "---|")
    misses = [0] * len(settings)
    spent = [0.0] * len(settings)
    samples = 0
    for path in paths:
        data = load_fixture(path)
        samples += len(data[0])
        limit = LIMIT_TURNING if path.stem.startswith("turning") else LIMIT_THESIS
        got = []
        for i, fu in enumerate(settings):
            t0 = time.perf_counter()
            got.append(ratios(data, fu))
            spent[i] += time.perf_counter() - t0
        for axis in ("roll", "pitch"):
            best, cue = got[0][axis][:2]
            rs = [g[axis][2] for g in got]
            for i, r in enumerate(rs):
                misses[i] += r > limit
            rel = " / ".join(f"{r / rs[0]:.2f}" for r in rs[1:])
            cells = " | ".join(f"{r:.2f}" for r in rs)
            print(f"| {path.stem} | {axis} | {best} | {cue * 1e3:.3f} | {cells} | {rel} |")
    print()
    print(
        "axis checks over the limit (1.1x thesis, 1.5x turning): "
        + ", ".join(f"{n} {m}" for n, m in zip(names, misses))
    )
    print(
        "replay time per IMU sample (the whole fusion and the scoring): "
        + ", ".join(
            f"{n} {t / samples * 1e6:.1f} us ({t / spent[0]:.2f}x)" for n, t in zip(names, spent)
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
