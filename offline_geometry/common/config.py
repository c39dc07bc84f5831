"""TOML overrides for the training configs (dataclasses) of offline_geometry."""

from __future__ import annotations

from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10 (JetPack 6)
    import tomli as tomllib


def read_overrides(path: str | Path, known: set[str]) -> dict:
    """The keys of a TOML file, refusing unknown ones (ValueError naming them)."""
    p = Path(path)
    try:
        over = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{p}: not valid TOML ({e})") from None
    unknown = set(over) - known
    if unknown:
        raise ValueError(f"{p}: unknown keys {sorted(unknown)}")
    return over
