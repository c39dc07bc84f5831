"""The optical flow's speed scale (estimation/vel_aid.py FlowScale) against the truth, on a
sim log, by replaying the IMU path offline (issue 33).

The truth scale: in each window, the true non-gravity specific force across the body
(the accelerometer less gravity at the simulator's true camera attitude) regressed, with
an intercept, on the flow's turn model across the body (the logged flow velocity, held
from one result to the next, times the true turn rate, turned by the true level). Its
slope is the factor by which the flow's speed must be multiplied; an accelerometer that
the turn-rate model reproduced exactly gives 1.

The replay: the log's `/imu` samples and valid `/vision/flow` results (handed over at
their log times, as the vision front hands them over) through a fresh `ImuPath`, once
with FLOW_SCALE 0 and once with 1. The flow results are the run's own (computed on that
run's fused attitude), so this is open-loop: the skyline and the fusion are not in it.
Prints per window the truth scale, the filter's median scale and its σ, and the aided
level's RMSE against the truth under both settings, with their ratio.

    skyline-gimbal run --board sim --scenario turning_nofc --seed 2 --log runs/nofc2.mcap
    python bench/flow_scale_replay.py runs/nofc2.mcap [--window 10]
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from firmware_app.estimation import ground_flow, gyro_cal, madgwick  # noqa: E402
from firmware_app.estimation.geometry import euler_zyx_to_rotmat  # noqa: E402
from firmware_app.estimation.ground_flow import FlowResult  # noqa: E402
from firmware_app.estimation.madgwick import GRAVITY_M_S2  # noqa: E402
from firmware_app.imu_path import ImuPath  # noqa: E402
from firmware_app.logread import read_log  # noqa: E402
from firmware_app.records import ImuSample  # noqa: E402


def load(path: str):
    r = read_log(path, topics=["/imu", "/sim/truth", "/vision/flow"])
    if not r.complete:
        print(f"{path}: the log is incomplete ({r.problem}); using what was read")
    imu = list(r.topic("/imu"))
    truth = [m.data for m in r.topic("/sim/truth")]
    flows = [m for m in r.topic("/vision/flow") if m.data.get("valid")]
    if not imu or not truth or not flows:
        raise SystemExit(f"{path}: needs /imu, /sim/truth and valid /vision/flow (a sim log)")
    return imu, truth, flows


def truth_at(truth, t_ns: np.ndarray):
    tt = np.array([d["t_ns"] for d in truth])
    roll = np.interp(t_ns, tt, [d["cam_roll_rad"] for d in truth])
    pitch = np.interp(t_ns, tt, [d["cam_pitch_rad"] for d in truth])
    yaw_u = np.unwrap([d["cam_yaw_rad"] for d in truth])
    yaw = np.interp(t_ns, tt, yaw_u)
    rate = np.interp(t_ns, tt, np.gradient(yaw_u, tt * 1e-9))
    return roll, pitch, yaw, rate


def flow_in_heading(f: dict) -> np.ndarray:
    c, s = math.cos(f["heading_rad"]), math.sin(f["heading_rad"])
    return np.array([c * f["ve_m_s"] + s * f["vn_m_s"], -s * f["ve_m_s"] + c * f["vn_m_s"], 0.0])


def truth_scale(imu, truth, flows, window: float):
    """(window start, slope) per window: see the module's text."""
    t_ns = np.array([m.data["t_ns"] for m in imu])
    acc = np.array([m.data["accel_m_s2"] for m in imu], float)
    roll, pitch, yaw, rate = truth_at(truth, t_ns)
    arrive = np.array([m.log_time_ns for m in flows])
    vh = [flow_in_heading(m.data) for m in flows]
    lat_f, lat_m, t_s = [], [], []
    for i in range(len(t_ns)):
        j = int(np.searchsorted(arrive, t_ns[i], side="right")) - 1
        if j < 0:
            continue
        R = euler_zyx_to_rotmat(yaw[i], pitch[i], roll[i])
        f = acc[i] - R.T @ [0.0, 0.0, GRAVITY_M_S2]
        v = vh[j]
        a_h = np.array([-rate[i] * v[1], rate[i] * v[0], 0.0])
        a_b = euler_zyx_to_rotmat(0.0, pitch[i], roll[i]).T @ a_h
        lat_f.append(f[1])
        lat_m.append(a_b[1])
        t_s.append(t_ns[i] * 1e-9)
    lat_f, lat_m, t_s = np.array(lat_f), np.array(lat_m), np.array(t_s)
    out = []
    for a in np.arange(0.0, t_s.max(), window):
        m = (t_s >= a) & (t_s < a + window)
        if m.sum() < 50 or np.ptp(lat_m[m]) < 0.5:
            out.append((a, math.nan))  # too short, or too little turn to tell
            continue
        X = np.c_[lat_m[m], np.ones(m.sum())]
        out.append((a, float(np.linalg.lstsq(X, lat_f[m], rcond=None)[0][0])))
    return out


def replay(imu, truth, flows, scale: int, **flow_params):
    fp = replace(ground_flow.PARAMS.snapshot_class(), scale=scale, **flow_params)
    path = ImuPath(gyro_cal.PARAMS.snapshot_class(), lambda *a: None)
    path.set_params(madgwick.PARAMS.snapshot_class())
    t_ns = np.array([m.data["t_ns"] for m in imu])
    roll, pitch, _, _ = truth_at(truth, t_ns)
    j, rows = 0, []
    for i, m in enumerate(imu):
        d = m.data
        while j < len(flows) and flows[j].log_time_ns <= m.log_time_ns:
            f = flows[j].data
            fr = FlowResult(
                f["t_ns"], f["t0_ns"], f["t1_ns"], (f["ve_m_s"], f["vn_m_s"], f["vu_m_s"]),
                f["sd_m_s"], f["n"], f["rms_px"], True, "", f["heading_rad"],
                f["yaw_rate_err"], f["yaw_rate_sd"],
            )  # fmt: skip
            path.set_flow(fr, flows[j].log_time_ns, fp)
            j += 1
        u = path.on_sample(
            ImuSample(d["t_ns"], tuple(d["gyro_rad_s"]), tuple(d["accel_m_s2"])), None, None
        )
        if u is None:
            continue
        fs = path.flow_scale
        k, sd = (fs.k, fs.k_sd) if fs is not None and fs.updates else (math.nan, math.nan)
        rows.append(
            (
                d["t_ns"] * 1e-9,
                u.vel_aided,
                u.estimate.roll_rad - roll[i],
                u.estimate.pitch_rad - pitch[i],
                k,
                sd,
            )
        )
    return np.array(rows, float)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+")
    ap.add_argument("--window", type=float, default=10.0, help="window length (s)")
    a = ap.parse_args(argv)
    for path in a.logs:
        imu, truth, flows = load(path)
        ks = truth_scale(imu, truth, flows, a.window)
        off, on = replay(imu, truth, flows, 0), replay(imu, truth, flows, 1)
        print(f"{path}: {len(imu)} IMU samples, {len(flows)} valid flow results")
        print("   window   truth k   filter k (σ)   aided level RMSE, roll/pitch: as is | scaled")
        errs = []
        for w0, kt in ks:
            m0 = (off[:, 0] >= w0) & (off[:, 0] < w0 + a.window) & (off[:, 1] > 0)
            m1 = (on[:, 0] >= w0) & (on[:, 0] < w0 + a.window) & (on[:, 1] > 0)
            if not m1.any():
                continue
            kf, sdf = float(np.nanmedian(on[m1, 4])), float(np.nanmedian(on[m1, 5]))
            r0 = np.sqrt(np.mean(off[m0, 2:4] ** 2, axis=0)) if m0.any() else (math.nan,) * 2
            r1 = np.sqrt(np.mean(on[m1, 2:4] ** 2, axis=0))
            if math.isfinite(kt):
                errs.append(abs(kf - kt))
            print(
                f"  {w0:4.0f}-{w0 + a.window:<4.0f} {kt:7.3f}   {kf:7.3f} ({sdf:.3f})"
                f"   {r0[0]:.4f}/{r0[1]:.4f} | {r1[0]:.4f}/{r1[1]:.4f}"
            )
        m0, m1 = off[:, 1] > 0, on[:, 1] > 0
        r0 = np.sqrt(np.mean(off[m0, 2:4] ** 2, axis=0))
        r1 = np.sqrt(np.mean(on[m1, 2:4] ** 2, axis=0))
        print(
            f"  |filter k − truth k|: median {np.median(errs):.3f} over {len(errs)} windows; "
            f"aided level RMSE roll {r0[0]:.4f} → {r1[0]:.4f} ({r1[0] / r0[0]:.2f}×), "
            f"pitch {r0[1]:.4f} → {r1[1]:.4f} ({r1[1] / r0[1]:.2f}×)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
