"""Bosch BNO055 9-axis IMU driver over I2C (smbus2-like bus) or UART (pyserial-like port).

Only `init()` may wait (chip-id poll and datasheet mode-switch delays, through the clock).
`read()` never blocks: on an I/O error or garbage it returns None and counts it; after a
chip reset (seen as OPR_MODE back in CONFIG) it re-initialises over the next calls, without
sleeping.

The chip's calibration profile (datasheet 3.6.4, 3.11: accelerometer, magnetometer and
gyro offsets and two radii, 22 bytes from ACC_OFFSET_X_LSB) is lost at every power-on;
the host saves it and writes it back. Both need CONFIG mode, so both are requested and
then done by `read()` over the next calls, without sleeping: `request_profile()` reads it
(into `profile`, `profile_seq` counts the reads), `set_profile()` writes it (and every
re-initialisation after a chip reset writes it again). `read()` returns None for the
~26 ms this takes (CONFIG and back: 19 + 7 ms, table 3-6).

Outputs are SI at the boundary: rad/s, m/s², unit quaternion (w, x, y, z).
The chip is mounted with its axes on the camera body's FLU axes (AXIS_MAP default, P1).
"""

from __future__ import annotations

import errno
import math
import struct
import threading
from dataclasses import dataclass
from typing import Any, Protocol

from firmware_app.clock import Clock
from firmware_app.drivers import bno055_registers as R
from firmware_app.params import Param, ParamGroup
from firmware_app.records import ImuSample

_DEG = math.pi / 180.0
_BLOCK = R.LIA_DATA_X_LSB - R.ACC_DATA_X_LSB  # 32 bytes: accel, mag, gyro, euler, quat
_STATUS_EVERY = 50  # read TEMP + CALIB_STAT every N data reads (0.5 s at 100 Hz)
_ACC_MAX_LSB = int(4 * 9.80665 * R.ACC_LSB_PER_M_S2 * 1.02)  # ±4 g in fusion modes
_STUCK_READS = 5  # identical data blocks in a row: the registers are frozen


class Bno055Error(RuntimeError):
    pass


PROFILE_FIELDS = (
    "ACC_OFS_X",
    "ACC_OFS_Y",
    "ACC_OFS_Z",
    "MAG_OFS_X",
    "MAG_OFS_Y",
    "MAG_OFS_Z",
    "GYR_OFS_X",
    "GYR_OFS_Y",
    "GYR_OFS_Z",
    "ACC_RAD",
    "MAG_RAD",
)  # fmt: skip  (the register order, datasheet 4.2)
_PROFILE_RANGE = {"ACC": 4000, "MAG": 6400, "GYR": 32000, "ACC_RAD": 1000, "MAG_RAD": 960}


@dataclass(frozen=True)
class Bno055Profile:
    """The chip's calibration profile as its registers hold it (int16 each, in the units
    UNIT_SEL sets: the driver's are m/s² (100 LSB), µT (16 LSB), °/s (16 LSB))."""

    values: tuple[int, ...]  # PROFILE_FIELDS order

    @classmethod
    def from_bytes(cls, raw: bytes) -> Bno055Profile:
        if len(raw) != R.CALIB_LEN:
            raise ValueError(f"a BNO055 profile is {R.CALIB_LEN} bytes, not {len(raw)}")
        return cls(tuple(struct.unpack("<11h", raw)))

    def to_bytes(self) -> bytes:
        return struct.pack("<11h", *self.values)

    @property
    def acc_offset_m_s2(self) -> tuple[float, float, float]:
        return tuple(v / R.ACC_LSB_PER_M_S2 for v in self.values[0:3])

    @property
    def gyr_offset_rad_s(self) -> tuple[float, float, float]:
        return tuple(v / R.GYR_LSB_PER_DPS * _DEG for v in self.values[6:9])


def _profile_range(name: str) -> tuple[int, int]:
    lim = _PROFILE_RANGE.get(name, _PROFILE_RANGE.get(name[:3], 0))
    return (-lim, lim)


# The saved profile (`calibrate imu`, firmware_app/calibration.py), restored at boot.
PARAMS = ParamGroup(
    "BNO_",
    [
        Param(
            "CAL_SET",
            int,
            0,
            range=(0, 1),
            doc="1: the saved calibration profile (the BNO_ values) is written to the "
            "BNO055 at boot and after every chip reset (calibrate imu)",
        ),
        Param(
            "CAL_STAT",
            int,
            0,
            range=(0, 255),
            doc="the chip's CALIB_STAT when the profile was saved (sys/gyro/acc/mag, 2 bits "
            "each, 3 = calibrated)",
        ),
        *(
            Param(name, int, 0, range=_profile_range(name), doc=f"saved BNO055 profile: {name}")
            for name in PROFILE_FIELDS
        ),
    ],
)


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
        self.status_reads = 0  # CALIB_STAT reads so far (calib_status means nothing before)
        self.temperature_c: float | None = None
        self._ready_at_ns: int | None = None  # set while a non-blocking re-init settles
        self._reinit_step = 0
        self._pending: set[str] = set()  # profile work waiting for CONFIG mode
        self._pending_lock = threading.Lock()  # asked from the loop, done in the reader thread
        self._cycle: set[str] = set()  # the profile work of the CONFIG visit in progress
        self.profile: Bno055Profile | None = None  # the last profile read
        self.profile_seq = 0
        self.profile_writes = 0  # profiles written (set_profile's, done by read())

    # ----- calibration profile (done by read(), in CONFIG mode) -----------------------------
    def set_profile(self, raw: bytes) -> None:
        """Write this profile now (over the next reads) and after every chip reset."""
        Bno055Profile.from_bytes(raw)  # the length check
        with self._pending_lock:
            self.calib_offsets = bytes(raw)
            self._pending.add("write")

    def request_profile(self) -> None:
        """Read the chip's current profile over the next reads (`profile`, `profile_seq`)."""
        with self._pending_lock:
            self._pending.add("read")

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
        if self._ready_at_ns is None and self._pending:
            return self._enter_config(now)
        if self._ready_at_ns is not None:
            return self._continue_reinit(now)
        try:
            raw = self.io.read(R.ACC_DATA_X_LSB, _BLOCK)
            if self.stats.reads % _STATUS_EVERY == 0:
                tc = self.io.read(R.TEMP, 2)
                self.temperature_c = float(struct.unpack("<b", tc[:1])[0])
                self.calib_status = tc[1]
                self.status_reads += 1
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

    def _enter_config(self, now: int) -> None:
        """Start a CONFIG visit for the pending profile work (one step of the re-init's
        step machine: _continue_reinit does the rest)."""
        try:
            self.io.write(R.OPR_MODE, R.MODE_CONFIG)
        except OSError:
            return self._fail(io=True)
        with self._pending_lock:
            self._cycle, self._pending = self._pending, set()
        self._ready_at_ns = now + R.SWITCH_TO_CONFIG_NS
        self._reinit_step = 2
        return None

    def _continue_reinit(self, now: int) -> None:
        """Non-blocking re-init after a chip reset, or a CONFIG visit for the profile: one
        step per call, waits via timestamps."""
        try:
            if self._reinit_step == 2:  # in CONFIG mode once SWITCH_TO_CONFIG has passed
                if now < self._ready_at_ns:
                    return None
                if "read" in self._cycle:
                    raw = self.io.read(R.ACC_OFFSET_X_LSB, R.CALIB_LEN)
                    self.profile = Bno055Profile.from_bytes(bytes(raw))
                    self.profile_seq += 1
                if "write" in self._cycle:
                    self._configure()
                    self.profile_writes += 1
                self._cycle = set()
                self.io.write(R.OPR_MODE, self.mode)
                self._ready_at_ns = now + R.SWITCH_FROM_CONFIG_NS
                self._reinit_step = 1
            elif self._reinit_step == 0:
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
