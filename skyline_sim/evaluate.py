"""Scoring a flight log against the simulator's truth (and plotting it).

Per cue and axis: RMSE of the estimated camera roll/pitch against the true camera attitude
in the world frame (rad), with the thesis's failure rule (frame error above 0.3 rad for
more than half of the run). Stabilisation: RMS of the true camera attitude against its
setpoint. Truth is interpolated at each estimate's capture time.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from firmware_app.flightlog import LogReadResult, read_log

CUES = ("imu", "imu_vel", "skyline", "ground", "fusion")
FAIL_RAD = 0.3  # thesis, Table "Average RMSE": frame error > 0.3 rad over half the run


class EvaluateError(RuntimeError):
    pass


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _truth(res: LogReadResult) -> dict[str, np.ndarray]:
    tr = res.topic("/sim/truth")
    if not tr:
        raise EvaluateError("the log has no /sim/truth channel (only sim runs can be scored)")
    keys = (
        "t_ns",
        "cam_roll_rad",
        "cam_pitch_rad",
        "base_roll_rad",
        "base_pitch_rad",
        "joint_roll_rad",
        "joint_pitch_rad",
    )
    return {k: np.array([m.data[k] for m in tr], dtype=float) for k in keys}


def cue_errors(res: LogReadResult, cue: str, truth: dict[str, np.ndarray]):
    msgs = [m.data for m in res.topic(f"/estimate/{cue}") if m.data.get("valid", True)]
    if not msgs:
        return None
    t = np.array([m["t_ns"] for m in msgs], dtype=float)
    keep = (t >= truth["t_ns"][0]) & (t <= truth["t_ns"][-1])
    t = t[keep]
    est_r = np.array([m["roll_rad"] for m in msgs])[keep]
    est_p = np.array([m["pitch_rad"] for m in msgs])[keep]
    tr_r = np.interp(t, truth["t_ns"], np.unwrap(truth["cam_roll_rad"]))
    tr_p = np.interp(t, truth["t_ns"], truth["cam_pitch_rad"])
    return t, _wrap(est_r - tr_r), _wrap(est_p - tr_p)


def evaluate_log(path: str | Path) -> dict[str, Any]:
    res = read_log(path)
    if not res.messages:
        raise EvaluateError(f"{path}: no readable messages ({res.summary()})")
    truth = _truth(res)
    meta = res.metadata.get("run", {})
    loops = res.topic("/loop")
    duration = (truth["t_ns"][-1] - truth["t_ns"][0]) * 1e-9
    out: dict[str, Any] = {
        "scenario": meta.get("scenario", Path(path).stem),
        "duration_s": round(float(duration), 6),
        "estimation": {},
        "stabilization": {},
        "loop": {},
    }
    n_truth = len(truth["t_ns"])
    for cue in CUES:
        e = cue_errors(res, cue, truth)
        if e is None:
            out["estimation"][cue] = None
            continue
        t, er, ep = e
        worst = np.maximum(np.abs(er), np.abs(ep))
        # A cue that did not report for a frame is counted as failing that frame.
        frames_bad = int(np.sum(worst > FAIL_RAD)) + max(
            0, int(round(duration * _rate(t))) - len(t)
        )
        out["estimation"][cue] = {
            "roll_rmse_rad": float(np.sqrt(np.mean(er**2))),
            "pitch_rmse_rad": float(np.sqrt(np.mean(ep**2))),
            # the thesis's table: the average of the roll and pitch RMSE
            "mean_rmse_rad": 0.5 * float(np.sqrt(np.mean(er**2)) + np.sqrt(np.mean(ep**2))),
            "failed": bool(frames_bad > 0.5 * max(len(t), 1)),
            "samples": len(t),
        }
    sp_r = np.array([m.data["setpoint_roll_rad"] for m in loops]) if loops else np.zeros(1)
    sp_p = np.array([m.data["setpoint_pitch_rad"] for m in loops]) if loops else np.zeros(1)
    lt = np.array([m.data["t_ns"] for m in loops], dtype=float) if loops else truth["t_ns"][:1]
    spr = np.interp(truth["t_ns"], lt, sp_r)
    spp = np.interp(truth["t_ns"], lt, sp_p)
    settle = truth["t_ns"] >= truth["t_ns"][0] + 1e9  # skip the first second (start-up)
    if not settle.any():
        settle[:] = True
    sr = float(np.sqrt(np.mean(_wrap(truth["cam_roll_rad"] - spr)[settle] ** 2)))
    sp = float(np.sqrt(np.mean((truth["cam_pitch_rad"] - spp)[settle] ** 2)))
    out["stabilization"] = {"roll_rms_rad": sr, "pitch_rms_rad": sp, "max_rms_rad": max(sr, sp)}
    stats = res.topic("/loop/stats")
    out["loop"] = {
        "ticks": int(stats[-1].data["ticks"]) if stats else len(loops),
        "overruns": int(stats[-1].data["overruns"]) if stats else 0,
    }
    if stats:
        out["loop"]["tasks"] = {
            t["name"]: {
                "calls": t["calls"],
                "overruns": t["overruns"],
                "run_us_median": round(t["run_us_median"], 1),
                "run_us_max": round(t["run_us_max"], 1),
            }
            for t in stats[-1].data["tasks"]
        }
    if not res.complete:
        out["log_problem"] = res.summary()
    _ = n_truth
    return out


def _rate(t: np.ndarray) -> float:
    if len(t) < 2:
        return 0.0
    return (len(t) - 1) / ((t[-1] - t[0]) * 1e-9)


def plot_log(path: str | Path, out_png: str | Path) -> None:
    """Roll and pitch (the estimates, the setpoint, and the truth when the log has it),
    the servo commands against the servos' positions, and the health flags. A log
    recorded on hardware has no /sim/truth: it plots without it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = read_log(path)
    truth = _truth(res) if res.topic("/sim/truth") else None
    loops = [m.data for m in res.topic("/loop")]
    if truth is None and not loops:
        raise EvaluateError(f"{path}: neither /sim/truth nor /loop: nothing to plot")
    t0 = truth["t_ns"][0] if truth is not None else loops[0]["t_ns"]
    ts = (truth["t_ns"] - t0) * 1e-9 if truth is not None else None
    tl = (np.array([m["t_ns"] for m in loops], float) - t0) * 1e-9
    fig, axes = plt.subplots(4, 1, figsize=(11, 10), sharex=True,
                             gridspec_kw={"height_ratios": [3, 3, 3, 1]})  # fmt: skip
    for ax, key in ((axes[0], "roll"), (axes[1], "pitch")):
        if truth is not None:
            ax.plot(ts, np.degrees(truth[f"cam_{key}_rad"]), "k", lw=1.2, label="camera (truth)")
            ax.plot(ts, np.degrees(truth[f"base_{key}_rad"]), color="0.7", lw=1,
                    label="vehicle (truth)")  # fmt: skip
        for cue, color in (
            ("imu", "tab:blue"),
            ("skyline", "tab:green"),
            ("ground", "tab:brown"),
            ("fusion", "tab:red"),
        ):
            msgs = res.topic(f"/estimate/{cue}")
            if msgs:
                t = (np.array([m.data["t_ns"] for m in msgs]) - t0) * 1e-9
                ax.plot(t, np.degrees([m.data[f"{key}_rad"] for m in msgs]), color=color,
                        lw=0.8, label=f"estimate: {cue}")  # fmt: skip
        if loops:
            sp = [m.get(f"setpoint_{key}_rad") for m in loops]
            sp = np.array([np.nan if v is None else v for v in sp], float)
            ax.plot(tl, np.degrees(sp), ":", color="tab:purple", lw=1, label="setpoint")
        ax.set_ylabel(f"{key} (deg)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=3)
    cmd = [(t, m["command"]) for t, m in zip(tl, loops) if m.get("command")]
    if cmd:
        t = np.array([c[0] for c in cmd])
        for key in ("roll", "pitch"):
            axes[2].plot(t, np.degrees([c[1][f"{key}_rad"] for c in cmd]), lw=0.9,
                         label=f"{key} servo command")  # fmt: skip
    srv = [(t, m["servo"]) for t, m in zip(tl, loops) if m.get("servo")]
    if srv:
        t = np.array([c[0] for c in srv])
        for key in ("roll", "pitch"):
            axes[2].plot(t, np.degrees([c[1][f"{key}_rad"] for c in srv]), "--", lw=0.8,
                         label=f"{key} servo position")  # fmt: skip
    if truth is not None:
        for key in ("roll", "pitch"):
            axes[2].plot(ts, np.degrees(truth[f"joint_{key}_rad"]), ":", lw=0.8,
                         label=f"{key} joint (truth)")  # fmt: skip
    axes[2].set_ylabel("servo (deg)")
    axes[2].grid(alpha=0.3)
    axes[2].legend(loc="upper right", fontsize=7, ncol=3)
    if loops:
        axes[3].step(tl, [int(m.get("health") or 0) for m in loops], where="post", lw=0.9)
    axes[3].set_ylabel("health flags")
    axes[3].set_xlabel("time (s)")
    axes[3].grid(alpha=0.3)
    meta = res.metadata.get("run", {})
    what = meta.get("scenario") or meta.get("board") or Path(path).stem
    note = "" if truth is not None else ", no truth: a hardware log"
    fig.suptitle(f"{what} (seed {meta.get('seed', '?')}{note})")
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def dumps(report: dict[str, Any]) -> str:
    return json.dumps(report, indent=2, allow_nan=False, default=_nan_safe)


def _nan_safe(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return str(v)
