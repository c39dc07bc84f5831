import math

import numpy as np
import pytest

from firmware_app.clock import SimClock
from firmware_app.drivers import bno055_registers as R
from firmware_app.drivers.bno055 import Bno055Error, Bno055I2C, Bno055Uart
from skyline_sim.devices.bno055 import Bno055Emulator, Bno055Noise, Bno055UartPort
from skyline_sim.devices.i2c import SimI2cBus

QUIET = Bno055Noise(scale=0.0, quat_err_deg=0.0)


def _setup(noise=QUIET, uart=False, seed=0):
    clock = SimClock()
    chip = Bno055Emulator(np.random.default_rng(seed), noise)
    if uart:
        drv = Bno055Uart(Bno055UartPort(chip), clock=clock)
    else:
        bus = SimI2cBus()
        bus.attach(0x28, chip)
        drv = Bno055I2C(bus, 0x28, clock=clock)
    drv.init()
    return clock, chip, drv


T0 = 100_000_000  # after init's datasheet waits (26 ms of sim time)


def _tick(clock, chip, t_ns, gyro, accel, quat=(1.0, 0.0, 0.0, 0.0)):
    t_ns += T0
    clock.set_ns(t_ns)
    chip.update(t_ns, np.array(gyro), np.array(accel), np.array(quat))


@pytest.mark.parametrize("uart", [False, True])
def test_si_values_match_truth_within_quantisation(uart):
    clock, chip, drv = _setup(uart=uart)
    gyro = (0.3, -1.2, 2.5)  # rad/s
    accel = (1.234, -0.567, 9.7)  # m/s²
    q = np.array([math.cos(0.2), math.sin(0.2), 0.0, 0.0])
    _tick(clock, chip, 100_000_000, gyro, accel, q)
    s = drv.read()
    assert s is not None and s.t_ns == T0 + 100_000_000
    gyro_q = math.radians(1 / 16) / 2  # half an LSB of 1/16 °/s
    np.testing.assert_allclose(s.gyro_rad_s, gyro, atol=gyro_q + 1e-12)
    np.testing.assert_allclose(s.accel_m_s2, accel, atol=0.005 + 1e-12)  # half of 1/100 m/s²
    np.testing.assert_allclose(s.quat_wxyz, q, atol=0.5 / 2**14 + 1e-12)


def test_noise_follows_the_datasheet_density():
    clock, chip, drv = _setup(noise=Bno055Noise(quat_err_deg=0.0), seed=3)
    g = []
    for k in range(1, 2001):
        _tick(clock, chip, k * 10_000_000, (0.0, 0.0, 0.0), (0.0, 0.0, 9.80665))
        g.append(drv.read().gyro_rad_s)
    g = np.array(g)
    sd = np.degrees(g - g.mean(axis=0)).std(axis=0)
    expected = 0.014 * math.sqrt(50)  # °/s RMS in the 50 Hz output bandwidth
    assert np.all(np.abs(sd - expected) < 0.35 * expected), sd
    assert np.all(np.abs(np.degrees(g.mean(axis=0))) <= 1.05)  # zero-rate offset within ±1 °/s


def test_init_checks_chip_id():
    clock = SimClock()
    bus = SimI2cBus()
    drv = Bno055I2C(bus, 0x28, clock=clock)
    with pytest.raises(Bno055Error, match="not found"):
        drv.init(timeout_ns=50_000_000)


def test_i2c_oserror_is_counted_and_survived():
    clock, chip, drv = _setup()
    bus = drv.io.bus
    _tick(clock, chip, 10_000_000, (0, 0, 0), (0, 0, 9.8))
    bus.fail_reads = 3
    assert [drv.read() for _ in range(3)] == [None, None, None]
    assert drv.stats.io_errors == 3 and not drv.healthy or drv.stats.consecutive_failures == 3
    assert drv.read() is not None and drv.stats.consecutive_failures == 0


def test_garbage_is_rejected_and_counted():
    clock, chip, drv = _setup()
    _tick(clock, chip, 10_000_000, (0, 0, 0), (0, 0, 9.8))
    chip.garbage = True
    bad = [drv.read() for _ in range(20)]
    assert bad.count(None) >= 19  # random bytes almost never form a unit quaternion
    assert drv.stats.garbage >= 19
    chip.garbage = False
    assert drv.read() is not None


def test_chip_reset_mid_run_reinitialises_without_blocking():
    clock, chip, drv = _setup()
    t = 10_000_000
    _tick(clock, chip, t, (0, 0, 0), (0, 0, 9.8))
    assert drv.read() is not None
    chip.reset(t + T0)  # brown-out: 650 ms of silence, then CONFIG mode with zeroed outputs
    recovered_at = None
    for _ in range(1, 120):
        t += 10_000_000
        _tick(clock, chip, t, (0, 0, 0), (0, 0, 9.8))
        s = drv.read()
        if s is not None and recovered_at is None:
            recovered_at = t
    assert drv.stats.reinits >= 1
    assert recovered_at is not None
    assert 0.65e9 <= recovered_at - 10_000_000 <= 0.75e9
    assert chip.regs[R.OPR_MODE] == R.MODE_IMU


def test_uart_error_status_is_an_io_error():
    clock, chip, drv = _setup(uart=True)
    chip.silent = True
    assert drv.read() is None and drv.stats.io_errors == 1


@pytest.mark.parametrize("uart", [False, True])
def test_calibration_profile_is_read_and_written_in_config_mode_without_blocking(uart):
    """request_profile() / set_profile(): done by read() over the next calls (CONFIG mode
    and back: ~26 ms without samples, no sleep); a written profile compensates the outputs
    (fusion modes, datasheet 3.6.5), reads back the same, and survives a chip reset."""
    from firmware_app.drivers.bno055 import Bno055Profile

    clock, chip, drv = _setup(uart=uart)
    chip.accel_offset = np.array([0.5, -0.3, 0.2])  # m/s², what the chip's data carries
    t = 0

    def step(n=1):
        nonlocal t
        out = []
        for _ in range(n):
            t += 10_000_000
            _tick(clock, chip, t, (0, 0, 0), (0, 0, 9.8))
            out.append(drv.read())
        return out

    first = step()[0]
    np.testing.assert_allclose(first.accel_m_s2, (0.5, -0.3, 10.0), atol=0.006)
    drv.request_profile()
    got = step(5)
    assert got[0] is None and got[-1] is not None and sum(s is None for s in got) <= 4
    assert drv.profile_seq == 1 and drv.profile.values == (0,) * 11  # nothing learnt
    prof = Bno055Profile((50, -30, 20, 0, 0, 0, 16, 0, -16, 1000, 0))
    drv.set_profile(prof.to_bytes())
    step(5)
    s = step()[0]
    np.testing.assert_allclose(s.accel_m_s2, (0.0, 0.0, 9.8), atol=0.006)  # compensated
    np.testing.assert_allclose(s.gyro_rad_s, (-math.radians(1), 0, math.radians(1)), atol=2e-3)
    drv.request_profile()
    step(5)
    assert drv.profile == prof and drv.profile.acc_offset_m_s2 == (0.5, -0.3, 0.2)
    chip.reset(t + T0)  # a brown-out loses the chip's profile; the re-init writes it back
    for s in step(120)[::-1]:
        if s is not None:
            break
    np.testing.assert_allclose(s.accel_m_s2, (0.0, 0.0, 9.8), atol=0.006)
    with pytest.raises(ValueError):
        drv.set_profile(b"\x00" * 21)
