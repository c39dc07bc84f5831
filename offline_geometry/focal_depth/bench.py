"""The focal-depth benchmark: FocDepthFormer against classical depth from focus.

    python -m offline_geometry bench-focal [--weights W] [--ablations DIR...] [--out D] --json

1. Held-out synthetic stacks from 7-Scenes frames 150–199 (N = 10, evenly spaced focus in
   inverse depth over 0.7–3.5 m, seeded sensor noise): DDFF-12 metrics **on depth in
   metres** over the valid Kinect pixels, for both methods, and the ratios.
2. Any length: the same stacks subsampled to N = 2, 4, 6, 8, 10 (evenly spaced slices);
   the model is the one trained on N = 10.
3. Ablations (weights trained with the same budget): no LSTM, no multi-scale stem, MSE only.
4. Real stacks without ground truth (`../shared/data/focal_stacks`): depth PNGs, a
   side-by-side figure, and the Spearman rank correlation of the two methods on textured
   pixels (the top 30 % of the all-in-focus gradient energy). Neither stack has metric focus
   distances (Lytro: none; the phone: uncalibrated units, far to near), so the distances
   given to both methods span the training range uniformly in inverse depth, in the
   stack's order, and depth is relative: hence a *rank* correlation. The phone stack is
   hand-held and is aligned first (ECC homography onto its middle slice).
5. Speed: a 10-slice stack at 256² on this CPU, median of repeated runs, both methods.

The classical method's window is chosen on training frames (0–149), never on held-out ones.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from offline_geometry.common.metrics import depth_metrics, mean_metrics
from offline_geometry.common.timing import perf_ns
from offline_geometry.focal_depth import data as D
from offline_geometry.focal_depth.infer import (
    agreement,
    align_stack,
    predict_classical,
    predict_former,
    read_focus_distances,
    read_stack,
    write_depth,
)
from offline_geometry.focal_depth.model import SHIPPED

REPO = Path(__file__).resolve().parents[2]
REAL = REPO.parent / "shared" / "data" / "focal_stacks"
LENGTHS = (2, 4, 6, 8, 10)
WINDOWS = (5, 9, 15, 21)
KEYS = ("rmse", "log_rmse", "abs_rel", "sqr_rel", "bump", "delta1", "delta2", "delta3")


def subsample(n_total: int, n: int) -> np.ndarray:
    return np.unique(np.round(np.linspace(0, n_total - 1, n)).astype(int))


def tune_classical_window(spec: D.StackSpec, frames=range(0, 150, 10)) -> tuple[int, dict]:
    """The focus-measure window with the lowest mean RMSE on training-frame stacks."""
    rng = np.random.default_rng(7)
    stacks = []
    for i in frames:
        rgb, d = D.load_frame(D.DEFAULT_ROOT, i)
        stacks.append(D.make_stack(rgb, d, spec, rng, jitter=False, source=f"frame {i}"))
    scores = {}
    for w in WINDOWS:
        rows = []
        for s in stacks:
            dep, _, _ = predict_classical(s.images.astype(np.float32) / 255, s.focus, 10**6, w)
            rows.append(depth_metrics(dep, s.depth, s.valid)["rmse"])
        scores[w] = float(np.mean(rows))
    return min(scores, key=scores.get), scores


def score(stacks, predict, n: int | None = None) -> dict:
    rows = []
    for s in stacks:
        idx = subsample(len(s.focus), n) if n else np.arange(len(s.focus))
        dep = predict(s.images[idx].astype(np.float32) / 255.0, s.focus[idx])
        rows.append(depth_metrics(dep, s.depth, s.valid))
    return mean_metrics(rows)


def _former(model):
    return lambda st, f: predict_former(model, st, f, work_px=10**6)


def _classical(window):
    return lambda st, f: predict_classical(st, f, 10**6, window)[0]


def _fmt(m: dict) -> str:
    return " ".join(f"{k}={m[k]:.4g}" for k in KEYS)


def real_stacks(model, window: int, out: Path, spec: D.StackSpec) -> dict:
    res = {}
    figs = []
    for name, reorder, align in (("lytro_48", False, False), ("mobile_depth_balls", True, True)):
        folder = REAL / name
        if not folder.exists():
            res[name] = {"skipped": f"{folder} is absent"}
            continue
        st, files = read_stack(folder)
        if name == "lytro_48":
            keep = [i for i, f in enumerate(files) if f.startswith("refocus_")]
            st = st[keep]
        n = len(st)
        # nominal distances over the training range, in the stack's own order
        focus = D.focus_distances(n, spec.near_m, spec.far_m)
        note = "Lytro refocus slices, near to far, no focus distances"
        if reorder:
            raw = read_focus_distances(folder / "focus_distance.txt")
            if raw[0] > raw[-1]:  # the phone stack runs far to near
                focus = focus[::-1].copy()
            note = "phone stack, far to near, focus distances in uncalibrated units"
        if align:
            t0 = perf_ns()
            st = align_stack(st)
            note += f"; aligned (ECC homography, {(perf_ns() - t0) * 1e-9:.1f} s)"
        dc, aif, _ = predict_classical(st, focus, 256, window)
        df = predict_former(model, st, focus, work_px=256)
        rho = agreement(df, dc, aif)
        rho = float("nan") if rho is None else rho  # undefined only on a textureless stack
        paths = {
            "classical": write_depth(out / f"{name}_classical.png", dc),
            "former": write_depth(out / f"{name}_former.png", df),
        }
        res[name] = {"slices": n, "note": note, "spearman_textured": rho, "outputs": paths}
        figs.append((name, st[n // 2], dc, df, rho))
    if figs:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(len(figs), 3, figsize=(11, 3.6 * len(figs)), squeeze=False)
        for r, (name, mid, dc, df, rho) in enumerate(figs):
            lo, hi = np.percentile(np.concatenate([dc.ravel(), df.ravel()]), [2, 98])
            ax[r, 0].imshow(mid)
            ax[r, 0].set_title(f"{name}: middle slice")
            ax[r, 1].imshow(dc, cmap="turbo", vmin=lo, vmax=hi)
            ax[r, 1].set_title("classical (modified Laplacian)")
            ax[r, 2].imshow(df, cmap="turbo", vmin=lo, vmax=hi)
            ax[r, 2].set_title(f"FocDepthFormer (Spearman {rho:.2f})")
            for a in ax[r]:
                a.axis("off")
        fig.tight_layout()
        fig.savefig(out / "real_stacks.png", dpi=90)
        plt.close(fig)
        res["figure"] = str(out / "real_stacks.png")
    return res


def speed(model, window: int, runs: int = 5) -> dict:
    import torch

    rng = np.random.default_rng(0)
    st = rng.uniform(0, 1, (10, 256, 256, 3)).astype(np.float32)
    f = D.focus_distances(10, 0.7, 3.5)
    out = {}
    for name, fn in (
        ("former_ms", lambda: predict_former(model, st, f, work_px=256)),
        ("classical_ms", lambda: predict_classical(st, f, 256, window)),
    ):
        fn()
        ts = []
        for _ in range(runs):
            t0 = perf_ns()
            fn()
            ts.append((perf_ns() - t0) * 1e-6)
        out[name] = float(np.median(ts))
    out["threads"] = torch.get_num_threads()
    out["ratio_former_over_classical"] = out["former_ms"] / out["classical_ms"]
    return out


def main(argv: list[str] | None = None) -> int:
    from offline_geometry.focal_depth.config import load_model

    ap = argparse.ArgumentParser(prog="python -m offline_geometry bench-focal")
    ap.add_argument("--weights", default=str(SHIPPED))
    ap.add_argument("--ablation", action="append", default=[], metavar="NAME=WEIGHTS")
    ap.add_argument("--out", default="runs/bench_focal")
    ap.add_argument("--frames", type=int, default=50, help="held-out frames used (≤ 50)")
    ap.add_argument("--json", help="also write the results to this file")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        model = load_model(a.weights)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    spec = D.StackSpec()
    window, wscores = tune_classical_window(spec)
    print(f"classical window (chosen on training frames 0-149): {window}  rmse by window {wscores}")
    stacks = D.held_out_stacks(spec, frames=range(150, 150 + min(a.frames, 50)))
    res: dict = {
        "data": f"7-Scenes frames 150-{149 + len(stacks)}, synthetic stacks, depth in metres"
    }
    res["classical_window"] = window
    held = {"former": score(stacks, _former(model)), "classical": score(stacks, _classical(window))}
    held["rmse_ratio_former_over_classical"] = held["former"]["rmse"] / held["classical"]["rmse"]
    held["delta1_gain_points"] = held["former"]["delta1"] - held["classical"]["delta1"]
    res["held_out_n10"] = held
    print(f"held-out N=10  former    {_fmt(held['former'])}")
    print(f"held-out N=10  classical {_fmt(held['classical'])}")
    print(
        f"  ratio rmse former/classical {held['rmse_ratio_former_over_classical']:.3f}"
        f"  delta1 gain {held['delta1_gain_points']:+.1f} points"
    )
    lengths = {}
    for n in LENGTHS:
        lengths[n] = {
            "former": score(stacks, _former(model), n),
            "classical": score(stacks, _classical(window), n),
        }
        fo, cl = lengths[n]["former"], lengths[n]["classical"]
        print(
            f"N={n:2d}  former rmse {fo['rmse']:.4f} d1 {fo['delta1']:.1f}"
            f"  | classical rmse {cl['rmse']:.4f} d1 {cl['delta1']:.1f}"
        )
    res["any_length"] = lengths
    abl = {}
    for item in a.ablation:
        name, _, w = item.partition("=")
        try:
            m = load_model(w)
        except (ValueError, OSError) as e:
            abl[name] = {"skipped": str(e)}
            continue
        abl[name] = score(stacks, _former(m))
        print(f"ablation {name:14s} {_fmt(abl[name])}")
    res["ablations"] = {"full": held["former"], **abl}
    res["real_stacks"] = real_stacks(model, window, out, spec)
    for k, v in res["real_stacks"].items():
        if isinstance(v, dict) and "spearman_textured" in v:
            print(
                f"real {k}: Spearman (textured pixels) {v['spearman_textured']:.3f}  ({v['note']})"
            )
    res["speed_256_n10"] = speed(model, window)
    s = res["speed_256_n10"]
    print(
        f"speed 10×256²: former {s['former_ms']:.0f} ms, classical {s['classical_ms']:.0f} ms "
        f"(ratio {s['ratio_former_over_classical']:.1f}, {s['threads']} threads)"
    )
    text = json.dumps(res, indent=1, default=float)
    if a.json:
        Path(a.json).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
