"""Every fault, injected in a HIL run, with its documented response checked and its recovery
measured (`skyline-gimbal faults --table`).

Each case runs a short scenario: the vehicle rocks gently (sine roll ±5°, from 2 s) so that a
gimbal that stops stabilising shows it; the fault starts at `T_FAULT` and lasts
`duration_s` (0: a one-shot event such as a chip reset or a servo overload, whose effect
lasts until the firmware deals with it). The case then checks what docs/faults.md promises:
the health bits raised during the fault, the STATUSTEXT, and anything specific (servos
held, control on the IMU, log resumed...). It measures

- the max camera attitude error during the fault (max of |roll|, |pitch| against the
  setpoint, from the simulator's truth), and
- the recovery time: from the end of the fault (its start for a one-shot) until the health
  is back to its pre-fault value and the attitude error is back within its pre-fault band
  (max(2 × pre-fault p99, 0.5°)) for the rest of the run.

"Crashed" is an exception out of the loop; a case that fails its checks is reported with
the reasons, not hidden. Two faults happen before the loop exists (a corrupt config, a
missing model): their cases run the CLI or the app start-up and check the refusal or the
degraded start.
"""

from __future__ import annotations

import math
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from firmware_app.app import health_change_text
from skyline_sim.fault_cases import (
    CASES,
    SAMPLE_EVERY,
    T_FAULT,
    CaseResult,
    CaseRun,
    FaultCase,
    perf_s,
)

DEFAULT_SEED = 3


def _scenario(case: FaultCase, seed: int = DEFAULT_SEED) -> Any:
    from skyline_sim.scenario import parse_scenario

    faults = []
    if case.kind not in ("model_missing", "config_corrupt"):
        f = {"t_s": T_FAULT, "kind": case.kind, "duration_s": case.duration_s}
        f.update(dict(case.params))
        faults.append(f)
    return parse_scenario(
        {
            "scenario": {
                "name": f"fault_{case.name}",
                "duration_s": T_FAULT + case.duration_s + case.after_s,
                "seed": seed,
            },
            "motion": {
                "profile": "sine",
                "axis": "roll",
                "rate_deg_s": 6.0,
                "amplitude_deg": 5.0,
                "start_static_s": 3.0,
            },
            "vehicle": {"altitude_m": 120.0},
            "world": {"terrain": "mountains", "terrain_seed": 7, "clouds": 0.2},
            "camera": {"enabled": case.camera, "width": 320, "height": 240},
            "faults": faults,
        },
        f"fault suite {case.name}",
    )


class _Peer:
    """A ground station on the other end of a memory link: a heartbeat a second, and a
    note of each time it decodes a message from the gimbal."""

    def __init__(self, transport: Any) -> None:
        from pymavlink.dialects.v20 import common as mavlink

        self.tr = transport
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.mav.robust_parsing = True
        self.heard: list[float] = []
        self._next_hb = 0.0
        self._mavlink = mavlink

    def tick(self, t: float) -> None:
        m = self._mavlink
        if t >= self._next_hb:
            self._next_hb = t + 1.0
            hb = self.mav.heartbeat_encode(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self.tr.write(hb.pack(self.mav))
        data = self.tr.read(1 << 16)
        if data:
            for msg in self.mav.parse_buffer(data) or []:
                if msg.get_srcComponent() == 154:
                    self.heard.append(t)
                    break


def _run_hil(case: FaultCase, work: Path, seed: int = DEFAULT_SEED) -> CaseRun:
    from firmware_app.estimation import segmenter as seg_mod
    from skyline_sim.hil import run_scenario

    run = CaseRun(case)
    rows: list[tuple] = []
    peer = None
    mavlink = None
    if case.kind == "mavlink_loss":
        from firmware_app.telemetry.links import MemoryTransport

        mavlink, other = MemoryTransport.pair()
        peer = _Peer(other)
    seen = {"n": 0}

    def on_tick(tick: int, app: Any, world: Any) -> None:
        t = world.t_ns * 1e-9
        events, lost = app.status.events.since(seen["n"])
        seen["n"] += lost + len(events)
        run.messages.extend((t, e.text) for e in events)
        if peer is not None:
            peer.tick(t)
        if tick % SAMPLE_EVERY:
            return
        tr = world.truth_sample()
        er = math.degrees(abs(tr.cam_roll_rad - app.setpoint[0]))
        ep = math.degrees(abs(tr.cam_pitch_rad - app.setpoint[1]))
        cmd = app.status.command
        rows.append(
            (
                t,
                app.status.health,
                max(er, ep),
                app.status.control_source,
                bool(world.servos[0].torque),
                bool(world.servos[1].torque),
                cmd.roll_rad if cmd is not None else math.nan,
                cmd.pitch_rad if cmd is not None else math.nan,
            )
        )

    log_path = None
    if case.kind == "disk_full":
        run.log_dir = work / case.name
        run.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = run.log_dir / "run.mcap"
    saved_model = seg_mod.DEFAULT_MODEL
    if case.kind == "model_missing":
        seg_mod.DEFAULT_MODEL = work / "no_such_model.onnx"
    t0 = perf_s()
    try:
        run_scenario(_scenario(case, seed), log_path=log_path, on_tick=on_tick, mavlink=mavlink)
    except Exception as e:  # a crash is a result here: record it, never hide it
        run.crashed = f"{type(e).__name__}: {e}"
    finally:
        seg_mod.DEFAULT_MODEL = saved_model
    run.wall_s = perf_s() - t0
    if rows:
        cols = list(zip(*rows, strict=True))
        run.t = np.array(cols[0])
        run.health = np.array(cols[1], int)
        run.err_deg = np.array(cols[2])
        run.source = list(cols[3])
        run.torque = np.array([cols[4], cols[5]]).T
        run.cmd = np.array([cols[6], cols[7]]).T
    if peer is not None:
        run.peer_heard = peer.heard
    return run


def _score(run: CaseRun) -> CaseResult:
    case = run.case
    problems: list[str] = []
    t, h, e = run.t, run.health, run.err_deg
    if run.crashed or not len(t):
        return CaseResult(
            case.name,
            case.kind,
            case.response,
            "",
            None,
            None,
            True,
            [run.crashed or "no samples"],
            run.wall_s,
        )
    start = 0.0 if case.kind == "model_missing" else T_FAULT
    end = run.fault_end if case.duration_s > 0 else T_FAULT
    pre = run.window(3.5, start - 0.05)
    pre_h = int(h[pre][-1]) if pre.any() else 0
    band = max(2.0 * float(np.percentile(e[pre], 99)) if pre.any() else 0.0, 0.5)
    # during: the fault window (one-shot: until the flags clear again, at least 0.5 s)
    d_end = end if case.duration_s > 0 else T_FAULT + 0.5
    if case.duration_s == 0:
        later = np.nonzero((t > T_FAULT) & (h == pre_h))[0]
        after_fault = later[later > np.searchsorted(t, T_FAULT + 0.05)]
        if len(after_fault):
            d_end = max(d_end, float(t[after_fault[0]]))
    during = run.window(start, d_end)
    raised = int(np.bitwise_or.reduce(h[during])) if during.any() else 0
    if case.flags and (raised & case.flags) != case.flags:
        problems.append(
            f"flags {health_change_text(0, case.flags)} expected, saw "
            f"{health_change_text(0, raised) if raised else 'none'}"
        )
    texts = [(tm, s) for tm, s in run.messages if tm >= start - 0.01]
    if case.text and not any(case.text in s for _, s in texts):
        problems.append(f"no STATUSTEXT containing {case.text!r}")
    if case.recovers_with and not any(case.recovers_with in s for tm, s in texts if tm >= start):
        problems.append(f"no STATUSTEXT containing {case.recovers_with!r} after the fault")
    if case.check is not None:
        problems += case.check(run)
    max_err = float(e[during].max()) if during.any() else None
    recovery = None
    if case.kind != "model_missing":
        ok = (h == pre_h) & (e <= band)
        after = np.nonzero(t >= end)[0]
        bad_after = [i for i in after if not ok[i]]
        if not bad_after:
            recovery = 0.0
        elif bad_after[-1] + 1 < len(t):
            recovery = float(t[bad_after[-1] + 1] - end)
        else:
            problems.append("not recovered by the end of the run")
    flags = health_change_text(0, raised).replace("+", "") if raised else "none"
    if case.kind != "model_missing" and pre_h != 0:
        problems.append(f"unhealthy before the fault: {health_change_text(0, pre_h)}")
    return CaseResult(
        case.name,
        case.kind,
        case.response,
        flags,
        recovery,
        max_err,
        False,
        problems,
        run.wall_s,
        pre_health=pre_h,
    )


def _config_corrupt(case: FaultCase, work: Path) -> CaseResult:
    from skyline_sim.hil import cli_run_command

    bad = work / "corrupt.toml"
    bad.write_text('[params]\nCTL_SLEW = "fast"\nNO_SUCH = 1\n[params\n')
    t0 = perf_s()
    p = subprocess.run(
        cli_run_command(
            "hover",
            "--duration",
            "1",
            "--params",
            str(bad),
            "--log",
            str(work / "never.mcap"),
        ),
        capture_output=True,
        text=True,
        timeout=120,
    )
    problems = []
    if p.returncode != 2:
        problems.append(f"exit code {p.returncode}, expected 2")
    if "Traceback" in p.stderr:
        problems.append("a traceback instead of a message")
    if "corrupt.toml" not in p.stderr:
        problems.append("the message does not name the file")
    if (work / "never.mcap").exists():
        problems.append("a run started anyway")
    return CaseResult(
        case.name,
        case.kind,
        case.response,
        "—",
        None,
        None,
        p.returncode not in (0, 2) and "Traceback" in p.stderr,
        problems,
        perf_s() - t0,
        note=p.stderr.strip().splitlines()[-1] if p.stderr else "",
    )


def run_case(case: FaultCase, work: Path, seed: int = DEFAULT_SEED) -> CaseResult:
    """One case at `seed` (the world's and the app's generators; the table's runs use
    DEFAULT_SEED, a campaign many)."""
    if case.kind == "config_corrupt":
        return _config_corrupt(case, work)
    return _score(_run_hil(case, work, seed))


def _run_named(name: str, work: Path) -> CaseResult:
    """run_case by name (a worker process looks the case up: its check is a function)."""
    return run_case(next(c for c in CASES if c.name == name), work)


def _results(todo: list[FaultCase], work: Path, workers: int):
    """Each case's result as it completes: in this process, or in `workers` of their own."""
    if workers <= 1 or len(todo) <= 1:
        for c in todo:
            yield run_case(c, work)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(min(workers, len(todo)), mp_context=mp.get_context("spawn")) as pool:
        for f in as_completed([pool.submit(_run_named, c.name, work) for c in todo]):
            yield f.result()


def run_suite(
    only: list[str] | None = None, work: Path | None = None, progress=None, workers: int = 1
) -> list[CaseResult]:
    """Every case (or `only` these), in CASES' order. `workers` > 1 runs them in that many
    processes of their own: each case is a lockstep run of its own, seeded, so the results
    are the same (the suite's test uses 2 on a 2-core machine: 146 -> 101 s)."""
    names = [c.name for c in CASES]
    for n in only or []:
        if n not in names:
            raise ValueError(f"unknown fault case {n!r} (known: {', '.join(names)})")
    todo = [c for c in CASES if not only or c.name in only]
    tmp = None
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix="faults_")
        work = Path(tmp.name)
    out: dict[str, CaseResult] = {}
    try:
        for r in _results(todo, work, workers):
            out[r.name] = r
            if progress is not None:
                progress(r)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return [out[c.name] for c in todo]


def markdown_table(results: list[CaseResult]) -> str:
    lines = [
        "| fault | response | flags | STATUSTEXT | recovery (s) | max error during fault (°) "
        "| crashed | checks |",
        "|---|---|---|---|---|---|---|---|",
    ]
    texts = {c.name: c for c in CASES}
    for r in results:
        rec = "—" if r.recovery_s is None else f"{r.recovery_s:.2f}"
        if r.recovery_s is None and r.kind not in ("model_missing", "config_corrupt"):
            rec = "not recovered"
        err = "—" if r.max_err_deg is None else f"{r.max_err_deg:.2f}"
        chk = "pass" if r.passed else "FAIL: " + "; ".join(r.problems)
        c = texts.get(r.name)
        txt = " / ".join(f"`{t}`" for t in (c.text, c.recovers_with) if t) if c else ""
        lines.append(
            f"| {r.name} | {r.response} | {r.flags_seen} | {txt or '—'} | {rec} | {err} | "
            f"{'yes' if r.crashed else 'no'} | {chk} |"
        )
    return "\n".join(lines) + "\n"
