import numpy as np
import pytest

from firmware_app import isa
from firmware_app.clock import SimClock
from firmware_app.drivers.bmp280 import Bmp280, Bmp280Error, compensate
from skyline_sim.devices.bmp280 import Bmp280Emulator
from skyline_sim.devices.i2c import SimI2cBus


def _setup(seed=0, noise=1.3):
    clock = SimClock()
    chip = Bmp280Emulator(np.random.default_rng(seed), noise_pa=noise)
    bus = SimI2cBus()
    bus.attach(0x76, chip)
    drv = Bmp280(bus, 0x76, clock=clock)
    drv.init()
    return clock, chip, drv, bus


def test_datasheet_compensation_example():
    # BMP280 datasheet section 3.11.3 worked example.
    from firmware_app.drivers.bmp280 import Calibration

    cal = Calibration(27504, 26435, -1000, 36477, -10685, 3024, 2855, 140, -7, 15500, -14600, 6000)
    t, p = compensate(cal, 519888, 415148)
    assert t == pytest.approx(25.08, abs=0.01)
    assert p == pytest.approx(100653.27, abs=0.05)


@pytest.mark.parametrize("alt", [0.0, 400.0, 1500.0])
def test_altitude_matches_truth_within_noise(alt):
    clock, chip, drv, _ = _setup(seed=int(alt))
    alts = []
    for k in range(1, 201):
        clock.set_ns(k * 40_000_000)
        chip.update(clock.now_ns(), alt)
        s = drv.read()
        alts.append(s.alt_m)
    alts = np.array(alts)
    # 1.3 Pa RMS ≈ 0.11 m near sea level; allow the temperature-drift offset too.
    assert abs(alts.mean() - alt) < 0.6
    assert alts.std() < 0.3
    assert abs(s.pressure_pa - isa.pressure_pa(alt)) < 15.0


def test_first_read_before_conversion_is_rejected_and_implausible_values():
    clock, chip, drv, _ = _setup()
    assert drv.read() is None and drv.stats.rejected == 1  # 0x80000 "skipped" word
    chip.spike_pa = 50_000.0  # impossible pressure (150 kPa)
    chip.update(40_000_000, 100.0)
    assert drv.read() is None and drv.stats.rejected == 2
    chip.spike_pa = 0.0
    clock.set_ns(80_000_000)
    chip.update(80_000_000, 100.0)
    assert drv.read() is not None
    chip.spike_pa = -200.0  # a 17 m jump in 40 ms: a spike, rejected by the rate gate
    clock.set_ns(120_000_000)
    chip.update(120_000_000, 100.0)
    assert drv.read() is None and drv.stats.rejected == 3


def test_wrong_chip_and_bus_errors():
    clock = SimClock()
    bus = SimI2cBus()
    with pytest.raises(Bmp280Error, match="init failed"):
        Bmp280(bus, 0x76, clock=clock).init()
    clock, chip, drv, bus = _setup()
    chip.update(40_000_000, 10.0)
    bus.fail_reads = 2
    assert drv.read() is None and drv.read() is None and drv.stats.io_errors == 2
    assert drv.read() is not None
