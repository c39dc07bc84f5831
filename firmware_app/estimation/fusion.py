"""Per-tick orchestration of the attitude estimate: the Madgwick IMU estimate, the vision
cues and the particle filter, with the late-measurement correction.

Vision results arrive after their frame's capture time t_f (segmentation takes several
ticks). Each cue is carried from t_f to now by the gyro-integrated body rotation since t_f,
R(now) = R(t_f) · ΔR(t_f → now), before it weights the particles. A cue far outside what
the gyro-carried estimate allows is dropped (innovation gate, FUS_GATE); if cues keep
disagreeing the filter restarts around them. The IMU's own level weighs in as a weak
anchor (FUS_IMU_SIGMA), so a chain of re-referenced skylines cannot drift without bound.
The IMU-only, per-cue and fused estimates are all kept so the log can compare them, as
the thesis's tables do.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from firmware_app.estimation.geometry import (
    euler_zyx_to_rotmat,
    quat_mul,
    quat_to_rotmat,
    rotmat_to_euler_zyx,
)
from firmware_app.estimation.particle_filter import ParticleFilter, PfParams
from firmware_app.params import Param, ParamGroup
from firmware_app.records import AttitudeEstimate, SkyObservation

PARAMS = ParamGroup(
    "FUS_",
    [
        Param("VISION", int, 1, range=(0, 1), units="", doc="use the vision cues (0: IMU only)"),
        Param(
            "LAT_TICKS",
            int,
            12,
            range=(0, 200),
            units="tick",
            doc="declared vision latency in sim/replay (results released this many ticks late)",
        ),
        Param(
            "STALE_S",
            float,
            1.0,
            range=(0.05, 30.0),
            units="s",
            doc="no cue for this long: fused estimate invalid, control falls back to IMU",
        ),
        Param("HIST_S", float, 2.0, range=(0.1, 10.0), units="s", doc="gyro history kept"),
        Param(
            "GATE",
            float,
            6.0,
            range=(0.0, 100.0),
            units="sigma",
            doc="reject a cue this many sigmas from the gyro-carried estimate (0: off)",
        ),
        Param(
            "GATE_MIN",
            float,
            0.01,
            range=(0.0, 0.5),
            units="rad",
            doc="the gate is never narrower than this",
        ),
        Param(
            "GATE_N",
            int,
            10,
            range=(1, 1000),
            units="",
            doc="after this many rejections in a row, accept and restart around the cues",
        ),
        Param(
            "IMU_SIGMA",
            float,
            0.03,
            range=(0.0, 1.0),
            units="rad",
            doc="the IMU's absolute level as a weak cue with each vision update (0: off)",
        ),
        Param(
            "IMU_VMAX",
            float,
            0.0,
            range=(0.0, 200.0),
            units="m/s",
            doc="vehicle cruise speed: in a turn at yaw rate w the IMU's level can be off by "
            "atan(v*w/g), added to IMU_SIGMA (0: a fixed IMU_SIGMA, for hovering rigs); "
            "not applied while the IMU level is velocity-aided",
        ),
        Param(
            "REF_TAU",
            float,
            3.0,
            range=(0.0, 600.0),
            units="s",
            doc="while the IMU level is velocity-aided (absolute in turns too), the skyline "
            "reference's offset from it is tracked with this time constant and removed "
            "(0: off)",
        ),
        Param(
            "CHAIN_TAU",
            float,
            4.0,
            range=(0.0, 3600.0),
            units="s",
            doc="without velocity aiding: once the skyline has been re-referenced (a chain "
            "of hand-overs, no longer the static level start) track its offset from the "
            "IMU level with this time constant (0: off; a hovering rig's IMU error is "
            "mostly fast, gusts, so a few seconds)",
        ),
        Param(
            "BIAS_TAU",
            float,
            300.0,
            range=(0.0, 600.0),
            units="s",
            doc="without velocity aiding: the gyro's residual roll/pitch-rate offset is "
            "learnt from the vision innovations with this time constant and removed "
            "from the prediction (0: off)",
        ),
        Param(
            "BIAS_MAX",
            float,
            0.01,
            range=(0.0, 0.2),
            units="rad/s",
            doc="bound of that learnt offset",
        ),
    ],
    name="FusionParams",
)


FusionParams = PARAMS.snapshot_class


class GyroHistory:
    """Pure gyro integration q(t) (body frame), to rotate late measurements to now."""

    def __init__(self, keep_s: float = 2.0) -> None:
        self.keep_ns = int(keep_s * 1e9)
        self.buf: deque[tuple[int, np.ndarray]] = deque()
        self.q = np.array([1.0, 0.0, 0.0, 0.0])

    def add(self, t_ns: int, gyro_rad_s, dt_s: float) -> None:
        w = np.asarray(gyro_rad_s, float)
        ang = float(np.linalg.norm(w)) * dt_s
        if ang > 0 and math.isfinite(ang):
            axis = w / np.linalg.norm(w)
            dq = np.concatenate([[math.cos(ang / 2)], math.sin(ang / 2) * axis])
            self.q = quat_mul(self.q, dq)
            self.q /= np.linalg.norm(self.q)
        self.buf.append((t_ns, self.q.copy()))
        while self.buf and self.buf[0][0] < t_ns - self.keep_ns:
            self.buf.popleft()

    def _at(self, t_ns: int) -> np.ndarray | None:
        if not self.buf or t_ns < self.buf[0][0] - 20_000_000:
            return None
        best = min(self.buf, key=lambda e: abs(e[0] - t_ns))
        return best[1]

    def delta(self, t_from: int, t_to: int) -> np.ndarray | None:
        """ΔR (3×3) with R(t_to) = R(t_from) · ΔR, or None if t_from is too old."""
        a, b = self._at(t_from), self._at(t_to)
        if a is None or b is None:
            return None
        return quat_to_rotmat(a).T @ quat_to_rotmat(b)


def euler_rates(roll: float, pitch: float, gyro_rad_s) -> tuple[float, float]:
    """ZYX roll and pitch rates from body rates (R = Rz Ry Rx, ω in the body frame)."""
    wx, wy, wz = (float(v) for v in gyro_rad_s)
    if not (math.isfinite(roll) and math.isfinite(pitch)):
        return wx, wy
    sr, cr = math.sin(roll), math.cos(roll)
    cp = max(math.cos(pitch), 1e-3)
    return wx + (wy * sr + wz * cr) * math.sin(pitch) / cp, wy * cr - wz * sr


def carry_to_now(roll: float, pitch: float, yaw: float, dR: np.ndarray) -> tuple[float, float]:
    R = euler_zyx_to_rotmat(yaw, pitch, roll) @ dR
    _, p, r = rotmat_to_euler_zyx(R)
    return r, p


class Fusion:
    def __init__(
        self, pf_params: PfParams | None = None, params: FusionParams | None = None
    ) -> None:
        self.params = params or FusionParams()
        self.pf = ParticleFilter(pf_params)
        self.hist = GyroHistory(self.params.hist_s)
        self._last_imu: tuple[float, float] | None = None
        self._last_gyro: np.ndarray | None = None
        self.last_cue_ns: int | None = None
        self.t_ns = 0
        self.yaw = 0.0
        self.rejected = 0
        self.rejected_in_row = 0
        self.restarts = 0
        self.aided = False
        self.ref_offset = np.zeros(2)  # skyline reference − aided IMU level (roll, pitch)
        self.ref_drift = np.zeros(2)  # its rate, rad/s
        self.ref_chained = False  # the reference is a hand-over, not the level start
        self._ref_offset_ns: int | None = None
        self.gyro_bias = np.zeros(3)  # residual body-rate offset learnt from vision, rad/s
        self._bias_ns: int | None = None

    def reset(self) -> None:
        self.__init__(self.pf.params, self.params)

    def on_imu(
        self,
        t_ns: int,
        gyro_rad_s,
        dt_s: float,
        imu_roll: float,
        imu_pitch: float,
        imu_yaw: float,
        rng: np.random.Generator,
        aided: bool = False,
    ) -> None:
        """`aided`: the IMU level is velocity-aided (vel_aid.py), so it is absolute in
        turns as well and may correct the skyline reference (FUS_REF_TAU)."""
        self.t_ns = t_ns
        self.yaw = imu_yaw
        self.aided = aided
        # The rotation over (t - dt, t] is that of the mean rate of the interval: the
        # trapezoid of the two samples. Integrating the end sample alone (rectangle) puts
        # the attitude half a sample (5 ms) ahead whenever the rate changes.
        w = np.asarray(gyro_rad_s, float) - self.gyro_bias
        w_mid = w if self._last_gyro is None else 0.5 * (w + self._last_gyro)
        self._last_gyro = w
        self.hist.add(t_ns, w_mid, dt_s)
        if not self.pf.initialised:
            self.pf.reset(imu_roll, imu_pitch, rng)
        else:
            r, p, _ = self.pf.estimate()
            d_r, d_p = euler_rates(r, p, w_mid)
            self.pf.predict(d_r * dt_s, d_p * dt_s, dt_s, rng)
        self._last_imu = (imu_roll, imu_pitch)

    def on_cues(
        self, obs: list[SkyObservation], rng: np.random.Generator
    ) -> list[tuple[float, float, float]]:
        """Weight the particles by the valid cues, each carried from its frame time to now."""
        cues = []
        for o in obs:
            if not o.valid or not math.isfinite(o.var_rad2):
                continue
            dR = self.hist.delta(o.t_ns, self.t_ns)
            if dR is None:
                continue  # older than the history: drop rather than apply it wrongly
            r, p = carry_to_now(o.roll_rad, o.pitch_rad, self.yaw, dR)
            if o.cue == "skyline":
                r, p = self._remove_ref_offset(r, p)
            cues.append((r, p, o.var_rad2))
        restarts = self.restarts
        cues = self._gate(cues, rng)
        if cues and self.restarts == restarts:
            self._learn_bias(cues)
        if cues:
            sig = self.params.imu_sigma
            anchor = None
            if sig > 0 and self._last_imu is not None:
                # Madgwick's level is absolute but disturbed by vehicle accelerations: a
                # weak cue that anchors relative (skyline) chains without following gusts.
                # In a turn the accelerometer reads the apparent vertical, tilted from
                # gravity by atan(v·ω/g) (coordinated turn at speed v, yaw rate ω): the
                # anchor is that much weaker, or it would pull the chain toward the bank.
                var = sig * sig
                if self.params.imu_vmax > 0 and self._last_gyro is not None and not self.aided:
                    wz = abs(float(self._last_gyro[2]))
                    var += math.atan(self.params.imu_vmax * wz / 9.81) ** 2
                anchor = (self._last_imu[0], self._last_imu[1], var)
            self.pf.update(cues, rng, anchor)
            self.last_cue_ns = self.t_ns
        return cues

    def _learn_bias(self, cues: list) -> None:
        """The gyro's residual offset after the boot calibration (its in-run drift, the
        calibration's own error) makes the prediction run ahead of every cue by the same
        sign, and the particle filter, a proportional correction, then sits behind the
        cues. Between two updates the prediction departs from the cues by the residual
        offset × Δt, so −ν/Δt (ν: the inverse-variance mean innovation, cue − prior)
        measures it; low-passed with time constant FUS_BIAS_TAU that is
        b += −ν / FUS_BIAS_TAU per update: the integral term of a PI (Mahony-style)
        observer. Mapped to body rates through the ZYX kinematics, bounded by
        FUS_BIAS_MAX. Slow (minutes), because ν carries the cue's noise. A constant
        reference error gives no steady innovation, so it is not taken for a bias. Not
        while the IMU level is velocity-aided: Madgwick's ζ term learns the bias there."""
        tau = self.params.bias_tau
        t_last, self._bias_ns = self._bias_ns, self.t_ns
        if tau <= 0 or self.aided or t_last is None:
            return
        r0, p0, _ = self.pf.estimate()
        if self.t_ns <= t_last or not (math.isfinite(r0) and math.isfinite(p0)):
            return  # (a second update in the same tick would count the same drift twice)
        wsum = sum(1.0 / c[2] for c in cues)
        nu_r = sum((c[0] - r0) / c[2] for c in cues) / wsum
        nu_p = sum((c[1] - p0) / c[2] for c in cues) / wsum
        d_rr, d_pr = -nu_r / tau, -nu_p / tau  # Euler-rate offsets
        sr, cr = math.sin(r0), math.cos(r0)
        cp = max(math.cos(p0), 1e-3)
        d_wy = d_pr / max(cr, 1e-3)
        d_wx = d_rr - sr * math.sin(p0) / cp * d_wy
        lim = self.params.bias_max
        self.gyro_bias[0] = min(max(self.gyro_bias[0] + d_wx, -lim), lim)
        self.gyro_bias[1] = min(max(self.gyro_bias[1] + d_wy, -lim), lim)

    def new_reference(self, chained: bool = False) -> None:
        """The skyline took a new reference (at the fused attitude, which already has the
        offset removed): its offset and drift start again from zero. (Keeping the drift
        across re-references was tried: the roll part of it changes with the heading, and
        the turning scenario's roll error grew from 4.8 to 6.0 mrad.)"""
        self.ref_offset = np.zeros(2)
        self.ref_drift = np.zeros(2)
        self._ref_offset_ns = None
        self.ref_chained = chained

    def _remove_ref_offset(self, r: float, p: float) -> tuple[float, float]:
        """The skyline is relative: its error is its reference's, constant between
        re-references except for the slow drift of parallax (a skyline a few km away rises
        as the vehicle flies toward it) and is common to every later observation, so it
        is not white noise the filter could average. With a velocity-aided IMU level (an
        absolute one whose error is fast noise) that offset is observable: track the
        difference skyline − IMU through a critically damped second-order loop of time
        constant FUS_REF_TAU (second order, so the parallax ramp has no lag) and remove it.
        The result is a complementary filter: the skyline's low noise at high frequency,
        the IMU's absolute level at low frequency.

        Without aiding the IMU level is absolute only on average (vehicle accelerations),
        and the first reference, taken static and level, is better than it: nothing is
        tracked until the skyline has been handed over at a new heading; from then on a
        chain of references has no better anchor, and FUS_CHAIN_TAU applies. Its default
        is a few seconds, not tens: in a hovering rig the IMU's error is mostly gusts,
        which a few seconds of averaging remove, while a chain's error wanders below
        0.1 Hz, so a crossover of a few seconds takes the better of each (the figures
        behind the default: docs/results/vision.md)."""
        if self.aided:
            tau = self.params.ref_tau
        else:
            tau = self.params.chain_tau if self.ref_chained else 0.0
        if tau > 0 and self._last_imu is not None:
            if self._ref_offset_ns is not None:
                # A critically damped second-order tracker (natural frequency 1/tau): it
                # follows the parallax's ramp without the lag rate·tau of a low-pass.
                dt = min((self.t_ns - self._ref_offset_ns) * 1e-9, tau)
                wn = 1.0 / tau
                d = np.array([r - self._last_imu[0], p - self._last_imu[1]])
                self.ref_offset = self.ref_offset + self.ref_drift * dt
                e = d - self.ref_offset
                self.ref_offset = self.ref_offset + 2.0 * wn * dt * e
                self.ref_drift = self.ref_drift + wn * wn * dt * e
            self._ref_offset_ns = self.t_ns
        # Without aiding the last offset stays (frozen): it is still the best guess of the
        # reference's error, and dropping it would step the estimate.
        return r - float(self.ref_offset[0]), p - float(self.ref_offset[1])

    def _gate(self, cues: list, rng: np.random.Generator) -> list:
        """Innovation gate: a cue far outside what the gyro-carried estimate allows is an
        outlier (a skyline at the image edge, a wrong segmentation) and is dropped. If the
        cues keep disagreeing (FUS_GATE_N in a row) the estimate is what is wrong, e.g.
        after a long gap: restart the filter around them."""
        p = self.params
        if p.gate <= 0 or not cues or not self.pf.initialised:
            return cues
        r0, p0, cov = self.pf.estimate()
        spread = float(np.trace(cov) / 2) if np.all(np.isfinite(cov)) else 0.0
        keep = []
        for r, pi, var in cues:
            d = math.hypot(r - r0, pi - p0)
            if d <= max(p.gate * math.sqrt(var + spread), p.gate_min):
                keep.append((r, pi, var))
        if keep:
            self.rejected_in_row = 0
            return keep
        self.rejected += len(cues)
        self.rejected_in_row += 1
        if self.rejected_in_row >= p.gate_n:
            self.rejected_in_row = 0
            self.restarts += 1
            self.pf.reset(cues[0][0], cues[0][1], rng, spread=math.sqrt(cues[0][2]))
            return cues
        return []

    def attitude_at(self, t_ns: int) -> tuple[float, float, float] | None:
        """(roll, pitch, yaw) at an earlier time t_ns: today's estimate carried back by the
        gyro rotation since then (yaw is the IMU's). None when t_ns is older than the
        gyro history or the filter has no estimate."""
        if not self.pf.initialised:
            return None
        roll, pitch, _ = self.pf.estimate()
        dR = self.hist.delta(t_ns, self.t_ns)
        if dR is None or not (math.isfinite(roll) and math.isfinite(pitch)):
            return None
        yaw, p, r = rotmat_to_euler_zyx(euler_zyx_to_rotmat(self.yaw, pitch, roll) @ dR.T)
        return r, p, yaw

    def estimate(self) -> AttitudeEstimate:
        roll, pitch, cov = self.pf.estimate()
        fresh = (
            self.last_cue_ns is not None
            and (self.t_ns - self.last_cue_ns) <= self.params.stale_s * 1e9
        )
        valid = fresh and math.isfinite(roll) and math.isfinite(pitch)
        return AttitudeEstimate(
            self.t_ns, "fusion", roll, pitch, 0.0, float(np.trace(cov) / 2), valid
        )
