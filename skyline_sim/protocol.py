"""The thesis's Chapter 3 protocol, run in the simulator and tabulated in the thesis's layout.

    skyline-gimbal protocol --out runs/protocol [--short] [--only roll_test01 ...]

Nine estimation sequences in `hold` (servos at neutral, the camera moves with the base):
roll, pitch and mixed at test01/02/03, then the stabilise scenarios (`turning`, with the
fused estimate and again IMU-only). Each run leaves DIR/NAME.mcap and DIR/NAME.json (the
`evaluate` report); DIR/protocol.md holds the table (ours beside the thesis's numbers,
mean of roll and pitch RMSE as the thesis reports) and DIR/protocol.json everything.

`--short` cuts every run (20 s roll/pitch, 40 s mixed, 20 s turning) for CI; its numbers
are a smoke test, not the protocol's.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

SEQUENCES = [
    ("roll", "roll_test01", 125.0),
    ("roll", "roll_test02", 125.0),
    ("roll", "roll_test03", 125.0),
    ("pitch", "pitch_test01", 127.0),
    ("pitch", "pitch_test02", 127.0),
    ("pitch", "pitch_test03", 127.0),
    ("mixed", "mixed_test01", 960.0),
    ("mixed", "mixed_test02", 960.0),
    ("mixed", "mixed_test03", 960.0),
]
SHORT_S = {"roll": 20.0, "pitch": 20.0, "mixed": 40.0}

# Thesis Table "Average RMSE of roll and pitch angles (in radians)", the thesis.
THESIS = {
    "roll_test01": {"imu": 0.0121, "skyline": 0.0182, "ground": 0.0344, "fusion": 0.0090},
    "roll_test02": {"imu": 0.0147, "skyline": 0.0236, "ground": 0.0457, "fusion": 0.0126},
    "roll_test03": {"imu": 0.0162, "skyline": 0.0325, "ground": 0.0593, "fusion": 0.0152},
    "pitch_test01": {"imu": 0.0147, "skyline": 0.0196, "ground": 0.0325, "fusion": 0.0118},
    "pitch_test02": {"imu": 0.0174, "skyline": 0.0214, "ground": 0.0291, "fusion": 0.0139},
    "pitch_test03": {"imu": 0.0208, "skyline": 0.0241, "ground": None, "fusion": 0.0165},
    "mixed_test01": {"imu": 0.386, "skyline": 0.0713, "ground": 0.0674, "fusion": 0.0451},
    "mixed_test02": {"imu": 0.415, "skyline": 0.0651, "ground": None, "fusion": 0.0584},
    "mixed_test03": {"imu": 0.491, "skyline": 0.0742, "ground": None, "fusion": 0.0617},
}
CUES = ("imu", "skyline", "ground", "fusion")
TURNING_TARGET_RAD = 0.0052  # goal: camera level error RMS with fusion ≤ 0.3°


def mean_rmse(cue: dict | None) -> float | None:
    if cue is None:
        return None
    return 0.5 * (cue["roll_rmse_rad"] + cue["pitch_rmse_rad"])


def _run(name: str, scenario: str, out: Path, duration: float | None, params: dict | None):
    from firmware_app.app import build_param_table
    from skyline_sim.evaluate import evaluate_log
    from skyline_sim.hil import run_scenario
    from skyline_sim.scenario import load_scenario

    sc = load_scenario(scenario)
    sc = replace(sc, name=name)
    table = build_param_table()
    if params:
        table.apply_mapping(params, f"protocol {name}", "protocol")
    log = out / f"{name}.mcap"
    summ = run_scenario(sc, table, log, duration_s=duration)
    rep = evaluate_log(log)
    rep["realtime_factor"] = round(summ.realtime_factor, 3)
    rep["notes"] = summ.notes[-20:]
    (out / f"{name}.json").write_text(json.dumps(rep, indent=2) + "\n")
    return rep


def run_protocol(
    out: str | Path, short: bool = False, only: list[str] | None = None, progress=print
) -> dict[str, Any]:
    from skyline_sim.scenario import ScenarioError

    known = [seq for _, seq, _ in SEQUENCES] + ["turning"]
    unknown = [n for n in only or [] if n not in known]
    if unknown:  # a configuration error (the CLI's exit 2), before anything runs
        raise ScenarioError(f"unknown protocol run {unknown} (known: {', '.join(known)})")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {"short": short, "sequences": {}, "stabilise": {}}

    def save() -> None:  # after every run, so a long protocol leaves a table as it goes
        results["checks"] = checks(results)
        (out / "protocol.json").write_text(json.dumps(results, indent=2) + "\n")
        (out / "protocol.md").write_text(to_markdown(results))

    def sequence(kind: str, seq: str, full_s: float) -> None:
        dur = SHORT_S[kind] if short else None
        progress(f"{seq}_hold: {dur or full_s:.0f} s")
        rep = _run(seq, f"{seq}_hold", out, dur, None)
        est = rep["estimation"]
        row = {c: mean_rmse(est[c]) for c in CUES}
        row["failed"] = {c: (est[c]["failed"] if est[c] else None) for c in CUES}
        row["per_axis"] = est
        results["sequences"][seq] = row
        save()

    # The short sequences and the stabilise scenario first, the 960 s mixed runs last.
    for kind, seq, full_s in SEQUENCES:
        if kind != "mixed" and (not only or seq in only):
            sequence(kind, seq, full_s)
    if not only or "turning" in only:
        # IMU-only is the thesis's Madgwick (no velocity aiding); the velocity-aided IMU
        # alone is run too, so the vision's share of the result is visible.
        runs = (
            ("turning_fusion", None),
            ("turning_imu", {"FUS_VISION": 0, "AHRS_VEL_AID": 0}),
            ("turning_imu_vel", {"FUS_VISION": 0}),
        )
        for label, params in runs:
            progress(f"{label}")
            rep = _run(label, "turning", out, 20.0 if short else None, params)
            results["stabilise"][label] = rep["stabilization"]
            save()
    for kind, seq, full_s in SEQUENCES:
        if kind == "mixed" and (not only or seq in only):
            sequence(kind, seq, full_s)
    save()
    return results


def checks(results: dict) -> dict[str, Any]:
    """The issue's acceptance tests, evaluated on whatever was run."""
    c: dict[str, Any] = {}
    for seq, row in results["sequences"].items():
        th = THESIS[seq]["fusion"]
        f = row["fusion"]
        singles = [row[k] for k in ("imu", "skyline", "ground") if row[k] is not None]
        per_axis = row["per_axis"]["fusion"]
        c[seq] = {
            "fusion_half_thesis": f is not None
            and per_axis is not None
            and max(per_axis["roll_rmse_rad"], per_axis["pitch_rmse_rad"]) <= 0.5 * th,
            "fusion_le_each_cue": f is not None and all(f <= s for s in singles),
        }
    st = results["stabilise"]
    if "turning_fusion" in st and "turning_imu" in st:
        fu, im = st["turning_fusion"], st["turning_imu"]
        lf = max(fu["roll_rms_rad"], fu["pitch_rms_rad"])
        li = max(im["roll_rms_rad"], im["pitch_rms_rad"])
        c["turning"] = {
            "level_rms_rad": lf,
            "imu_only_rms_rad": li,
            "le_0.3deg": lf <= TURNING_TARGET_RAD,
            "3x_better": li >= 3 * lf,
        }
        if "turning_imu_vel" in st:
            iv = st["turning_imu_vel"]
            c["turning"]["imu_vel_rms_rad"] = max(iv["roll_rms_rad"], iv["pitch_rms_rad"])
    return c


def _fmt(v: float | None) -> str:
    return "—" if v is None else f"{v:.4f}"


def to_markdown(results: dict) -> str:
    lines = [
        "# Thesis Chapter 3 protocol in the HIL simulator"
        + (" (SHORT: smoke-test durations, not the protocol)" if results["short"] else ""),
        "",
        "Average RMSE of roll and pitch (rad), hold mode; ours / thesis. A run fails when",
        "its frame error exceeds 0.3 rad for more than half of it (marked ✗).",
        "",
        "| sequence | IMU (Madgwick) | skyline only | ground plane only | fusion | "
        "fusion ≤ ½ thesis | fusion ≤ each cue |",
        "|---|---|---|---|---|---|---|",
    ]
    order = [s for _, s, _ in SEQUENCES]
    for seq, row in sorted(results["sequences"].items(), key=lambda kv: order.index(kv[0])):
        th = THESIS[seq]
        cells = []
        for cue in CUES:
            mark = " ✗" if row["failed"].get(cue) else ""
            cells.append(f"{_fmt(row[cue])}{mark} / {_fmt(th[cue])}")
        chk = results["checks"].get(seq, {})
        lines.append(
            f"| {seq} | "
            + " | ".join(cells)
            + f" | {'yes' if chk.get('fusion_half_thesis') else 'NO'}"
            + f" | {'yes' if chk.get('fusion_le_each_cue') else 'NO'} |"
        )
    t = results["checks"].get("turning")
    if t:
        lines += [
            "",
            "Stabilise, `turning` (camera level error RMS, rad): "
            f"fusion {t['level_rms_rad']:.4f}, IMU-only {t['imu_only_rms_rad']:.4f}; "
            f"≤ 0.3° (0.0052): {'yes' if t['le_0.3deg'] else 'NO'}; "
            f"≥ 3× better than IMU-only: {'yes' if t['3x_better'] else 'NO'}.",
        ]
        if "imu_vel_rms_rad" in t:
            lines.append(
                f"The velocity-aided IMU alone (no vision): {t['imu_vel_rms_rad']:.4f}; "
                "IMU-only above is the thesis's Madgwick, not aided."
            )
    return "\n".join(lines) + "\n"
