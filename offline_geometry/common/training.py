"""What the offline_geometry training loops share: the device choice (`--device`, also
for inference and the SDF fits) and resumable checkpoints (model, optimiser, step, loss
history, numpy and torch RNG states, config)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from offline_geometry.common.device import (  # noqa: F401 (pick_device re-exported)
    DeviceError,
    add_device_argument,
    pick_device,
)


def save_checkpoint(
    path: Path, model, opt, step: int, history: list, rng: np.random.Generator, config: dict
) -> None:
    tmp = Path(path).with_suffix(".tmp")
    torch.save(
        {
            "model": model.state_dict(),
            "opt": opt.state_dict(),
            "step": step,
            "history": history,
            "rng": rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "config": config,
        },
        tmp,
    )
    tmp.replace(path)  # a kill mid-save leaves the previous checkpoint intact


def resume_checkpoint(path: Path, model, opt, rng: np.random.Generator, device) -> tuple[int, list]:
    """Restore model, optimiser and RNG states from `path`; (step, history), or (0, []) when
    there is no checkpoint."""
    if not Path(path).exists():
        return 0, []
    s = torch.load(path, map_location=device, weights_only=False)
    model.load_state_dict(s["model"])
    opt.load_state_dict(s["opt"])
    rng.bit_generator.state = s["rng"]
    torch.set_rng_state(s["torch_rng"])
    return s["step"], s["history"]


def training_main(argv, prog: str, load_config, train) -> int:
    """The command line both training entry points share:
    `--out DIR [--config C.toml] [--minutes M] [--steps S] [--no-resume]`; a bad config
    exits 2 with the reason; the training summary is printed as one JSON line."""
    import argparse
    import json
    import sys

    ap = argparse.ArgumentParser(prog=prog)
    ap.add_argument("--out", required=True)
    ap.add_argument("--config", help="TOML overriding the config's fields")
    ap.add_argument("--minutes", type=float)
    ap.add_argument("--steps", type=int)
    ap.add_argument("--no-resume", action="store_true")
    add_device_argument(ap)
    a = ap.parse_args(argv)
    try:
        cfg = load_config(a.config)
        if a.device != "auto" or not getattr(cfg, "device", ""):
            cfg.device = a.device
        pick_device(cfg.device)  # refused here, before any data is loaded
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.minutes is not None:
        cfg.minutes = a.minutes
    if a.steps is not None:
        cfg.steps = a.steps
    print(json.dumps(train(cfg, Path(a.out), resume=not a.no_resume)))
    return 0
