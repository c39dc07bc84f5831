"""BNO055 emulator: page-0 register map, modes and switch delays, units, reset, noise.

Noise and errors follow the datasheet (BST-BNO055-DS000 table 0-1/0-2):
- gyro noise density 0.014 °/s/√Hz, zero-rate offset within ±1 °/s, plus a bias random
  walk (0.0005 °/s/√s, a typical MEMS figure; the datasheet gives none), range ±2000 °/s;
- accelerometer noise density 150 µg/√Hz, zero-g offset ±80 mg (drawn within ±30 mg,
  after factory trim), range ±4 g in fusion modes (clipped);
- 100 Hz output data rate in fusion modes, 16-bit registers (quantised to 1/100 m/s²,
  1/16 °/s, 1/16 °, 2⁻¹⁴).
The fused quaternion and Euler outputs are truth plus a small error; the firmware does
not use them (the thesis's baseline is our own Madgwick on raw gyro + accel).

The chip's calibration profile (datasheet 3.6.4, 3.10, 3.11): in fusion modes the data
registers are offset-compensated ("the fusion algorithm output offset compensated ...
data", 3.6.5) by the chip's current offsets. Those start at zero at power-on, can be
written in CONFIG mode (the host restoring a saved profile; they take effect when the chip
leaves CONFIG) and read in CONFIG mode (entering it copies the chip's current estimate
into the offset registers). With `self_cal` (the field profile) the chip also calibrates
itself as the datasheet's section 3.11 describes: the gyro after a still period of a few
seconds (1.5 s here; re-estimated at every later still period), the accelerometer once it
has been still in six different positions (2 s each here), leaving the residual offset
`acc_cal_residual`; CALIB_STAT follows (gyro 3 once calibrated, accelerometer 1/2/3 after
2/4/6 positions, system the lower of the two, magnetometer 0 in IMU mode). A restored
profile compensates at once but, as on the chip, does not raise CALIB_STAT by itself.
Without `self_cal` (the ideal profile) no background calibration runs and CALIB_STAT reads
3/3/3/3 after 2 s, as before.
Also UART framing (datasheet 4.7) for `Bno055Uart`, as an in-process pyserial-like port.
"""

from __future__ import annotations

import errno
import math
import struct
from dataclasses import dataclass

import numpy as np

from firmware_app.drivers import bno055_registers as R
from firmware_app.estimation.geometry import quat_to_euler_zyx

_DEG = math.pi / 180.0
G = 9.80665


@dataclass(frozen=True)
class Bno055Noise:
    gyro_nd_dps_rthz: float = 0.014
    gyro_offset_max_dps: float = 1.0
    gyro_bias_rw_dps_rts: float = 0.0005
    accel_nd_ug_rthz: float = 150.0
    accel_offset_max_mg: float = 5.0
    accel_range_g: float = 4.0
    gyro_range_dps: float = 2000.0
    vibration_m_s2: float = 0.0  # broadband airframe vibration RMS, added to the accel
    quat_err_deg: float = 0.3
    scale: float = 1.0  # multiplies every noise term (scenario [sensors] bno_noise_scale)


class Bno055Emulator:
    ODR_HZ = 100

    def __init__(self, rng: np.random.Generator, noise: Bno055Noise | None = None) -> None:
        self.rng = rng
        self.noise = noise or Bno055Noise()
        n = self.noise
        self.gyro_offset = rng.uniform(-1, 1, 3) * n.gyro_offset_max_dps * _DEG * n.scale
        self.accel_offset = rng.uniform(-1, 1, 3) * n.accel_offset_max_mg * 1e-3 * G * n.scale
        self.gyro_bias_rw = np.zeros(3)
        self.regs = bytearray(0x80)
        self.t_ns = 0
        self._power_on(0)
        # fault state
        self.silent = False
        self.stuck = False
        self.garbage = False
        self.gyro_bias_step = np.zeros(3)
        self.shake_m_s2 = 0.0  # extra vibration RMS (fault: the accelerometer saturates)
        # field realism (skyline_sim/realism.py): the IMU's axes against the camera's (R_ic), the
        # gyro offset's temperature coefficient and the board's warm-up
        self.R_ic: np.ndarray | None = None
        self.gyro_tco = np.zeros(3)  # rad/s per K
        self.warmup_k, self.warmup_tau_s = 0.0, 240.0
        self.temp_c = 30.0
        # the chip's calibration (see the module docstring)
        self.self_cal = False
        self.acc_cal_residual = np.zeros(3)  # m/s²: what its accelerometer calibration leaves
        self.gyr_cal_sd = 0.02 * _DEG  # rad/s: its gyro calibration's error (1σ)
        # the vehicle's propeller vibration as it reaches the data (apply_realism): per
        # axis, the amplitude after the dampers and the chip's low-pass, and a phase
        self._vib_hz = 0.0
        self._vib_acc = np.zeros(3)
        self._vib_gyr = np.zeros(3)
        self._vib_phase = np.zeros(6)

    def apply_realism(self, e) -> None:
        """A rig's errors (realism.FieldErrors): mounting rotation, accelerometer offset,
        the gyro offset's temperature drift over the board's warm-up."""
        if any(e.imu_mount_deg):
            self.R_ic = e.imu_mount_rotation.T
        if e.accel_offset_mg is not None:
            self.accel_offset = np.asarray(e.accel_offset_mg, float) * 1e-3 * G
        if e.accel_offset_raw_mg is not None:  # before the chip's own calibration
            self.self_cal = True
            self.acc_cal_residual = self.accel_offset
            self.accel_offset = np.asarray(e.accel_offset_raw_mg, float) * 1e-3 * G
        self.gyro_tco = np.asarray(e.gyro_tco_dps_per_k, float) * _DEG
        self.warmup_k, self.warmup_tau_s = e.warmup_k, e.warmup_tau_s
        if e.prop_hz > 0 and (e.vib_frame_m_s2 > 0 or e.vib_frame_dps > 0):
            f = e.prop_hz
            damper = _transmissibility(f, e.damper_hz, 0.15)
            lpf_acc = 1.0 / math.hypot(1.0, f / 62.5)  # the chip's filters (table 3-4)
            lpf_gyr = 1.0 / math.hypot(1.0, f / 32.0)
            amp = math.sqrt(2.0) * damper  # RMS → amplitude of a sinusoid
            self._vib_hz = f
            self._vib_acc = np.full(3, e.vib_frame_m_s2 * amp * lpf_acc)
            self._vib_gyr = np.full(3, e.vib_frame_dps * _DEG * amp * lpf_gyr)
            self._vib_phase = self.rng.uniform(0.0, 2.0 * math.pi, 6)

    def _power_on(self, t_ns: int) -> None:
        r = self.regs
        r[:] = bytes(0x80)
        r[R.CHIP_ID], r[R.ACC_ID], r[R.MAG_ID], r[R.GYR_ID] = 0xA0, 0xFB, 0x32, 0x0F
        r[R.SW_REV_ID_LSB], r[R.SW_REV_ID_MSB], r[R.BL_REV_ID] = 0x11, 0x03, 0x15
        r[R.OPR_MODE] = R.MODE_CONFIG
        r[R.ST_RESULT] = 0x0F
        r[R.AXIS_MAP_CONFIG], r[R.AXIS_MAP_SIGN] = 0x24, 0x00
        self.mode = R.MODE_CONFIG
        self.mode_valid_at_ns = t_ns
        self.reset_until_ns = t_ns  # not answering before this
        self.calib = 0
        # the chip's current offsets (chip axes, SI): lost at power-off
        self.acc_est = np.zeros(3)
        self.gyr_est = np.zeros(3)
        self.acc_radius, self.mag_radius = 0, 0
        self._profile_written = False
        self._faces: list[np.ndarray] = []  # gravity directions of the still positions seen
        self._still_since: int | None = None
        self._gyr_done_this_still = False
        self._face_done_this_still = False
        self._gyr_level = 0

    # ----- bus side -------------------------------------------------------------------------
    def _check_alive(self) -> None:
        if self.silent or self.t_ns < self.reset_until_ns:
            raise OSError(errno.EREMOTEIO, "Remote I/O error (BNO055 not answering)")

    def read_regs(self, reg: int, n: int) -> bytes:
        self._check_alive()
        if reg + n > len(self.regs):
            raise OSError(errno.EIO, "read past the register map")
        if self.garbage:
            return bytes(self.rng.integers(0, 256, n, dtype=np.uint8))
        return bytes(self.regs[reg : reg + n])

    def write_reg(self, reg: int, value: int) -> None:
        self._check_alive()
        if reg == R.OPR_MODE:
            new = value & 0x0F
            delay = R.SWITCH_TO_CONFIG_NS if new == R.MODE_CONFIG else R.SWITCH_FROM_CONFIG_NS
            if new == R.MODE_CONFIG and self.mode != R.MODE_CONFIG:
                self._profile_to_regs()
            elif new != R.MODE_CONFIG and self.mode == R.MODE_CONFIG and self._profile_written:
                self._profile_from_regs()
            self.mode = new
            self.mode_valid_at_ns = self.t_ns + delay
            self.regs[R.OPR_MODE] = new
        elif reg == R.SYS_TRIGGER:
            if value & R.TRIGGER_RST_SYS:
                self.reset(self.t_ns)
        elif reg == R.PAGE_ID:
            self.regs[R.PAGE_ID] = value & 1
        elif self.mode == R.MODE_CONFIG or reg in (R.PWR_MODE,):
            # Most configuration registers are writable only in CONFIG mode (section 3.3).
            self.regs[reg] = value
            if R.ACC_OFFSET_X_LSB <= reg <= R.MAG_RADIUS_MSB:
                self._profile_written = True
        # Writes to read-only or locked registers are ignored, as the chip does.

    def _units(self) -> tuple[float, float]:
        """LSB per m/s² and per rad/s of the offset and data registers (UNIT_SEL)."""
        unit = self.regs[R.UNIT_SEL]
        acc = R.ACC_LSB_PER_MG / (1e-3 * G) if unit & R.UNIT_ACC_MG else R.ACC_LSB_PER_M_S2
        gyr = R.GYR_LSB_PER_RPS if unit & R.UNIT_GYR_RPS else R.GYR_LSB_PER_DPS / _DEG
        return acc, gyr

    def _profile_to_regs(self) -> None:
        acc, gyr = self._units()
        self._put(R.ACC_OFFSET_X_LSB, self.acc_est * acc)
        self._put(R.ACC_OFFSET_X_LSB + 6, np.zeros(3))  # magnetometer: unused in IMU mode
        self._put(R.ACC_OFFSET_X_LSB + 12, self.gyr_est * gyr)
        self._put(R.ACC_OFFSET_X_LSB + 18, np.array([self.acc_radius, self.mag_radius]))
        self._profile_written = False

    def _profile_from_regs(self) -> None:
        acc, gyr = self._units()
        v = struct.unpack("<11h", bytes(self.regs[R.ACC_OFFSET_X_LSB : R.MAG_RADIUS_MSB + 1]))
        self.acc_est = np.array(v[0:3], float) / acc
        self.gyr_est = np.array(v[6:9], float) / gyr
        self.acc_radius, self.mag_radius = v[9], v[10]
        self._profile_written = False

    def _self_calibrate(self, t_ns: int, gyro_true: np.ndarray, accel_true: np.ndarray,
                        gyro_offset: np.ndarray) -> None:  # fmt: skip
        """The chip's background calibration (datasheet 3.11), on the truth's stillness."""
        still = float(np.linalg.norm(gyro_true)) < 0.3 * _DEG and (
            abs(float(np.linalg.norm(accel_true)) - G) < 0.2
        )
        if not still:
            self._still_since = None
            return
        if self._still_since is None:
            self._still_since = t_ns
            self._gyr_done_this_still = self._face_done_this_still = False
        held = (t_ns - self._still_since) * 1e-9
        if held >= 1.5 and not self._gyr_done_this_still:
            self._gyr_done_this_still = True
            self.gyr_est = gyro_offset + self.rng.normal(0.0, self.gyr_cal_sd, 3)
            self._gyr_level = 3
        if held >= 2.0 and not self._face_done_this_still:
            self._face_done_this_still = True
            d = accel_true / np.linalg.norm(accel_true)
            if all(float(d @ f) < math.cos(math.radians(45.0)) for f in self._faces):
                self._faces.append(d)
                if len(self._faces) == 6:  # its accelerometer calibration completes
                    self.acc_est = self.accel_offset - self.acc_cal_residual
                    self.acc_radius = 1000

    def _calib_stat(self, t_ns: int) -> int:
        if not self.self_cal:
            return 0xFF if t_ns > 2_000_000_000 else 0x3C
        n = len(self._faces)
        acc = 3 if n >= 6 else 2 if n >= 4 else 1 if n >= 2 else 0
        sys_ = min(acc, self._gyr_level)
        return (sys_ << 6) | (self._gyr_level << 4) | (acc << 2)

    def reset(self, t_ns: int) -> None:
        """Chip reset (SYS_TRIGGER RST_SYS or a brown-out): 650 ms without answers."""
        self._power_on(t_ns)
        self.reset_until_ns = t_ns + R.POR_NS

    # ----- physics side ---------------------------------------------------------------------
    def update(
        self, t_ns: int, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray, quat: np.ndarray
    ) -> None:
        """Called at 100 Hz with the truth at the IMU site; refreshes the data registers."""
        dt = 1.0 / self.ODR_HZ
        self.t_ns = t_ns
        n = self.noise
        s = n.scale
        self.gyro_bias_rw += self.rng.normal(
            0, n.gyro_bias_rw_dps_rts * _DEG * math.sqrt(dt) * s, 3
        )
        if self.t_ns < self.reset_until_ns or self.mode == R.MODE_CONFIG:
            return
        if t_ns < self.mode_valid_at_ns or self.stuck:
            return
        bw = self.ODR_HZ / 2.0  # noise bandwidth of the sampled output
        if self.R_ic is not None:  # the chip's axes are not the camera's
            gyro_rad_s = self.R_ic @ np.asarray(gyro_rad_s)
            accel_m_s2 = self.R_ic @ np.asarray(accel_m_s2)
            quat = _quat_times_rot(np.asarray(quat, float), self.R_ic.T)
        warm = self.warmup_k * (1.0 - math.exp(-t_ns * 1e-9 / self.warmup_tau_s))
        self.temp_c = 30.0 + warm
        if self.self_cal and self.mode in R.FUSION_MODES:
            off = self.gyro_tco * warm + self.gyro_offset + self.gyro_bias_rw + self.gyro_bias_step
            self._self_calibrate(t_ns, np.asarray(gyro_rad_s), np.asarray(accel_m_s2), off)
        gyro = (
            np.asarray(gyro_rad_s)
            + self.gyro_tco * warm
            + self.gyro_offset
            + self.gyro_bias_rw
            + self.gyro_bias_step
            + self.rng.normal(0, n.gyro_nd_dps_rthz * _DEG * math.sqrt(bw) * s, 3)
        )
        accel = (
            np.asarray(accel_m_s2)
            + self.accel_offset
            + self.rng.normal(0, n.accel_nd_ug_rthz * 1e-6 * G * math.sqrt(bw) * s, 3)
        )
        if self.mode in R.FUSION_MODES:  # offset-compensated outputs (datasheet 3.6.5)
            gyro = gyro - self.gyr_est
            accel = accel - self.acc_est
        if self._vib_hz > 0:  # sampled at the output rate: it aliases
            ph = 2.0 * math.pi * self._vib_hz * t_ns * 1e-9 + self._vib_phase
            accel = accel + self._vib_acc * np.sin(ph[:3])
            gyro = gyro + self._vib_gyr * np.sin(ph[3:])
        if n.vibration_m_s2 > 0:
            accel = accel + self.rng.normal(0, n.vibration_m_s2 / math.sqrt(3), 3)
        if self.shake_m_s2 > 0:
            accel = accel + self.rng.normal(0, self.shake_m_s2 / math.sqrt(3), 3)
        gmax = n.gyro_range_dps * _DEG
        amax = n.accel_range_g * G
        gyro = np.clip(gyro, -gmax, gmax)
        accel = np.clip(accel, -amax, amax)
        unit = self.regs[R.UNIT_SEL]
        acc_lsb, gyr_lsb = self._units()
        eul_lsb = R.EUL_LSB_PER_RAD if unit & R.UNIT_EUL_RAD else R.EUL_LSB_PER_DEG / _DEG
        q = np.asarray(quat, dtype=float)
        if n.quat_err_deg > 0:
            e = self.rng.normal(0, n.quat_err_deg * _DEG / 2, 3) * s
            q = q + 0.5 * np.array([-q[1:] @ e, *(q[0] * e + np.cross(q[1:], e))])
            q /= np.linalg.norm(q)
        yaw, pitch, roll = quat_to_euler_zyx(q)
        self._put(R.ACC_DATA_X_LSB, accel * acc_lsb)
        self._put(R.GYR_DATA_X_LSB, gyro * gyr_lsb)
        self._put(R.EUL_HEADING_LSB, np.array([yaw % (2 * math.pi), roll, pitch]) * eul_lsb)
        self._put(R.QUA_DATA_W_LSB, q * R.QUA_LSB)
        self.regs[R.TEMP] = int(round(self.temp_c)) & 0xFF
        self.calib = self._calib_stat(t_ns)
        self.regs[R.CALIB_STAT] = self.calib

    def _put(self, reg: int, values: np.ndarray) -> None:
        ints = np.clip(np.round(values), -32768, 32767).astype(int)
        self.regs[reg : reg + 2 * len(ints)] = struct.pack(f"<{len(ints)}h", *ints)


def _transmissibility(f: float, fn: float, zeta: float) -> float:
    """A base-excited mass-spring-damper's amplitude ratio at f (a rubber damper mount)."""
    r = f / fn
    return math.sqrt((1 + (2 * zeta * r) ** 2) / ((1 - r * r) ** 2 + (2 * zeta * r) ** 2))


def _quat_times_rot(q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """q ⊗ quat(R): the attitude of a frame turned by R (its axes → the parent's) inside q."""
    from firmware_app.estimation.geometry import quat_to_rotmat, rotmat_to_quat

    return rotmat_to_quat(quat_to_rotmat(q) @ R)


class Bno055UartPort:
    """pyserial-like port speaking the BNO055 UART protocol to an emulator (in-process)."""

    def __init__(self, chip: Bno055Emulator) -> None:
        self.chip = chip
        self._rx = bytearray()
        self.timeout = 0.05
        self.is_open = True

    def reset_input_buffer(self) -> None:
        self._rx.clear()

    @property
    def in_waiting(self) -> int:
        return len(self._rx)

    def write(self, data: bytes) -> int:
        self._rx += handle_uart_command(self.chip, bytes(data))
        return len(data)

    def read(self, n: int = 1) -> bytes:
        out = bytes(self._rx[:n])
        del self._rx[:n]
        return out

    def close(self) -> None:
        self.is_open = False


class Bno055UartStream:
    """The BNO055's UART side as a byte stream (for a pty): frames commands out of the
    bytes as they arrive (read: AA 01 reg len; write: AA 00 reg len data) and answers each.
    A byte that cannot start a frame gets the chip's WRONG_START_BYTE status."""

    def __init__(self, chip: Bno055Emulator) -> None:
        self.chip = chip
        self._buf = bytearray()

    def feed(self, data: bytes) -> bytes:
        self._buf += data
        out = bytearray()
        while self._buf:
            if self._buf[0] != R.UART_START:
                out += bytes([R.UART_STATUS, R.UART_WRONG_START_BYTE])
                del self._buf[0]
                continue
            if len(self._buf) < 4:
                break
            n = 4 + (self._buf[3] if self._buf[1] == R.UART_WRITE else 0)
            if len(self._buf) < n:
                break
            out += handle_uart_command(self.chip, bytes(self._buf[:n]))
            del self._buf[:n]
        return bytes(out)


def handle_uart_command(chip: Bno055Emulator, cmd: bytes) -> bytes:
    """One UART command frame → the chip's response bytes (datasheet 4.7)."""
    if len(cmd) < 4:
        return bytes([R.UART_STATUS, R.UART_MIN_LENGTH_ERROR])
    if cmd[0] != R.UART_START:
        return bytes([R.UART_STATUS, R.UART_WRONG_START_BYTE])
    op, reg, n = cmd[1], cmd[2], cmd[3]
    try:
        if op == R.UART_READ:
            if n == 0 or n > R.UART_MAX_LEN:
                return bytes([R.UART_STATUS, R.UART_MAX_LENGTH_ERROR])
            data = chip.read_regs(reg, n)
            return bytes([R.UART_READ_OK, n]) + data
        if op == R.UART_WRITE:
            payload = cmd[4 : 4 + n]
            if len(payload) != n:
                return bytes([R.UART_STATUS, R.UART_RECEIVE_CHARACTER_TIMEOUT])
            for i, b in enumerate(payload):
                chip.write_reg(reg + i, b)
            return bytes([R.UART_STATUS, R.UART_WRITE_SUCCESS])
    except OSError:
        return b""  # a chip in reset does not answer at all
    return bytes([R.UART_STATUS, R.UART_WRONG_START_BYTE])
