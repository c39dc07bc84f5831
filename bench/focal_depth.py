"""Depth from a focal stack: the shipped FocDepthFormer against its peer, the
classical modified-Laplacian depth from focus, on held-out 7-Scenes stacks (any length),
the ablations, the real stacks and the speed. Prints the numbers and the ratios; the
full JSON goes to runs/bench_focal/bench_focal.json."""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from offline_geometry.focal_depth.bench import main  # noqa: E402
from offline_geometry.models import MODELS  # noqa: E402

if __name__ == "__main__":
    argv = ["--out", "runs/bench_focal", "--json", "runs/bench_focal/bench_focal.json"]
    for name in ("no_lstm", "no_multiscale", "mse_only"):
        w = MODELS / f"focdepthformer_{name}.pt"
        if w.exists():
            argv += ["--ablation", f"{name}={w}"]
    sys.exit(main(argv + sys.argv[1:]))
