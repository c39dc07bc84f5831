"""GimbalApp: the only place that wires estimation, control and telemetry together.

Each 200 Hz tick: apply pending parameter changes (tick boundary), then run the task table
in its fixed order (imu, baro, camera, control, telemetry, log). The telemetry task (50 Hz)
checks health and, when a link is attached (`attach_mavlink`), runs the MAVLink endpoint:
commands it accepts arrive through `command()` and take effect on the next control tick.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from firmware_app.board import Board
from firmware_app.control.gimbal_controller import (
    CTL_PARAMS,
    MNT_PARAMS,
    MODES,
    ControllerParams,
    GimbalController,
)
from firmware_app.estimation import fusion as fusion_mod
from firmware_app.estimation import ground_plane as gnd_mod
from firmware_app.estimation import gyro_cal as gcal_mod
from firmware_app.estimation import particle_filter as pf_mod
from firmware_app.estimation import segmenter as seg_mod
from firmware_app.estimation import skyline as sky_mod
from firmware_app.estimation.geometry import quat_to_euler_zyx
from firmware_app.estimation.madgwick import PARAMS as AHRS_PARAMS
from firmware_app.estimation.madgwick import Madgwick
from firmware_app.estimation.vel_aid import centripetal_in_body
from firmware_app.flightlog import FlightLogWriter
from firmware_app.params import Param, ParamGroup, ParamTable
from firmware_app.records import (
    HEALTH_BARO,
    HEALTH_CAMERA,
    HEALTH_ESTIMATOR,
    HEALTH_IMU,
    HEALTH_LOG,
    HEALTH_SERVO,
    HEALTH_VISION,
    AttitudeEstimate,
    LoopRecord,
    ServoCommand,
    ServoState,
)
from firmware_app.scheduler import Scheduler, Task

# Task table (STYLE rule 7): name, rate (Hz), budget (µs). Order within a tick is fixed.
TASKS = (
    # imu: the sample (read in the tick on lockstep boards, from the reader thread's queue
    # on wall-clock ones) through Madgwick, the particle filter's prediction and the vision
    # updates released at this tick; 0.46-0.71 ms median on the 2-core soak.
    Task("imu", 100, 1500),
    Task("baro", 25, 400),
    Task("camera", 20, 1500),
    Task("control", 200, 1200),
    Task("telemetry", 50, 2500),
    Task("log", 200, 600),
)


SYS_PARAMS = ParamGroup(
    "SYS_",
    [
        Param(
            "IMU_TIMEOUT",
            float,
            0.1,
            range=(0.02, 2.0),
            units="s",
            doc="IMU silent this long: estimator invalid, servos hold",
        ),
        Param(
            "FRAME_LOG_N",
            int,
            20,
            range=(0, 1000),
            units="",
            doc="log one camera frame in N (0: none)",
        ),
        Param(
            "CAM_TIMEOUT",
            float,
            0.5,
            range=(0.05, 10.0),
            units="s",
            doc="no camera frame this long (camera enabled): camera unhealthy",
        ),
        Param(
            "FROZEN_N",
            int,
            3,
            range=(2, 100),
            units="",
            doc="this many identical frames in a row: camera frozen, frames not used",
        ),
        Param(
            "SPIN_US",
            int,
            1000,
            range=(0, 2000),
            units="us",
            doc="hw loop: busy-wait the last this-much of each tick's sleep (CPU vs precision)",
            reboot=True,
        ),
        Param(
            "VIS_PROC",
            int,
            1,
            range=(0, 1),
            units="",
            doc="wall-clock boards: vision in its own process (1) or a thread of the loop's (0)",
            reboot=True,
        ),
        Param(
            "RT_IO",
            int,
            0,
            range=(0, 1),
            units="",
            doc="with --rt-priority P: the bus and camera threads SCHED_FIFO at P-1 too",
            reboot=True,
        ),
        Param(
            "VIS_NICE",
            int,
            5,
            range=(0, 19),
            units="",
            doc="nice level of the vision process (the loop keeps the CPU it needs first)",
            reboot=True,
        ),
        Param(
            "SYSID",
            int,
            1,
            range=(1, 255),
            units="",
            doc="MAVLink system id (an autopilot's is adopted, MAV_ADOPT_SYSID)",
        ),
    ],
)
SRV_PARAMS = ParamGroup(
    "SRV_",
    [
        Param(
            "ROLL_ID",
            int,
            1,
            range=(0, 252),
            units="",
            doc="Dynamixel id of the roll servo",
            reboot=True,
        ),
        Param(
            "PIT_ID",
            int,
            2,
            range=(0, 252),
            units="",
            doc="Dynamixel id of the pitch servo",
            reboot=True,
        ),
        Param(
            "ROLL_CTR",
            int,
            2048,
            range=(0, 4095),
            units="tick",
            doc="roll servo tick at 0 rad",
            reboot=True,
        ),
        Param(
            "PIT_CTR",
            int,
            2048,
            range=(0, 4095),
            units="tick",
            doc="pitch servo tick at 0 rad",
            reboot=True,
        ),
        Param(
            "ROLL_DIR", int, 1, range=(-1, 1), units="", doc="roll direction (+1/-1)", reboot=True
        ),
        Param(
            "PIT_DIR", int, 1, range=(-1, 1), units="", doc="pitch direction (+1/-1)", reboot=True
        ),
        Param(
            "PROF_VEL",
            int,
            0,
            range=(0, 1023),
            units="0.229rpm",
            doc="Profile Velocity (0: unlimited)",
            reboot=True,
        ),
        Param(
            "REBOOT_N",
            int,
            3,
            range=(0, 20),
            units="",
            doc="servo hardware error: reboot it at most this many times per run (0: never)",
        ),
        Param(
            "REBOOT_S",
            float,
            1.0,
            range=(0.1, 30.0),
            units="s",
            doc="servo hardware error: wait this long before rebooting the servo",
        ),
    ],
)


_HEALTH_NAMES = (
    (HEALTH_IMU, "IMU"),
    (HEALTH_BARO, "BARO"),
    (HEALTH_CAMERA, "CAMERA"),
    (HEALTH_SERVO, "SERVO"),
    (HEALTH_LOG, "LOG"),
    (HEALTH_ESTIMATOR, "ESTIMATOR"),
    (HEALTH_VISION, "VISION"),
)
_HW_ERRORS = (
    (0x01, "input voltage"),
    (0x04, "overheating"),
    (0x08, "encoder"),
    (0x10, "electrical shock"),
    (0x20, "overload"),
)


def health_change_text(old: int, new: int) -> str:
    """'+IMU +ESTIMATOR -VISION': the bits raised and cleared."""
    parts = [("+" if new & bit else "-") + name for bit, name in _HEALTH_NAMES if (old ^ new) & bit]
    return " ".join(parts) or "no change"


def hw_error_text(bits: int) -> str:
    return ", ".join(n for b, n in _HW_ERRORS if bits & b) or "unknown"


def param_groups() -> list[ParamGroup]:
    """Every declared parameter group, in the fixed order that gives MAVLink indices."""
    from firmware_app.telemetry.mavlink_gimbal import PARAMS as MAV_PARAMS
    from firmware_app.vision import CAM_PARAMS

    return [
        SYS_PARAMS,
        AHRS_PARAMS,
        gcal_mod.PARAMS,
        CTL_PARAMS,
        MNT_PARAMS,
        SRV_PARAMS,
        CAM_PARAMS,
        seg_mod.PARAMS,
        sky_mod.PARAMS,
        gnd_mod.PARAMS,
        pf_mod.PARAMS,
        fusion_mod.PARAMS,
        MAV_PARAMS,
    ]


def build_param_table() -> ParamTable:
    return ParamTable(param_groups())


@dataclass
class AppStatus:
    mode: str = "stabilize"
    health: int = 0
    last_imu_ns: int | None = None
    imu_estimate: AttitudeEstimate | None = None
    servo: ServoState | None = None
    command: ServoCommand | None = None
    messages: list[str] | None = None
    fused: AttitudeEstimate | None = None
    control_source: str = "imu"
    baro_alt_m: float | None = None


def _providers_text(providers: list[str], missing: list[str]) -> str:
    short = [p.replace("ExecutionProvider", "") for p in missing]
    return providers[0].replace("ExecutionProvider", "") + (
        f" ({', '.join(short)} not usable here)" if short else ""
    )


class GimbalApp:
    def __init__(
        self,
        board: Board,
        params: ParamTable,
        log: FlightLogWriter | None = None,
        mode: str | None = None,
        setpoint_rad: tuple[float, float] = (0.0, 0.0),
        timer=None,
    ) -> None:
        self.board = board
        self.params = params
        self.log = log
        self.scheduler = Scheduler(TASKS, timer=timer)
        self.madgwick = Madgwick()  # the estimate the gimbal uses (velocity-aided if it can)
        self.madgwick_raw: Madgwick | None = None  # the thesis's plain Madgwick, once aided
        self._vel_aided = False
        self.gyro_cal = gcal_mod.GyroCalibrator(params.snapshot("GCAL_"))
        self.controller = GimbalController()
        self.fusion = fusion_mod.Fusion(params.snapshot("PF_"), params.snapshot("FUS_"))
        self.vision = None
        self._vision_errors_seen = 0
        self._last_gyro = (0.0, 0.0, 0.0)
        self._param_version = -1
        self._refresh_params()
        mode = mode if mode is not None else MODES[self.params.get("CTL_MODE")]
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}")
        self.status = AppStatus(mode=mode, messages=[])
        self.setpoint = setpoint_rad
        self._last_imu_t: int | None = None
        self._frames = 0
        self._handlers = {
            "imu": self._task_imu,
            "baro": self._task_baro,
            "camera": self._task_camera,
            "control": self._task_control,
            "telemetry": self._task_telemetry,
            "log": self._task_log,
        }
        self._tick_t_ns = 0
        self._tick = 0
        self._reported_health = 0
        self._rerefs = 0
        self._imu_rejected = 0
        self._hold_over = False
        self._imu_lost_since: int | None = None
        self._last_frame_ns: int | None = None
        self._last_seq: int | None = None
        self._frame_digest: int | None = None
        self._same_frames = 0
        self._seg_reason = ""
        self._camera_problem = ""
        self._log_error_reported = False
        self._servo_fault = [None, None]  # per axis: (first seen ns, hardware error bits)
        self._servo_reboots = 0
        self._servo_restore_at: list[int | None] = [None, None]
        self._servo_msg_seen: str | None = None
        self._record: LoopRecord | None = None
        self._start_ns: int | None = None
        self.rng = board.rng
        self.mavlink = None
        self.config_path: str | None = None  # where a MAVLink "save parameters" writes
        self.commands: list[tuple[int, str, float, float, str]] = []
        if board.camera is not None and self.params.get("FUS_VISION"):
            self._start_vision()

    def _start_vision(self) -> None:
        """Load the segmenter; if that fails the gimbal runs IMU-only and says why."""
        from firmware_app.vision import VisionPipeline, VisionScheduler

        oracle = getattr(self.board, "oracle_masks", None)
        if self.board.realtime and self.params.get("SYS_VIS_PROC") and oracle is None:
            self._start_vision_process()
            return
        try:
            if oracle is not None:  # sim diagnosis: ground-truth masks, no network
                seg = seg_mod.OracleSegmenter(oracle, self.params.snapshot("SEG_"))
                self._message("vision on ORACLE masks (simulator ground truth)")
            else:
                seg = seg_mod.Segmenter(params=self.params.snapshot("SEG_"))
                self._message("vision on " + _providers_text(seg.providers, seg.missing))
        except Exception as e:
            self._message(f"vision disabled: {e}")
            return
        self._vision_rng = self.rng.spawn(1)[0]  # the worker never shares the loop's generator
        pipe = VisionPipeline(
            seg,
            self.params.snapshot("SKY_"),
            self.params.get("CAM_FOVY"),
            self.params.snapshot("GND_"),
        )
        self.vision = VisionScheduler(
            pipe, threaded=self.board.realtime, latency_ticks=self.params.get("FUS_LAT_TICKS")
        )

    def _start_vision_process(self) -> None:
        """Wall-clock boards: the segmenter is loaded (model, sha256, providers) in the
        vision process only (vision_proc.py). The loop does not wait for it: it runs on
        the IMU until the process says it is ready (`_vision_update` reports that, or
        the reason it failed, as a vision error)."""
        from firmware_app.vision_proc import VisionProcess

        self._vision_rng = self.rng.spawn(1)[0]
        try:
            vp = VisionProcess(
                self.params.values(),
                int(self._vision_rng.integers(2**63)),
                nice=self.params.get("SYS_VIS_NICE"),
            )
        except Exception as e:
            self._message(f"vision disabled: {e}")
            return
        self.vision = vp
        self._message("vision process starting (IMU-only until it is ready)")

    # ----- parameters -----------------------------------------------------------------------
    def _refresh_params(self) -> None:
        if self.params.version == self._param_version:
            return
        a = self.params.snapshot("AHRS_")
        self.madgwick.params = a
        if self.madgwick_raw is not None:
            self.madgwick_raw.params = a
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
            self._message(f"mode {self.status.mode} -> {mode}")
            self.status.mode = mode

    # ----- MAVLink side ----------------------------------------------------------------------
    def attach_mavlink(self, transport, signing_key: bytes | None = None) -> None:
        from firmware_app.clock import wall_time_s
        from firmware_app.telemetry.mavlink_gimbal import MavlinkGimbal

        self.mavlink = MavlinkGimbal(
            transport, self, signing_key, wall_time_s() if signing_key else None
        )

    @property
    def last_gyro(self) -> tuple[float, float, float]:
        return self._last_gyro

    def command(self, mode: str, roll_rad: float, pitch_rad: float, source: str) -> None:
        """A mode and setpoint from outside (MAVLink); applies from the next control tick.
        In `stabilize` the setpoint is the camera's roll/pitch to the horizon, in `hold`
        the joint angles (follow the vehicle)."""
        if mode not in MODES or not (math.isfinite(roll_rad) and math.isfinite(pitch_rad)):
            raise ValueError(f"bad command {mode!r} {roll_rad!r} {pitch_rad!r}")
        changed_mode = mode != self.status.mode
        self.set_mode(mode)
        new = (float(roll_rad), float(pitch_rad))
        if new != self.setpoint or changed_mode:
            self.setpoint = new
            self.commands.append((self._tick_t_ns, mode, new[0], new[1], source))
            if self.log is not None:
                self.log.write_json(
                    "/telemetry/command",
                    "GimbalCommand",
                    {
                        "t_ns": self._tick_t_ns,
                        "mode": mode,
                        "roll_rad": new[0],
                        "pitch_rad": new[1],
                        "source": source,
                    },
                    self._tick_t_ns,
                )

    def note(self, text: str) -> None:
        self._message(text)

    def save_params(self) -> str | None:
        if self.config_path is None:
            return None
        self.params.save_toml(self.config_path)
        return self.config_path

    def _message(self, text: str) -> None:
        self.status.messages.append(text)
        if self.log is not None:
            self.log.write_json(
                "/status/text",
                "StatusText",
                {"t_ns": self._tick_t_ns, "text": text},
                self._tick_t_ns,
            )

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
        return LoopRecord(
            self._tick,
            self._tick_t_ns,
            ran,
            st.imu_estimate,
            st.command,
            st.servo,
            self.setpoint[0],
            self.setpoint[1],
            st.health,
            st.mode,
        )

    def _task_imu(self) -> None:
        imu = self.board.imu
        if imu is None:
            return
        # Wall-clock boards read the IMU in its own thread and queue the samples
        # (drivers/io_threads.py); the lockstep boards read it here, one sample a call.
        # The estimator itself stays in the tick: run in the reader thread it contended
        # for the GIL with the loop (bench/soak.py: control overruns 3-6 vs 1 in 2 min).
        samples = imu.drain() if hasattr(imu, "drain") else [imu.read()]
        fresh = False
        for s in samples:
            if s is not None:
                fresh |= self._on_imu_sample(s)
        if fresh and self.vision is not None:
            self._vision_update(self._tick_t_ns)

    def _on_imu_sample(self, s) -> bool:
        """One IMU sample through the gyro calibration, Madgwick and the particle filter's
        prediction; False when it was rejected."""
        if not all(math.isfinite(v) for v in (*s.gyro_rad_s, *s.accel_m_s2)):
            self._imu_rejected += 1  # never from the registers (int16); a bad driver or log
            if self._imu_rejected in (1, 10, 100) or self._imu_rejected % 1000 == 0:
                self._message(f"IMU: non-finite sample rejected (#{self._imu_rejected})")
            return False
        dt = 0.01 if self._last_imu_t is None else (s.t_ns - self._last_imu_t) * 1e-9
        self._last_imu_t = s.t_ns
        if dt <= 0.0 or dt > 0.5:
            dt = 0.01
            self.madgwick.init_from_accel(np.asarray(s.accel_m_s2))
            if self.madgwick_raw is not None:
                self.madgwick_raw.init_from_accel(np.asarray(s.accel_m_s2))
        cal = self.gyro_cal
        if not (cal.done or cal.failed):
            if cal.add(s.t_ns, s.gyro_rad_s, s.accel_m_s2):
                b = np.degrees(cal.bias)
                self._message(f"gyro offset {b[0]:+.3f} {b[1]:+.3f} {b[2]:+.3f} deg/s removed")
            elif cal.failed:
                self._message("gyro calibration: never still; offset not removed")
        gyro = np.asarray(s.gyro_rad_s) - cal.bias
        accel = np.asarray(s.accel_m_s2)
        aided = self._aided_accel(s.t_ns, gyro - self.madgwick.state.gyro_bias, accel)
        if aided is not None and self.madgwick_raw is None:
            # From the first velocity on, the plain filter runs beside the aided one, for
            # the log's IMU-only column (the thesis's Madgwick); until then they are one.
            self.madgwick_raw = Madgwick(self.madgwick.params)
            self.madgwick_raw.reset(self.madgwick.state.q.copy())
        if self.madgwick_raw is not None:
            self.madgwick_raw.update(gyro, accel, dt)
        if (aided is not None) != self._vel_aided:
            self._vel_aided = aided is not None
            self._message(
                "IMU level: velocity-aided (autopilot 286)"
                if self._vel_aided
                else "IMU level: not velocity-aided (no fresh autopilot velocity)"
            )
        if aided is None:
            self.madgwick.update(gyro, accel, dt)
        else:
            self.madgwick.update(gyro, aided, dt, self.madgwick.params.zeta)
        # The in-flight gyro bias estimate (zero unless it was ever aided) for the filter's
        # prediction and the rate damping too.
        gyro = gyro - self.madgwick.state.gyro_bias
        roll, pitch = self.madgwick.roll_pitch()
        yaw = quat_to_euler_zyx(self.madgwick.state.q)[0]
        self.status.last_imu_ns = s.t_ns
        src = "imu+vel" if self._vel_aided else "imu"
        self.status.imu_estimate = AttitudeEstimate(s.t_ns, src, roll, pitch, yaw)
        self._last_gyro = (float(gyro[0]), float(gyro[1]), float(gyro[2]))
        if self.log is not None:
            self.log.write("/imu", s)
            if self.madgwick_raw is None:
                self.log.write("/estimate/imu", self.status.imu_estimate)
            else:
                r0, p0 = self.madgwick_raw.roll_pitch()
                y0 = quat_to_euler_zyx(self.madgwick_raw.state.q)[0]
                self.log.write("/estimate/imu", AttitudeEstimate(s.t_ns, "imu", r0, p0, y0))
                self.log.write("/estimate/imu_vel", self.status.imu_estimate)
        if self.vision is not None:
            self.fusion.on_imu(
                s.t_ns, self._last_gyro, dt, roll, pitch, yaw, self.rng, self._vel_aided
            )
        return True

    def _aided_accel(self, t_ns: int, gyro: np.ndarray, accel: np.ndarray) -> np.ndarray | None:
        """The accelerometer less the turn's centripetal acceleration (vel_aid.py), when
        the autopilot's velocity and heading are fresh and AHRS_VEL_AID is on; else None."""
        a = self.madgwick.params
        if not a.vel_aid or self.mavlink is None or not self.madgwick.state.initialised:
            return None
        mot = self.mavlink.vehicle_motion(t_ns, int(a.vel_to * 1e9))
        if mot is None:
            return None
        roll, pitch = self.madgwick.roll_pitch()
        return accel - centripetal_in_body(mot[0], mot[1], roll, pitch, gyro, mot[2])

    def _vision_update(self, now_ns: int) -> None:
        """The vision results released by now into the filter, then its estimate."""
        vp = self.vision
        if getattr(vp, "notice", None) is not None:
            vp.notice = None
            self._message(f"vision on {_providers_text(vp.providers, vp.missing)}, own process")
        if self.vision.errors != self._vision_errors_seen:
            self._vision_errors_seen = self.vision.errors
            if self.vision.errors in (1, 10, 100) or self.vision.errors % 1000 == 0:
                self._message(f"vision error #{self.vision.errors}: {self.vision.last_error}")
        for res in self.vision.released(self._tick):
            self._seg_reason = res.seg_reason
            cues = [res.skyline] + ([res.ground] if res.ground is not None else [])
            self.fusion.on_cues(cues, self.rng)
            if self.log is not None:
                f = res.fit
                self.log.write_json(
                    "/vision/line",
                    "VisionLine",
                    {
                        "t_ns": res.t_ns,
                        "m": f.m if f is not None else None,
                        "b": f.b if f is not None else None,
                        "rms_px": f.rms_px if f is not None else None,
                        "n": f.n if f is not None else 0,
                        "skyline_valid": res.skyline.valid,
                        "ground_valid": bool(res.ground is not None and res.ground.valid),
                        "seg_reason": res.seg_reason,
                    },
                    now_ns,
                )
            for ob in cues:
                if self.log is not None and ob.valid:
                    est = AttitudeEstimate(
                        ob.t_ns, ob.cue, ob.roll_rad, ob.pitch_rad, 0.0, ob.var_rad2
                    )
                    self.log.write(f"/estimate/{ob.cue}", est, log_time_ns=now_ns)
        fused = self.fusion.estimate()
        self.status.fused = fused
        if self.log is not None and fused.valid:
            self.log.write("/estimate/fusion", fused)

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
        f = cam.poll() if hasattr(cam, "poll") and not self.board.realtime else cam.latest()
        if f is None or f.seq == self._last_seq:
            return  # no frame, or the threaded driver's latest one was seen already
        self._last_seq = f.seq
        self._frames += 1
        self._last_frame_ns = self._tick_t_ns
        # A stalled driver hands out the same buffer again: real sensor noise never repeats
        # a frame bit for bit (a black or uniform frame is the segmenter's to judge).
        img = f.image
        digest = zlib.crc32(img[::8, ::8].tobytes()) if img is not None else None
        self._same_frames = self._same_frames + 1 if digest == self._frame_digest else 1
        self._frame_digest = digest
        frozen = self._same_frames >= self.sys.frozen_n and img is not None and img.std() > 2.0
        if frozen != (self._camera_problem == "frozen"):
            self._camera_problem = "frozen" if frozen else ""
            self._message(
                f"camera: frozen ({self._same_frames} identical frames): vision off"
                if frozen
                else "camera: frames changing again"
            )
        n = self.sys.frame_log_n
        if self.log is not None and n and self._frames % n == 1 % n:
            self.log.write_frame("/camera/image", f)
        if self.vision is not None and not frozen:
            self._vision_frame(f)

    def _vision_frame(self, f) -> None:
        pipe = self.vision.pipeline
        trk = pipe.tracker
        if trk is not None and trk.state.ref is None:
            self._maybe_reference(trk)
        elif trk is not None and self.params.get("SKY_REREF"):
            self._maybe_rereference(trk)
        yaw = self.status.imu_estimate.yaw_rad if self.status.imu_estimate else None
        att = self.fusion.attitude_at(f.t_ns) if yaw is not None else None
        if att is not None:
            yaw = att[2]  # the heading at the frame's capture, as the references take it
        self.vision.submit(self._tick, f, self._vision_rng, self.status.baro_alt_m, yaw)

    def _maybe_reference(self, trk) -> None:
        """Skyline reference: the last good fit, taken while the IMU says static and level."""
        est = self.status.imu_estimate
        fit = trk.state.last_fit
        lim = self.params.get("CAM_REF_LEVEL")
        if est is None or fit is None or self._start_ns is None:
            return
        if self._tick_t_ns - self._start_ns < self.params.get("CAM_REF_AFTER_S") * 1e9:
            return
        if abs(est.roll_rad) < lim and abs(est.pitch_rad) < lim:
            r, p = (est.roll_rad, est.pitch_rad) if self.params.get("CAM_REF_IMU") else (0.0, 0.0)
            trk.set_reference(fit, r, p, self.status.baro_alt_m, est.yaw_rad)
            self._new_reference("initial", r, p, est.yaw_rad)
            self._message("skyline reference captured")

    def _maybe_rereference(self, trk) -> None:
        """The view has turned from the reference skyline by more than SKY_MAX_YAW (as the
        registration measures it, skyline.heading_since_reference): take this skyline as
        the new reference, at the fused attitude (which the old reference and the IMU
        kept accurate until now). Each hand-over adds the fused error of that moment; the
        IMU's absolute level in the filter (FUS_IMU_SIGMA) keeps the chain from drifting."""
        st = trk.state
        est, fused = self.status.imu_estimate, self.status.fused
        if est is None or fused is None or not fused.valid or st.frame_fit is None:
            return
        if st.ref_yaw is None:
            return
        dyaw = sky_mod.heading_since_reference(st, est.yaw_rad)
        if dyaw is None or abs(dyaw) <= self.params.get("SKY_MAX_YAW"):
            return
        fit = st.frame_fit
        # The fit is of a frame captured a vision latency ago: the reference takes the
        # attitude and heading of that moment (the fused estimate carried back by the
        # gyro), not today's — in a turn they differ by the rates × the latency.
        att = self.fusion.attitude_at(fit.t_ns) if fit.t_ns is not None else None
        r, p, y = att if att is not None else (fused.roll_rad, fused.pitch_rad, est.yaw_rad)
        trk.set_reference(fit, r, p, self.status.baro_alt_m, y)
        self._new_reference("heading", r, p, y)
        self._rerefs += 1
        if self._rerefs in (1, 10, 100) or self._rerefs % 1000 == 0:
            self._message(f"skyline re-referenced (#{self._rerefs}) at a new heading")

    def _new_reference(self, why: str, roll: float, pitch: float, yaw: float) -> None:
        """A skyline reference was taken: the fusion restarts its offset tracking, and the
        log records it (tools/fusion_replay.py replays the hand-overs from it)."""
        self.fusion.new_reference(chained=why != "initial")
        if self.log is not None:
            rec = {"t_ns": self._tick_t_ns, "why": why, "roll_rad": roll, "pitch_rad": pitch}
            rec["yaw_rad"] = yaw
            self.log.write_json("/vision/reference", "SkylineReference", rec, self._tick_t_ns)

    def _calibrating(self) -> bool:
        """Servos held at neutral for the boot gyro calibration (see gyro_cal.py)."""
        cal = self.gyro_cal
        if self._hold_over or cal.done or cal.failed or self._start_ns is None:
            return False
        moved = cal.last_restart_ns is not None and cal.last_restart_ns - self._start_ns > 3e8
        if moved or self._tick_t_ns - self._start_ns >= cal.params.hold_s * 1e9:
            self._hold_over = True
            if moved:
                self._message("gyro calibration: the base is moving; stabilising without it")
            return False
        return True

    def _imu_valid(self) -> bool:
        last = self.status.last_imu_ns
        return last is not None and (self._tick_t_ns - last) <= self.sys.imu_timeout * 1e9

    def _task_control(self) -> None:
        servos = self.board.servos
        state = servos.read_state() if servos is not None else None
        if state is not None:
            state = ServoState(
                self._tick_t_ns,
                state.roll_rad,
                state.pitch_rad,
                state.roll_vel_rad_s,
                state.pitch_vel_rad_s,
                state.hw_error,
                state.voltage_v,
            )
            self.status.servo = state
        est = self.status.imu_estimate
        fused = self.status.fused
        source = "fusion" if fused is not None and fused.valid else "imu"
        if source != self.status.control_source:
            self._message(f"control estimate: {source}")
            self.status.control_source = source
        if source == "fusion":
            est = fused
        valid = self._imu_valid() and est is not None
        jr = self.status.servo.roll_rad if self.status.servo else math.nan
        jp = self.status.servo.pitch_rad if self.status.servo else math.nan
        gyro = self._last_gyro
        mode, sp = self.status.mode, self.setpoint
        if self._calibrating():
            mode, sp = "hold", (0.0, 0.0)  # a still camera for the gyro offset (gyro_cal.py)
        cmd = self.controller.step(
            self._tick_t_ns,
            1.0 / self.scheduler.base_hz,
            mode,
            est.roll_rad if valid else math.nan,
            est.pitch_rad if valid else math.nan,
            gyro,
            jr,
            jp,
            sp[0],
            sp[1],
        )
        self.status.command = cmd
        if servos is not None:
            servos.write(cmd)
            if self._tick % 20 == 0:
                self._servo_faults()

    def _health(self) -> int:
        """Health bits, and one STATUSTEXT per fault onset saying what happened and what the
        gimbal does about it (docs/faults.md lists them all)."""
        h = 0
        b = self.board
        t = self._tick_t_ns
        if not self._imu_valid():
            h |= HEALTH_IMU | HEALTH_ESTIMATOR
            if self._imu_lost_since is None:
                self._imu_lost_since = t
                st = getattr(b.imu, "stats", None)
                why = ""
                if st is not None and hasattr(st, "io_errors"):
                    why = (
                        f" ({st.io_errors} bus errors, {st.garbage} bad frames, "
                        f"{st.reinits} re-inits)"
                    )
                self._message(
                    f"IMU: no valid sample for {self.sys.imu_timeout:.2f} s{why}: "
                    "estimator invalid, servos hold their position"
                )
        elif self._imu_lost_since is not None:
            self._message(f"IMU: back after {(t - self._imu_lost_since) * 1e-9:.2f} s")
            self._imu_lost_since = None
        if b.baro is not None and not getattr(b.baro, "healthy", True):
            h |= HEALTH_BARO
        if b.servos is not None and not getattr(b.servos, "healthy", True):
            h |= HEALTH_SERVO
        msg = getattr(b.servos, "fault_message", None)
        if msg is not None and msg != self._servo_msg_seen:
            self._servo_msg_seen = msg
            self._message(msg)
        if self.log is not None and not self.log.ok:
            h |= HEALTH_LOG
            if not self._log_error_reported and self.log.error:
                self._log_error_reported = True
                self._message(f"{self.log.error}: logging stopped, the loop goes on")
        elif self._log_error_reported and self.log is not None and self.log.ok:
            self._log_error_reported = False
            self._message(f"flight log resumed in {self.log.path.name}")
        if b.camera is not None:
            stale = self._last_frame_ns is None or (
                t - self._last_frame_ns > self.sys.cam_timeout * 1e9
            )
            if self._start_ns is not None and t - self._start_ns < self.sys.cam_timeout * 1e9:
                stale = False  # the first frame is on its way
            problem = self._camera_problem or ("no frames" if stale else "")
            if self._seg_reason in ("too dark", "saturated", "uniform"):
                problem = problem or f"frames {self._seg_reason}"
            if problem:
                h |= HEALTH_CAMERA
            if self.status.control_source != "fusion":
                h |= HEALTH_VISION
        return h

    def _servo_faults(self) -> None:
        """A servo that reports a hardware error has turned its own torque off (Shutdown
        register): say so, then reboot it after SRV_REBOOT_S, at most SRV_REBOOT_N times a
        run; the other axis goes on stabilising."""
        bus = self.board.servos
        axes = getattr(bus, "hw_error_axes", None)
        if axes is None:
            return
        t = self._tick_t_ns
        srv = self.srv
        for axis, err in enumerate(axes):
            name = ("roll", "pitch")[axis]
            seen = self._servo_fault[axis]
            due = self._servo_restore_at[axis]
            if due is not None and t >= due:
                self._servo_restore_at[axis] = None
                ok = bus.restore(axis)
                self._message(
                    f"servo {name}: "
                    + ("back after reboot" if ok else "still in error after reboot")
                )
                if ok:
                    self._servo_fault[axis] = None
                    continue
                seen = self._servo_fault[axis] = (t, bus.hw_error_axes[axis])
            if err and seen is None:
                self._servo_fault[axis] = (t, err)
                self._message(
                    f"servo {name}: hardware error 0x{err:02X} ({hw_error_text(err)}): "
                    "torque off on that axis"
                )
            elif seen is not None and due is None and t - seen[0] >= srv.reboot_s * 1e9:
                if self._servo_reboots >= srv.reboot_n:
                    if self._servo_reboots == srv.reboot_n:
                        self._message(f"servo {name}: no reboots left (SRV_REBOOT_N); axis off")
                        self._servo_reboots += 1
                    continue
                self._servo_reboots += 1
                if bus.reboot(axis):
                    self._servo_restore_at[axis] = t + 200_000_000  # boot time of an XM430
                    self._message(f"servo {name}: rebooting (#{self._servo_reboots})")
                else:
                    self._servo_fault[axis] = (t, seen[1])

    def _task_telemetry(self) -> None:
        h = self._health()
        if h != self.status.health:
            old = self._reported_health
            self.status.health = h
            self._message(f"health 0x{old:02X} -> 0x{h:02X}: {health_change_text(old, h)}")
            self._reported_health = h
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
            self.log.write("/loop", rec)

    def shutdown_servos(self) -> None:
        """End of run (SIGTERM, Ctrl-C, duration): torque off, said in the log."""
        servos = self.board.servos
        if servos is None:
            return
        try:
            ok = servos.set_torque(False)
        except Exception as e:  # the log must still be finalised
            ok = False
            self._message(f"servos: torque-off failed: {e}")
        if ok is not False:
            self._message("servos: torque off (shutdown)")
        else:
            self._message("servos: torque-off write failed; servos may still hold torque")

    def close(self) -> None:
        if self.vision is not None:
            self.vision.close()
        if self.mavlink is not None:
            self.mavlink.close()
        if self.log is not None:
            stats = self.scheduler.stats()
            self.log.write("/loop/stats", stats, log_time_ns=self._tick_t_ns)
            self.log.close()
