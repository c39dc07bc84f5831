"""Scoring a flight log against the simulator's truth (and plotting it).

Per cue and axis: RMSE of the estimated camera roll/pitch against the true camera attitude
in the world frame (rad), with the thesis's failure rule (frame error above 0.3 rad for
more than half of the run). Stabilisation: RMS of the true camera attitude against its
setpoint. Truth is interpolated at each estimate's capture time.

The log is read through its index, topic by topic, into columns of floats (`LogColumns`),
never as one dict per message: an hour-long log (2.9 M messages) is scored in a few
hundred MB (bench/evaluate_memory.py). A damaged log is read by the recovery scan.
"""

from __future__ import annotations

import json
import math
from array import array
from pathlib import Path
from typing import Any

import numpy as np

from firmware_app.flightlog import LogReadResult, read_log

CUES = ("imu", "imu_vel", "skyline", "ground", "fusion")
FAIL_RAD = 0.3  # thesis, Table "Average RMSE": frame error > 0.3 rad over half the run
TRUTH_KEYS = (
    "t_ns",
    "cam_roll_rad",
    "cam_pitch_rad",
    "base_roll_rad",
    "base_pitch_rad",
    "joint_roll_rad",
    "joint_pitch_rad",
)
EST_KEYS = ("t_ns", "roll_rad", "pitch_rad", "valid")
LOOP_KEYS = (
    "t_ns",
    "setpoint_roll_rad",
    "setpoint_pitch_rad",
    "command.roll_rad",
    "command.pitch_rad",
    "servo.roll_rad",
    "servo.pitch_rad",
    "health",
)
# what the report and the plot read (flightlog.read_log, through the log's index)
COLUMNS = {
    "/sim/truth": TRUTH_KEYS,
    "/loop": LOOP_KEYS,
    **{f"/estimate/{c}": EST_KEYS for c in CUES},
}
LAST = ("/loop/stats",)  # only the last message is kept
TOPICS = (*COLUMNS, *LAST)


def _num(d: dict, key: str) -> float:
    """A field as a float (`a.b`: nested); missing or null → NaN, a bool → 0/1."""
    v: Any = d
    for k in key.split("."):
        v = v.get(k) if isinstance(v, dict) else None
        if v is None:
            return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


class LogColumns:
    """The report's fields of a log as float columns, read message by message."""

    def __init__(self, path: str | Path, columns=COLUMNS, last=LAST) -> None:
        self._spec = dict(columns)
        self._last_topics = set(last)
        self._reset()
        self.result: LogReadResult = read_log(path, (*self._spec, *last), self._add)

    def _reset(self) -> None:
        self._cols = {t: {k: array("d") for k in keys} for t, keys in self._spec.items()}
        self.last: dict[str, dict] = {}

    def _add(self, m) -> None:
        if m is None:  # the index failed part-way: the recovery scan starts again
            self._reset()
            return
        if m.topic in self._last_topics:
            self.last[m.topic] = m.data
            return
        for k, col in self._cols[m.topic].items():
            col.append(_num(m.data, k))

    def get(self, topic: str) -> dict[str, np.ndarray]:
        return {k: np.frombuffer(c, dtype=float) for k, c in self._cols.get(topic, {}).items()}

    def count(self, topic: str) -> int:
        c = self._cols.get(topic)
        return len(next(iter(c.values()))) if c else int(topic in self.last)


def _columns(src, topic: str) -> dict[str, np.ndarray]:
    """`topic`'s columns from LogColumns, or from a LogReadResult read whole."""
    if isinstance(src, LogColumns):
        return src.get(topic)
    msgs = src.topic(topic)
    return {k: np.array([_num(m.data, k) for m in msgs], float) for k in COLUMNS[topic]}


class EvaluateError(RuntimeError):
    pass


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _truth(src) -> dict[str, np.ndarray]:
    tr = _columns(src, "/sim/truth")
    if not len(tr["t_ns"]):
        raise EvaluateError("the log has no /sim/truth channel (only sim runs can be scored)")
    return tr


def cue_errors(src, cue: str, truth: dict[str, np.ndarray]):
    """(t, roll error, pitch error) of the cue's valid estimates within the truth's span;
    `src` is LogColumns or a LogReadResult."""
    c = _columns(src, f"/estimate/{cue}")
    ok = ~(c["valid"] == 0.0)  # a missing `valid` counts as valid
    if not ok.any():
        return None
    t = c["t_ns"][ok]
    keep = (t >= truth["t_ns"][0]) & (t <= truth["t_ns"][-1])
    t = t[keep]
    est_r = c["roll_rad"][ok][keep]
    est_p = c["pitch_rad"][ok][keep]
    tr_r = np.interp(t, truth["t_ns"], np.unwrap(truth["cam_roll_rad"]))
    tr_p = np.interp(t, truth["t_ns"], truth["cam_pitch_rad"])
    return t, _wrap(est_r - tr_r), _wrap(est_p - tr_p)


def level_errors(loops: dict[str, np.ndarray], truth: dict[str, np.ndarray]):
    """(roll, pitch) of the true camera against the loop's setpoint at each truth sample
    (a setpoint of zero when the log has no loop records)."""
    n = len(loops["t_ns"])
    sp_r = loops["setpoint_roll_rad"] if n else np.zeros(1)
    sp_p = loops["setpoint_pitch_rad"] if n else np.zeros(1)
    lt = loops["t_ns"] if n else truth["t_ns"][:1]
    spr = np.interp(truth["t_ns"], lt, sp_r)
    spp = np.interp(truth["t_ns"], lt, sp_p)
    return _wrap(truth["cam_roll_rad"] - spr), truth["cam_pitch_rad"] - spp


def evaluate_log(path: str | Path) -> dict[str, Any]:
    cols = LogColumns(path)
    res = cols.result
    if not res.count:
        raise EvaluateError(f"{path}: no readable messages ({res.summary()})")
    truth = _truth(cols)
    meta = res.metadata.get("run", {})
    loops = cols.get("/loop")
    n_loops = len(loops["t_ns"])
    duration = (truth["t_ns"][-1] - truth["t_ns"][0]) * 1e-9
    out: dict[str, Any] = {
        "scenario": meta.get("scenario", Path(path).stem),
        "duration_s": round(float(duration), 6),
        "estimation": {},
        "stabilization": {},
        "loop": {},
    }
    for cue in CUES:
        e = cue_errors(cols, cue, truth)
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
    lr, lp = level_errors(loops, truth)
    settle = truth["t_ns"] >= truth["t_ns"][0] + 1e9  # skip the first second (start-up)
    if not settle.any():
        settle[:] = True
    sr = float(np.sqrt(np.mean(lr[settle] ** 2)))
    sp = float(np.sqrt(np.mean(lp[settle] ** 2)))
    out["stabilization"] = {"roll_rms_rad": sr, "pitch_rms_rad": sp, "max_rms_rad": max(sr, sp)}
    stats = cols.last.get("/loop/stats")
    out["loop"] = {
        "ticks": int(stats["ticks"]) if stats else n_loops,
        "overruns": int(stats["overruns"]) if stats else 0,
    }
    if stats:
        out["loop"]["tasks"] = {
            t["name"]: {
                "calls": t["calls"],
                "overruns": t["overruns"],
                "run_us_median": round(t["run_us_median"], 1),
                "run_us_max": round(t["run_us_max"], 1),
            }
            for t in stats["tasks"]
        }
    if not res.complete:
        out["log_problem"] = res.summary()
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

    cols = LogColumns(path)
    res = cols.result
    truth = _truth(cols) if cols.count("/sim/truth") else None
    lp = cols.get("/loop")
    if truth is None and not len(lp["t_ns"]):
        raise EvaluateError(f"{path}: neither /sim/truth nor /loop: nothing to plot")
    t0 = truth["t_ns"][0] if truth is not None else lp["t_ns"][0]
    ts = (truth["t_ns"] - t0) * 1e-9 if truth is not None else None
    tl = (lp["t_ns"] - t0) * 1e-9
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
            c = cols.get(f"/estimate/{cue}")
            if len(c["t_ns"]):
                ax.plot((c["t_ns"] - t0) * 1e-9, np.degrees(c[f"{key}_rad"]), color=color,
                        lw=0.8, label=f"estimate: {cue}")  # fmt: skip
        if len(tl):
            sp = lp[f"setpoint_{key}_rad"]
            ax.plot(tl, np.degrees(sp), ":", color="tab:purple", lw=1, label="setpoint")
        ax.set_ylabel(f"{key} (deg)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=3)
    for what, style, label in (
        ("command", "-", "servo command"),
        ("servo", "--", "servo position"),
    ):
        for key in ("roll", "pitch"):
            v = lp[f"{what}.{key}_rad"]
            have = np.isfinite(v)
            if have.any():
                axes[2].plot(tl[have], np.degrees(v[have]), style, lw=0.9 if what == "command"
                             else 0.8, label=f"{key} {label}")  # fmt: skip
    if truth is not None:
        for key in ("roll", "pitch"):
            axes[2].plot(ts, np.degrees(truth[f"joint_{key}_rad"]), ":", lw=0.8,
                         label=f"{key} joint (truth)")  # fmt: skip
    axes[2].set_ylabel("servo (deg)")
    axes[2].grid(alpha=0.3)
    axes[2].legend(loc="upper right", fontsize=7, ncol=3)
    if len(tl):
        axes[3].step(tl, np.nan_to_num(lp["health"]).astype(int), where="post", lw=0.9)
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
