"""Allan deviation of the emulated BNO055 against its datasheet and a real MEMS IMU at rest
(docs/results/calibration.md).

- Emulator: skyline_sim/devices/bno055.py at rest (level, no motion), read back through its
  registers as the driver reads them (16-bit quantised), --hours of 100 Hz samples.
- Datasheet (BST-BNO055-DS000 table 0-1/0-2): gyro noise density 0.014 °/s/√Hz,
  accelerometer 150 µg/√Hz; it gives no bias instability.
- BROAD (../shared/data/broad, measurement only): the still stretches of its trials (gyro
  norm below 0.02 rad/s and the accelerometer within 0.3 m/s² of its mean, at least
  `--min-still` s), each its own Allan curve up to a third of its length; BROAD's IMU is a
  MEMS IMU of a higher grade than the BNO055 (its noise is printed beside it).

Noise density is read at τ = 1 s on the white-noise slope: σ(τ)·√τ is the random walk
coefficient N, and a datasheet's noise density (the square root of the one-sided power
spectral density) is √2·N. Bias instability is the curve's minimum / 0.664 (IEEE Std
952). Prints the numbers and the ratios to the datasheet, and writes the plot to --out.

    python bench/allan_imu.py --hours 1 --out docs/results/allan_imu.png
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DATASHEET = {"gyro": 0.014 * math.pi / 180.0, "accel": 150e-6 * 9.80665}  # per √Hz, SI
UNITS = {"gyro": ("°/s", 180.0 / math.pi), "accel": ("mg", 1e3 / 9.80665)}


def allan(x: np.ndarray, rate: float, taus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Overlapping Allan deviation of a rate signal x (n, 3) per axis, at cluster times
    `taus` that fit at least 3 times in the record; (taus used, adev (k, 3))."""
    theta = np.cumsum(x, axis=0) / rate
    n = len(theta)
    out_t, out_a = [], []
    for tau in taus:
        m = int(round(tau * rate))
        if m < 1 or 2 * m >= n // 1.5:
            continue
        d = theta[2 * m :] - 2 * theta[m:-m] + theta[: -2 * m]
        out_t.append(m / rate)
        out_a.append(np.sqrt(np.mean(d**2, axis=0) / (2.0 * (m / rate) ** 2)))
    return np.array(out_t), np.array(out_a)


def emulator_still(hours: float, seed: int) -> dict[str, np.ndarray]:
    from firmware_app.drivers import bno055_registers as R
    from skyline_sim.devices.bno055 import Bno055Emulator

    chip = Bno055Emulator(np.random.default_rng(seed))
    chip.write_reg(R.OPR_MODE, R.MODE_IMU)
    n = int(hours * 3600 * 100)
    g = np.zeros((n, 3))
    a = np.zeros((n, 3))
    up = np.array([0.0, 0.0, 9.80665])
    q = np.array([1.0, 0.0, 0.0, 0.0])
    zero = np.zeros(3)
    for k in range(n):
        chip.update(100_000_000 + k * 10_000_000, zero, up, q)
        raw = np.frombuffer(bytes(chip.regs[R.ACC_DATA_X_LSB : R.ACC_DATA_X_LSB + 6]), "<i2")
        gr = np.frombuffer(bytes(chip.regs[R.GYR_DATA_X_LSB : R.GYR_DATA_X_LSB + 6]), "<i2")
        a[k] = raw / R.ACC_LSB_PER_M_S2
        g[k] = gr / R.GYR_LSB_PER_DPS * math.pi / 180.0
    return {"gyro": g, "accel": a, "rate": 100.0}


def broad_still(folder: Path, min_s: float) -> list[dict[str, np.ndarray]]:
    import h5py

    out = []
    for f in sorted(folder.glob("*.hdf5")):
        with h5py.File(f, "r") as h:
            rate = float(h.attrs["sampling_rate"])
            gyr, acc = np.asarray(h["imu_gyr"]), np.asarray(h["imu_acc"])
        still = np.linalg.norm(gyr, axis=1) < 0.02
        k = int(0.5 * rate)  # a still stretch: 0.5 s windows all still, joined
        idx = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(int), [0]])))
        for s0, s1 in zip(idx[::2], idx[1::2]):
            s0, s1 = s0 + k, s1 - k  # away from the motion's ends
            if (s1 - s0) / rate < min_s:
                continue
            a = acc[s0:s1]
            if np.any(np.abs(a - a.mean(axis=0)) > 0.3 * 3):
                continue
            out.append({"gyro": gyr[s0:s1], "accel": a, "rate": rate, "trial": f.stem})
    return out


def density(t: np.ndarray, adev: np.ndarray) -> np.ndarray:
    """The one-sided noise density √2·σ(1 s)·√1 s (interpolated in log-log), per axis."""
    lt = np.log(t)
    n = [math.exp(np.interp(0.0, lt, np.log(adev[:, i] * np.sqrt(t)))) for i in range(3)]
    return math.sqrt(2.0) * np.array(n)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--min-still", type=float, default=6.0)
    ap.add_argument(
        "--broad", default=str(Path(__file__).resolve().parents[2] / "shared/data/broad")
    )
    ap.add_argument("--out", default="runs/allan_imu.png")
    a = ap.parse_args()
    taus = np.logspace(-2, 3.5, 60)
    emu = emulator_still(a.hours, a.seed)
    curves = {}
    for s in ("gyro", "accel"):
        curves[("emulator", s)] = allan(emu[s], emu["rate"], taus)
    broad = broad_still(Path(a.broad), a.min_still) if Path(a.broad).is_dir() else []
    found = "" if broad else " (data not found)"
    print(f"emulator: {a.hours:g} h at 100 Hz, seed {a.seed}; BROAD: {len(broad)} still "
          f"stretches of >= {a.min_still:g} s{found}")  # fmt: skip
    for s in ("gyro", "accel"):
        unit, k = UNITS[s]
        t, ad = curves[("emulator", s)]
        nd = density(t, ad)
        bi = ad.min(axis=0) / 0.664
        ds = DATASHEET[s]
        print(
            f"{s}: noise density emulator {np.mean(nd) * k:.4f} {unit}/√Hz (axes "
            f"{', '.join(f'{v * k:.4f}' for v in nd)}), datasheet {ds * k:.4f}: ratio "
            f"{np.mean(nd) / ds:.2f}; bias instability emulator {np.mean(bi) * k:.5f} {unit} "
            f"(datasheet: none given)"
        )
        if broad:
            nds = []
            for b in broad:
                tb, ab = allan(b[s], b["rate"], taus)
                if len(tb) >= 3 and tb[0] <= 1.0 <= tb[-1]:
                    nds.append(np.mean(density(tb, ab)))
                curves.setdefault(("broad", s), []).append((tb, ab))
            if nds:
                med = float(np.median(nds))
                ratio = np.mean(nd) / med
                print(f"{s}: BROAD still stretches: noise density median {med * k:.4f} "
                      f"{unit}/√Hz over {len(nds)}; emulator / BROAD {ratio:.2f}")  # fmt: skip
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, s in zip(axs, ("gyro", "accel")):
        unit, k = UNITS[s]
        t, ad = curves[("emulator", s)]
        ax.loglog(t, ad.mean(axis=1) * k, "C0", lw=2, label="emulator (mean of axes)")
        ax.loglog(t, DATASHEET[s] / np.sqrt(2 * t) * k, "k--", label="datasheet noise density")
        for i, (tb, ab) in enumerate(curves.get(("broad", s), [])):
            if len(tb):
                ax.loglog(tb, ab.mean(axis=1) * k, "C1", alpha=0.5,
                          label="BROAD still stretches" if i == 0 else None)  # fmt: skip
        ax.set_xlabel("τ (s)")
        ax.set_ylabel(f"Allan deviation ({unit})")
        ax.set_title(f"BNO055 {s}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=110)
    print(f"plot: {a.out}")


if __name__ == "__main__":
    main()
