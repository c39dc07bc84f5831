"""The board: every device the app talks to, plus the clock and the random generators.

`make_board(kind, config)` builds the firmware's own boards: the hardware (`hw`) and the
replay of a log (`replay`). The simulator builds its boards (`sim`, `hwsim`) in
`skyline_sim/boards.py` on the same helpers, so the firmware never imports the simulator
(docs/architecture.md). `board_rngs(seed)` is the one place that derives the random
generators, all from one seed (`numpy.random.SeedSequence` children), so a sim run is a
pure function of (scenario, seed, params).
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
    # hardware
    i2c_bus: int = 1  # Jetson Nano header pins 3/5 are /dev/i2c-1
    imu_address: int = 0x28
    baro_address: int = 0x76
    imu_uart: str | None = None  # e.g. /dev/ttyTHS1 with the BNO055 in UART mode
    dxl_port: str = "/dev/ttyACM0"  # OpenCR enumerates as ttyACM
    dxl_baudrate: int = 1_000_000
    camera_source: Any = 0
    camera_width: int | None = None  # ask the driver for this capture size (None: its own)
    camera_height: int | None = None
    camera_calibration: str | None = None  # intrinsics + distortion YAML (camera_calibration.py)
    # replay
    log_path: Path | None = None
    # servo mapping (SRV_ params)
    servo_ids: tuple[int, int] = (1, 2)
    servo_center: tuple[int, int] = (2048, 2048)
    servo_direction: tuple[int, int] = (1, 1)
    servo_profile_velocity: int = 0

    def set_servo_mapping(self, srv) -> None:
        """The SRV_ parameters (a snapshot) that say which servo is which and how it turns."""
        self.servo_ids = (srv.roll_id, srv.pit_id)
        self.servo_center = (srv.roll_ctr, srv.pit_ctr)
        self.servo_direction = (srv.roll_dir, srv.pit_dir)
        self.servo_profile_velocity = srv.prof_vel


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
    oracle_masks: Any | None = None  # diagnosis: t_ns -> ground-truth sky mask (sim boards)
    replay: Any | None = None
    boot_ns: int = 0
    notes: list[str] = field(default_factory=list)
    world: Any | None = None  # what a simulator board runs on (closed with the board)
    camera_calibration: Any | None = None  # camera_calibration.CameraCalibration, or None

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
        if self.world is not None:
            self.world.close()


def board_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(the world's generator, the app's): independent children of one seed."""
    world_seq, app_seq = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(world_seq), np.random.default_rng(app_seq)


def make_board(kind: str, config: BoardConfig | None = None) -> Board:
    cfg = config or BoardConfig()
    _, app_rng = board_rngs(cfg.seed)
    if kind == "hw":
        return _hw_board(cfg, app_rng)
    if kind == "replay":
        return _replay_board(cfg, app_rng)
    if kind in ("sim", "hwsim"):
        raise BoardError(f"the {kind!r} board is the simulator's: skyline_sim.boards builds it")
    raise BoardError(f"unknown board kind {kind!r} (hw, replay; the simulator adds sim, hwsim)")


def bno055_on_uart(device: str, clock: Clock):
    """The BNO055 in UART mode (PS1 high) on a serial device: 115200 8N1, as the chip fixes."""
    import serial

    from firmware_app.drivers.bno055 import Bno055Uart

    return Bno055Uart(serial.Serial(device, 115200, timeout=0.02), clock=clock)


def servo_bus(port: Any, cfg: BoardConfig, center: tuple[int, int], direction: tuple[int, int]):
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


def _hw_board(cfg: BoardConfig, app_rng: np.random.Generator) -> Board:
    from firmware_app.drivers.bmp280 import Bmp280
    from firmware_app.drivers.bno055 import Bno055I2C
    from firmware_app.drivers.camera import OpenCvCamera

    cal = board_calibration(cfg)  # a bad file stops here, before any device is opened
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
        imu = bno055_on_uart(cfg.imu_uart, clock)
    else:
        imu = Bno055I2C(bus, cfg.imu_address, clock=clock)
    imu.init()
    baro = Bmp280(bus, cfg.baro_address, clock=clock)
    baro.init()
    servos = servo_bus(open_port(cfg.dxl_port), cfg, cfg.servo_center, cfg.servo_direction)
    camera = OpenCvCamera(
        cfg.camera_source,
        clock=clock,
        threaded=True,
        width=cfg.camera_width,
        height=cfg.camera_height,
    )
    imu, servos = off_tick(imu, servos)
    return Board("hw", clock, imu, baro, camera, servos, None, app_rng, camera_calibration=cal)


def board_calibration(cfg: BoardConfig):
    """The [board] camera_calibration file, loaded and checked against camera_width ×
    camera_height when both are set (camera_calibration.CalibrationError otherwise)."""
    if not cfg.camera_calibration:
        return None
    from firmware_app.camera_calibration import load_calibration

    size = None
    if cfg.camera_width and cfg.camera_height:
        size = (cfg.camera_width, cfg.camera_height)
    return load_calibration(cfg.camera_calibration, size)


def off_tick(imu: Any, servos: Any) -> tuple[Any, Any]:
    """Wall-clock boards: the IMU and servo bus transactions in their own threads
    (drivers/io_threads.py), so bus latency is not tick jitter."""
    from firmware_app.drivers.io_threads import ImuReader, ServoWorker

    return ImuReader(imu), ServoWorker(servos)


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
