"""Issue 37's restated focal-depth goals, measured, with a hybrid of the two methods.

The goals, on held-out synthetic stacks (7-Scenes frames 150-199): (100 - delta1) at most
0.7x the classical method's at N = 10, and RMSE at most the classical method's at every N
from 2 to 10. The classical method (modified Laplacian + parabola) is right where its focus
curve has a clear peak and wrong where the texture gives it none; FocDepthFormer is
smoother and better with few slices. The hybrid blends them where the classical
confidence is at least tau, alpha·classical + (1 − alpha)·former, and takes the former's
depth elsewhere; (tau, alpha) are chosen per N on training-frame stacks (0-149, every
10th), never on held-out ones, as bench-focal chooses the classical window.

    python bench/focal_hybrid.py [--frames 50]

Prints, per N: RMSE and delta1 of classical, former and hybrid, the ratios the goals name,
and whether each goal is met.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from offline_geometry.common.metrics import depth_metrics, mean_metrics  # noqa: E402
from offline_geometry.focal_depth import data as D  # noqa: E402
from offline_geometry.focal_depth.bench import (  # noqa: E402
    LENGTHS,
    subsample,
    tune_classical_window,
)
from offline_geometry.focal_depth.infer import predict_classical, predict_former  # noqa: E402

QUANTILES = np.linspace(0, 100, 21)
ALPHAS = (0.25, 0.5, 0.75, 1.0)


def predictions(model, window: int, stacks, n: int):
    """Per stack: (classical depth, its confidence, former depth, truth, valid)."""
    out = []
    for s in stacks:
        idx = subsample(len(s.focus), n)
        st = s.images[idx].astype(np.float32) / 255.0
        c, _, conf = predict_classical(st, s.focus[idx], 10**6, window)
        f = predict_former(model, st, s.focus[idx], work_px=10**6)
        out.append((c, conf, f, s.depth, s.valid))
    return out


def hybrid(c, conf, f, rule: tuple[float, float]):
    tau, alpha = rule
    return np.where(conf >= tau, alpha * c + (1.0 - alpha) * f, f)


def choose_rule(preds) -> tuple[float, float]:
    """(tau, alpha) with the lowest mean RMSE on these (training) stacks."""
    pooled = np.concatenate([p[1][p[4]].ravel() for p in preds])
    taus = np.r_[np.unique(np.percentile(pooled, QUANTILES)), np.inf]  # inf: the former
    best, best_rmse = (np.inf, 1.0), np.inf
    for tau in taus:
        for alpha in ALPHAS:
            r = np.mean(
                [
                    depth_metrics(hybrid(c, k, f, (tau, alpha)), d, v)["rmse"]
                    for c, k, f, d, v in preds
                ]
            )
            if r < best_rmse:
                best, best_rmse = (float(tau), alpha), r
    return best


def main(argv=None) -> int:
    from offline_geometry.focal_depth.config import load_model
    from offline_geometry.focal_depth.model import SHIPPED

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50, help="held-out frames used (<= 50)")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    model = load_model(SHIPPED)
    spec = D.StackSpec()
    window, _ = tune_classical_window(spec)
    rng = np.random.default_rng(7)
    train = []
    for i in range(0, 150, 10):
        rgb, d = D.load_frame(D.DEFAULT_ROOT, i)
        train.append(D.make_stack(rgb, d, spec, rng, jitter=False, source=f"frame {i}"))
    held = D.held_out_stacks(spec, frames=range(150, 150 + min(a.frames, 50)))
    print(f"classical window {window} (training frames); held-out stacks {len(held)}")
    res = {}
    for n in LENGTHS:
        rule = choose_rule(predictions(model, window, train, n))
        tau = rule[0]
        rows = {"classical": [], "former": [], "hybrid": []}
        share = []
        for c, k, f, d, v in predictions(model, window, held, n):
            rows["classical"].append(depth_metrics(c, d, v))
            rows["former"].append(depth_metrics(f, d, v))
            rows["hybrid"].append(depth_metrics(hybrid(c, k, f, rule), d, v))
            share.append(float((k[v] >= tau).mean()))
        m = {name: mean_metrics(r) for name, r in rows.items()}
        res[n] = {**m, "tau": tau, "alpha": rule[1], "classical_share": float(np.mean(share))}
        line = "  ".join(
            f"{name} rmse {m[name]['rmse']:.4f} d1 {m[name]['delta1']:.1f}" for name in rows
        )
        print(
            f"N={n:2d} tau={tau:.4g} alpha={rule[1]} (blended on {100 * np.mean(share):.0f} %)"
            f"  {line}"
        )
    print()
    for name in ("former", "hybrid"):
        c10, x10 = res[10]["classical"], res[10][name]
        miss_ratio = (100 - x10["delta1"]) / max(100 - c10["delta1"], 1e-9)
        rmse_ok = {n: res[n][name]["rmse"] <= res[n]["classical"]["rmse"] for n in LENGTHS}
        print(
            f"{name}: (100 - d1) / classical's at N=10 = {miss_ratio:.2f} (goal <= 0.7: "
            f"{'met' if miss_ratio <= 0.7 else 'not met'}); RMSE <= classical's at "
            f"N={[n for n in LENGTHS if rmse_ok[n]]} of {list(LENGTHS)} "
            f"({'met' if all(rmse_ok.values()) else 'not met'}); RMSE ratio by N "
            + ", ".join(
                f"{n}: {res[n][name]['rmse'] / res[n]['classical']['rmse']:.2f}" for n in LENGTHS
            )
        )
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
