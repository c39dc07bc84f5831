"""Hardware-in-the-loop lockstep: physics → devices → SimClock → app.step(tick).

`SimWorld` owns the MuJoCo model and the device emulators and hands out the *bus objects*
(an smbus2-like I2C bus, a PortHandler-like Dynamixel transport or a real pty, a
VideoCapture-like camera). `firmware_app.board.make_board("sim")` builds the real drivers
on top of them; the firmware never imports mujoco.
"""

from __future__ import annotations

import math
import os
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from firmware_app.estimation.geometry import quat_to_euler_zyx
from firmware_app.records import TruthSample
from sim.devices.bmp280 import Bmp280Emulator
from sim.devices.bno055 import Bno055Emulator, Bno055Noise, Bno055UartPort, Bno055UartStream
from sim.devices.dynamixel import DynamixelBusEmulator, PtyBridge, SimPortHandler, Xm430
from sim.devices.i2c import SimI2cBus
from sim.physics import PHYSICS_HZ, STEP_NS, GimbalSim
from sim.scenario import Scenario, ScenarioError
from sim.terrain import sun_direction

BASE_RATE_HZ = 200
TICK_NS = 1_000_000_000 // BASE_RATE_HZ
DEFAULT_CACHE = Path(os.environ.get("SKYLINE_CACHE", Path.home() / ".cache" / "skyline-gimbal"))

if PHYSICS_HZ % BASE_RATE_HZ:
    raise RuntimeError(f"physics rate {PHYSICS_HZ} Hz must be a multiple of {BASE_RATE_HZ} Hz")
STEPS_PER_TICK = PHYSICS_HZ // BASE_RATE_HZ


@dataclass
class SimBuses:
    """What a sim board's drivers are built on."""

    i2c: SimI2cBus
    dxl_port: Any  # SimPortHandler, or a pty device path (str)
    camera: Any | None  # VideoCapture-like
    imu_uart: Any | None  # pyserial-like port for Bno055Uart
    servo_center: tuple[int, int]
    servo_direction: tuple[int, int]


class SimWorld:
    def __init__(
        self,
        scenario: Scenario,
        rng: np.random.Generator,
        cache_dir: Path | None = None,
        sim_bus: str = "inproc",
        imu_bus: str = "i2c",
        camera: bool | None = None,
    ) -> None:
        self.scenario = scenario
        self.physics = GimbalSim(scenario, Path(cache_dir or DEFAULT_CACHE))
        r_bno, r_bmp, r_cam = rng.spawn(3)
        sensors = dict(scenario.sensors)
        noise = Bno055Noise(
            vibration_m_s2=scenario.vehicle.vibration_m_s2,
            scale=float(sensors.get("bno_noise_scale", 1.0)),
        )
        self.bno = Bno055Emulator(r_bno, noise)
        self.bmp = Bmp280Emulator(r_bmp, noise_pa=float(sensors.get("baro_noise_pa", 1.3)))
        self.i2c = SimI2cBus()
        self.i2c.attach(0x28, self.bno)
        self.i2c.attach(0x76, self.bmp)
        self.servos = [Xm430(1), Xm430(2)]
        self.servo_center = (2048, 2048)
        self.servo_direction = (1, 1)
        self.dxl = DynamixelBusEmulator(self.servos)
        self.pty: PtyBridge | None = None
        self.imu_pty: PtyBridge | None = None
        self._inproc_port: SimPortHandler | None = None
        self.lock = threading.Lock()  # held by pty threads while they touch emulators
        if sim_bus == "pty":
            self.pty = PtyBridge(self.dxl, self.lock, "dxl-pty")
        elif sim_bus != "inproc":
            raise ValueError(f"sim_bus must be inproc or pty, not {sim_bus!r}")
        use_cam = scenario.camera.enabled if camera is None else camera
        self.camera = None
        if use_cam:
            from sim.devices.camera import CameraEmulator

            cc = scenario.camera
            self.camera = CameraEmulator(
                self.physics.model,
                self.physics.data,
                cc.width,
                cc.height,
                r_cam,
                exposure_s=cc.exposure_s,
                sun_dir_world=sun_direction(scenario.world),
                haze=scenario.world.haze,
            )
        if imu_bus not in ("i2c", "uart", "pty"):
            raise ValueError(f"imu_bus must be i2c, uart or pty, not {imu_bus!r}")
        self.imu_uart: Any = Bno055UartPort(self.bno) if imu_bus == "uart" else None
        if imu_bus == "pty":  # the BNO055's UART on a real pseudo-terminal (pyserial)
            self.imu_pty = PtyBridge(Bno055UartStream(self.bno), self.lock, "bno-pty")
            self.imu_uart = self.imu_pty.slave_name
        self._torque = [None, None]
        self.cam_div = TICK_NS * (BASE_RATE_HZ // scenario.camera.rate_hz)

    def buses(self) -> SimBuses:
        port = self.pty.slave_name if self.pty else self._port()
        return SimBuses(
            self.i2c, port, self.camera, self.imu_uart, self.servo_center, self.servo_direction
        )

    def _port(self) -> SimPortHandler:
        if self._inproc_port is None:
            self._inproc_port = SimPortHandler(self.dxl)
        return self._inproc_port

    @property
    def t_ns(self) -> int:
        return self.physics.t_ns

    def sample_devices(self) -> None:
        """Refresh the emulated sensors at the current physics time (before app.step)."""
        t = self.physics.t_ns
        tr = None
        if t % (1_000_000_000 // Bno055Emulator.ODR_HZ) == 0:
            tr = self.physics.truth()
            with self.lock:
                self.bno.update(t, tr.gyro_rad_s, tr.accel_m_s2, tr.cam_quat)
        if t % (1_000_000_000 // Bmp280Emulator.ODR_HZ) == 0:
            tr = tr or self.physics.truth()
            self.bmp.update(t, tr.alt_m)
        if self.camera is not None and t % self.cam_div == 0:
            tr = tr or self.physics.truth()
            self.camera.capture(t, tr.cam_quat, tr.gyro_rad_s)

    def advance(self, steps: int = STEPS_PER_TICK) -> None:
        """Step physics; the servo emulators track their goals every physics step."""
        dt = 1.0 / PHYSICS_HZ
        lock = self.lock if self.pty else None
        for _ in range(steps):
            pos, vel = self.physics.joints()
            targets = []
            if lock:
                lock.acquire()
            try:
                for axis, s in enumerate(self.servos):
                    targets.append(
                        s.update(
                            dt,
                            float(pos[axis]),
                            float(vel[axis]),
                            self.servo_center[axis],
                            self.servo_direction[axis],
                        )
                    )
                    on = s.torque and not s.unplugged
                    if on != self._torque[axis]:
                        self.physics.set_servo_torque(axis, on)
                        self._torque[axis] = on
            finally:
                if lock:
                    lock.release()
            self.physics.set_servo_targets(targets[0], targets[1])
            self.physics.step(1)

    def truth_sample(self) -> TruthSample:
        tr = self.physics.truth()
        cy, cp, cr = quat_to_euler_zyx(tr.cam_quat)
        by, bp, br = quat_to_euler_zyx(tr.base_quat)
        return TruthSample(
            tr.t_ns,
            cr,
            cp,
            cy,
            br,
            bp,
            by,
            tr.alt_m,
            float(tr.joint_pos[0]),
            float(tr.joint_pos[1]),
        )

    def close(self) -> None:
        for bridge in (self.pty, self.imu_pty):
            if bridge is not None:
                bridge.stop()
        if self.camera is not None:
            self.camera.release()


def n_ticks(duration_s: float) -> int:
    return int(math.floor(duration_s * BASE_RATE_HZ + 1e-9))


def cli_run_command(scenario: str, *args: str, board: str = "sim") -> list[str]:
    """The argv of `python -m firmware_app run --board sim --scenario S ARGS...` with this
    interpreter (tests and the fault suite start the gimbal as a user would)."""
    return [
        sys.executable,
        "-m",
        "firmware_app",
        "run",
        "--board",
        board,
        "--scenario",
        scenario,
        *args,
    ]


__all__ = [
    "SimWorld",
    "SimBuses",
    "STEPS_PER_TICK",
    "TICK_NS",
    "STEP_NS",
    "n_ticks",
    "cli_run_command",
]


@dataclass
class RunSummary:
    scenario: str
    seed: int
    ticks: int
    sim_s: float
    wall_s: float
    overruns: int
    log_path: str | None
    realtime_factor: float
    notes: list[str]


def run_scenario(
    scenario: Scenario,
    params=None,
    log_path: str | Path | None = None,
    seed: int | None = None,
    duration_s: float | None = None,
    camera: bool | None = None,
    sim_bus: str = "inproc",
    imu_bus: str = "i2c",
    truth_every: int = 2,
    progress=None,
    mavlink=None,
    signing_key: bytes | None = None,
    realtime: bool = False,
    config_path: str | None = None,
    on_tick=None,
    should_stop=None,
    oracle_masks: bool = False,
) -> RunSummary:
    """Run one scenario in lockstep and write its flight log. Deterministic given
    (scenario, seed, params) and no MAVLink peer: only the /loop/stats channel holds
    wall-clock timings.

    `mavlink` is a telemetry transport (or a link URL) for the gimbal's MAVLink endpoint.
    `realtime` paces lockstep to the wall clock, so a ground station sees true rates;
    without it the sim runs as fast as it can and telemetry rates are in sim time.
    `on_tick(tick, app, world)` runs after each tick (tests drive peers with it);
    `should_stop()` true ends the run early, cleanly (the CLI wires SIGTERM to it)."""
    from dataclasses import replace

    from firmware_app.app import GimbalApp, build_param_table
    from firmware_app.board import BoardConfig, make_board
    from firmware_app.clock import perf_ns
    from firmware_app.flightlog import FlightLogWriter

    if seed is not None:
        scenario = replace(scenario, seed=int(seed))
    if duration_s is not None:
        scenario = replace(scenario, duration_s=float(duration_s))
    table = params if params is not None else build_param_table()
    if scenario.params:
        table.apply_mapping(dict(scenario.params), f"{scenario.source} [params]", "scenario")
    srv = table.snapshot("SRV_")
    cfg = BoardConfig(
        seed=scenario.seed,
        scenario=scenario,
        sim_bus=sim_bus,
        imu_bus=imu_bus,
        camera=camera,
        servo_ids=(srv.roll_id, srv.pit_id),
        servo_center=(srv.roll_ctr, srv.pit_ctr),
        servo_direction=(srv.roll_dir, srv.pit_dir),
        servo_profile_velocity=srv.prof_vel,
        oracle_masks=oracle_masks,
    )
    from sim.faults import FaultInjector, validate_faults

    validate_faults(scenario.faults, scenario.source or scenario.name)
    board = make_board("sim", cfg)
    # Boot took sim time (driver init waits): the loop starts at the first tick after it.
    first_tick = -(-board.boot_ns // TICK_NS)
    if n_ticks(scenario.duration_s) <= first_tick:
        board.close()
        raise ScenarioError(
            f"{scenario.source or scenario.name}: duration {scenario.duration_s:g} s ends "
            f"before the drivers have booted ({first_tick / BASE_RATE_HZ:g} s of sim time): "
            "nothing would run"
        )
    world: SimWorld = board.sim
    faults = FaultInjector(world, scenario.faults)
    log = None
    if log_path is not None:
        meta = {
            "scenario": scenario.name,
            "seed": scenario.seed,
            "duration_s": scenario.duration_s,
            "source": scenario.source,
            "board": "sim",
            "mode": scenario.control.mode,
        }
        log = FlightLogWriter(log_path, metadata=meta)
        for name, value in table.values().items():
            log.write_json("/params/initial", "Param", {"name": name, "value": value}, 0)
    sp = (math.radians(scenario.control.roll_deg), math.radians(scenario.control.pitch_deg))
    app = GimbalApp(board, table, log, mode=scenario.control.mode, setpoint_rad=sp, timer=perf_ns)
    app.config_path = config_path
    autopilot = ap_link = None
    if scenario.autopilot.enabled and mavlink is not None:
        # One parser per link: the virtual flight controller cannot share an external
        # peer's link. The run goes on without it (IMU level not velocity-aided).
        app.note("sim: [autopilot] not started: the gimbal's link is the external peer's")
    elif scenario.autopilot.enabled:
        from firmware_app.telemetry.links import MemoryTransport
        from sim.autopilot import VirtualAutopilot

        mavlink, ap_link = MemoryTransport.pair()
        autopilot = VirtualAutopilot(
            ap_link,
            scenario.autopilot,
            np.random.default_rng([scenario.seed, 286]),
            gimbal_sysid=int(table.get("SYS_SYSID")),
        )
    if mavlink is not None:
        if isinstance(mavlink, str):
            from firmware_app.telemetry.links import open_link

            mavlink = open_link(mavlink)
        app.attach_mavlink(mavlink, signing_key)
    faults.attach_app(app)
    pacer = None
    if realtime:
        from firmware_app.clock import MonotonicClock

        pacer = MonotonicClock(spin_ns=0)  # sleep only: the sim need not be µs-exact
    world.advance(first_tick * STEPS_PER_TICK)
    total = n_ticks(scenario.duration_s)
    t0 = perf_ns()
    pace0 = pacer.now_ns() if pacer is not None else 0
    try:
        for tick in range(first_tick, total):
            if should_stop is not None and should_stop():
                total = tick
                break
            if pacer is not None:
                pacer.sleep_until_ns(pace0 + (tick - first_tick) * TICK_NS)
            n_events = len(faults.log)
            faults.update(world.t_ns)
            if log is not None:
                for t_ns, kind, what in faults.log[n_events:]:
                    ev = {"t_ns": t_ns, "kind": kind, "event": what}
                    log.write_json("/sim/faults", "FaultEvent", ev, t_ns)
            world.sample_devices()
            board.clock.set_ns(world.t_ns)
            if pacer is not None and log is not None and tick % 200 == 0:
                # log time ↔ the system's CLOCK_MONOTONIC, once a second (paced runs only)
                mono = {"t_ns": world.t_ns, "monotonic_ns": pacer.now_ns()}
                log.write_json("/loop/clock", "LoopClock", mono, world.t_ns)
            app.step(tick)
            if log is not None and tick % truth_every == 0:
                log.write("/sim/truth", world.truth_sample())
            world.advance()
            if autopilot is not None:
                autopilot.tick(world)
                ap_link.read(1 << 16)  # what the gimbal sends its autopilot: not used here
            if on_tick is not None:
                on_tick(tick, app, world)
            if progress is not None and tick % 200 == 0:
                progress(tick, total)
    finally:
        wall = (perf_ns() - t0) * 1e-9
        app.shutdown_servos()
        app.close()
        board.close()
    sim_s = (total - first_tick) / BASE_RATE_HZ
    stats = app.scheduler.stats()
    return RunSummary(
        scenario.name,
        scenario.seed,
        stats.ticks,
        sim_s,
        wall,
        stats.overruns,
        str(log_path) if log_path else None,
        sim_s / wall if wall > 0 else math.inf,
        list(app.status.messages or []),
    )
