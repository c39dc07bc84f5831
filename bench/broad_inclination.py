"""Our Madgwick on real IMU data (BROAD, 10 trials, measurement only), against ahrs'
Madgwick at the same beta, VQF (6D) and imufusion (Fusion AHRS, no magnetometer), all in
the same run.

Score: inclination RMSE (deg) over the `movement` samples: the angle between the
estimated and the optical reference's gravity direction in the sensor frame (BROAD's
reference is already aligned to the IMU; inclination ignores heading). All filters start
from the same accelerometer-levelled quaternion. Also: time per sample, ours against
ahrs' Madgwick.

    python bench/broad_inclination.py [--data ../shared/data/broad]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

from firmware_app.estimation.madgwick import PARAMS as AHRS_PARAMS
from firmware_app.estimation.madgwick import Madgwick

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "broad"
BETA = next(p.default for p in AHRS_PARAMS.params if p.name == "BETA")


def load(path: Path) -> dict:
    import h5py

    with h5py.File(path, "r") as f:
        return {
            "gyr": np.asarray(f["imu_gyr"], float),
            "acc": np.asarray(f["imu_acc"], float),
            "quat": np.asarray(f["opt_quat"], float),
            "movement": np.asarray(f["movement"], bool),
            "fs": float(f.attrs["sampling_rate"]),
        }


def up_in_sensor(q_wxyz: np.ndarray) -> np.ndarray:
    """World up (ENU z) in sensor coordinates, for quaternions sensor → world, (N, 4)."""
    w, x, y, z = q_wxyz.T
    # third row of R(q): R[2, :] = (2(xz - wy), 2(yz + wx), 1 - 2(x² + y²))
    return np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1)


def inclination_rmse_deg(q_est: np.ndarray, d: dict) -> float:
    ok = d["movement"] & np.all(np.isfinite(d["quat"]), axis=1) & np.all(np.isfinite(q_est), axis=1)
    a = up_in_sensor(q_est[ok])
    b = up_in_sensor(d["quat"][ok])
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))
    return float(np.sqrt(np.mean(ang**2)))


def q0_from_acc(acc: np.ndarray) -> np.ndarray:
    m = Madgwick()
    m.init_from_accel(np.asarray(acc[:10].mean(axis=0)))
    return m.state.q.copy()


def ours(d: dict) -> tuple[np.ndarray, float]:
    m = Madgwick()
    m.reset(q0_from_acc(d["acc"]))
    dt = 1.0 / d["fs"]
    out = np.empty((len(d["gyr"]), 4))
    gyr, acc = d["gyr"], d["acc"]
    t = time.perf_counter()
    for i in range(len(gyr)):
        m.update(gyr[i], acc[i], dt)
        out[i] = m.state.q
    return out, (time.perf_counter() - t) / len(gyr)


def ahrs_madgwick(d: dict) -> tuple[np.ndarray, float]:
    from ahrs.filters import Madgwick as AM

    f = AM(frequency=d["fs"], gain=BETA)
    q = q0_from_acc(d["acc"])
    out = np.empty((len(d["gyr"]), 4))
    gyr, acc = d["gyr"], d["acc"]
    t = time.perf_counter()
    for i in range(len(gyr)):
        q = f.updateIMU(q, gyr[i], acc[i])
        out[i] = q
    return out, (time.perf_counter() - t) / len(gyr)


def vqf6d(d: dict) -> tuple[np.ndarray, float]:
    from vqf import VQF

    v = VQF(1.0 / d["fs"])
    t = time.perf_counter()
    res = v.updateBatch(np.ascontiguousarray(d["gyr"]), np.ascontiguousarray(d["acc"]))
    return res["quat6D"], (time.perf_counter() - t) / len(d["gyr"])


def fusion(d: dict) -> tuple[np.ndarray, float]:
    import imufusion

    ahrs = imufusion.Ahrs()  # default settings (gain 0.5, acceleration rejection on)
    ahrs.set_sample_period(1.0 / d["fs"])
    gyr = np.degrees(d["gyr"])
    acc = d["acc"] / 9.80665
    out = np.empty((len(gyr), 4))
    t = time.perf_counter()
    for i in range(len(gyr)):
        ahrs.update_no_magnetometer(gyr[i], acc[i])
        out[i] = ahrs.get_quaternion()
    return out, (time.perf_counter() - t) / len(gyr)


FILTERS = {"ours": ours, "ahrs_madgwick": ahrs_madgwick, "vqf_6d": vqf6d, "imufusion": fusion}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default=str(DATA))
    a = ap.parse_args()
    files = sorted(Path(a.data).glob("*.hdf5"))
    if not files:
        print(f"no BROAD trials under {a.data}")
        return 1
    print(f"BROAD inclination RMSE (deg) over movement samples; Madgwick beta {BETA}")
    print(f"{'trial':<46}" + "".join(f"{k:>14}" for k in FILTERS))
    table = {k: [] for k in FILTERS}
    per_sample = {"ours": [], "ahrs_madgwick": []}
    for p in files:
        d = load(p)
        row = []
        for k, fn in FILTERS.items():
            q, t = fn(d)
            e = inclination_rmse_deg(q, d)
            table[k].append(e)
            row.append(e)
            if k in per_sample:
                per_sample[k].append(t)
        print(f"{p.stem:<46}" + "".join(f"{e:>14.3f}" for e in row))
    print(f"{'mean':<46}" + "".join(f"{np.mean(table[k]):>14.3f}" for k in FILTERS))
    ratio = np.mean(table["ours"]) / np.mean(table["ahrs_madgwick"])
    worst = max(o / r for o, r in zip(table["ours"], table["ahrs_madgwick"]))
    print(
        f"ours / ahrs Madgwick (same beta): mean {ratio:.4f}, worst trial {worst:.4f} "
        f"(target <= 1.05)"
    )
    to = statistics.median(per_sample["ours"]) * 1e6
    ta = statistics.median(per_sample["ahrs_madgwick"]) * 1e6
    print(f"per sample: ours {to:.1f} us, ahrs Madgwick {ta:.1f} us, ratio {to / ta:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
