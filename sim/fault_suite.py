"""Every fault, injected in a HIL run, with its documented response checked and its recovery
measured (`python -m firmware_app faults --table`).

Each case runs a short scenario: the vehicle rocks gently (sine roll ±5°, from 2 s) so that a
gimbal that stops stabilising shows it; the fault starts at `T_FAULT` and lasts
`duration_s` (0: a one-shot event such as a chip reset or a servo overload, whose effect
lasts until the firmware deals with it). The case then checks what docs/faults.md promises:
the health bits raised during the fault, the STATUSTEXT, and anything specific (servos
held, control on the IMU, log resumed...). It measures

- the max camera attitude error during the fault (max of |roll|, |pitch| against the
  setpoint, from the simulator's truth), and
- the recovery time: from the end of the fault (its start for a one-shot) until the health
  is back to its pre-fault value and the attitude error is back within its pre-fault band
  (max(2 × pre-fault p99, 0.5°)) for the rest of the run.

"Crashed" is an exception out of the loop; a case that fails its checks is reported with
the reasons, not hidden. Two faults happen before the loop exists (a corrupt config, a
missing model): their cases run the CLI or the app start-up and check the refusal or the
degraded start.
"""

from __future__ import annotations

import math
import subprocess
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_app.app import health_change_text
from firmware_app.clock import perf_ns
from firmware_app.records import (
    HEALTH_BARO,
    HEALTH_CAMERA,
    HEALTH_ESTIMATOR,
    HEALTH_IMU,
    HEALTH_LOG,
    HEALTH_SERVO,
    HEALTH_VISION,
)


def perf_s() -> float:
    return perf_ns() * 1e-9


T_FAULT = 5.0  # s: after gyro calibration (still until 3 s), the skyline reference and rocking
SAMPLE_EVERY = 4  # ticks (50 Hz)


@dataclass(frozen=True)
class FaultCase:
    name: str
    kind: str  # a sim.faults kind, or "config_corrupt" / "model_missing"
    response: str  # what the firmware does (docs/faults.md)
    flags: int = 0  # health bits that must be raised during the fault
    text: str = ""  # a STATUSTEXT that must appear (substring)
    recovers_with: str = ""  # a STATUSTEXT that must appear after the fault
    camera: bool = False
    duration_s: float = 1.5
    after_s: float = 4.0  # run this long after the fault
    params: tuple[tuple[str, Any], ...] = ()
    check: Callable[[CaseRun], list[str]] | None = None


@dataclass
class CaseRun:
    case: FaultCase
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    health: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    err_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    source: list[str] = field(default_factory=list)
    torque: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), bool))
    cmd: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    messages: list[tuple[float, str]] = field(default_factory=list)
    peer_heard: list[float] = field(default_factory=list)
    log_dir: Path | None = None
    wall_s: float = 0.0
    crashed: str = ""

    @property
    def fault_end(self) -> float:
        return T_FAULT + self.case.duration_s

    def window(self, a: float, b: float) -> np.ndarray:
        return (self.t >= a) & (self.t <= b)


@dataclass
class CaseResult:
    name: str
    kind: str
    response: str
    flags_seen: str
    recovery_s: float | None  # None: did not recover within the run (or not applicable)
    max_err_deg: float | None
    crashed: bool
    problems: list[str]
    wall_s: float
    note: str = ""
    pre_health: int = 0  # health before the fault (a healthy run: 0)

    @property
    def passed(self) -> bool:
        return not self.crashed and not self.problems


def _held(run: CaseRun) -> list[str]:
    """The servos hold their last command while the estimator is invalid."""
    w = run.window(T_FAULT + 0.2, run.fault_end - 0.05)
    if not w.any():
        return ["no samples during the fault"]
    c = run.cmd[w]
    return [] if np.ptp(c, axis=0).max() < 1e-9 else ["servos moved with no valid estimate"]


def _on_imu(run: CaseRun) -> list[str]:
    """Control falls back to the IMU estimate once the fused one is stale (FUS_STALE_S,
    1 s: until then the filter coasts on the gyro)."""
    w = run.window(T_FAULT + 1.3, run.fault_end - 0.05)
    src = {s for s, k in zip(run.source, w, strict=True) if k}
    return [] if src == {"imu"} else [f"control on {sorted(src)} during the fault, not imu"]


def _torque_off_axis(axis: int) -> Callable[[CaseRun], list[str]]:
    def check(run: CaseRun) -> list[str]:
        w = run.window(T_FAULT + 0.05, T_FAULT + 0.5)
        out = []
        if run.torque[w, axis].any():
            out.append("the faulty axis kept its torque")
        if not run.torque[w, 1 - axis].all():
            out.append("the healthy axis lost its torque")
        if not run.torque[-1].all():
            out.append("torque not back on both axes at the end")
        return out

    return check


def _peer_hears_again(run: CaseRun) -> list[str]:
    before = [t for t in run.peer_heard if t < T_FAULT]
    during = [t for t in run.peer_heard if T_FAULT + 0.1 < t < run.fault_end - 0.1]
    after = [t for t in run.peer_heard if t > run.fault_end]
    out = []
    if not before:
        out.append("the peer never heard the gimbal before the loss")
    if during:
        out.append("the peer heard the gimbal during the loss")
    if not after or after[0] - run.fault_end > 0.1:
        out.append("the gimbal was not heard within 0.1 s of the link coming back")
    return out


def _log_resumed(run: CaseRun) -> list[str]:
    from firmware_app.flightlog import read_log

    out = []
    parts = sorted(p.name for p in run.log_dir.glob("run*.mcap")) if run.log_dir else []
    if parts != ["run.1.mcap", "run.mcap"]:
        return [f"expected run.mcap and run.1.mcap, found {parts}"]
    first, second = read_log(run.log_dir / "run.mcap"), read_log(run.log_dir / "run.1.mcap")
    t1 = [m.log_time_ns * 1e-9 for m in first.topic("/imu")]
    t2 = [m.log_time_ns * 1e-9 for m in second.topic("/imu")]
    if not t1 or T_FAULT - t1[-1] > 0.2:
        out.append("more than 0.2 s lost before the disk filled")
    if not second.complete or not t2 or t2[-1] < run.t[-1] - 0.1:
        out.append("the continuation file is not complete up to the end of the run")
    return out


CASES: tuple[FaultCase, ...] = (
    FaultCase(
        "imu_silent",
        "imu_silent",
        "estimator invalid after SYS_IMU_TIMEOUT: servos hold their last position; resumes "
        "on the next good sample",
        HEALTH_IMU | HEALTH_ESTIMATOR,
        "IMU: no valid sample",
        "IMU: back after",
        check=_held,
    ),
    FaultCase(
        "imu_stuck",
        "imu_stuck",
        "frozen data registers repeat the same sample: the driver drops repeats (a MEMS "
        "gyro's noise never repeats), so the IMU times out as if silent: servos hold",
        HEALTH_IMU | HEALTH_ESTIMATOR,
        "IMU: no valid sample",
        "IMU: back after",
        check=_held,
    ),
    FaultCase(
        "imu_garbage",
        "imu_garbage",
        "random bytes fail the quaternion-norm or the 4 g range check and are dropped: "
        "estimator invalid after SYS_IMU_TIMEOUT, servos hold",
        HEALTH_IMU | HEALTH_ESTIMATOR,
        "IMU: no valid sample",
        "IMU: back after",
        check=_held,
    ),
    FaultCase(
        "imu_reset",
        "imu_reset",
        "chip reset (650 ms silent, back in CONFIG mode): the driver sees the mode change "
        "and re-initialises without blocking; servos hold meanwhile",
        HEALTH_IMU | HEALTH_ESTIMATOR,
        "IMU: no valid sample",
        "IMU: back after",
        duration_s=0.0,
    ),
    FaultCase(
        "imu_gyro_bias",
        "imu_gyro_bias",
        "a 2 deg/s gyro bias step cannot be told from motion at once: the Madgwick accel "
        "correction bounds the tilt error; no flag",
        params=(("deg_s", 2.0),),
        duration_s=3.0,
    ),
    FaultCase(
        "imu_accel_saturation",
        "imu_accel_saturation",
        "vibration clips the ±4 g accelerometer: samples off 1 g by more than AHRS_ACC_REJ "
        "skip the accel correction, the gyro carries the attitude",
        duration_s=2.0,
    ),
    FaultCase(
        "i2c_errors",
        "i2c_errors",
        "every I2C transfer NACKs (OSError): IMU and barometer flagged, servos hold",
        HEALTH_IMU | HEALTH_ESTIMATOR | HEALTH_BARO,
        "IMU: no valid sample",
        "IMU: back after",
        check=_held,
    ),
    FaultCase(
        "baro_silent",
        "baro_silent",
        "barometer flagged; only the height compensation and the ground cue use it, so "
        "attitude control is unaffected",
        HEALTH_BARO,
        "+BARO",
    ),
    FaultCase(
        "baro_spike",
        "baro_spike",
        "a pressure jump faster than any climb is rejected for 5 reads, then accepted as "
        "the new level (weather); attitude unaffected, no flag",
        params=(("pa", 500.0),),
    ),
    FaultCase(
        "servo_overload",
        "servo_overload",
        "the servo's Shutdown turns its torque off; the firmware reports it, the other "
        "axis keeps stabilising, and the servo is rebooted after SRV_REBOOT_S (at most "
        "SRV_REBOOT_N times)",
        HEALTH_SERVO,
        "hardware error 0x20 (overload)",
        "back after reboot",
        duration_s=0.0,
        params=(("axis", 1),),
        check=_torque_off_axis(1),
    ),
    FaultCase(
        "servo_unplugged",
        "servo_unplugged",
        "the pitch servo stops answering: bus failures counted and reported, servo health "
        "flagged; commands keep going to both (the roll servo still obeys)",
        HEALTH_SERVO,
        "servo bus:",
        params=(("axis", 1),),
    ),
    FaultCase(
        "servo_crc",
        "servo_crc",
        "status packets with bad CRCs are rejected by the SDK: reads fail and are counted, "
        "servo health flagged; the goal writes (broadcast) still land",
        HEALTH_SERVO,
        "servo bus:",
        params=(("axis", 1),),
    ),
    FaultCase(
        "servo_timeout",
        "servo_timeout",
        "the servo's status packets time out: as CRC errors (the read is lost, the write "
        "lands); flagged and reported",
        HEALTH_SERVO,
        "servo bus:",
        params=(("axis", 1),),
    ),
    FaultCase(
        "camera_blackout",
        "camera_blackout",
        "black frames are flagged 'too dark' by the segmenter's frame check: vision "
        "invalid, control on the IMU estimate; the skyline is re-acquired afterwards",
        HEALTH_CAMERA | HEALTH_VISION,
        "control estimate: imu",
        "control estimate: fusion",
        camera=True,
        duration_s=2.5,
        check=_on_imu,
    ),
    FaultCase(
        "camera_frozen",
        "camera_frozen",
        "a repeated frame (bit for bit, SYS_FROZEN_N in a row) marks the camera frozen: "
        "frames are not used, control on the IMU estimate",
        HEALTH_CAMERA | HEALTH_VISION,
        "camera: frozen",
        "camera: frames changing again",
        camera=True,
        duration_s=2.5,
        check=_on_imu,
    ),
    FaultCase(
        "camera_overexposed",
        "camera_overexposed",
        "a sun-blinded frame (over SEG_SAT_FRAC saturated) is flagged 'saturated': vision "
        "invalid, control on the IMU estimate",
        HEALTH_CAMERA | HEALTH_VISION,
        "control estimate: imu",
        "control estimate: fusion",
        camera=True,
        duration_s=2.5,
        check=_on_imu,
    ),
    FaultCase(
        "camera_occlusion",
        "camera_occlusion",
        "a water drop blurs part of the view: the skyline fit's Huber weights and gates "
        "keep the cue or drop it, and the fusion's innovation gate rejects what is off; "
        "no flag",
        camera=True,
        duration_s=2.0,
    ),
    FaultCase(
        "segmenter_error",
        "segmenter_error",
        "an exception in inference is caught per frame and counted: vision invalid, "
        "control on the IMU estimate, STATUSTEXT at the 1st, 10th, 100th error",
        HEALTH_VISION,
        "vision error #1",
        "control estimate: fusion",
        camera=True,
        duration_s=2.5,
        check=_on_imu,
    ),
    FaultCase(
        "model_missing",
        "model_missing",
        "no model file at start: vision disabled with the reason, the gimbal runs IMU-only",
        HEALTH_VISION,
        "vision disabled",
        camera=True,
        duration_s=0.0,
        after_s=0.5,
    ),
    FaultCase(
        "mavlink_loss",
        "mavlink_loss",
        "nothing in or out: the gimbal keeps stabilising on its last setpoint, notes the "
        "loss after MAV_LOSS_S, and is heard again at the next message once the link is back",
        text="mavlink: link lost",
        recovers_with="mavlink: link back",
        duration_s=4.0,
        check=_peer_hears_again,
    ),
    FaultCase(
        "disk_full",
        "disk_full",
        "log writes fail (ENOSPC): STATUSTEXT, logging stops, the loop goes on; a "
        "continuation file (run.1.mcap) is tried every 5 s and logging resumes there",
        HEALTH_LOG,
        "No space left on device",
        "flight log resumed",
        after_s=7.0,
        check=_log_resumed,
    ),
    FaultCase(
        "config_corrupt",
        "config_corrupt",
        "the run refuses to start: one line per problem, exit code 2, servos never powered",
        duration_s=0.0,
    ),
)


def _scenario(case: FaultCase) -> Any:
    from sim.scenario import parse_scenario

    faults = []
    if case.kind not in ("model_missing", "config_corrupt"):
        f = {"t_s": T_FAULT, "kind": case.kind, "duration_s": case.duration_s}
        f.update(dict(case.params))
        faults.append(f)
    return parse_scenario(
        {
            "scenario": {
                "name": f"fault_{case.name}",
                "duration_s": T_FAULT + case.duration_s + case.after_s,
                "seed": 3,
            },
            "motion": {
                "profile": "sine",
                "axis": "roll",
                "rate_deg_s": 6.0,
                "amplitude_deg": 5.0,
                "start_static_s": 3.0,
            },
            "vehicle": {"altitude_m": 120.0},
            "world": {"terrain": "mountains", "terrain_seed": 7, "clouds": 0.2},
            "camera": {"enabled": case.camera, "width": 320, "height": 240},
            "faults": faults,
        },
        f"fault suite {case.name}",
    )


class _Peer:
    """A ground station on the other end of a memory link: a heartbeat a second, and a
    note of each time it decodes a message from the gimbal."""

    def __init__(self, transport: Any) -> None:
        from pymavlink.dialects.v20 import common as mavlink

        self.tr = transport
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.mav.robust_parsing = True
        self.heard: list[float] = []
        self._next_hb = 0.0
        self._mavlink = mavlink

    def tick(self, t: float) -> None:
        m = self._mavlink
        if t >= self._next_hb:
            self._next_hb = t + 1.0
            hb = self.mav.heartbeat_encode(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self.tr.write(hb.pack(self.mav))
        data = self.tr.read(1 << 16)
        if data:
            for msg in self.mav.parse_buffer(data) or []:
                if msg.get_srcComponent() == 154:
                    self.heard.append(t)
                    break


def _run_hil(case: FaultCase, work: Path) -> CaseRun:
    from firmware_app.estimation import segmenter as seg_mod
    from sim.hil import run_scenario

    run = CaseRun(case)
    rows: list[tuple] = []
    peer = None
    mavlink = None
    if case.kind == "mavlink_loss":
        from firmware_app.telemetry.links import MemoryTransport

        mavlink, other = MemoryTransport.pair()
        peer = _Peer(other)
    seen = {"n": 0}

    def on_tick(tick: int, app: Any, world: Any) -> None:
        t = world.t_ns * 1e-9
        events, lost = app.status.events.since(seen["n"])
        seen["n"] += lost + len(events)
        run.messages.extend((t, e.text) for e in events)
        if peer is not None:
            peer.tick(t)
        if tick % SAMPLE_EVERY:
            return
        tr = world.truth_sample()
        er = math.degrees(abs(tr.cam_roll_rad - app.setpoint[0]))
        ep = math.degrees(abs(tr.cam_pitch_rad - app.setpoint[1]))
        cmd = app.status.command
        rows.append(
            (
                t,
                app.status.health,
                max(er, ep),
                app.status.control_source,
                bool(world.servos[0].torque),
                bool(world.servos[1].torque),
                cmd.roll_rad if cmd is not None else math.nan,
                cmd.pitch_rad if cmd is not None else math.nan,
            )
        )

    log_path = None
    if case.kind == "disk_full":
        run.log_dir = work / case.name
        run.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = run.log_dir / "run.mcap"
    saved_model = seg_mod.DEFAULT_MODEL
    if case.kind == "model_missing":
        seg_mod.DEFAULT_MODEL = work / "no_such_model.onnx"
    t0 = perf_s()
    try:
        run_scenario(_scenario(case), log_path=log_path, on_tick=on_tick, mavlink=mavlink)
    except Exception as e:  # a crash is a result here: record it, never hide it
        run.crashed = f"{type(e).__name__}: {e}"
    finally:
        seg_mod.DEFAULT_MODEL = saved_model
    run.wall_s = perf_s() - t0
    if rows:
        cols = list(zip(*rows, strict=True))
        run.t = np.array(cols[0])
        run.health = np.array(cols[1], int)
        run.err_deg = np.array(cols[2])
        run.source = list(cols[3])
        run.torque = np.array([cols[4], cols[5]]).T
        run.cmd = np.array([cols[6], cols[7]]).T
    if peer is not None:
        run.peer_heard = peer.heard
    return run


def _score(run: CaseRun) -> CaseResult:
    case = run.case
    problems: list[str] = []
    t, h, e = run.t, run.health, run.err_deg
    if run.crashed or not len(t):
        return CaseResult(
            case.name,
            case.kind,
            case.response,
            "",
            None,
            None,
            True,
            [run.crashed or "no samples"],
            run.wall_s,
        )
    start = 0.0 if case.kind == "model_missing" else T_FAULT
    end = run.fault_end if case.duration_s > 0 else T_FAULT
    pre = run.window(3.5, start - 0.05)
    pre_h = int(h[pre][-1]) if pre.any() else 0
    band = max(2.0 * float(np.percentile(e[pre], 99)) if pre.any() else 0.0, 0.5)
    # during: the fault window (one-shot: until the flags clear again, at least 0.5 s)
    d_end = end if case.duration_s > 0 else T_FAULT + 0.5
    if case.duration_s == 0:
        later = np.nonzero((t > T_FAULT) & (h == pre_h))[0]
        after_fault = later[later > np.searchsorted(t, T_FAULT + 0.05)]
        if len(after_fault):
            d_end = max(d_end, float(t[after_fault[0]]))
    during = run.window(start, d_end)
    raised = int(np.bitwise_or.reduce(h[during])) if during.any() else 0
    if case.flags and (raised & case.flags) != case.flags:
        problems.append(
            f"flags {health_change_text(0, case.flags)} expected, saw "
            f"{health_change_text(0, raised) if raised else 'none'}"
        )
    texts = [(tm, s) for tm, s in run.messages if tm >= start - 0.01]
    if case.text and not any(case.text in s for _, s in texts):
        problems.append(f"no STATUSTEXT containing {case.text!r}")
    if case.recovers_with and not any(case.recovers_with in s for tm, s in texts if tm >= start):
        problems.append(f"no STATUSTEXT containing {case.recovers_with!r} after the fault")
    if case.check is not None:
        problems += case.check(run)
    max_err = float(e[during].max()) if during.any() else None
    recovery = None
    if case.kind != "model_missing":
        ok = (h == pre_h) & (e <= band)
        after = np.nonzero(t >= end)[0]
        bad_after = [i for i in after if not ok[i]]
        if not bad_after:
            recovery = 0.0
        elif bad_after[-1] + 1 < len(t):
            recovery = float(t[bad_after[-1] + 1] - end)
        else:
            problems.append("not recovered by the end of the run")
    flags = health_change_text(0, raised).replace("+", "") if raised else "none"
    if case.kind != "model_missing" and pre_h != 0:
        problems.append(f"unhealthy before the fault: {health_change_text(0, pre_h)}")
    return CaseResult(
        case.name,
        case.kind,
        case.response,
        flags,
        recovery,
        max_err,
        False,
        problems,
        run.wall_s,
        pre_health=pre_h,
    )


def _config_corrupt(case: FaultCase, work: Path) -> CaseResult:
    from sim.hil import cli_run_command

    bad = work / "corrupt.toml"
    bad.write_text('[params]\nCTL_SLEW = "fast"\nNO_SUCH = 1\n[params\n')
    t0 = perf_s()
    p = subprocess.run(
        cli_run_command(
            "hover",
            "--duration",
            "1",
            "--params",
            str(bad),
            "--log",
            str(work / "never.mcap"),
        ),
        capture_output=True,
        text=True,
        timeout=120,
    )
    problems = []
    if p.returncode != 2:
        problems.append(f"exit code {p.returncode}, expected 2")
    if "Traceback" in p.stderr:
        problems.append("a traceback instead of a message")
    if "corrupt.toml" not in p.stderr:
        problems.append("the message does not name the file")
    if (work / "never.mcap").exists():
        problems.append("a run started anyway")
    return CaseResult(
        case.name,
        case.kind,
        case.response,
        "—",
        None,
        None,
        p.returncode not in (0, 2) and "Traceback" in p.stderr,
        problems,
        perf_s() - t0,
        note=p.stderr.strip().splitlines()[-1] if p.stderr else "",
    )


def run_case(case: FaultCase, work: Path) -> CaseResult:
    if case.kind == "config_corrupt":
        return _config_corrupt(case, work)
    return _score(_run_hil(case, work))


def run_suite(
    only: list[str] | None = None, work: Path | None = None, progress=None
) -> list[CaseResult]:
    names = [c.name for c in CASES]
    for n in only or []:
        if n not in names:
            raise ValueError(f"unknown fault case {n!r} (known: {', '.join(names)})")
    tmp = None
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix="faults_")
        work = Path(tmp.name)
    out = []
    try:
        for c in CASES:
            if only and c.name not in only:
                continue
            r = run_case(c, work)
            out.append(r)
            if progress is not None:
                progress(r)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return out


def markdown_table(results: list[CaseResult]) -> str:
    lines = [
        "| fault | response | flags | STATUSTEXT | recovery (s) | max error during fault (°) "
        "| crashed | checks |",
        "|---|---|---|---|---|---|---|---|",
    ]
    texts = {c.name: c for c in CASES}
    for r in results:
        rec = "—" if r.recovery_s is None else f"{r.recovery_s:.2f}"
        if r.recovery_s is None and r.kind not in ("model_missing", "config_corrupt"):
            rec = "not recovered"
        err = "—" if r.max_err_deg is None else f"{r.max_err_deg:.2f}"
        chk = "pass" if r.passed else "FAIL: " + "; ".join(r.problems)
        c = texts.get(r.name)
        txt = " / ".join(f"`{t}`" for t in (c.text, c.recovers_with) if t) if c else ""
        lines.append(
            f"| {r.name} | {r.response} | {r.flags_seen} | {txt or '—'} | {rec} | {err} | "
            f"{'yes' if r.crashed else 'no'} | {chk} |"
        )
    return "\n".join(lines) + "\n"
