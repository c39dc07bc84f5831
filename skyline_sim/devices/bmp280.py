"""BMP280 emulator: chip id, calibration words, ctrl/config, 20-bit raw ADC words.

The raw temperature and pressure words are *found* (bisection; the compensation is
monotonic in each) so that the datasheet compensation, run by the real driver, gives the
true values: the ISA pressure at the true altitude plus sensor noise and drift.
Noise: 1.3 Pa RMS at ultra-high resolution (datasheet table 7, osrs_p ×16), scaled as
√(16/osrs) for other settings; temperature coefficient of offset 1.5 Pa/K (table 2),
with the die temperature following a slow random walk.
"""

from __future__ import annotations

import errno
import math

import numpy as np

from firmware_app import isa
from firmware_app.drivers.bmp280 import (
    CHIP_ID_VALUE,
    REG_CALIB,
    REG_CONFIG,
    REG_CTRL_MEAS,
    REG_ID,
    REG_PRESS_MSB,
    REG_RESET,
    REG_STATUS,
    RESET_VALUE,
    Calibration,
    compensate,
)

# Datasheet section 3.11.3 example calibration, perturbed per chip by the seed.
_TYPICAL = (27504, 26435, -1000, 36477, -10685, 3024, 2855, 140, -7, 15500, -14600, 6000)
_OSRS_FACTOR = {0: 0, 1: 1, 2: 2, 3: 4, 4: 8, 5: 16, 6: 16, 7: 16}


class Bmp280Emulator:
    ODR_HZ = 25

    def __init__(
        self, rng: np.random.Generator, noise_pa: float = 1.3, drift_k_per_min: float = 0.1
    ):
        self.rng = rng
        jitter = [int(v * (1 + rng.uniform(-0.01, 0.01))) for v in _TYPICAL]
        self.cal = Calibration(*jitter)
        self.noise_pa = noise_pa
        self.drift_k_per_min = drift_k_per_min
        self.regs = bytearray(0x100)
        self.regs[REG_ID] = CHIP_ID_VALUE
        self.regs[REG_CALIB : REG_CALIB + 24] = self.cal.pack()
        self.regs[REG_PRESS_MSB : REG_PRESS_MSB + 3] = bytes([0x80, 0x00, 0x00])  # "skipped"
        self.regs[REG_PRESS_MSB + 3 : REG_PRESS_MSB + 6] = bytes([0x80, 0x00, 0x00])
        self.die_offset_k = 5.0  # self-heating above ambient
        self.silent = False
        self.spike_pa = 0.0

    def read_regs(self, reg: int, n: int) -> bytes:
        if self.silent:
            raise OSError(errno.EREMOTEIO, "Remote I/O error (BMP280 not answering)")
        return bytes(self.regs[reg : reg + n])

    def write_reg(self, reg: int, value: int) -> None:
        if self.silent:
            raise OSError(errno.EREMOTEIO, "Remote I/O error (BMP280 not answering)")
        if reg == REG_RESET and value == RESET_VALUE:
            self.regs[REG_CTRL_MEAS] = 0
            self.regs[REG_CONFIG] = 0
        elif reg in (REG_CTRL_MEAS, REG_CONFIG):
            self.regs[reg] = value

    @property
    def measuring(self) -> bool:
        ctrl = self.regs[REG_CTRL_MEAS]
        return (ctrl & 0x03) == 0x03 and (ctrl >> 2) & 0x07 != 0

    def update(self, t_ns: int, alt_m: float) -> None:
        """Called at the output data rate with the true altitude."""
        dt_min = 1.0 / self.ODR_HZ / 60.0
        self.die_offset_k += self.rng.normal(0.0, self.drift_k_per_min * math.sqrt(dt_min))
        if not self.measuring:
            return
        osrs = _OSRS_FACTOR[(self.regs[REG_CTRL_MEAS] >> 2) & 0x07]
        temp_c = isa.temperature_c(alt_m) + self.die_offset_k
        noise = self.noise_pa * math.sqrt(16.0 / osrs)
        p = isa.pressure_pa(alt_m) + 1.5 * (self.die_offset_k - 5.0) + self.rng.normal(0, noise)
        p += self.spike_pa
        adc_t = self._solve(lambda a: compensate(self.cal, a, 0x80000)[0], temp_c, increasing=True)
        adc_p = self._solve(lambda a: compensate(self.cal, adc_t, a)[1], p, increasing=False)
        self.regs[REG_PRESS_MSB : REG_PRESS_MSB + 3] = _adc_bytes(adc_p)
        self.regs[REG_PRESS_MSB + 3 : REG_PRESS_MSB + 6] = _adc_bytes(adc_t)
        self.regs[REG_STATUS] = 0

    @staticmethod
    def _solve(f, target: float, increasing: bool) -> int:
        lo, hi = 0, (1 << 20) - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            v = f(mid)
            if (v < target) == increasing:
                lo = mid
            else:
                hi = mid
        return lo if abs(f(lo) - target) <= abs(f(hi) - target) else hi


def _adc_bytes(adc: int) -> bytes:
    return bytes([(adc >> 12) & 0xFF, (adc >> 4) & 0xFF, (adc & 0x0F) << 4])
