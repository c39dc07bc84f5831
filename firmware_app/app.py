"""GimbalApp: the tick wiring of the firmware, and nothing else.

Each 200 Hz tick: apply pending parameter changes (tick boundary), then run the task table
in its fixed order (imu, baro, camera, control, telemetry, log). The work of each task
lives in its own module: the IMU path (`imu_path.py`), vision and its reference policy
(`vision/front.py`), the camera input (`camera_input.py`), health (`health.py`), servo
supervision (`servo_supervisor.py`) and the parameter table (`param_table.py`).
Components report through `emit`: typed status events (`events.py`) that go to the log,
to the MAVLink endpoint when one is attached (`attach_mavlink`), and to its commands
through `command()`, which take effect on the next control tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from firmware_app.board import Board
from firmware_app.calibration import Procedures
from firmware_app.camera_input import CameraInput
from firmware_app.control.gimbal_controller import MODES, ControllerParams, GimbalController
from firmware_app.estimation import fusion as fusion_mod
from firmware_app.events import EventLog, Severity, StatusEvent, log_event
from firmware_app.flightlog import LogSink, RecordQueue
from firmware_app.foxglove import LOG, LOG_TOPIC, SCHEMAS, TransformPublisher, log_message
from firmware_app.health import HealthMonitor, health_change_text
from firmware_app.imu_path import ImuPath
from firmware_app.param_table import SRV_PARAMS, SYS_PARAMS, build_param_table, param_groups
from firmware_app.params import ParamTable
from firmware_app.records import AttitudeEstimate, LoopRecord, ServoCommand, ServoState
from firmware_app.scheduler import Scheduler, Task
from firmware_app.servo_supervisor import ServoSupervisor, hw_error_text

# Task table: name, rate (Hz), budget (µs). The order within a tick is fixed
# (docs/architecture.md, "The tick").
TASKS = (
    # imu: the sample (read in the tick on lockstep boards, from the reader thread's queue
    # on wall-clock ones) through Madgwick and the particle filter's prediction.
    Task("imu", 100, 1500),
    # fusion: the vision results released by now weigh the particles (the costly part of
    # the filter), on the ticks the imu task leaves free.
    Task("fusion", 100, 3000, phase=1),
    Task("baro", 25, 400),
    Task("camera", 20, 1500),
    Task("control", 200, 1200),
    Task("telemetry", 50, 2500),
    Task("log", 200, 600),
    # log_flush: the flight log's buffered chunk written out every 100 ms (0.3–0.6 ms of
    # Python in the MCAP writer), on the ticks the imu task leaves free; before, the write
    # that crossed the interval did it, in the imu task on about one run in twenty.
    Task("log_flush", 100, 1500, phase=1),
)

__all__ = [
    "AppStatus",
    "GimbalApp",
    "SRV_PARAMS",
    "SYS_PARAMS",
    "TASKS",
    "build_param_table",
    "health_change_text",
    "hw_error_text",
    "param_groups",
]


@dataclass
class AppStatus:
    mode: str = "stabilize"
    health: int = 0
    last_imu_ns: int | None = None
    imu_estimate: AttitudeEstimate | None = None
    servo: ServoState | None = None
    command: ServoCommand | None = None
    events: EventLog = field(default_factory=EventLog)
    fused: AttitudeEstimate | None = None
    control_source: str = "imu"
    baro_alt_m: float | None = None
    calibrating: bool = False  # servos held still for the boot gyro calibration
    # the base moved during the boot calibration: the start was not the still, level one
    # that "level by procedure" (CAM_REF_IMU = 0) assumes
    moving_start: bool = False

    @property
    def messages(self) -> list[str]:
        """The texts of the recent events (EventLog keeps the last 1000)."""
        return self.events.texts()


class GimbalApp:
    def __init__(
        self,
        board: Board,
        params: ParamTable,
        log: LogSink | None = None,
        mode: str | None = None,
        setpoint_rad: tuple[float, float] = (0.0, 0.0),
        timer=None,
    ) -> None:
        self.board = board
        self.params = params
        self.log = log
        # the imu task's records, written by the log task of the same tick (RecordQueue)
        self._imu_log = RecordQueue(log) if log is not None else None
        self.scheduler = Scheduler(TASKS, timer=timer)
        self.rng = board.rng
        self.status = AppStatus()
        self.imu = ImuPath(params.snapshot("GCAL_"), self.emit)
        self.controller = GimbalController()
        self.fusion = fusion_mod.Fusion(params.snapshot("PF_"), params.snapshot("FUS_"))
        self.camera = CameraInput(self.emit)
        self.health = HealthMonitor(self.emit)
        self.servo_supervisor = ServoSupervisor(self.emit)
        self.vision = None
        self.mavlink = None
        self.config_path: str | None = None  # where a MAVLink "save parameters" writes
        self.procedures = Procedures(self)  # calibration procedures (calibration.py)
        self.stop_requested = False  # the runners end the run at the next tick
        self._last_gyro = (0.0, 0.0, 0.0)
        self._tf = TransformPublisher()  # /tf for Foxglove's 3D panel (foxglove.py)
        self._param_version = -1
        self._refresh_params()
        mode = mode if mode is not None else MODES[self.params.get("CTL_MODE")]
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}")
        self.status.mode = mode
        self.setpoint = setpoint_rad
        self._handlers = {
            "imu": self._task_imu,
            "fusion": self._task_fusion,
            "baro": self._task_baro,
            "camera": self._task_camera,
            "control": self._task_control,
            "telemetry": self._task_telemetry,
            "log": self._task_log,
            "log_flush": self._task_log_flush,
        }
        self._tick_t_ns = 0
        self._tick = 0
        self._record: LoopRecord | None = None
        self._start_ns: int | None = None
        if board.camera is not None and self.params.get("FUS_VISION"):
            from firmware_app.vision.front import start_vision

            self.vision = start_vision(board, params, self.rng, self.emit)
            if self.vision is not None:
                self.vision.on_flow = self.imu.set_flow

    # ----- events, parameters, commands -----------------------------------------------------
    def emit(self, kind: str, severity: Severity, text: str, origin: str = "app") -> None:
        """A status event: kept for the MAVLink endpoint, written to the flight log and
        to the `skyline_gimbal.events` logger (the journal, on a wall-clock run)."""
        ev = StatusEvent(self._tick_t_ns, kind, severity, text, origin)
        self.status.events.append(ev)
        log_event(ev)
        if self.log is not None:
            rec = {"t_ns": self._tick_t_ns, "text": text, "severity": severity.name.lower()}
            rec["kind"] = kind
            self.log.write_json("/status/text", "StatusText", rec, self._tick_t_ns)
            fx = log_message(self._tick_t_ns, severity, text, kind)
            self.log.write_json(LOG_TOPIC, LOG, fx, self._tick_t_ns, SCHEMAS[LOG])

    def note(self, text: str, severity: Severity = Severity.INFO, kind: str = "system") -> None:
        self.emit(kind, severity, text)

    def _refresh_params(self) -> None:
        if self.params.version == self._param_version:
            return
        self.imu.set_params(self.params.snapshot("AHRS_"))
        self.imu.set_accel_cal(self.params.snapshot("INS_"))
        self.controller.set_params(
            ControllerParams.from_snapshots(
                self.params.snapshot("MNT_"), self.params.snapshot("CTL_")
            )
        )
        self.sys = self.params.snapshot("SYS_")
        self.srv = self.params.snapshot("SRV_")
        # The filter and vision tunables apply live too.
        self.fusion.pf.params = self.params.snapshot("PF_")
        self.fusion.params = self.params.snapshot("FUS_")
        if self.vision is not None:
            self.vision.apply_params(self.params)
        self._param_version = self.params.version

    def set_mode(self, mode: str) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}")
        if mode != self.status.mode:
            self.emit("control", Severity.INFO, f"mode {self.status.mode} -> {mode}")
            self.status.mode = mode

    def attach_mavlink(self, transport, signing_key: bytes | None = None) -> None:
        from firmware_app.clock import wall_time_s
        from firmware_app.telemetry.mavlink_gimbal import MavlinkGimbal

        self.mavlink = MavlinkGimbal(
            transport, self, signing_key, wall_time_s() if signing_key else None
        )
        if self.vision is not None:  # the panorama's odometer takes its velocity too
            self.vision.motion = self.mavlink.vehicle_motion

    @property
    def last_gyro(self) -> tuple[float, float, float]:
        return self._last_gyro

    def command(self, mode: str, roll_rad: float, pitch_rad: float, source: str) -> None:
        """A mode and setpoint from outside (MAVLink); applies from the next control tick.
        In `stabilize` the setpoint is the camera's roll/pitch to the horizon, in `hold`
        the joint angles (follow the vehicle). Each change is logged."""
        if mode not in MODES or not (math.isfinite(roll_rad) and math.isfinite(pitch_rad)):
            raise ValueError(f"bad command {mode!r} {roll_rad!r} {pitch_rad!r}")
        changed_mode = mode != self.status.mode
        self.set_mode(mode)
        new = (float(roll_rad), float(pitch_rad))
        if new != self.setpoint or changed_mode:
            self.setpoint = new
            if self.log is not None:
                rec = {"t_ns": self._tick_t_ns, "mode": mode, "roll_rad": new[0]}
                rec.update({"pitch_rad": new[1], "source": source})
                self.log.write_json("/telemetry/command", "GimbalCommand", rec, self._tick_t_ns)

    def save_params(self) -> str | None:
        if self.config_path is None:
            return None
        self.params.save_toml(self.config_path)
        return self.config_path

    # ----- the tick -------------------------------------------------------------------------
    def step(self, tick: int) -> LoopRecord:
        t = self.board.clock.now_ns()
        if self._start_ns is None:
            self._start_ns = t
        self._tick_t_ns, self._tick = t, tick
        for ev in self.params.apply_pending(t):
            if self.log is not None:
                self.log.write_param_event(ev)
        self._refresh_params()
        ran = self.scheduler.run_tick(tick, self._handlers)
        return self._record if self._record is not None else self._make_record(ran)

    def _make_record(self, ran: tuple[str, ...]) -> LoopRecord:
        st = self.status
        sp = self.setpoint
        return LoopRecord(
            self._tick, self._tick_t_ns, ran, st.imu_estimate, st.command, st.servo,
            sp[0], sp[1], st.health, st.mode,
        )  # fmt: skip

    def _task_imu(self) -> None:
        imu = self.board.imu
        if imu is None:
            return
        # Wall-clock boards read the IMU in its own thread and queue the samples
        # (drivers/io_threads.py); the lockstep boards read it here, one sample a call.
        samples = imu.drain() if hasattr(imu, "drain") else [imu.read()]
        motion = self.mavlink.vehicle_motion if self.mavlink is not None else None
        fresh = False
        for s in samples:
            if s is None:
                continue
            u = self.imu.on_sample(s, motion, self._imu_log)
            if u is None:
                continue
            fresh = True
            self.status.last_imu_ns = u.t_ns
            self.status.imu_estimate = u.estimate
            self._last_gyro = u.gyro
            if self.vision is not None:
                e = u.estimate
                self.fusion.on_imu(
                    u.t_ns, u.gyro, u.dt_s, e.roll_rad, e.pitch_rad, e.yaw_rad, self.rng,
                    u.vel_aided, u.vel_sd, u.gyro_epoch,
                )  # fmt: skip
        if fresh and self.vision is not None:
            self._publish_fused(self._imu_log)
        self.procedures.poll()

    def _task_fusion(self) -> None:
        if self.vision is not None and self.status.last_imu_ns is not None:
            if self.vision.update(self._tick, self._tick_t_ns, self.fusion, self.rng, self.log):
                self._publish_fused()

    def _publish_fused(self, log=None) -> None:
        fused = self.fusion.estimate()
        self.status.fused = fused
        log = log if log is not None else self.log
        if log is not None and fused.valid:
            log.write("/estimate/fusion", fused)

    def _task_baro(self) -> None:
        b = self.board.baro.read() if self.board.baro is not None else None
        if b is not None:
            self.status.baro_alt_m = b.alt_m
            if self.log is not None:
                self.log.write("/baro", b)

    def _task_camera(self) -> None:
        cam = self.board.camera
        if cam is None:
            return
        f = self.camera.poll(cam, self.board.realtime, self._tick_t_ns, self.sys, self.log)
        if f is not None and self.vision is not None:
            self.vision.on_frame(
                f, self._tick, self._tick_t_ns, self._start_ns, self.status, self.fusion, self.log
            )

    def _imu_valid(self) -> bool:
        last = self.status.last_imu_ns
        return last is not None and (self._tick_t_ns - last) <= self.sys.imu_timeout * 1e9

    def _task_control(self) -> None:
        servos = self.board.servos
        state = servos.read_state() if servos is not None else None
        st = self.status
        if state is not None:
            st.servo = ServoState(
                self._tick_t_ns, state.roll_rad, state.pitch_rad, state.roll_vel_rad_s,
                state.pitch_vel_rad_s, state.hw_error, state.voltage_v,
            )  # fmt: skip
        est = st.imu_estimate
        source = "fusion" if st.fused is not None and st.fused.valid else "imu"
        if source != st.control_source:
            self.emit("control", Severity.INFO, f"control estimate: {source}")
            st.control_source = source
        if source == "fusion":
            est = st.fused
        valid = self._imu_valid() and est is not None
        jr = st.servo.roll_rad if st.servo else math.nan
        jp = st.servo.pitch_rad if st.servo else math.nan
        mode, sp = st.mode, self.setpoint
        st.calibrating = self.procedures.holding(self._tick_t_ns, self._start_ns)
        if st.calibrating:
            mode, sp = "hold", (0.0, 0.0)  # a still camera for the gyro offset (gyro_cal.py)
        cmd = self.controller.step(
            self._tick_t_ns, 1.0 / self.scheduler.base_hz, mode,
            est.roll_rad if valid else math.nan, est.pitch_rad if valid else math.nan,
            self._last_gyro, jr, jp, sp[0], sp[1],
        )  # fmt: skip
        st.command = cmd
        self._tf.maybe(self.log, self._tick_t_ns, est if valid else None, jr, jp)
        if servos is not None:
            servos.write(cmd)
            if self._tick % 20 == 0:
                self.servo_supervisor.check(self._tick_t_ns, servos, self.srv)

    def _task_telemetry(self) -> None:
        v = self.vision
        h = self.health.evaluate(
            self._tick_t_ns, self._start_ns, self.board, self.log, self._imu_valid(), self.sys,
            self.camera, v.seg_reason if v is not None else "",
            self.status.control_source == "fusion",
        )  # fmt: skip
        self.health.report(h)
        self.status.health = h
        if self.mavlink is not None:
            from firmware_app.clock import wall_time_s

            self.mavlink.tick(self._tick_t_ns, wall_time_s() if self.mavlink.signing else None)
            if self.log is not None and self._tick % (self.scheduler.base_hz) == 0:
                c = self.mavlink.counters.as_dict()
                c["t_ns"] = self._tick_t_ns
                c["sysid"] = self.mavlink.sysid
                self.log.write_json("/telemetry/mavlink", "MavlinkCounters", c, self._tick_t_ns)

    def _task_log(self) -> None:
        rec = self._make_record(self.scheduler.due(self._tick))
        self._record = rec
        if self.log is not None:
            self._imu_log.drain()
            self.log.write("/loop", rec)

    def _task_log_flush(self) -> None:
        if self.log is not None:
            self.log.flush_due(self._tick_t_ns)

    def shutdown_servos(self) -> None:
        """End of run (SIGTERM, Ctrl-C, duration): torque off, said in the log."""
        self.servo_supervisor.shutdown(self.board.servos)

    def close(self) -> None:
        if self.vision is not None:
            self.vision.close()
        if self.mavlink is not None:
            self.mavlink.close()
        if self.log is not None:
            self._imu_log.drain()
            stats = self.scheduler.stats()
            self.log.write("/loop/stats", stats, log_time_ns=self._tick_t_ns)
            self.log.close()
