"""A campaign file, read and expanded into runs.

    [campaign]
    name = "protocol"
    scenarios = ["roll_test01_hold", "turning"]   # names in skyline_sim/scenarios/ or paths
    seeds = 10                                     # 0..9, or a list [1, 5, 9]
    duration_s = 20.0                              # optional: every run this long

    [[variant]]                                    # optional; one empty variant if none
    name = "field"
    params = { FUS_VISION = 1 }                    # parameter overrides
    scenario = { "world.clouds" = 0.8 }            # scenario overrides, dotted keys

    [[metric]]
    name = "fusion_roll"
    path = "estimation.fusion.roll_rmse_rad"       # a number in the evaluate report

    [[goal]]
    metric = "fusion_roll"
    stat = "median"                                # median | p90 | mean | max | min
    max = 0.01                                     # and/or min
    scenario = "roll_test01_hold"                  # optional: the goal of one scenario
    # or relative: than = "skyline_mean", factor = 1.0  (metric <= factor × that metric)

Fault-suite campaigns name cases instead of scenarios (`faults = ["imu_silent", ...]` or
`faults = "all"`); each run is the case's scenario at that seed, scored by its check.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from skyline_sim.scenario import ScenarioError, parse_scenario, read_named_toml, read_scenario_file

STATS = ("median", "p90", "mean", "max", "min")


class CampaignError(ValueError):
    """A campaign file that cannot be run as written (exit code 2)."""


@dataclass(frozen=True)
class Metric:
    name: str
    path: str


@dataclass(frozen=True)
class Goal:
    metric: str
    stat: str = "median"
    max: float | None = None
    min: float | None = None
    scenario: str | None = None
    variant: str | None = None
    than: str | None = None  # relative: stat(metric) <= factor × stat(than), same group
    factor: float = 1.0


@dataclass(frozen=True)
class Variant:
    name: str = "default"
    params: dict = field(default_factory=dict)
    scenario: dict = field(default_factory=dict)


@dataclass(frozen=True)
class RunSpec:
    """One task: everything that determines its result, and its cache key."""

    scenario: str  # the scenario's name (for tables)
    scenario_data: dict  # the TOML tables, overrides applied
    source: str  # where the scenario came from
    seed: int
    variant: str
    params: dict
    fault_case: str | None = None

    def key(self, code_version: str) -> str:
        blob = json.dumps(
            [self.scenario_data, self.seed, self.params, self.fault_case, code_version],
            sort_keys=True,
            default=str,
        )
        return hashlib.sha256(blob.encode()).hexdigest()[:24]

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class Campaign:
    name: str
    runs: list[RunSpec]
    metrics: list[Metric]
    goals: list[Goal]
    source: str = ""
    kind: str = "scenario"  # scenario | faults


def _set_dotted(data: dict, key: str, value: Any, where: str) -> None:
    parts = key.split(".")
    if len(parts) < 2:
        raise CampaignError(f"{where}: scenario override {key!r} needs SECTION.KEY")
    d = data
    for p in parts[:-1]:
        nxt = d.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise CampaignError(f"{where}: scenario override {key!r}: {p} is not a table")
        d = nxt
    d[parts[-1]] = value


def _seeds(v: Any, where: str) -> list[int]:
    if isinstance(v, bool) or v is None:
        raise CampaignError(f"{where}: [campaign] seeds must be a count or a list of integers")
    if isinstance(v, int):
        if v < 1:
            raise CampaignError(f"{where}: [campaign] seeds must be >= 1")
        return list(range(v))
    if isinstance(v, list) and v and all(isinstance(s, int) and not isinstance(s, bool) for s in v):
        if len(set(v)) != len(v):
            raise CampaignError(f"{where}: [campaign] seeds repeat")
        return list(v)
    raise CampaignError(f"{where}: [campaign] seeds must be a count or a list of integers")


def _table(raw: Any, cls: type, where: str, what: str) -> Any:
    if not isinstance(raw, dict):
        raise CampaignError(f"{where}: [[{what}]] must be a table")
    known = set(cls.__dataclass_fields__)
    unknown = sorted(set(raw) - known)
    if unknown:
        raise CampaignError(
            f"{where}: [[{what}]] unknown key(s) {unknown} (known: {sorted(known)})"
        )
    try:
        return cls(**raw)
    except TypeError as e:
        raise CampaignError(f"{where}: [[{what}]]: {e}") from None


def load_campaign(path: str | Path) -> Campaign:
    """A campaign file by path, or by name in skyline_sim/campaigns/."""
    folder = Path(__file__).resolve().parents[1] / "campaigns"
    p, data = read_named_toml(path, folder, CampaignError, "campaign")
    return parse_campaign(data, str(p))


def parse_campaign(data: dict, where: str = "<campaign>") -> Campaign:
    unknown = sorted(set(data) - {"campaign", "variant", "metric", "goal"})
    if unknown:
        raise CampaignError(f"{where}: unknown table(s) {unknown}")
    head = data.get("campaign")
    if not isinstance(head, dict):
        raise CampaignError(f"{where}: no [campaign] table")
    allowed = {"name", "scenarios", "faults", "seeds", "duration_s"}
    bad = sorted(set(head) - allowed)
    if bad:
        raise CampaignError(f"{where}: [campaign] unknown key(s) {bad} (known: {sorted(allowed)})")
    name = str(head.get("name", Path(where).stem))
    seeds = _seeds(head.get("seeds", 1), where)
    variants = [_table(v, Variant, where, "variant") for v in data.get("variant", [])] or [
        Variant()
    ]
    if len({v.name for v in variants}) != len(variants):
        raise CampaignError(f"{where}: two [[variant]]s share a name")
    metrics = [_table(m, Metric, where, "metric") for m in data.get("metric", [])]
    goals = [_table(g, Goal, where, "goal") for g in data.get("goal", [])]
    names = {m.name for m in metrics}
    for g in goals:
        if g.metric not in names and not (head.get("faults") and g.metric in FAULT_METRICS):
            raise CampaignError(f"{where}: goal on unknown metric {g.metric!r}")
        if g.stat not in STATS:
            raise CampaignError(f"{where}: goal stat must be one of {STATS}, not {g.stat!r}")
        if g.max is None and g.min is None and g.than is None:
            raise CampaignError(f"{where}: goal on {g.metric} has neither max, min nor than")
        if g.than is not None and g.than not in names:
            raise CampaignError(f"{where}: goal compares with unknown metric {g.than!r}")
    if "faults" in head:
        if "scenarios" in head:
            raise CampaignError(f"{where}: [campaign] has both scenarios and faults")
        runs = _fault_runs(head["faults"], seeds, where)
        return Campaign(name, runs, [Metric(m, m) for m in FAULT_METRICS], goals, where, "faults")
    scen = head.get("scenarios")
    if not isinstance(scen, list) or not scen or not all(isinstance(s, str) for s in scen):
        raise CampaignError(f"{where}: [campaign] scenarios must be a non-empty list of names")
    if not metrics:
        raise CampaignError(f"{where}: no [[metric]]: nothing to aggregate")
    duration = head.get("duration_s")
    runs = []
    for s in scen:
        try:
            path, base = read_scenario_file(s)
        except ScenarioError as e:
            raise CampaignError(f"{where}: {e}") from None
        for v in variants:
            d = json.loads(json.dumps(base))  # a deep copy of plain TOML data
            for k, val in v.scenario.items():
                _set_dotted(d, k, val, where)
            if duration is not None:
                _set_dotted(d, "scenario.duration_s", float(duration), where)
            try:  # refuse a bad override before anything runs
                sc = parse_scenario(d, f"{path} ({v.name})")
            except ScenarioError as e:
                raise CampaignError(str(e)) from None
            for seed in seeds:
                runs.append(RunSpec(sc.name, d, str(path), seed, v.name, dict(v.params)))
    _check_params(variants, where)
    return Campaign(name, runs, metrics, goals, where)


FAULT_METRICS = ("passed", "recovery_s", "max_err_deg")


def _fault_runs(faults: Any, seeds: list[int], where: str) -> list[RunSpec]:
    from skyline_sim.fault_cases import CASES

    known = [c.name for c in CASES]
    names = known if faults == "all" else faults
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise CampaignError(f'{where}: [campaign] faults must be "all" or a list of case names')
    for n in names:
        if n not in known:
            raise CampaignError(f"{where}: unknown fault case {n!r} (known: {', '.join(known)})")
    return [
        RunSpec(n, {"fault_case": n}, "skyline_sim/fault_cases.py", seed, "default", {}, n)
        for n in names
        for seed in seeds
    ]


def _check_params(variants: list[Variant], where: str) -> None:
    from firmware_app.param_table import build_param_table

    for v in variants:
        try:
            build_param_table().apply_mapping(dict(v.params), f"variant {v.name}", "campaign")
        except Exception as e:  # ConfigError / ParamError: each problem named, exit 2
            why = "; ".join(getattr(e, "problems", [])) or str(e)
            raise CampaignError(f"{where}: variant {v.name!r}: {why}") from None
