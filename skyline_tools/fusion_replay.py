"""Replay a flight log's IMU and vision cues through `Fusion`, offline, in seconds.

It reproduces the in-loop fusion of a sim log (same gyro calibration, same cue release
latency FUS_LAT_TICKS × 5 ms), so filter parameters can be tuned without re-rendering:

    python -m skyline_tools.fusion_replay runs/protocol_final/roll_test02.mcap [PF_SPAWN=0.1 ...]

Prints the fused roll and pitch RMSE (rad) against the simulator's truth.
"""

from __future__ import annotations

import bisect
import math
import sys
from dataclasses import replace

import numpy as np

from firmware_app.estimation.fusion import Fusion, FusionParams
from firmware_app.estimation.gyro_cal import GyroCalibrator, GyroCalParams
from firmware_app.estimation.particle_filter import PfParams
from firmware_app.flightlog import iter_records, read_log
from firmware_app.records import SkyObservation


def load(path: str):
    """The log's IMU samples, IMU level, cues and truth. A velocity-aided run (an
    autopilot on the link) logs the aided level as /estimate/imu_vel, which is the one
    the in-loop fusion used."""
    r = read_log(path)
    topics = ("/imu", "/estimate/imu", "/estimate/skyline", "/estimate/ground", "/sim/truth")
    data = [list(iter_records(r, t)) for t in topics]
    aided = {e["t_ns"]: e for e in iter_records(r, "/estimate/imu_vel")}
    if aided:
        data[1] = [aided.get(e["t_ns"], e) for e in data[1]]
    fits = [e["t_ns"] for e in iter_records(r, "/vision/line") if e.get("m") is not None]
    data.append(sorted(fits))
    refs = iter_records(r, "/vision/reference")
    data.append([(e["t_ns"], e["why"], e.get("roll_rad"), e.get("pitch_rad")) for e in refs])
    return data


def replay(data, pf: PfParams | None = None, fu: FusionParams | None = None, lat_ns=60_000_000):
    imu, est, sky, gnd, tr = data[:5]
    fit_ns = data[5] if len(data) > 6 else []
    refs = list(data[6]) if len(data) > 6 else []
    f = Fusion(pf or PfParams(), fu or FusionParams())
    rng = np.random.default_rng(0)
    cal = GyroCalibrator(GyroCalParams())
    cues = sorted(((s["t_ns"] + lat_ns, s) for s in sky + gnd), key=lambda x: x[0])
    ci, last, out = 0, None, []
    # A hand-over took the in-loop fused attitude at the last fitted frame (/vision/line)
    # as the new reference, for the frames from then on; the replay takes its own, and
    # those frames' skyline cues, which are the reference plus the change the skyline
    # measured (thesis eqs. 1-4: additive), move by the difference. So a change of the
    # filter is felt in the chain as it would be in the loop. (Logs without the reference
    # attitude replay the hand-overs as logged.)
    shifts: list[tuple[int, float, float]] = [(-1, 0.0, 0.0)]  # (from frame t_ns, roll, pitch)
    for m, e in zip(imu, est):
        t = m["t_ns"]
        if not cal.done and not cal.failed:
            cal.add(t, m["gyro_rad_s"], m["accel_m_s2"])
        g = np.asarray(m["gyro_rad_s"]) - cal.bias
        dt = 0.01 if last is None else (t - last) * 1e-9
        last = t
        aided = e.get("source") == "imu+vel"
        f.on_imu(t, g, dt, e["roll_rad"], e["pitch_rad"], e["yaw_rad"], rng, aided)
        while refs and refs[0][0] <= t:
            t_ref, why, ref_r, ref_p = refs.pop(0)
            k = bisect.bisect_left(fit_ns, t_ref) - 1  # the last fitted frame before it
            att = f.attitude_at(fit_ns[k]) if k >= 0 else None
            if why in ("initial", "imu"):
                shifts.append((t_ref, 0.0, 0.0))
            elif att is not None and ref_r is not None:
                shifts.append((t_ref, att[0] - ref_r, att[1] - ref_p))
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
    o = np.array(out)
    tt = np.array([x["t_ns"] for x in tr])
    roll = np.unwrap([x["cam_roll_rad"] for x in tr])
    pitch = np.array([x["cam_pitch_rad"] for x in tr])
    er = o[:, 1] - np.interp(o[:, 0], tt, roll)
    ep = o[:, 2] - np.interp(o[:, 0], tt, pitch)
    return math.sqrt(np.mean(er**2)), math.sqrt(np.mean(ep**2)), len(o)


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__)
        return 2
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
