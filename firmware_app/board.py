"""The board: every device the app talks to, plus the clock and the random generators.

`make_board(kind, config)` is the one factory that chooses hardware, simulation or replay
(STYLE rule 4). It is also the only place that creates random generators, all from one
seed (`numpy.random.SeedSequence` children), so a sim run is a pure function of
(scenario, seed, params).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_app.clock import Clock, MonotonicClock, SimClock


class BoardError(RuntimeError):
    pass


@dataclass
class BoardConfig:
    seed: int = 0
    # sim
    scenario: Any = None  # sim.scenario.Scenario
    scenario_path: str | None = None  # hwsim: the physics process loads it
    sim_rt_priority: int = 0  # hwsim: SCHED_FIFO for the physics process (its pty threads)
    sim_cpus: tuple[int, ...] = ()  # hwsim: CPUs for the physics and render processes
    sim_bus: str = "inproc"  # inproc | pty (Dynamixel transport)
    imu_bus: str = "i2c"  # i2c | uart
    camera: bool | None = None  # override the scenario's camera switch
    oracle_masks: bool = False  # sim: ground-truth masks instead of the segmenter
    cache_dir: Path | None = None
    # hardware
    i2c_bus: int = 1  # Jetson Nano header pins 3/5 are /dev/i2c-1
    imu_address: int = 0x28
    baro_address: int = 0x76
    imu_uart: str | None = None  # e.g. /dev/ttyTHS1 with the BNO055 in UART mode
    dxl_port: str = "/dev/ttyACM0"  # OpenCR enumerates as ttyACM
    dxl_baudrate: int = 1_000_000
    camera_source: Any = 0
    # replay
    log_path: Path | None = None
    # servo mapping (SRV_ params)
    servo_ids: tuple[int, int] = (1, 2)
    servo_center: tuple[int, int] = (2048, 2048)
    servo_direction: tuple[int, int] = (1, 1)
    servo_profile_velocity: int = 0


@dataclass
class Board:
    kind: str
    clock: Clock
    imu: Any | None
    baro: Any | None
    camera: Any | None
    servos: Any | None
    link: Any | None
    rng: np.random.Generator  # for the app's stochastic algorithms (particle filter)
    sim: Any | None = None  # sim.hil.SimWorld on sim boards
    oracle_masks: Any | None = None  # sim diagnosis: t_ns -> ground-truth sky mask
    replay: Any | None = None
    boot_ns: int = 0
    notes: list[str] = field(default_factory=list)
    physics: Any | None = None  # hwsim: the physics process (sim.hwsim.PhysicsHandle)

    @property
    def realtime(self) -> bool:
        """Wall-clock boards: threaded camera and vision, results when they are ready."""
        return self.kind in ("hw", "hwsim")

    def close(self) -> None:
        for dev in (self.servos, self.camera, self.imu):
            if dev is not None and hasattr(dev, "close"):
                try:
                    dev.close()
                except Exception as e:  # closing must not hide the run's result
                    self.notes.append(f"close {type(dev).__name__}: {e}")
        if self.sim is not None:
            self.sim.close()
        if self.physics is not None:
            self.physics.stop()


def make_board(kind: str, config: BoardConfig | None = None) -> Board:
    cfg = config or BoardConfig()
    seq = np.random.SeedSequence(cfg.seed)
    world_seq, app_seq = seq.spawn(2)
    app_rng = np.random.default_rng(app_seq)
    if kind == "sim":
        return _sim_board(cfg, np.random.default_rng(world_seq), app_rng)
    if kind == "hw":
        return _hw_board(cfg, app_rng)
    if kind == "replay":
        return _replay_board(cfg, app_rng)
    if kind == "hwsim":
        return _hwsim_board(cfg, np.random.default_rng(world_seq), app_rng)
    raise BoardError(f"unknown board kind {kind!r} (hw, hwsim, sim, replay)")


def _bno055_on_uart(device: str, clock: Clock):
    """The BNO055 in UART mode (PS1 high) on a serial device: 115200 8N1, as the chip fixes."""
    import serial

    from firmware_app.drivers.bno055 import Bno055Uart

    return Bno055Uart(serial.Serial(device, 115200, timeout=0.02), clock=clock)


def _servo_bus(port: Any, cfg: BoardConfig, center: tuple[int, int], direction: tuple[int, int]):
    from firmware_app.drivers.dynamixel import DynamixelBus

    bus = DynamixelBus(
        port,
        cfg.servo_ids,
        cfg.dxl_baudrate,
        center_ticks=center,
        direction=direction,
        profile_velocity=cfg.servo_profile_velocity,
    )
    bus.open()
    return bus


def _sim_board(
    cfg: BoardConfig, world_rng: np.random.Generator, app_rng: np.random.Generator
) -> Board:
    if cfg.scenario is None:
        raise BoardError("a sim board needs a scenario")
    try:
        from sim.hil import SimWorld  # the simulator provides buses; firmware never imports mujoco
    except ImportError as e:
        raise BoardError(f"the simulator is not installed ({e}); pip install -e .[sim]") from e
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
            imu = _bno055_on_uart(buses.imu_uart, clock)
        else:
            imu = Bno055I2C(buses.i2c, cfg.imu_address, clock=clock)
        imu.init()
        baro = Bmp280(buses.i2c, cfg.baro_address, clock=clock)
        baro.init()
        port = buses.dxl_port
        if isinstance(port, str):
            from firmware_app.drivers.dynamixel import open_port

            port = open_port(port)
        servos = _servo_bus(port, cfg, cfg.servo_center, cfg.servo_direction)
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
        sim=world,
        boot_ns=clock.now_ns(),
        oracle_masks=oracle,
    )


def _hw_board(cfg: BoardConfig, app_rng: np.random.Generator) -> Board:
    from firmware_app.drivers.bmp280 import Bmp280
    from firmware_app.drivers.bno055 import Bno055I2C
    from firmware_app.drivers.camera import OpenCvCamera

    clock = MonotonicClock()
    try:
        import dynamixel_sdk  # noqa: F401 (open_port needs it)
        import smbus2
    except ImportError as e:
        raise BoardError(f"hardware extras missing ({e}); pip install -e .[hw]") from e
    from firmware_app.drivers.dynamixel import open_port

    try:
        bus = smbus2.SMBus(cfg.i2c_bus)
    except OSError as e:
        raise BoardError(f"cannot open /dev/i2c-{cfg.i2c_bus}: {e}") from e
    if cfg.imu_uart:
        imu = _bno055_on_uart(cfg.imu_uart, clock)
    else:
        imu = Bno055I2C(bus, cfg.imu_address, clock=clock)
    imu.init()
    baro = Bmp280(bus, cfg.baro_address, clock=clock)
    baro.init()
    servos = _servo_bus(open_port(cfg.dxl_port), cfg, cfg.servo_center, cfg.servo_direction)
    camera = OpenCvCamera(cfg.camera_source, clock=clock, threaded=True)
    imu, servos = _off_tick(imu, servos)
    return Board("hw", clock, imu, baro, camera, servos, None, app_rng)


def _off_tick(imu: Any, servos: Any) -> tuple[Any, Any]:
    """Wall-clock boards: the IMU and servo bus transactions in their own threads
    (drivers/io_threads.py), so bus latency is not tick jitter."""
    from firmware_app.drivers.io_threads import ImuReader, ServoWorker

    return ImuReader(imu), ServoWorker(servos)


def _hwsim_board(
    cfg: BoardConfig, world_rng: np.random.Generator, app_rng: np.random.Generator
) -> Board:
    """The hardware board's drivers and wall clock on emulated devices: a physics process
    in wall-clock time, the Dynamixel bus and the BNO055 UART on real ptys (sim/hwsim.py)."""
    if cfg.scenario_path is None:
        raise BoardError("a hwsim board needs a scenario")
    try:
        import dynamixel_sdk  # noqa: F401 (the hw extra must be there before a process starts)
        import serial  # noqa: F401

        from sim.devices.bmp280 import Bmp280Emulator
        from sim.devices.i2c import SimI2cBus
        from sim.hwsim import LiveBaro, ShmCapture, start_physics
    except ImportError as e:
        raise BoardError(f"hwsim needs the sim and hw extras ({e}); pip install -e .[all]") from e
    from firmware_app.drivers.bmp280 import Bmp280
    from firmware_app.drivers.camera import OpenCvCamera
    from firmware_app.drivers.dynamixel import open_port

    clock = MonotonicClock()
    phys = start_physics(cfg.scenario_path, cfg.seed, cfg.camera is not False, cfg.sim_rt_priority)
    try:
        imu = _bno055_on_uart(phys.imu_pty, clock)
        imu.init()
        i2c = SimI2cBus()
        i2c.attach(cfg.baro_address, LiveBaro(Bmp280Emulator(world_rng), phys.alt, clock))
        baro = Bmp280(i2c, cfg.baro_address, clock=clock)
        baro.init()
        servos = _servo_bus(open_port(phys.dxl_pty), cfg, cfg.servo_center, cfg.servo_direction)
        camera = None
        if phys.ring is not None:
            camera = OpenCvCamera(ShmCapture(phys.ring), clock=clock, threaded=True)
    except Exception:
        phys.stop()
        raise
    imu, servos = _off_tick(imu, servos)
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
        physics=phys,
    )


def _replay_board(cfg: BoardConfig, app_rng: np.random.Generator) -> Board:
    from firmware_app.drivers.replay import ReplaySource

    if cfg.log_path is None:
        raise BoardError("a replay board needs a log path")
    clock = SimClock(0)
    src = ReplaySource(cfg.log_path, clock)
    return Board(
        "replay",
        clock,
        src.imu,
        src.baro,
        None,
        src.servos,
        None,
        app_rng,
        replay=src,
        boot_ns=src.start_ns,
    )
