"""The simulator's boards: the firmware's real drivers on emulated devices.

`sim`: lockstep, on the SimWorld's in-process buses (or a pty) and a SimClock.
`hwsim`: the hardware board's drivers and wall clock on a physics process that runs in
wall-clock time, with the Dynamixel bus and the BNO055 UART on real ptys (skyline_sim/hwsim.py).
The random generators come from `firmware_app.board.board_rngs`, as on every board.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_app.board import (
    Board,
    BoardConfig,
    BoardError,
    bno055_on_uart,
    board_rngs,
    off_tick,
    servo_bus,
)
from firmware_app.clock import MonotonicClock, SimClock
from skyline_sim.world import SimWorld


@dataclass
class SimBoardConfig(BoardConfig):
    scenario: Any = None  # skyline_sim.scenario.Scenario
    scenario_path: str | None = None  # hwsim: the physics process loads it
    sim_rt_priority: int = 0  # hwsim: SCHED_FIFO for the physics process (its pty threads)
    sim_cpus: tuple[int, ...] = ()  # hwsim: CPUs for the physics and render processes
    sim_bus: str = "inproc"  # inproc | pty (Dynamixel transport)
    imu_bus: str = "i2c"  # i2c | uart | pty
    camera: bool | None = None  # override the scenario's camera switch
    oracle_masks: bool = False  # ground-truth masks instead of the segmenter (diagnosis)
    cache_dir: Path | None = None


def make_sim_board(cfg: SimBoardConfig) -> Board:
    """The lockstep board: the real drivers on the SimWorld's emulated buses, a SimClock."""
    world_rng, app_rng = board_rngs(cfg.seed)
    if cfg.scenario is None:
        raise BoardError("a sim board needs a scenario")
    from firmware_app.drivers.bmp280 import Bmp280
    from firmware_app.drivers.bno055 import Bno055I2C, Bno055Uart
    from firmware_app.drivers.camera import OpenCvCamera

    world = SimWorld(cfg.scenario, world_rng, cfg.cache_dir, cfg.sim_bus, cfg.imu_bus, cfg.camera)
    buses = world.buses()
    clock = SimClock(0)
    try:
        if cfg.imu_bus == "uart":
            imu = Bno055Uart(buses.imu_uart, clock=clock)
        elif cfg.imu_bus == "pty":
            imu = bno055_on_uart(buses.imu_uart, clock)
        else:
            imu = Bno055I2C(buses.i2c, cfg.imu_address, clock=clock)
        imu.init()
        baro = Bmp280(buses.i2c, cfg.baro_address, clock=clock)
        baro.init()
        port = buses.dxl_port
        if isinstance(port, str):
            from firmware_app.drivers.dynamixel import open_port

            port = open_port(port)
        servos = servo_bus(port, cfg, cfg.servo_center, cfg.servo_direction)
        camera = None
        if buses.camera is not None:
            camera = OpenCvCamera(buses.camera, clock=clock, threaded=False)
    except Exception:
        world.close()
        raise
    oracle = None
    if cfg.oracle_masks and buses.camera is not None:
        buses.camera.keep_masks = True
        oracle = buses.camera.mask_at
    return Board(
        "sim",
        clock,
        imu,
        baro,
        camera,
        servos,
        None,
        app_rng,
        world=world,
        boot_ns=clock.now_ns(),
        oracle_masks=oracle,
    )


def make_hwsim_board(cfg: SimBoardConfig) -> Board:
    """The hardware board's drivers and wall clock on emulated devices: a physics process
    in wall-clock time, the Dynamixel bus and the BNO055 UART on real ptys
    (skyline_sim/hwsim.py)."""
    if cfg.scenario_path is None:
        raise BoardError("a hwsim board needs a scenario")
    world_rng, app_rng = board_rngs(cfg.seed)
    try:
        import dynamixel_sdk  # noqa: F401 (the hw extra must be there before a process starts)
        import serial  # noqa: F401

        from skyline_sim.devices.bmp280 import Bmp280Emulator
        from skyline_sim.devices.i2c import SimI2cBus
        from skyline_sim.hwsim import LiveBaro, ShmCapture, start_physics
    except ImportError as e:
        raise BoardError(f"hwsim needs the sim and hw extras ({e}); pip install -e .[all]") from e
    from firmware_app.drivers.bmp280 import Bmp280
    from firmware_app.drivers.camera import OpenCvCamera
    from firmware_app.drivers.dynamixel import open_port

    clock = MonotonicClock()
    phys = start_physics(cfg.scenario_path, cfg.seed, cfg.camera is not False, cfg.sim_rt_priority)
    try:
        imu = bno055_on_uart(phys.imu_pty, clock)
        imu.init()
        i2c = SimI2cBus()
        i2c.attach(cfg.baro_address, LiveBaro(Bmp280Emulator(world_rng), phys.alt, clock))
        baro = Bmp280(i2c, cfg.baro_address, clock=clock)
        baro.init()
        servos = servo_bus(open_port(phys.dxl_pty), cfg, cfg.servo_center, cfg.servo_direction)
        camera = None
        if phys.ring is not None:
            camera = OpenCvCamera(ShmCapture(phys.ring), clock=clock, threaded=True)
    except Exception:
        phys.stop()
        raise
    imu, servos = off_tick(imu, servos)
    return Board(
        "hwsim",
        clock,
        imu,
        baro,
        camera,
        servos,
        None,
        app_rng,
        boot_ns=clock.now_ns(),
        world=phys,
    )
