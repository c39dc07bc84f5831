"""Parameters: declared once next to the code that uses them, loaded from TOML, served
over MAVLink's PARAM protocol by index.

A module declares a group::

    PARAMS = ParamGroup("PF_", [Param("N", int, 500, range=(50, 5000), doc="particles")])

`ParamTable` collects groups in a fixed order (stable MAVLink indices). Components get a
frozen, typed snapshot (`table.snapshot("PF_")`) and never look names up in the hot path.
Changes are queued and applied only at a tick boundary (`apply_pending`), and every change
becomes a `ParamEvent` for the flight log.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, field, make_dataclass
from pathlib import Path
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10 (JetPack 6): the same parser, as a package
    import tomli as tomllib

from firmware_app.records import ParamEvent

MAX_NAME_LEN = 16  # MAVLink PARAM_VALUE.param_id is char[16]
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
# Config-file tables that are settings, not parameters: kept verbatim, never served over
# MAVLink (a signing key must not be readable by PARAM_REQUEST_LIST).
SETTINGS_TABLES = ("mavlink", "board")


class ParamError(ValueError):
    """One parameter problem, with a message fit for a user."""


class ConfigError(ValueError):
    """Every problem found in a config file; the CLI prints each and exits 2."""

    def __init__(self, path: str, problems: list[str]) -> None:
        self.path = path
        self.problems = problems
        super().__init__("; ".join(f"{path}: {p}" for p in problems))


@dataclass(frozen=True, slots=True)
class Param:
    name: str  # within the group, e.g. "N" → "PF_N"
    type: type  # int, float or bool
    default: Any
    range: tuple[float, float] | None = None
    units: str = ""
    doc: str = ""
    reboot: bool = False

    def __post_init__(self) -> None:
        if self.type not in (int, float, bool):
            raise TypeError(f"param {self.name}: type must be int, float or bool")


@dataclass(frozen=True)
class ParamGroup:
    prefix: str  # e.g. "PF_"
    params: list[Param] = field(default_factory=list)
    name: str = ""  # name of the typed snapshot class, e.g. "PfParams"

    def full_names(self) -> list[str]:
        return [self.prefix + p.name for p in self.params]

    @property
    def snapshot_class(self) -> type:
        """The group's frozen, typed snapshot: one field per param (lower-case name), the
        declared defaults as defaults. Components take it as their Params dataclass, so a
        tunable is declared once."""
        cls = _SNAPSHOT_CLASSES.get(id(self))
        if cls is None:
            cls = make_dataclass(
                self.name or f"{self.prefix.rstrip('_').title()}Params",
                [(p.name.lower(), p.type, field(default=p.default)) for p in self.params],
                frozen=True,
                slots=True,
            )
            _SNAPSHOT_CLASSES[id(self)] = cls
        return cls


_SNAPSHOT_CLASSES: dict[int, type] = {}


class ParamTable:
    def __init__(self, groups: Iterable[ParamGroup]) -> None:
        self._groups: list[ParamGroup] = list(groups)
        self._specs: dict[str, Param] = {}
        self._group_of: dict[str, str] = {}
        for g in self._groups:
            if not g.prefix.endswith("_"):
                raise ValueError(f"group prefix {g.prefix!r} must end with '_'")
            for p in g.params:
                full = g.prefix + p.name
                if len(full) > MAX_NAME_LEN:
                    raise ValueError(f"param name {full!r} is longer than {MAX_NAME_LEN}")
                if full in self._specs:
                    raise ValueError(f"param {full!r} declared twice")
                self._specs[full] = p
                self._group_of[full] = g.prefix
                self._check(full, p.default)  # a default outside its range is a defect
        self._order = list(self._specs)
        self._index = {n: i for i, n in enumerate(self._order)}
        self._values: dict[str, Any] = {n: s.default for n, s in self._specs.items()}
        self._pending: list[tuple[str, Any, str]] = []
        self._snapshots: dict[str, Any] = {}
        self.version = 0  # bumps on every applied change

    # ----- look-ups (not for the hot path) -------------------------------------------------
    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, name: str) -> bool:
        return name in self._specs

    def names(self) -> list[str]:
        return list(self._order)

    def groups(self) -> list[ParamGroup]:
        return list(self._groups)

    def index(self, name: str) -> int:
        return self._index[name]

    def name_at(self, index: int) -> str:
        return self._order[index]

    def spec(self, name: str) -> Param:
        if name not in self._specs:
            raise ParamError(f"unknown parameter {name!r}")
        return self._specs[name]

    def get(self, name: str) -> Any:
        self.spec(name)
        return self._values[name]

    def mavlink_type(self, name: str) -> int:
        return MAV_PARAM_TYPE_REAL32 if self.spec(name).type is float else MAV_PARAM_TYPE_INT32

    # ----- validation ----------------------------------------------------------------------
    def _check(self, name: str, value: Any) -> Any:
        p = self._specs[name]
        v = _coerce(name, p, value)
        if p.range is not None and not (p.range[0] <= v <= p.range[1]):
            raise ParamError(
                f"{name}={value!r} is out of range [{_fmt(p.range[0])}, {_fmt(p.range[1])}]"
                + (f" {p.units}" if p.units else "")
            )
        return v

    def validate(self, name: str, value: Any) -> Any:
        """Coerce and range-check; raises ParamError with a specific message."""
        self.spec(name)
        return self._check(name, value)

    # ----- changes ------------------------------------------------------------------------
    def request_set(self, name: str, value: Any, source: str) -> Any:
        """Validate now, apply at the next tick boundary. Returns the coerced value."""
        v = self.validate(name, value)
        self._pending.append((name, v, source))
        return v

    def has_pending(self) -> bool:
        return bool(self._pending)

    def apply_pending(self, t_ns: int) -> list[ParamEvent]:
        """Apply queued changes (call at a tick boundary). Returns the events to log."""
        events: list[ParamEvent] = []
        for name, v, source in self._pending:
            old = self._values[name]
            self._values[name] = v
            events.append(ParamEvent(t_ns, name, old, v, source))
        if self._pending:
            self._pending.clear()
            self._snapshots.clear()
            self.version += 1
        return events

    def set_now(self, name: str, value: Any, source: str, t_ns: int = 0) -> ParamEvent:
        """Apply at once; only for start-up (config load), before the loop runs."""
        v = self.validate(name, value)
        old = self._values[name]
        self._values[name] = v
        self._snapshots.clear()
        self.version += 1
        return ParamEvent(t_ns, name, old, v, source)

    # ----- snapshots ----------------------------------------------------------------------
    def snapshot(self, prefix: str) -> Any:
        """Frozen dataclass of one group, fields named like the params in lower case."""
        snap = self._snapshots.get(prefix)
        if snap is None:
            group = next((g for g in self._groups if g.prefix == prefix), None)
            if group is None:
                raise KeyError(f"no parameter group {prefix!r}")
            cls = group.snapshot_class
            snap = cls(**{p.name.lower(): self._values[prefix + p.name] for p in group.params})
            self._snapshots[prefix] = snap
        return snap

    def values(self) -> dict[str, Any]:
        return dict(self._values)

    # ----- files --------------------------------------------------------------------------
    def load_toml(self, path: str | os.PathLike[str], source: str = "config") -> list[ParamEvent]:
        """Apply a TOML config. Every problem is collected; raises ConfigError if any.

        Accepted layouts: top-level full names (``PF_N = 500``) and tables named by the
        group prefix (``[PF]`` then ``N = 500``). Nothing is applied if anything is wrong.
        """
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(str(p), ["file not found"]) from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise ConfigError(str(p), [f"not valid TOML: {e}"]) from None
        return self.apply_mapping(data, str(p), source)

    def apply_mapping(self, data: dict[str, Any], where: str, source: str) -> list[ParamEvent]:
        flat: list[tuple[str, Any]] = []
        problems: list[str] = []
        prefixes = {g.prefix.rstrip("_"): g.prefix for g in self._groups}
        for key, value in data.items():
            if key in SETTINGS_TABLES:
                continue
            if isinstance(value, dict):
                if key not in prefixes:
                    problems.append(f"unknown parameter group [{key}]")
                    continue
                flat.extend((prefixes[key] + k, v) for k, v in value.items())
            else:
                flat.append((key, value))
        checked: list[tuple[str, Any]] = []
        for name, value in flat:
            if name not in self._specs:
                problems.append(f"unknown parameter {name!r}")
                continue
            try:
                checked.append((name, self._check(name, value)))
            except ParamError as e:
                problems.append(str(e))
        if problems:
            raise ConfigError(where, problems)
        return [self.set_now(n, v, source) for n, v in checked]

    def save_toml(self, path: str | os.PathLike[str]) -> None:
        """Write every non-default value, atomically (temp file + rename). Settings tables
        already in the file (`[mavlink]`) are kept."""
        import tomli_w

        changed: dict[str, Any] = {
            n: v for n, v in self._values.items() if v != self._specs[n].default
        }
        p = Path(path)
        changed.update(read_settings(p))
        fd, tmp = tempfile.mkstemp(dir=p.parent if str(p.parent) else ".", prefix=p.name)
        try:
            with os.fdopen(fd, "wb") as f:
                tomli_w.dump(changed, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def to_markdown(self) -> str:
        lines = [
            "| # | name | type | default | range | units | reboot | description |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for i, name in enumerate(self._order):
            p = self._specs[name]
            rng = f"{_fmt(p.range[0])} … {_fmt(p.range[1])}" if p.range else ""
            lines.append(
                f"| {i} | `{name}` | {p.type.__name__} | {_fmt(p.default)} | {rng} | "
                f"{p.units} | {'yes' if p.reboot else ''} | {p.doc} |"
            )
        return "\n".join(lines) + "\n"


def read_settings(path: str | os.PathLike[str]) -> dict[str, dict[str, Any]]:
    """The settings tables of a config file ({} if the file is absent)."""
    p = Path(path)
    if not p.exists():
        return {}
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(str(p), [f"not valid TOML: {e}"]) from None
    out = {}
    for k in SETTINGS_TABLES:
        if k in data:
            if not isinstance(data[k], dict):
                raise ConfigError(str(p), [f"[{k}] must be a table"])
            out[k] = data[k]
    return out


def _coerce(name: str, p: Param, value: Any) -> Any:
    if p.type is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, (int, float)) and value in (0, 1):
            return bool(value)
        raise ParamError(f"{name}={value!r} has the wrong type: expected bool")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParamError(f"{name}={value!r} has the wrong type: expected {p.type.__name__}")
    if p.type is int:
        if isinstance(value, float):
            if not value.is_integer():
                raise ParamError(f"{name}={value!r} has the wrong type: expected int")
            return int(value)
        return int(value)
    v = float(value)
    if not math.isfinite(v):
        raise ParamError(f"{name}={value!r} is not a finite number")
    return v


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)
