"""One campaign run, as a worker does it: the scenario in lockstep into a log on the
worker's disk, the log scored (`skyline_sim.evaluate`) and hashed (`skyline_sim.logdigest`);
only that JSON comes back, so the object store holds kilobytes, not frames.

A run that raises is a result too (`ok: false` with its traceback): it never stops the
campaign. The run is the one `skyline-gimbal run --board sim --scenario S --seed N` makes
with the variant's parameters in a `--params` file, record for record.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import traceback
from pathlib import Path
from typing import Any

from firmware_app.clock import perf_ns


def run_task(spec: dict, pid_dir: str | None = None, keep_log: str | None = None) -> dict:
    """Run one RunSpec (as a dict). `pid_dir`: write this process's pid there while the
    run lasts (the campaign tests kill a worker through it). `keep_log`: copy the log
    here (a path on the worker's filesystem)."""
    from skyline_sim.headless import headless_gl

    headless_gl()
    t0 = perf_ns()
    pid_file = None
    if pid_dir:
        pid_file = Path(pid_dir) / f"{os.getpid()}-{spec['scenario']}-{spec['seed']}"
        pid_file.write_text(str(os.getpid()))
    out: dict[str, Any] = {"ok": False, "pid": os.getpid(), "host": os.uname().nodename}
    try:
        if spec.get("fault_case"):
            out.update(_fault_run(spec))
        else:
            out.update(_scenario_run(spec, keep_log))
        out["ok"] = True
    except Exception as e:  # recorded, never raised: one failing run is one failed row
        out["error"] = f"{type(e).__name__}: {e}"
        out["traceback"] = traceback.format_exc()
    finally:
        if pid_file is not None:
            pid_file.unlink(missing_ok=True)
    out["wall_s"] = (perf_ns() - t0) * 1e-9
    return out


def scenario_and_table(spec: dict):
    """The run's scenario and parameter table. run_scenario applies the scenario's
    [params] on top of the table, so a variant's value for a parameter the scenario also
    sets goes into the scenario's too: the variant's wins."""
    from dataclasses import replace

    from firmware_app.param_table import build_param_table
    from skyline_sim.scenario import parse_scenario

    sc = parse_scenario(spec["scenario_data"], spec["source"])
    table = build_param_table()
    if spec["params"]:
        table.apply_mapping(dict(spec["params"]), "campaign variant", "config")
        sc = replace(sc, params=tuple({**dict(sc.params), **dict(spec["params"])}.items()))
    return sc, table


def _scenario_run(spec: dict, keep_log: str | None) -> dict:
    from skyline_sim.evaluate import evaluate_log
    from skyline_sim.hil import run_scenario
    from skyline_sim.logdigest import digest_log, overall

    sc, table = scenario_and_table(spec)
    work = Path(tempfile.mkdtemp(prefix="campaign-"))
    try:
        log = work / "run.mcap"
        run_scenario(sc, table, log, seed=spec["seed"])
        report = evaluate_log(log)
        digests = digest_log(log)
        if keep_log:
            Path(keep_log).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(log, keep_log)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {"report": report, "digests": digests, "digest": overall(digests)}


def _fault_run(spec: dict) -> dict:
    from skyline_sim.fault_cases import CASES
    from skyline_sim.fault_suite import run_case

    case = next(c for c in CASES if c.name == spec["fault_case"])
    work = Path(tempfile.mkdtemp(prefix="campaign-fault-"))
    try:
        r = run_case(case, work, seed=spec["seed"])
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {
        "report": {
            "passed": float(r.passed),
            "recovery_s": r.recovery_s,
            "max_err_deg": r.max_err_deg,
            "problems": list(r.problems),
            "flags_seen": r.flags_seen,
        }
    }
