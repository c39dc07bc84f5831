"""The manifest beside trained weights (`final.pt` → `final.json`): sha256, size, the
resolved config, the data it was trained on, the training summary and measured metrics.
Loaders check the sha256, so weights and manifest cannot drift apart silently."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path


class ManifestError(ValueError):
    pass


def sha256_file(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def write_manifest(
    weights: str | Path, config: dict, data: str, summary: dict, metrics: dict | None = None
) -> Path:
    w = Path(weights)
    man = {
        "sha256": sha256_file(w),
        "file_bytes": w.stat().st_size,
        "config": config,
        "data": data,
        "training": summary,
        "metrics": metrics or {},
    }
    path = w.with_suffix(".json")
    path.write_text(json.dumps(man, indent=1))
    return path


def read_manifest(weights: str | Path) -> dict:
    """The manifest of `weights`; ManifestError if it is missing, unreadable or its sha256
    does not match the file."""
    w = Path(weights)
    mp = w.with_suffix(".json")
    if not w.exists():
        raise ManifestError(f"{w}: no such weights file")
    if not mp.exists():
        raise ManifestError(f"{w}: no manifest {mp.name} beside it")
    try:
        man = json.loads(mp.read_text())
    except json.JSONDecodeError as e:
        raise ManifestError(f"{mp}: not valid JSON ({e})") from None
    if man.get("sha256") != sha256_file(w):
        raise ManifestError(f"{w}: sha256 does not match its manifest {mp.name}")
    return man


def add_metrics(weights: str | Path, metrics: dict) -> Path:
    """Merge measured metrics into the manifest (the weights, and so the sha256, stay)."""
    man = read_manifest(weights)
    man.setdefault("metrics", {}).update(metrics)
    path = Path(weights).with_suffix(".json")
    path.write_text(json.dumps(man, indent=1))
    return path
