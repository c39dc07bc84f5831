"""Hardware-in-the-loop lockstep: physics → devices → SimClock → app.step(tick).

`run_scenario` builds the sim board (`skyline_sim.boards`), the firmware's `GimbalApp` on it, the
fault injector and, when the scenario has one, the virtual flight controller, then steps
them in lockstep and writes the flight log.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_app.scheduler import BASE_RATE_HZ, TICK_NS
from skyline_sim.physics import STEP_NS
from skyline_sim.scenario import Scenario, ScenarioError
from skyline_sim.world import DEFAULT_CACHE, STEPS_PER_TICK, SimBuses, SimWorld


def n_ticks(duration_s: float) -> int:
    return int(math.floor(duration_s * BASE_RATE_HZ + 1e-9))


def cli_run_command(scenario: str, *args: str, board: str = "sim") -> list[str]:
    """The argv of `skyline-gimbal run --board sim --scenario S ARGS...` with this
    interpreter (tests and the fault suite start the gimbal as a user would)."""
    return [
        sys.executable,
        "-m",
        "skyline_gimbal",
        "run",
        "--board",
        board,
        "--scenario",
        scenario,
        *args,
    ]


__all__ = [
    "DEFAULT_CACHE",
    "SimWorld",
    "SimBuses",
    "STEPS_PER_TICK",
    "TICK_NS",
    "STEP_NS",
    "n_ticks",
    "cli_run_command",
    "run_scenario",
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
    procedures: list[dict] = field(default_factory=list)  # calibration results (if any)


# documented_calibration's results by (rig, seed): the benches are deterministic, and a
# process that flies one rig several times (tests, a replay) runs them once
_CALIBRATIONS: dict[tuple, dict[str, float]] = {}


def documented_calibration(scenario: Scenario) -> dict[str, float]:
    """The parameters the documented calibration (docs/calibration.md) gives this
    scenario's rig: `calibrate imu` on its bench (skyline_sim/scenarios/calibration_imu.toml),
    then `calibrate level` on its bench (calibration.toml) with the IMU's result, both
    with the same realism and seed, as a user sets a gimbal up before flying it.
    ScenarioError if either fails."""
    key = (repr(scenario.realism), scenario.seed)  # (its overrides may hold lists)
    if key not in _CALIBRATIONS:
        _CALIBRATIONS[key] = _run_calibration(scenario)
    return dict(_CALIBRATIONS[key])


def _run_calibration(scenario: Scenario) -> dict[str, float]:
    from dataclasses import replace

    from firmware_app.app import build_param_table
    from skyline_sim.scenario import load_scenario

    table = build_param_table()
    out: dict[str, float] = {}
    for procedure, bench_name in (("imu", "calibration_imu"), ("level", "calibration")):
        bench = load_scenario(bench_name)
        rig = scenario.realism  # this rig, with the bench's own conditions (motors off)
        rig = replace(rig, calibrated=False, overrides=rig.overrides + bench.realism.overrides)
        bench = replace(bench, seed=scenario.seed, realism=rig)
        before = table.values()
        summ = run_scenario(bench, table, None, procedure=procedure)  # sets its results
        res = summ.procedures[-1] if summ.procedures else None
        if res is None or not res["ok"]:
            why = res["reason"] if res else "it did not finish"
            where = scenario.source or scenario.name
            raise ScenarioError(f"{where}: {procedure} calibration: {why}")
        out.update({n: v for n, v in table.values().items() if v != before[n]})
    return out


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
    procedure: str | None = None,
    live=None,
) -> RunSummary:
    """Run one scenario in lockstep and write its flight log. Deterministic given
    (scenario, seed, params) and no MAVLink peer: only the /loop/stats channel holds
    wall-clock timings.

    `mavlink` is a telemetry transport (or a link URL) for the gimbal's MAVLink endpoint.
    `realtime` paces lockstep to the wall clock, so a ground station sees true rates;
    without it the sim runs as fast as it can and telemetry rates are in sim time.
    `on_tick(tick, app, world)` runs after each tick (tests drive peers with it);
    `should_stop()` true ends the run early, cleanly (the CLI wires SIGTERM to it).
    `procedure`: a calibration to run from the start ("level", "imu"); the run ends with
    it. `live`: a telemetry.foxglove_live.LiveView that gets every logged message
    (`--foxglove`), with or without a log file."""
    from dataclasses import replace

    from firmware_app.app import GimbalApp, build_param_table
    from firmware_app.calibration import start_procedure
    from firmware_app.clock import perf_ns
    from firmware_app.flightlog import open_log
    from skyline_sim.boards import SimBoardConfig, make_sim_board

    if seed is not None:
        scenario = replace(scenario, seed=int(seed))
    if duration_s is not None:
        scenario = replace(scenario, duration_s=float(duration_s))
    table = params if params is not None else build_param_table()
    if scenario.params:
        table.apply_mapping(dict(scenario.params), f"{scenario.source} [params]", "scenario")
    if scenario.realism.calibrated and procedure is None:
        for name, value in documented_calibration(scenario).items():
            table.set_now(name, value, "calibration")
    cfg = SimBoardConfig(
        seed=scenario.seed,
        scenario=scenario,
        sim_bus=sim_bus,
        imu_bus=imu_bus,
        camera=camera,
        oracle_masks=oracle_masks,
    )
    cfg.set_servo_mapping(table.snapshot("SRV_"))
    from skyline_sim.faults import FaultInjector, validate_faults

    validate_faults(scenario.faults, scenario.source or scenario.name)
    board = make_sim_board(cfg)
    # Boot took sim time (driver init waits): the loop starts at the first tick after it.
    first_tick = -(-board.boot_ns // TICK_NS)
    if n_ticks(scenario.duration_s) <= first_tick:
        board.close()
        raise ScenarioError(
            f"{scenario.source or scenario.name}: duration {scenario.duration_s:g} s ends "
            f"before the drivers have booted ({first_tick / BASE_RATE_HZ:g} s of sim time): "
            "nothing would run"
        )
    world: SimWorld = board.world
    if scenario.realism.calibrated and world.camera is not None:
        board.camera_calibration = world.camera.lens  # None: the lens is the pinhole
    faults = FaultInjector(world, scenario.faults)
    log = open_log(None, None, live)  # the live view alone, or None
    if log_path is not None:
        meta = {
            "scenario": scenario.name,
            "seed": scenario.seed,
            "duration_s": scenario.duration_s,
            "source": scenario.source,
            "board": "sim",
            "mode": scenario.control.mode,
        }
        log = open_log(log_path, meta, live)
        for name, value in table.values().items():
            log.write_json("/params/initial", "Param", {"name": name, "value": value}, 0)
    sp = (math.radians(scenario.control.roll_deg), math.radians(scenario.control.pitch_deg))
    app = GimbalApp(board, table, log, mode=scenario.control.mode, setpoint_rad=sp, timer=perf_ns)
    app.config_path = config_path
    if procedure is not None:
        start_procedure(app, procedure)
    autopilot = ap_link = None
    if scenario.autopilot.enabled and mavlink is not None:
        # One parser per link: the virtual flight controller cannot share an external
        # peer's link. The run goes on without it (IMU level not velocity-aided).
        app.note("sim: [autopilot] not started: the gimbal's link is the external peer's")
    elif scenario.autopilot.enabled:
        from firmware_app.telemetry.links import MemoryTransport
        from skyline_sim.autopilot import VirtualAutopilot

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
            if app.stop_requested or (should_stop is not None and should_stop()):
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
        list(app.procedures.results),
    )
