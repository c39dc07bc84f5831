"""The manifest beside trained weights (`final.pt` → `final.json`): sha256, size, the
resolved config, the data it was trained on, the training summary and measured metrics.
Loaders check the sha256, so weights and manifest cannot drift apart silently."""

from __future__ import annotations

import json
from pathlib import Path

from skyline_common.manifest import ManifestError, sha256_file
from skyline_common.manifest import read_manifest as _read

__all__ = ["ManifestError", "add_metrics", "read_manifest", "sha256_file", "write_manifest"]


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
    does not match the file (skyline_common.manifest)."""
    return _read(weights, what="weights")


def add_metrics(weights: str | Path, metrics: dict) -> Path:
    """Merge measured metrics into the manifest (the weights, and so the sha256, stay)."""
    man = read_manifest(weights)
    man.setdefault("metrics", {}).update(metrics)
    path = Path(weights).with_suffix(".json")
    path.write_text(json.dumps(man, indent=1))
    return path
