"""A campaign's summary: per scenario (and variant) and metric the median, p90 and a 95 %
bootstrap confidence interval of the median, each goal's pass or fail with its margin,
and a box plot per metric.

The bootstrap resamples the runs 2000 times with a fixed generator, so a table is
reproducible from its runs. A run that failed, or whose report lacks the metric (a cue
that never ran), counts as missing for that metric and is counted in the table; it is
never replaced by a number.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from skyline_sim.campaign.spec import Campaign, Goal

N_BOOT = 2000


def metric_value(report: dict | None, path: str) -> float | None:
    v: object = report
    for part in path.split("."):
        if not isinstance(v, dict) or part not in v:
            return None
        v = v[part]
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)) and math.isfinite(v):
        return float(v)
    return None


def stat(values: list[float], name: str) -> float:
    a = np.asarray(values, dtype=float)
    return {
        "median": lambda: float(np.median(a)),
        "p90": lambda: float(np.percentile(a, 90)),
        "mean": lambda: float(a.mean()),
        "max": lambda: float(a.max()),
        "min": lambda: float(a.min()),
    }[name]()


def bootstrap_ci(values: list[float], level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """The percentile bootstrap interval of the median."""
    a = np.asarray(values, dtype=float)
    if len(a) < 2:
        return (float(a[0]), float(a[0])) if len(a) else (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    meds = np.median(a[rng.integers(0, len(a), (N_BOOT, len(a)))], axis=1)
    lo, hi = np.percentile(meds, [100 * (1 - level) / 2, 100 * (1 + level) / 2])
    return float(lo), float(hi)


def summarise(camp: Campaign, records: list[dict]) -> dict:
    """{"groups": [...], "goals": [...]}: one group per (scenario, variant)."""
    groups: dict[tuple[str, str], dict] = {}
    for rec in records:
        s = rec["spec"]
        g = groups.setdefault(
            (s["scenario"], s["variant"]),
            {"scenario": s["scenario"], "variant": s["variant"], "runs": 0, "failed": 0,
             "metrics": {m.name: [] for m in camp.metrics}, "errors": []},
        )  # fmt: skip
        g["runs"] += 1
        if not rec.get("ok"):
            g["failed"] += 1
            g["errors"].append(f"seed {s['seed']}: {rec.get('error', '?')}")
            continue
        for m in camp.metrics:
            v = metric_value(rec.get("report"), m.path)
            if v is not None:
                g["metrics"][m.name].append(v)
    out = []
    for g in groups.values():
        stats = {}
        for name, vals in g["metrics"].items():
            if not vals:
                stats[name] = {"n": 0}
                continue
            lo, hi = bootstrap_ci(vals)
            stats[name] = {
                "n": len(vals),
                "median": stat(vals, "median"),
                "p90": stat(vals, "p90"),
                "ci95": [lo, hi],
                "values": vals,
            }
        out.append({**{k: g[k] for k in ("scenario", "variant", "runs", "failed", "errors")},
                    "stats": stats})  # fmt: skip
    goals = [_check(goal, out) for goal in camp.goals]
    return {"groups": out, "goals": [x for xs in goals for x in xs]}


def _check(goal: Goal, groups: list[dict]) -> list[dict]:
    res = []
    for g in groups:
        if goal.scenario is not None and g["scenario"] != goal.scenario:
            continue
        if goal.variant is not None and g["variant"] != goal.variant:
            continue
        st = g["stats"].get(goal.metric, {"n": 0})
        row = {"scenario": g["scenario"], "variant": g["variant"], "metric": goal.metric,
               "stat": goal.stat, "max": goal.max, "min": goal.min, "than": goal.than,
               "factor": goal.factor}  # fmt: skip
        if goal.than is not None:
            other = g["stats"].get(goal.than, {"n": 0})
            if not other.get("n"):
                continue  # the other cue never ran here (e.g. ground below 300 m): no goal
            row["max"] = goal.factor * stat(other["values"], goal.stat)
        if not st.get("n"):
            res.append({**row, "value": None, "passed": False, "margin": None,
                        "why": "no run gave this metric"})  # fmt: skip
            continue
        v = stat(st["values"], goal.stat)
        margins = []
        if row["max"] is not None:
            margins.append(row["max"] - v)
        if goal.min is not None:
            margins.append(v - goal.min)
        margin = min(margins)
        passed = margin >= 0 and g["failed"] == 0
        why = "" if g["failed"] == 0 else f"{g['failed']} run(s) failed"
        res.append({**row, "value": v, "passed": passed, "margin": margin, "why": why})
    return res


def _fmt(v: float | None) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    a = abs(v)
    return f"{v:.3g}" if a >= 1e-3 or a == 0 else f"{v:.2e}"


def markdown(camp: Campaign, summary: dict, command: str, machine: str, date: str) -> str:
    lines = [
        f"# Campaign `{camp.name}`",
        "",
        f"Regenerate: `{command}`  ",
        f"Date: {date}. Machine: {machine}.  ",
        "Each cell: median [95 % bootstrap CI of the median] · p90 (n runs).",
        "",
    ]
    names = [m.name for m in camp.metrics]
    multi = len({g["variant"] for g in summary["groups"]}) > 1
    head = ["scenario"] + (["variant"] if multi else []) + ["runs"] + names
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g in summary["groups"]:
        cells = [g["scenario"]] + ([g["variant"]] if multi else [])
        cells.append(str(g["runs"]) + (f" ({g['failed']} failed)" if g["failed"] else ""))
        for n in names:
            st = g["stats"][n]
            if not st.get("n"):
                cells.append("—")
                continue
            lo, hi = st["ci95"]
            cells.append(f"{_fmt(st['median'])} [{_fmt(lo)}, {_fmt(hi)}] · {_fmt(st['p90'])}"
                         f" ({st['n']})")  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    if summary["goals"]:
        lines += ["", "## Goals", "", "| scenario | metric | goal | value | margin | |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
        for r in summary["goals"]:
            rel = f" ({_fmt(r['factor'])}× {r['than']})" if r.get("than") else ""
            bound = " and ".join(
                ([f"≤ {_fmt(r['max'])}{rel}"] if r["max"] is not None else [])
                + ([f"≥ {_fmt(r['min'])}"] if r["min"] is not None else [])
            )
            verdict = "pass" if r["passed"] else "FAIL" + (f" ({r['why']})" if r["why"] else "")
            lines.append(
                f"| {r['scenario']} | {r['metric']} | {r['stat']} {bound} | {_fmt(r['value'])} "
                f"| {_fmt(r['margin'])} | {verdict} |"
            )
    errs = [(g["scenario"], e) for g in summary["groups"] for e in g["errors"]]
    if errs:
        lines += ["", "## Failed runs", ""] + [f"- {s}, {e}" for s, e in errs]
    return "\n".join(lines) + "\n"


def box_plots(camp: Campaign, summary: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for m in camp.metrics:
        data = [(g["scenario"] + (f"\n{g['variant']}" if g["variant"] != "default" else ""),
                 g["stats"][m.name].get("values", [])) for g in summary["groups"]]  # fmt: skip
        data = [(lbl, v) for lbl, v in data if v]
        if not data:
            continue
        fig, ax = plt.subplots(figsize=(max(4, 0.9 * len(data) + 2), 4))
        ax.boxplot([v for _, v in data], tick_labels=[lbl for lbl, _ in data])
        ax.set_title(f"{camp.name}: {m.name} ({m.path})")
        ax.tick_params(axis="x", labelrotation=45, labelsize=7)
        fig.tight_layout()
        p = out / f"box_{m.name}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def write_outputs(camp: Campaign, records: list[dict], out: Path, command: str, machine: str,
                  date: str) -> dict:  # fmt: skip
    summary = summarise(camp, records)
    (out / "campaign.json").write_text(
        json.dumps(
            {
                "campaign": camp.name,
                "source": camp.source,
                "command": command,
                "date": date,
                "machine": machine,
                "runs": records,
                "summary": summary,
            },
            indent=1,
            default=str,
        )  # fmt: skip
    )
    (out / "campaign.md").write_text(markdown(camp, summary, command, machine, date))
    box_plots(camp, summary, out)
    return summary
