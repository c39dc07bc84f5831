"""Gimbal controller: modes, inverse kinematics, per-axis PID, slew and mechanical limits.

Joint chain (skyline_sim/mujoco_gimbal.xml): R_world_cam = R_world_base · Rx(q_roll) · Ry(q_pitch).
In `stabilize` the base attitude is recovered from the camera estimate and the measured
joints, the joints that put the camera at the setpoint are solved in closed form (the
feed-forward a servo gimbal needs: ArduPilot's AP_Mount_Servo does the same from the
vehicle attitude), and a PID on the camera attitude error corrects what the servos and the
model miss. Gyro rate is the derivative term (derivative on measurement).

Invariant (property-tested): whatever the inputs, NaN and inf included, a command never
leaves [MNT_*_MIN, MNT_*_MAX] and never moves faster than CTL_SLEW.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from firmware_app.control.pid import Pid, PidParams
from firmware_app.estimation.geometry import up_in_base, up_in_body
from firmware_app.params import Param, ParamGroup
from firmware_app.records import ServoCommand

MODES = ("stabilize", "hold", "neutral", "retract")

_D45 = math.radians(45.0)
MNT_PARAMS = ParamGroup(
    "MNT_",
    [
        Param(
            "ROLL_MIN", float, -_D45, range=(-_D45, 0.0), units="rad", doc="roll joint lower limit"
        ),
        Param(
            "ROLL_MAX", float, _D45, range=(0.0, _D45), units="rad", doc="roll joint upper limit"
        ),
        Param(
            "PIT_MIN", float, -_D45, range=(-_D45, 0.0), units="rad", doc="pitch joint lower limit"
        ),
        Param(
            "PIT_MAX", float, _D45, range=(0.0, _D45), units="rad", doc="pitch joint upper limit"
        ),
        Param(
            "RETRACT_PIT",
            float,
            _D45,
            range=(-_D45, _D45),
            units="rad",
            doc="pitch joint angle in retract (stowed)",
        ),
    ],
)

CTL_PARAMS = ParamGroup(
    "CTL_",
    [
        Param("RLL_P", float, 0.6, range=(0.0, 20.0), units="1", doc="roll PID proportional"),
        Param("RLL_I", float, 4.0, range=(0.0, 100.0), units="1/s", doc="roll PID integral"),
        Param("RLL_D", float, 0.0, range=(0.0, 1.0), units="s", doc="roll PID derivative"),
        Param("PIT_P", float, 0.6, range=(0.0, 20.0), units="1", doc="pitch PID proportional"),
        Param("PIT_I", float, 4.0, range=(0.0, 100.0), units="1/s", doc="pitch PID integral"),
        Param("PIT_D", float, 0.0, range=(0.0, 1.0), units="s", doc="pitch PID derivative"),
        Param("I_LIM", float, 0.2, range=(0.0, 0.8), units="rad", doc="integrator cap"),
        Param("CORR_LIM", float, 0.3, range=(0.0, 0.8), units="rad", doc="PID correction cap"),
        Param(
            "FF_T",
            float,
            0.01,
            range=(0.0, 0.1),
            units="s",
            doc="gyro feed-forward lead: joints move by -rate x FF_T",
        ),
        Param("SLEW", float, 4.0, range=(0.1, 20.0), units="rad/s", doc="max joint command rate"),
        Param(
            "MODE",
            int,
            0,
            range=(0, 3),
            units="",
            doc="start-up mode: 0 stabilize, 1 hold, 2 neutral, 3 retract",
        ),
    ],
)


@dataclass(frozen=True, slots=True)
class ControllerParams:
    roll_min: float = -_D45
    roll_max: float = _D45
    pitch_min: float = -_D45
    pitch_max: float = _D45
    retract_pitch: float = _D45
    roll_pid: PidParams = PidParams(0.6, 4.0, 0.0, 0.2, 0.3)
    pitch_pid: PidParams = PidParams(0.6, 4.0, 0.0, 0.2, 0.3)
    ff_t_s: float = 0.01
    slew_rad_s: float = 4.0

    @classmethod
    def from_snapshots(cls, mnt: object, ctl: object) -> ControllerParams:
        return cls(
            roll_min=mnt.roll_min,
            roll_max=mnt.roll_max,
            pitch_min=mnt.pit_min,
            pitch_max=mnt.pit_max,
            retract_pitch=mnt.retract_pit,
            roll_pid=PidParams(ctl.rll_p, ctl.rll_i, ctl.rll_d, ctl.i_lim, ctl.corr_lim),
            pitch_pid=PidParams(ctl.pit_p, ctl.pit_i, ctl.pit_d, ctl.i_lim, ctl.corr_lim),
            ff_t_s=ctl.ff_t,
            slew_rad_s=ctl.slew,
        )


@dataclass(slots=True)
class ControllerState:
    last_roll: float = 0.0
    last_pitch: float = 0.0
    initialised: bool = False
    bad_inputs: int = 0
    mode: str = "stabilize"
    faults: list[str] = field(default_factory=list)


def solve_joints(up_base: np.ndarray, roll_sp: float, pitch_sp: float) -> tuple[float, float]:
    """Joint angles (q_roll, q_pitch) that give the camera ZYX (roll_sp, pitch_sp), given
    world up in base coordinates. Closed form of Ry(−qp)·Rx(−qr)·u_b = up_in_body(sp)."""
    ux, uy, uz = up_base
    uc = up_in_body(roll_sp, pitch_sp)
    r = math.hypot(uy, uz)
    if r < 1e-9:
        return 0.0, 0.0
    alpha = math.atan2(uz, uy)
    qr = alpha - math.acos(max(-1.0, min(1.0, uc[1] / r)))
    qr = (qr + math.pi) % (2.0 * math.pi) - math.pi
    c, s = math.cos(qr), math.sin(qr)
    vx, vz = ux, -uy * s + uz * c
    qp = math.atan2(vx, vz) - math.atan2(uc[0], uc[2])
    qp = (qp + math.pi) % (2.0 * math.pi) - math.pi
    return qr, qp


class GimbalController:
    def __init__(self, params: ControllerParams | None = None) -> None:
        self.params = params or ControllerParams()
        self.roll_pid = Pid(self.params.roll_pid)
        self.pitch_pid = Pid(self.params.pitch_pid)
        self.state = ControllerState()

    def set_params(self, params: ControllerParams) -> None:
        """Swap parameters at a tick boundary, keeping the integrators."""
        self.params = params
        self.roll_pid.params = params.roll_pid
        self.pitch_pid.params = params.pitch_pid

    def reset(self) -> None:
        self.roll_pid.reset()
        self.pitch_pid.reset()
        self.state = ControllerState(mode=self.state.mode)

    def step(
        self,
        t_ns: int,
        dt_s: float,
        mode: str,
        est_roll: float,
        est_pitch: float,
        gyro_rad_s: tuple[float, float, float],
        joint_roll: float,
        joint_pitch: float,
        roll_sp: float = 0.0,
        pitch_sp: float = 0.0,
    ) -> ServoCommand:
        """One control step; returns joint targets that respect limits and slew."""
        p = self.params
        if mode not in MODES:
            mode = "hold"
        if mode != self.state.mode:
            self.roll_pid.reset()
            self.pitch_pid.reset()
            self.state.mode = mode
        if not self.state.initialised:
            jr = joint_roll if math.isfinite(joint_roll) else 0.0
            jp = joint_pitch if math.isfinite(joint_pitch) else 0.0
            self.state.last_roll, self.state.last_pitch = (
                _clamp(jr, p.roll_min, p.roll_max),
                _clamp(jp, p.pitch_min, p.pitch_max),
            )
            self.state.initialised = True
        target = self._target(
            mode, dt_s, est_roll, est_pitch, gyro_rad_s, joint_roll, joint_pitch, roll_sp, pitch_sp
        )
        if target is None:
            self.state.bad_inputs += 1
            tr, tp = self.state.last_roll, self.state.last_pitch  # hold on bad input
        else:
            tr, tp = target
        step = p.slew_rad_s * (dt_s if math.isfinite(dt_s) and dt_s > 0.0 else 0.0)
        tr = self.state.last_roll + _clamp(tr - self.state.last_roll, -step, step)
        tp = self.state.last_pitch + _clamp(tp - self.state.last_pitch, -step, step)
        tr, tp = _clamp(tr, p.roll_min, p.roll_max), _clamp(tp, p.pitch_min, p.pitch_max)
        self.state.last_roll, self.state.last_pitch = tr, tp
        return ServoCommand(t_ns, tr, tp, True, mode)

    def _target(self, mode, dt_s, est_roll, est_pitch, gyro, jr, jp, roll_sp, pitch_sp):
        p = self.params
        if mode == "hold":  # follow the vehicle: the setpoint is the joint angles
            ok = math.isfinite(roll_sp) and math.isfinite(pitch_sp)
            return (roll_sp, pitch_sp) if ok else (0.0, 0.0)
        if mode == "neutral":
            return 0.0, 0.0
        if mode == "retract":
            return 0.0, p.retract_pitch
        vals = (dt_s, est_roll, est_pitch, jr, jp, roll_sp, pitch_sp, *gyro)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals) or dt_s <= 0:
            return None
        # World up in base coordinates: u_b = Rx(qr) Ry(qp) u_cam.
        up_base = up_in_base(jr, jp, est_roll, est_pitch)
        qr_ff, qp_ff = solve_joints(up_base, roll_sp, pitch_sp)
        # Lead the servo lag with the body rate: a camera rotating at ω needs the joints to
        # counter-rotate ω·FF_T further (gyro axes x = roll, y = pitch, FLU).
        qr_ff -= gyro[0] * p.ff_t_s
        qp_ff -= gyro[1] * p.ff_t_s
        corr_r = self.roll_pid.update(roll_sp - est_roll, gyro[0], dt_s)
        corr_p = self.pitch_pid.update(pitch_sp - est_pitch, gyro[1], dt_s)
        return qr_ff + corr_r, qp_ff + corr_p


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v
