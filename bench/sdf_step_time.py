"""The triplane SDF's per-scene fit, seconds a step on this machine: the CPU-sized
default against the thesis's scale (`triplane_sdf.THESIS_SCALE`: 1024 rays × 64 + 64
samples, a 256-wide decoder), with the thesis's photometric + Eikonal loss, on rendered
bunny views. It projects the thesis's 100 000 steps to hours a fit and prints the ratio to
the thesis's own fit time (1–2 h a DTU scene on an RTX 3090, the thesis): why the
thesis's photometric training, where its wavelet ablation gap is measured, cannot be run
here. Median of `--steps` timed steps after `--warmup` untimed ones, one model each."""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

THESIS_FIT_H = (1.0, 2.0)  # the thesis: DTU per-scene SDF training on an RTX 3090


def step_times(cfg, views, box, steps: int, warmup: int) -> list[float]:
    """Seconds of each of `steps` fit steps (after `warmup`), read from the fit's clock."""
    from firmware_app.clock import perf_ns
    from offline_geometry.reconstruction import triplane_sdf as ts

    times: list[float] = []
    t_last = [perf_ns()]

    def on_step(i: int) -> None:
        t = perf_ns()
        if i >= warmup:
            times.append((t - t_last[0]) * 1e-9)
        t_last[0] = t

    ts.fit_views(
        views.images, views.Ks, views.poses, box, cfg, wave_planes=None, step_callback=on_step
    )
    return times


def main(argv: list[str] | None = None) -> int:
    import numpy as np

    from offline_geometry.reconstruction.bench import SHARED, read_obj
    from offline_geometry.reconstruction.triplane_sdf import (
        THESIS_SCALE,
        SceneBox,
        TriplaneSDFConfig,
    )
    from offline_geometry.reconstruction.views import render_views

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--views", type=int, default=6)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)

    gt_v, gt_f = read_obj(SHARED / "meshes" / "stanford_bunny.obj")
    views = render_views(gt_v, gt_f, a.views, (240, 320))
    ext = float(np.ptp(gt_v, 0).max())
    box = SceneBox(0.5 * (gt_v.min(0) + gt_v.max(0)), ext / 2 / 0.8)
    scales = {
        "default": {},
        "thesis": {k: v for k, v in THESIS_SCALE.items() if k != "iters"},
    }
    res: dict = {"views": a.views, "hw": [240, 320], "thesis_iters": THESIS_SCALE["iters"]}
    for name, over in scales.items():
        cfg = TriplaneSDFConfig(iters=a.warmup + a.steps, use_wavelet=False, **over)
        med = statistics.median(step_times(cfg, views, box, a.steps, a.warmup))
        res[name] = {
            "rays": cfg.rays,
            "samples": cfg.n_samples + cfg.n_importance,
            "hidden": cfg.hidden,
            "s_per_step": med,
            "thesis_iters_h": med * THESIS_SCALE["iters"] / 3600,
        }
        print(
            f"{name:8s} {cfg.rays:5d} rays × {cfg.n_samples + cfg.n_importance} samples, "
            f"hidden {cfg.hidden}: {med:.3f} s a step (median of {a.steps}) → "
            f"{res[name]['thesis_iters_h']:.1f} h for {THESIS_SCALE['iters']} steps",
            flush=True,
        )
    h = res["thesis"]["thesis_iters_h"]
    res["ratio_to_thesis_gpu_fit"] = [h / THESIS_FIT_H[1], h / THESIS_FIT_H[0]]
    print(
        f"ratio: the thesis's fit on this CPU {h:.0f} h against {THESIS_FIT_H[0]:.0f}–"
        f"{THESIS_FIT_H[1]:.0f} h on an RTX 3090 (the thesis) = "
        f"{h / THESIS_FIT_H[1]:.0f}–{h / THESIS_FIT_H[0]:.0f}×; thesis/default scale a step "
        f"{res['thesis']['s_per_step'] / res['default']['s_per_step']:.1f}×"
    )
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
