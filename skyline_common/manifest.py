"""The manifest beside a shipped or trained model (`model.onnx` → `model.json`,
`final.pt` → `final.json`): its sha256 and whatever its maker recorded (the recipe, the
data it saw, measured metrics). Loaders check the sha256, so a model and its manifest
cannot drift apart silently, and a model that does not match is refused."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path


class ManifestError(ValueError):
    pass


def sha256_file(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_manifest(path: str | Path, required: tuple[str, ...] = (), what: str = "model") -> dict:
    """The manifest of the file at `path`, checked: ManifestError (naming `what`) if the
    file or its manifest is missing, the manifest is not JSON, lacks a `required` key, or
    its sha256 does not match the file's bytes."""
    p = Path(path)
    mp = p.with_suffix(".json")
    if not p.exists():
        raise ManifestError(f"{what} not found: {p}")
    if not mp.exists():
        raise ManifestError(f"{what} manifest not found: {mp} (beside {p.name})")
    try:
        man = json.loads(mp.read_text())
    except json.JSONDecodeError as e:
        raise ManifestError(f"{what} manifest {mp} is not valid JSON: {e}") from None
    if not isinstance(man, dict):
        raise ManifestError(f"{what} manifest {mp} is not a JSON object")
    for key in ("sha256", *required):
        if key not in man:
            raise ManifestError(f"{what} manifest {mp} lacks {key!r}")
    digest = sha256_file(p)
    if digest != man["sha256"]:
        raise ManifestError(
            f"{what} {p.name}: sha256 does not match its manifest "
            f"({digest[:12]}… != {str(man['sha256'])[:12]}…): refusing to use it"
        )
    return man
