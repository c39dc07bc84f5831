"""Bosch BNO055 9-axis IMU driver over I2C (smbus2-like bus) or UART (pyserial-like port).

Only `init()` may wait (chip-id poll and datasheet mode-switch delays, through the clock).
`read()` never blocks: on an I/O error or garbage it returns None and counts it; after a
chip reset (seen as OPR_MODE back in CONFIG) it re-initialises over the next calls, without
sleeping. Outputs are SI at the boundary: rad/s, m/s², unit quaternion (w, x, y, z).
The chip is mounted with its axes on the camera body's FLU axes (AXIS_MAP default, P1).
"""

from __future__ import annotations

import errno
import math
import struct
from dataclasses import dataclass
from typing import Any, Protocol

from firmware_app.clock import Clock
from firmware_app.drivers import bno055_registers as R
from firmware_app.records import ImuSample

_DEG = math.pi / 180.0
_BLOCK = R.LIA_DATA_X_LSB - R.ACC_DATA_X_LSB  # 32 bytes: accel, mag, gyro, euler, quat
_STATUS_EVERY = 50  # read TEMP + CALIB_STAT every N data reads (0.5 s at 100 Hz)
_ACC_MAX_LSB = int(4 * 9.80665 * R.ACC_LSB_PER_M_S2 * 1.02)  # ±4 g in fusion modes
_STUCK_READS = 5  # identical data blocks in a row: the registers are frozen


class Bno055Error(RuntimeError):
    pass


class RegisterIO(Protocol):
    def read(self, reg: int, n: int) -> bytes: ...

    def write(self, reg: int, value: int) -> None: ...


class I2cRegisterIO:
    """Register access through any object with smbus2.SMBus's methods."""

    def __init__(self, bus: Any, address: int) -> None:
        self.bus, self.address = bus, address

    def read(self, reg: int, n: int) -> bytes:
        return bytes(self.bus.read_i2c_block_data(self.address, reg, n))

    def write(self, reg: int, value: int) -> None:
        self.bus.write_byte_data(self.address, reg, value)


class UartRegisterIO:
    """Register access over the BNO055 UART protocol (datasheet 4.7), pyserial-like port."""

    def __init__(self, port: Any) -> None:
        self.port = port

    def _response(self, n_expected: int | None) -> bytes:
        head = self.port.read(2)
        if len(head) < 2:
            raise OSError(errno.ETIMEDOUT, "BNO055 UART: no response")
        if head[0] == R.UART_STATUS:
            if head[1] == R.UART_WRITE_SUCCESS and n_expected is None:
                return b""
            raise OSError(errno.EIO, f"BNO055 UART status 0x{head[1]:02X}")
        if head[0] != R.UART_READ_OK or n_expected is None:
            self.port.reset_input_buffer()
            raise OSError(errno.EIO, f"BNO055 UART: bad response header 0x{head[0]:02X}")
        data = self.port.read(head[1])
        if len(data) != head[1] or head[1] != n_expected:
            raise OSError(errno.EIO, "BNO055 UART: truncated read response")
        return bytes(data)

    def read(self, reg: int, n: int) -> bytes:
        self.port.reset_input_buffer()
        self.port.write(bytes([R.UART_START, R.UART_READ, reg, n]))
        return self._response(n)

    def write(self, reg: int, value: int) -> None:
        self.port.reset_input_buffer()
        self.port.write(bytes([R.UART_START, R.UART_WRITE, reg, 1, value & 0xFF]))
        self._response(None)


@dataclass
class Bno055Stats:
    reads: int = 0
    ok: int = 0
    io_errors: int = 0
    garbage: int = 0
    reinits: int = 0
    stuck: int = 0  # reads rejected because the data registers stopped changing
    consecutive_failures: int = 0


class Bno055:
    """Driver core, shared by the I2C and UART front ends."""

    def __init__(
        self,
        io: RegisterIO,
        clock: Clock,
        mode: int = R.MODE_IMU,
        calib_offsets: bytes | None = None,
    ) -> None:
        if mode not in R.FUSION_MODES and mode != R.MODE_AMG:
            raise ValueError(f"unsupported BNO055 mode 0x{mode:02X}")
        if calib_offsets is not None and len(calib_offsets) != R.CALIB_LEN:
            raise ValueError(f"calibration offsets must be {R.CALIB_LEN} bytes")
        self.io, self.clock, self.mode = io, clock, mode
        self.calib_offsets = calib_offsets
        self.stats = Bno055Stats()
        self._last_raw = b""
        self._same_raw = 0
        self.calib_status = 0
        self.temperature_c: float | None = None
        self._ready_at_ns: int | None = None  # set while a non-blocking re-init settles
        self._reinit_step = 0

    # ----- init (may wait) ------------------------------------------------------------------
    def init(self, timeout_ns: int = R.POR_NS + 200_000_000) -> None:
        """Check the chip id, configure units and mode. Raises Bno055Error on failure."""
        deadline = self.clock.now_ns() + timeout_ns
        chip = None
        while True:
            try:
                chip = self.io.read(R.CHIP_ID, 1)[0]
                if chip == R.CHIP_ID_VALUE:
                    break
            except OSError:
                pass
            if self.clock.now_ns() >= deadline:
                got = "no answer" if chip is None else f"0x{chip:02X}"
                raise Bno055Error(f"BNO055 not found (chip id {got}, expected 0xA0)")
            self.clock.sleep_until_ns(self.clock.now_ns() + 10_000_000)
        try:
            self.io.write(R.OPR_MODE, R.MODE_CONFIG)
            self.clock.sleep_until_ns(self.clock.now_ns() + R.SWITCH_TO_CONFIG_NS)
            self._configure()
            self.io.write(R.OPR_MODE, self.mode)
            self.clock.sleep_until_ns(self.clock.now_ns() + R.SWITCH_FROM_CONFIG_NS)
            if self.io.read(R.OPR_MODE, 1)[0] & 0x0F != self.mode:
                raise Bno055Error("BNO055 did not enter the requested operating mode")
        except OSError as e:
            raise Bno055Error(f"BNO055 init failed: {e}") from e
        self._ready_at_ns = None

    def _configure(self) -> None:
        """CONFIG-mode settings: page 0, SI units (m/s², dps, deg, °C), offsets."""
        self.io.write(R.PAGE_ID, 0)
        self.io.write(R.UNIT_SEL, 0x00)
        if self.calib_offsets is not None:
            for i, b in enumerate(self.calib_offsets):
                self.io.write(R.ACC_OFFSET_X_LSB + i, b)

    # ----- loop (never blocks) --------------------------------------------------------------
    def read(self) -> ImuSample | None:
        now = self.clock.now_ns()
        self.stats.reads += 1
        if self._ready_at_ns is not None:
            return self._continue_reinit(now)
        try:
            raw = self.io.read(R.ACC_DATA_X_LSB, _BLOCK)
            if self.stats.reads % _STATUS_EVERY == 0:
                tc = self.io.read(R.TEMP, 2)
                self.temperature_c = float(struct.unpack("<b", tc[:1])[0])
                self.calib_status = tc[1]
        except OSError:
            return self._fail(io=True)
        if len(raw) != _BLOCK:
            return self._fail(io=False)
        ax, ay, az, _mx, _my, _mz, gx, gy, gz, _h, _r, _p, qw, qx, qy, qz = struct.unpack(
            "<16h", raw
        )
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz) / R.QUA_LSB
        if self.mode in R.FUSION_MODES and abs(qn - 1.0) > 0.02:
            if qn < 0.5:  # outputs zero: the chip may have reset into CONFIG mode
                self._check_mode(now)
            return self._fail(io=False)
        if raw == b"\xff" * _BLOCK:
            return self._fail(io=False)
        if self.mode in R.FUSION_MODES and max(abs(ax), abs(ay), abs(az)) > _ACC_MAX_LSB:
            return self._fail(io=False)  # beyond the 4 g range fusion modes fix: not data
        # Frozen data registers: sensor noise never repeats all 32 bytes for long (a read
        # faster than the 100 Hz output rate may repeat one sample, not STUCK_READS).
        self._same_raw = self._same_raw + 1 if raw == self._last_raw else 0
        self._last_raw = raw
        if self._same_raw >= _STUCK_READS:
            self.stats.stuck += 1
            return self._fail(io=False)
        self.stats.ok += 1
        self.stats.consecutive_failures = 0
        a = R.ACC_LSB_PER_M_S2
        g = R.GYR_LSB_PER_DPS
        quat = (qw / R.QUA_LSB, qx / R.QUA_LSB, qy / R.QUA_LSB, qz / R.QUA_LSB)
        return ImuSample(
            t_ns=now,
            gyro_rad_s=(gx / g * _DEG, gy / g * _DEG, gz / g * _DEG),
            accel_m_s2=(ax / a, ay / a, az / a),
            quat_wxyz=quat if self.mode in R.FUSION_MODES else None,
            calib=self.calib_status,
            temperature_c=self.temperature_c,
        )

    def _fail(self, io: bool) -> None:
        if io:
            self.stats.io_errors += 1
        else:
            self.stats.garbage += 1
        self.stats.consecutive_failures += 1
        return None

    def _check_mode(self, now: int) -> None:
        try:
            mode = self.io.read(R.OPR_MODE, 1)[0] & 0x0F
        except OSError:
            return
        if mode != self.mode:
            self._ready_at_ns = now  # start re-initialising on this and later calls
            self._reinit_step = 0
            self.stats.reinits += 1

    def _continue_reinit(self, now: int) -> None:
        """Non-blocking re-init after a chip reset: one step per call, waits via timestamps."""
        try:
            if self._reinit_step == 0:
                if self.io.read(R.CHIP_ID, 1)[0] != R.CHIP_ID_VALUE:
                    return self._fail(io=False)
                self._configure()
                self.io.write(R.OPR_MODE, self.mode)
                self._ready_at_ns = now + R.SWITCH_FROM_CONFIG_NS
                self._reinit_step = 1
            elif now >= self._ready_at_ns:
                self._ready_at_ns = None
                self._reinit_step = 0
        except OSError:
            return self._fail(io=True)
        return None

    @property
    def healthy(self) -> bool:
        return self.stats.consecutive_failures < 10 and self._ready_at_ns is None


def Bno055I2C(  # noqa: N802 (class-like factory, the name docs/architecture.md uses)
    bus: Any, address: int = R.I2C_ADDR_PRIMARY, *, clock: Clock, **kw: Any
) -> Bno055:
    """BNO055 on an I2C bus (any object with smbus2.SMBus's methods)."""
    return Bno055(I2cRegisterIO(bus, address), clock, **kw)


def Bno055Uart(port: Any, *, clock: Clock, **kw: Any) -> Bno055:  # noqa: N802
    """BNO055 on UART (PS1 high), 115200 8N1, via any pyserial-like port."""
    return Bno055(UartRegisterIO(port), clock, **kw)
