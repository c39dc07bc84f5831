"""Bosch BMP280 barometer driver (BST-BMP280-DS001), I2C through an smbus2-like bus.

Compensation is the datasheet's double-precision formula (section 8.1), with the
calibration words read once at init (0x88-0x9F). `read()` is non-blocking (normal mode,
the chip converts continuously) and rejects implausible readings.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

from firmware_app import isa
from firmware_app.clock import Clock
from firmware_app.records import BaroSample

CHIP_ID_VALUE = 0x58
REG_CALIB = 0x88
REG_ID = 0xD0
REG_RESET = 0xE0
REG_STATUS = 0xF3
REG_CTRL_MEAS = 0xF4
REG_CONFIG = 0xF5
REG_PRESS_MSB = 0xF7
RESET_VALUE = 0xB6

# ctrl_meas: osrs_t[7:5], osrs_p[4:2], mode[1:0]. Ultra-high resolution: osrs_p ×16,
# osrs_t ×2, IIR filter 16 (datasheet table 7, 15).
OSRS = {0: 0, 1: 1, 2: 2, 4: 3, 8: 4, 16: 5}
MODE_NORMAL = 0x03
PLAUSIBLE_PA = (30_000.0, 110_000.0)  # about 9 km to −700 m
PLAUSIBLE_C = (-40.0, 85.0)  # operating range


class Bmp280Error(RuntimeError):
    pass


@dataclass(frozen=True, slots=True)
class Calibration:
    t1: int
    t2: int
    t3: int
    p1: int
    p2: int
    p3: int
    p4: int
    p5: int
    p6: int
    p7: int
    p8: int
    p9: int

    @classmethod
    def unpack(cls, raw: bytes) -> Calibration:
        return cls(*struct.unpack("<HhhHhhhhhhhh", raw))

    def pack(self) -> bytes:
        return struct.pack("<HhhHhhhhhhhh", *(getattr(self, f) for f in self.__slots__))


def compensate(cal: Calibration, adc_t: int, adc_p: int) -> tuple[float, float]:
    """Datasheet 8.1 (double precision): raw 20-bit ADC words → (°C, Pa)."""
    v1 = (adc_t / 16384.0 - cal.t1 / 1024.0) * cal.t2
    v2 = ((adc_t / 131072.0 - cal.t1 / 8192.0) ** 2) * cal.t3
    t_fine = v1 + v2
    temp_c = t_fine / 5120.0
    v1 = t_fine / 2.0 - 64000.0
    v2 = v1 * v1 * cal.p6 / 32768.0
    v2 = v2 + v1 * cal.p5 * 2.0
    v2 = v2 / 4.0 + cal.p4 * 65536.0
    v1 = (cal.p3 * v1 * v1 / 524288.0 + cal.p2 * v1) / 524288.0
    v1 = (1.0 + v1 / 32768.0) * cal.p1
    if v1 == 0.0:
        return temp_c, float("nan")
    p = 1048576.0 - adc_p
    p = (p - v2 / 4096.0) * 6250.0 / v1
    v1 = cal.p9 * p * p / 2147483648.0
    v2 = p * cal.p8 / 32768.0
    return temp_c, p + (v1 + v2 + cal.p7) / 16.0


@dataclass
class Bmp280Stats:
    reads: int = 0
    ok: int = 0
    io_errors: int = 0
    rejected: int = 0
    consecutive_failures: int = 0


class Bmp280:
    def __init__(
        self,
        bus: Any,
        address: int = 0x76,
        *,
        clock: Clock,
        osrs_p: int = 16,
        osrs_t: int = 2,
        iir: int = 4,
        sea_level_pa: float = isa.SEA_LEVEL_PA,
        max_rate_m_s: float = 150.0,
    ) -> None:
        if osrs_p not in OSRS or osrs_t not in OSRS or iir not in (0, 1, 2, 3, 4):
            raise ValueError("bad BMP280 oversampling or filter setting")
        self.bus, self.address, self.clock = bus, address, clock
        self.osrs_p, self.osrs_t, self.iir = osrs_p, osrs_t, iir
        self.sea_level_pa = sea_level_pa
        self.cal: Calibration | None = None
        self.stats = Bmp280Stats()
        self.max_rate_m_s = max_rate_m_s  # faster altitude changes are spikes, not flight
        self._last: BaroSample | None = None
        self._rate_rejects = 0

    def init(self) -> None:
        try:
            chip = self.bus.read_byte_data(self.address, REG_ID)
            if chip != CHIP_ID_VALUE:
                raise Bmp280Error(f"BMP280 not found (chip id 0x{chip:02X}, expected 0x58)")
            raw = bytes(self.bus.read_i2c_block_data(self.address, REG_CALIB, 24))
            self.cal = Calibration.unpack(raw)
            if self.cal.t1 == 0 or self.cal.p1 == 0:
                raise Bmp280Error("BMP280 calibration words are blank")
            self.bus.write_byte_data(self.address, REG_CONFIG, (self.iir << 2))  # t_sb 0.5 ms
            ctrl = (OSRS[self.osrs_t] << 5) | (OSRS[self.osrs_p] << 2) | MODE_NORMAL
            self.bus.write_byte_data(self.address, REG_CTRL_MEAS, ctrl)
        except OSError as e:
            raise Bmp280Error(f"BMP280 init failed: {e}") from e

    def read(self) -> BaroSample | None:
        if self.cal is None:
            raise Bmp280Error("BMP280 read before init()")
        now = self.clock.now_ns()
        self.stats.reads += 1
        try:
            d = self.bus.read_i2c_block_data(self.address, REG_PRESS_MSB, 6)
        except OSError:
            self.stats.io_errors += 1
            self.stats.consecutive_failures += 1
            return None
        adc_p = (d[0] << 12) | (d[1] << 4) | (d[2] >> 4)
        adc_t = (d[3] << 12) | (d[4] << 4) | (d[5] >> 4)
        temp_c, p_pa = compensate(self.cal, adc_t, adc_p)
        if (
            adc_p == 0x80000  # "skipped" value the chip reports with no measurement
            or not (PLAUSIBLE_PA[0] <= p_pa <= PLAUSIBLE_PA[1])
            or not (PLAUSIBLE_C[0] <= temp_c <= PLAUSIBLE_C[1])
        ):
            self.stats.rejected += 1
            self.stats.consecutive_failures += 1
            return None
        sample = BaroSample(now, p_pa, temp_c, isa.altitude_m(p_pa, self.sea_level_pa))
        last = self._last
        if last is not None and now > last.t_ns:
            rate = abs(sample.alt_m - last.alt_m) / ((now - last.t_ns) * 1e-9)
            # A spike is rejected; a level that persists (5 reads) becomes the new baseline.
            if rate > self.max_rate_m_s and self._rate_rejects < 5:
                self._rate_rejects += 1
                self.stats.rejected += 1
                self.stats.consecutive_failures += 1
                return None
        self._rate_rejects = 0
        self._last = sample
        self.stats.ok += 1
        self.stats.consecutive_failures = 0
        return sample

    @property
    def healthy(self) -> bool:
        return self.stats.consecutive_failures < 10
