"""Replay a flight log's IMU and vision cues through `Fusion`, offline, in seconds.

It reproduces the in-loop fusion of a sim log (same gyro calibration, same cue release
latency FUS_LAT_TICKS × 5 ms), so filter parameters can be tuned without re-rendering:

    python -m skyline_tools.fusion_replay runs/protocol_final/roll_test02.mcap [PF_SPAWN=0.1 ...]
    python -m skyline_tools.fusion_replay --contract [tests/data/fusion_contract]

Prints the fused roll and pitch RMSE (rad) against the simulator's truth.

`save_fixture` / `load_fixture` keep a log's replay inputs as a compact `.npz` (float32
angles and rates, int64 times): the fusion-contract test replays those of
`tests/data/fusion_contract/` (recorded by `bench/fusion_contract_record.py`).

From a log alone the replay is close to the loop, not identical: its gyro is the raw
sample less the boot calibration (the loop also removes the flow-learnt vertical offset
and Madgwick's in-flight bias), and a velocity-aided level enters without the aiding's
speed uncertainty. A run recorded with `FusionTap` (what the fixtures are) keeps every
IMU-side call the loop made to `Fusion.on_imu`, arguments and all, and the replay feeds
those; the cues come from the log, each released after the loop's vision latency.
"""

from __future__ import annotations

import bisect
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from firmware_app.estimation.fusion import Fusion, FusionParams
from firmware_app.estimation.gyro_cal import GyroCalibrator, GyroCalParams
from firmware_app.estimation.particle_filter import PfParams
from firmware_app.flightlog import iter_records, read_log
from firmware_app.records import SkyObservation


class FusionTap:
    """`run_scenario(..., on_tick=tap.on_tick)`: records every `Fusion.on_imu` call of the
    run (from the first tick's end on: the samples of tick 0 are not seen), for `load`."""

    def __init__(self) -> None:
        self.rows: list[dict] = []
        self._wrapped = False

    def on_tick(self, tick, app, world) -> None:
        if self._wrapped or getattr(app, "fusion", None) is None:
            return
        self._wrapped = True
        inner = app.fusion.on_imu

        def on_imu(t_ns, gyro, dt_s, roll, pitch, yaw, rng, aided=False, aided_sd=0.0, epoch=0):
            self.rows.append(
                {
                    "t_ns": int(t_ns),
                    "gyro_rad_s": tuple(float(g) for g in gyro),
                    "dt_s": float(dt_s),
                    "fusion_input": True,
                    "aided_sd": float(aided_sd),
                    "gyro_epoch": int(epoch),
                    "est": (float(roll), float(pitch), float(yaw), bool(aided)),
                }
            )
            return inner(t_ns, gyro, dt_s, roll, pitch, yaw, rng, aided, aided_sd, epoch)

        app.fusion.on_imu = on_imu


def load(path: str, tap: FusionTap | None = None):
    """The log's IMU samples, IMU level, cues and truth. A velocity-aided run (an
    autopilot on the link) logs the aided level as /estimate/imu_vel, which is the one
    the in-loop fusion used. With the run's `tap`, the IMU side is the fusion's own
    inputs instead."""
    r = read_log(path)
    topics = ("/imu", "/estimate/imu", "/estimate/skyline", "/estimate/ground", "/sim/truth")
    data = [list(iter_records(r, t)) for t in topics]
    aided = {e["t_ns"]: e for e in iter_records(r, "/estimate/imu_vel")}
    if aided:
        data[1] = [aided.get(e["t_ns"], e) for e in data[1]]
    fits = [e["t_ns"] for e in iter_records(r, "/vision/line") if e.get("m") is not None]
    data.append(sorted(fits))
    refs = iter_records(r, "/vision/reference")
    data.append(
        [
            (e["t_ns"], e["why"], e.get("roll_rad"), e.get("pitch_rad"), _entry(e.get("entry")))
            for e in refs
        ]
    )
    if tap is not None:
        data[0] = [{k: v for k, v in m.items() if k != "est"} for m in tap.rows]
        data[1] = [
            {
                "t_ns": m["t_ns"],
                "source": "imu+vel" if m["est"][3] else "imu",
                "roll_rad": m["est"][0],
                "pitch_rad": m["est"][1],
                "yaw_rad": m["est"][2],
            }
            for m in tap.rows
        ]
    return data


# 2: with the gyro's calibration epoch per IMU sample (ImuUpdate.gyro_epoch), which the
# fusion's fine stage needs; a version-1 fixture lacks it and is refused, not replayed as
# if the gyro's offset never changed
_FIXTURE_VERSION = 2


def _entry(key) -> int:
    """A hand-over's panorama entry (vision/front.py), -1 where it has none."""
    return -1 if key is None else int(key)


def save_fixture(data, path) -> None:
    """`load(path, tap)`'s output (the fusion's own IMU inputs: ValueError otherwise),
    compressed. Angles and rates as float32 (their rounding, 1e-8 rad at 0.3 rad, is far
    below every error the contract compares), times as int64 ns."""
    imu, est, sky, gnd, tr, fits, refs = data
    if not imu or not all(m.get("fusion_input") for m in imu):
        raise ValueError("a fixture holds the fusion's inputs: load the log with its FusionTap")

    def cue(rows):
        return {
            "t": np.array([c["t_ns"] for c in rows], np.int64),
            "rp": np.array([(c["roll_rad"], c["pitch_rad"]) for c in rows], np.float32).reshape(
                -1, 2
            ),
            "var": np.array([c["var_rad2"] for c in rows], np.float64),
        }

    s, g = cue(sky), cue(gnd)
    np.savez_compressed(
        path,
        version=np.array(_FIXTURE_VERSION),
        imu_t=np.array([m["t_ns"] for m in imu], np.int64),
        gyro=np.array([m["gyro_rad_s"] for m in imu], np.float32),
        dt=np.array([m["dt_s"] for m in imu], np.float32),
        aided_sd=np.array([m["aided_sd"] for m in imu], np.float32),
        gyro_epoch=np.array([m["gyro_epoch"] for m in imu], np.int32),
        est=np.array([(e["roll_rad"], e["pitch_rad"], e["yaw_rad"]) for e in est], np.float32),
        aided=np.array([e.get("source") == "imu+vel" for e in est], bool),
        sky_t=s["t"],
        sky_rp=s["rp"],
        sky_var=s["var"],
        gnd_t=g["t"],
        gnd_rp=g["rp"],
        gnd_var=g["var"],
        truth_t=np.array([x["t_ns"] for x in tr], np.int64),
        truth=np.array([(x["cam_roll_rad"], x["cam_pitch_rad"]) for x in tr], np.float32),
        fits=np.array(fits, np.int64),
        ref_t=np.array([r[0] for r in refs], np.int64),
        ref_why=np.array([r[1] for r in refs], str),
        ref_entry=np.array([r[4] if len(r) > 4 else -1 for r in refs], np.int64),
        ref_rp=np.array(
            [(np.nan if r[2] is None else r[2], np.nan if r[3] is None else r[3]) for r in refs],
            np.float64,
        ).reshape(-1, 2),
    )


def load_fixture(path):
    """What `load` returns, from a `save_fixture` file (ValueError: not one)."""
    try:
        z = np.load(path)
    except (OSError, ValueError, EOFError) as e:  # not an .npz (np.load's own errors)
        raise ValueError(f"{path}: not a fusion-replay fixture ({e})") from e
    if not hasattr(z, "files"):
        raise ValueError(f"{path}: not a fusion-replay fixture (a single array)")
    with z:
        if "version" not in z or int(z["version"]) != _FIXTURE_VERSION:
            raise ValueError(
                f"{path}: not a fusion-replay fixture of version {_FIXTURE_VERSION} (record "
                "it again: bench/fusion_contract_record.py)"
            )
        imu = [
            {
                "t_ns": int(t),
                "gyro_rad_s": g.astype(float),
                "dt_s": float(dt),
                "fusion_input": True,
                "aided_sd": float(sd),
                "gyro_epoch": int(ep),
            }
            for t, g, dt, sd, ep in zip(
                z["imu_t"], z["gyro"], z["dt"], z["aided_sd"], z["gyro_epoch"]
            )
        ]
        est = [
            {
                "t_ns": int(t),
                "source": "imu+vel" if ai else "imu",
                "roll_rad": float(e[0]),
                "pitch_rad": float(e[1]),
                "yaw_rad": float(e[2]),
            }
            for t, e, ai in zip(z["imu_t"], z["est"], z["aided"])
        ]

        def cue(name, source):
            return [
                {
                    "t_ns": int(t),
                    "source": source,
                    "roll_rad": float(rp[0]),
                    "pitch_rad": float(rp[1]),
                    "var_rad2": float(v),
                }
                for t, rp, v in zip(z[f"{name}_t"], z[f"{name}_rp"], z[f"{name}_var"])
            ]

        tr = [
            {"t_ns": int(t), "cam_roll_rad": float(x[0]), "cam_pitch_rad": float(x[1])}
            for t, x in zip(z["truth_t"], z["truth"])
        ]
        entries = z["ref_entry"] if "ref_entry" in z.files else np.full(len(z["ref_t"]), -1)
        refs = [
            (
                int(t),
                str(w),
                None if np.isnan(rp[0]) else float(rp[0]),
                None if np.isnan(rp[1]) else float(rp[1]),
                int(k),
            )
            for t, w, rp, k in zip(z["ref_t"], z["ref_why"], z["ref_rp"], entries)
        ]
        return [
            imu,
            est,
            cue("sky", "skyline"),
            cue("gnd", "ground"),
            tr,
            [int(t) for t in z["fits"]],
            refs,
        ]


def cue_rmse(data) -> dict[str, tuple[float, float, int]]:
    """Each single cue's (roll, pitch) RMSE against the truth, as the fusion received it:
    `imu` the IMU level (velocity-aided where the log's was), `skyline` the relative cue
    as measured (before the fusion removes its reference's offset), `ground` the
    ground-plane horizon. Only cues with samples."""
    est, sky, gnd, tr = data[1], data[2], data[3], data[4]
    out = {}
    for name, rows in (("imu", est), ("skyline", sky), ("ground", gnd)):
        if not rows:
            continue
        t = np.array([c["t_ns"] for c in rows], float)
        r, p = (np.array([c[k] for c in rows]) for k in ("roll_rad", "pitch_rad"))
        er, ep = _errors(tr, t, r, p)
        out[name] = (math.sqrt(np.mean(er**2)), math.sqrt(np.mean(ep**2)), len(rows))
    return out


def replay(data, pf: PfParams | None = None, fu: FusionParams | None = None, lat_ns=60_000_000):
    """The replayed fusion's (roll RMSE, pitch RMSE, estimates) against the truth."""
    o = replay_series(data, pf, fu, lat_ns)
    er, ep = _errors(data[4], o[:, 0], o[:, 1], o[:, 2])
    return math.sqrt(np.mean(er**2)), math.sqrt(np.mean(ep**2)), len(o)


def _errors(tr, t, roll, pitch) -> tuple[np.ndarray, np.ndarray]:
    tt = np.array([x["t_ns"] for x in tr])
    r_true = np.unwrap([x["cam_roll_rad"] for x in tr])
    p_true = np.array([x["cam_pitch_rad"] for x in tr])
    return roll - np.interp(t, tt, r_true), pitch - np.interp(t, tt, p_true)


def contract(data, **kw) -> dict[str, dict[str, float]]:
    """Per cue, its (roll, pitch) RMSE and the replayed fusion's on the same frames (the
    last fused estimate at each of the cue's frame times, as the gimbal had it then), so a cue
    that is valid only part of the time is compared where it is. `imu` is valid at every
    IMU sample, so its fusion figures are the fusion's overall ones."""
    o = replay_series(data, **kw)
    out = {}
    for name, (cr, cp, n) in cue_rmse(data).items():
        rows = data[1] if name == "imu" else data[2] if name == "skyline" else data[3]
        t = np.array([c["t_ns"] for c in rows], np.int64)
        # the last valid estimate at or before each frame, if within two IMU samples: where
        # the fusion had none (stale), it is not scored, as in the loop's evaluate report
        k = np.searchsorted(o[:, 0], t, side="right") - 1
        ok = (k >= 0) & (t - o[np.maximum(k, 0), 0] <= 20_000_000)
        t, k = t[ok], k[ok]
        er, ep = _errors(data[4], t.astype(float), o[k, 1], o[k, 2])
        out[name] = {
            "cue_roll": cr,
            "cue_pitch": cp,
            "fusion_roll": math.sqrt(np.mean(er**2)),
            "fusion_pitch": math.sqrt(np.mean(ep**2)),
            "n": n,
        }
    return out


def replay_series(
    data, pf: PfParams | None = None, fu: FusionParams | None = None, lat_ns=60_000_000
) -> np.ndarray:
    """The replayed fusion's valid estimates, rows of (t_ns, roll, pitch)."""
    imu, est, sky, gnd, tr = data[:5]
    fit_ns = data[5] if len(data) > 6 else []
    refs = list(data[6]) if len(data) > 6 else []
    f = Fusion(pf or PfParams(), fu or FusionParams())
    rng = np.random.default_rng(0)
    cal = GyroCalibrator(GyroCalParams())
    cues = sorted(((s["t_ns"] + lat_ns, s) for s in sky + gnd), key=lambda x: x[0])
    ci, last, out, epoch = 0, None, [], 0
    # A hand-over took the in-loop fused attitude at the last fitted frame (/vision/line)
    # as the new reference, for the frames from then on; the replay takes its own, and
    # those frames' skyline cues, which are the reference plus the change the skyline
    # measured (thesis eqs. 1-4: additive), move by the difference. So a change of the
    # filter is felt in the chain as it would be in the loop. (Logs without the reference
    # attitude replay the hand-overs as logged.) A return to a stored reference (the
    # panorama) takes that reference's shift back, and the replay's own offset of it.
    shifts: list[tuple[int, float, float]] = [(-1, 0.0, 0.0)]  # (from frame t_ns, roll, pitch)
    entry_shift: dict[int, tuple[float, float]] = {}
    entry_state: dict[int, tuple] = {}
    cur = -1
    for m, e in zip(imu, est):
        t = m["t_ns"]
        aided = e.get("source") == "imu+vel"
        if m.get("fusion_input"):  # the loop's own call (FusionTap)
            g, dt, sd = np.asarray(m["gyro_rad_s"]), m["dt_s"], m["aided_sd"]
            epoch = m["gyro_epoch"]
        else:
            if not cal.done and not cal.failed:
                epoch += cal.add(t, m["gyro_rad_s"], m["accel_m_s2"])
            g = np.asarray(m["gyro_rad_s"]) - cal.bias
            dt = 0.01 if last is None else (t - last) * 1e-9
            sd = 0.0
        last = t
        f.on_imu(t, g, dt, e["roll_rad"], e["pitch_rad"], e["yaw_rad"], rng, aided, sd, epoch)
        while refs and refs[0][0] <= t:
            t_ref, why, ref_r, ref_p, *rest = refs.pop(0)
            entry = rest[0] if rest else -1
            if cur >= 0:
                entry_state[cur] = f.ref.snapshot()
            cur = entry
            if why == "panorama":
                shifts.append((t_ref, *entry_shift.get(entry, (0.0, 0.0))))
                f.new_reference(why, entry_state.get(entry))
                continue
            k = bisect.bisect_left(fit_ns, t_ref) - 1  # the last fitted frame before it
            att = f.attitude_at(fit_ns[k]) if k >= 0 else None
            if why in ("initial", "imu"):
                shifts.append((t_ref, 0.0, 0.0))
            elif att is not None and ref_r is not None:
                shifts.append((t_ref, att[0] - ref_r, att[1] - ref_p))
            entry_shift[entry] = shifts[-1][1:]
            f.new_reference(why)
        batch = []
        while ci < len(cues) and cues[ci][0] <= t:
            s = cues[ci][1]
            ci += 1
            dr = dp = 0.0
            if s["source"] == "skyline":
                _, dr, dp = next(x for x in reversed(shifts) if x[0] <= s["t_ns"])
            batch.append(
                SkyObservation(
                    s["t_ns"],
                    s["source"],
                    s["roll_rad"] + dr,
                    s["pitch_rad"] + dp,
                    s["var_rad2"],
                    True,
                )
            )
        if batch:
            f.on_cues(batch, rng)
        e2 = f.estimate()
        if e2.valid:
            out.append((t, e2.roll_rad, e2.pitch_rad))
    if not out:
        raise ValueError("the replayed fusion gave no valid estimate")
    return np.array(out, float)


def contract_table(paths) -> str:
    """The fusion contract of each fixture as a Markdown table: per axis, the best single
    cue (on its own frames), its RMSE, the fusion's on the same frames, and the ratio."""
    rows = [
        "| run | axis | best cue | cue RMSE (mrad) | fusion (mrad) | ratio |",
        "|---|---|---|---|---|---|",
    ]
    for path in paths:
        res = contract(load_fixture(path))
        for axis in ("roll", "pitch"):
            best = min(res, key=lambda c: res[c][f"cue_{axis}"])
            c, f = res[best][f"cue_{axis}"], res[best][f"fusion_{axis}"]
            name = Path(path).stem
            rows.append(
                f"| {name} | {axis} | {best} | {c * 1e3:.3f} | {f * 1e3:.3f} | {f / c:.2f} |"
            )
    return "\n".join(rows)


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__)
        return 2
    if argv[0] == "--contract":  # --contract FIXTURE.npz ... (or a folder of them)
        paths = []
        for a in argv[1:] or ["tests/data/fusion_contract"]:
            pa = Path(a)
            paths += sorted(pa.glob("*.npz")) if pa.is_dir() else [pa]
        try:
            print(contract_table(paths))
        except (OSError, ValueError) as e:
            print(f"fusion replay: {e}", file=sys.stderr)
            return 2
        return 0
    pf, fu = PfParams(), FusionParams()
    for kv in argv[1:]:
        k, v = kv.split("=")
        grp, name = k.split("_", 1)
        if grp == "PF":
            pf = replace(pf, **{name.lower(): type(getattr(pf, name.lower()))(float(v))})
        else:
            fu = replace(fu, **{name.lower(): type(getattr(fu, name.lower()))(float(v))})
    r, p, n = replay(load(argv[0]), pf, fu)
    print(f"fusion replay: roll {r:.6f} pitch {p:.6f} rad RMSE over {n} estimates")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
