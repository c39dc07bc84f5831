"""Per-tick orchestration of the attitude estimate: the Madgwick IMU estimate, the vision
cues and the particle filter, with the late-measurement correction.

Vision results arrive after their frame's capture time t_f (segmentation takes several
ticks). Each cue is carried from t_f to now by the gyro-integrated body rotation since t_f,
R(now) = R(t_f) · ΔR(t_f → now), before it weights the particles. A cue far outside what
the gyro-carried estimate allows is dropped (innovation gate, FUS_GATE); if cues keep
disagreeing the filter restarts around them. The IMU's own level weighs in as a weak
anchor (FUS_IMU_SIGMA), so a chain of re-referenced skylines cannot drift without bound.
The particles decide which cues to believe; where those cues' errors are steady, a
Gaussian fine stage over the same cues gives the output (FUS_FINE, refine.py), since the
particles' mean is coarser than a sharp cue.
The IMU-only, per-cue and fused estimates are all kept so the log can compare them, as
the thesis's tables do.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_app.estimation.fusion_params import PARAMS, FusionParams
from firmware_app.estimation.geometry import euler_zyx_to_rotmat, rotmat_to_euler_zyx
from firmware_app.estimation.gyro_history import GyroHistory, carry_to_now, euler_rates
from firmware_app.estimation.particle_filter import ParticleFilter, PfParams
from firmware_app.estimation.ref_offset import ReferenceOffset, combine
from firmware_app.estimation.refine import FineLevel
from firmware_app.records import AttitudeEstimate, SkyObservation

__all__ = ["PARAMS", "Fusion", "FusionParams"]


class Fusion:
    def __init__(
        self, pf_params: PfParams | None = None, params: FusionParams | None = None
    ) -> None:
        self.params = params or FusionParams()
        self.pf = ParticleFilter(pf_params)
        self.fine = FineLevel()  # the output's precise stage (refine.py)
        self._gyro_epoch = 0
        self._fine_steady = False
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
        self.aided_sd = 0.0
        self._aided_since: int | None = None  # start of the current run of aided samples
        self.ref = ReferenceOffset()  # the skyline reference's offset (ref_offset.py)
        self.abs_rejected_in_row = 0  # absolute cues gated out while the skyline passed
        self.last_absolute_ns: int | None = None  # an absolute vision cue last accepted
        self._abs_run_since: dict[str, int] = {}  # cue -> start of its run of valid frames
        self._trusted: set[str] = set()  # the absolute cues trusted in their current run
        self._abs_last: dict[str, int] = {}  # cue -> its last frame time
        self.gyro_bias = np.zeros(3)  # residual body-rate offset learnt from vision, rad/s
        self._bias_ns: int | None = None
        self._bias_abs_s = 0.0  # seconds of updates the offset has been learnt from the horizon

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
        aided_sd: float = 0.0,
        gyro_epoch: int = 0,
    ) -> None:
        """`aided`: the IMU level is velocity-aided (vel_aid.py), so it is absolute in
        turns as well and may correct the skyline reference (FUS_REF_TAU); `aided_sd`
        (m/s) is how far the aiding velocity may be off (a cruise airspeed's, not an
        autopilot's): the anchor is weakened by the bank that much speed makes.
        `gyro_epoch` (ImuUpdate.gyro_epoch) changes when the gyro's removed offset
        changes: the fine stage's estimate of its residual starts again."""
        self.t_ns = t_ns
        self.yaw = imu_yaw
        if gyro_epoch != self._gyro_epoch:
            self._gyro_epoch = gyro_epoch
            self.fine.forget_offsets(self.params.fine_b0**2)
        self.aided = aided
        self.aided_sd = aided_sd
        if not aided:
            self._aided_since = None
        elif self._aided_since is None:
            self._aided_since = t_ns
        # The rotation over (t - dt, t] is that of the mean rate of the interval: the
        # trapezoid of the two samples. Integrating the end sample alone (rectangle) puts
        # the attitude half a sample (5 ms) ahead whenever the rate changes.
        w = np.asarray(gyro_rad_s, float) - self.gyro_bias
        w_mid = w if self._last_gyro is None else 0.5 * (w + self._last_gyro)
        self._last_gyro = w
        self.hist.add(t_ns, w_mid, dt_s)
        if not self.pf.initialised:
            self.pf.reset(imu_roll, imu_pitch, rng)
            if self.params.fine:
                self._seed_fine()
        else:
            r, p, _ = self.pf.estimate()
            d_r, d_p = euler_rates(r, p, w_mid)
            self.pf.predict(d_r * dt_s, d_p * dt_s, dt_s, rng)
            if self.params.fine and self.fine.ready:
                pp, fp = self.pf.params, self.params
                d_r, d_p = euler_rates(self.fine.roll, self.fine.pitch, w_mid)
                self.fine.predict(
                    (d_r + pp.bias_r) * dt_s,
                    (d_p + pp.bias_p) * dt_s,
                    dt_s,
                    fp.fine_q**2 * dt_s,
                    fp.fine_qb**2 * dt_s,
                )
            elif not self.params.fine:
                self.fine.clear()  # switched off: seeded afresh if switched on again
        self._last_imu = (imu_roll, imu_pitch)

    def on_cues(
        self, obs: list[SkyObservation], rng: np.random.Generator
    ) -> list[tuple[float, float, float]]:
        """Weight the particles by the valid cues of one frame, each carried from its frame
        time to now. Absolute cues (the ground plane) also correct the skyline's reference
        offset (ref_offset.py) before the skyline enters the filter."""
        carried = []
        trusted, newly = self._absolute_trust(obs)
        for o in obs:
            if not o.valid or not math.isfinite(o.var_rad2):
                continue
            if o.cue != "skyline" and o.cue not in trusted:
                continue  # not yet (or no longer) a steady horizon: unsure, so unused
            dR = self.hist.delta(o.t_ns, self.t_ns)
            if dR is None:
                continue  # older than the history: drop rather than apply it wrongly
            r, p = carry_to_now(o.roll_rad, o.pitch_rad, self.yaw, dR)
            carried.append((o.cue, r, p, o.var_rad2))
        absolute = [(r, p, v) for cue, r, p, v in carried if cue in trusted]
        # The IMU's level anchors the chain only while no absolute vision cue is in view:
        # beside the true horizon it only adds the vehicle's accelerations (in a turn, the
        # bank: 0.2 rad against the ground cue's few mrad).
        imu = None if absolute else self._imu_level()
        cues = []
        for cue, r, p, var in carried:
            if cue == "skyline":
                self._track_ref_offset(r, p, absolute, imu)
                r, p = self.ref.remove(r, p)
                var += self.ref.var  # the reference's own error, common to the chain
            cues.append((cue, r, p, var))
        restarts = self.restarts
        absolute_cues = [c for c in cues if c[0] in trusted]
        if newly and absolute_cues and self.pf.initialised:
            # The true horizon has just come into view (or back): it overrules whatever the
            # chain of relative references and the IMU made of the level meanwhile.
            cues = self._restart_on(absolute_cues, cues, rng)
        else:
            cues = self._gate(cues, rng, trusted)
        if cues and self.restarts == restarts:
            absolute_in = any(c[0] in trusted for c in cues)
            tau = self.params.bias_tau_abs if absolute_in else self.params.bias_tau
            self._learn_bias([c[1:] for c in cues], tau, absolute_in)
        if any(c[0] in trusted for c in cues):
            self.last_absolute_ns = self.t_ns
        kept = [c[1:] for c in cues]
        if kept:
            self.pf.update(kept, rng, imu)
            if self.params.fine:
                # the gyro's offsets are learnt from cues whose error is steady: the
                # absolute horizon, a skyline on the level start's reference
                steady = [c[0] in trusted or not self.ref.chained for c in cues]
                self._update_fine(kept, steady, restarted=self.restarts != restarts)
            self.last_cue_ns = self.t_ns
        return kept

    def _seed_fine(self) -> None:
        r, p, cov = self.pf.estimate()
        self.fine.seed(r, p, float(np.trace(cov) / 2), self.params.fine_b0**2)

    def _update_fine(self, kept: list, steady: list, restarted: bool) -> None:
        """The fine stage (refine.py) takes the cues the particles took; it starts again
        from the particles after a restart or when the two disagree by more than FUS_FINE_K
        joint standard deviations. It takes no IMU anchor: the particles have it, and
        where it matters (a chain of references) the two drift apart and the fine stage
        is seeded again."""
        if restarted or not self.fine.ready:
            self._seed_fine()
            return
        for (r, p, var), st in zip(kept, steady):
            self.fine.update(r, p, var, offsets=st)
        self._fine_steady = any(steady)
        r, p, cov = self.pf.estimate()
        if not self.fine.agrees(r, p, float(np.trace(cov) / 2), self.params.fine_k):
            self._seed_fine()

    def level(self) -> tuple[float, float, float]:
        """The fused (roll, pitch, variance rad²): the fine stage's where it gives the
        output (FUS_FINE 1: after an update on a cue whose error is steady; 2: always),
        else the particles' mean and spread."""
        if self.params.fine and self.fine.ready and (self._fine_steady or self.params.fine == 2):
            return self.fine.roll, self.fine.pitch, self.fine.var
        r, p, cov = self.pf.estimate()
        return r, p, float(np.trace(cov) / 2)

    def _absolute_trust(self, obs: list[SkyObservation]) -> tuple[set[str], bool]:
        """The absolute cues of this frame that have been valid on every frame for
        FUS_ABS_RUN_S (a gap of half a second breaks a run), and whether one of them is
        trusted for the first time since its run began."""
        trusted: set[str] = set()
        newly = False
        for o in obs:
            if o.cue == "skyline":
                continue
            last = self._abs_last.get(o.cue)
            self._abs_last[o.cue] = o.t_ns
            if last is not None and o.t_ns - last > 500_000_000:
                self._abs_run_since.pop(o.cue, None)  # a gap: the run starts again
                self._trusted.discard(o.cue)
            if not (o.valid and math.isfinite(o.var_rad2)):
                self._abs_run_since.pop(o.cue, None)
                self._trusted.discard(o.cue)
                continue
            since = self._abs_run_since.setdefault(o.cue, o.t_ns)
            if o.t_ns - since >= self.params.abs_run_s * 1e9:
                trusted.add(o.cue)
                newly = newly or o.cue not in self._trusted
                self._trusted.add(o.cue)
        return trusted, newly

    def absolute_pending(self) -> bool:
        """An absolute cue is in a run of valid frames that is not yet trusted: the first
        skyline reference had better wait for it than assume the camera level."""
        return any(c not in self._trusted for c in self._abs_run_since)

    def _imu_level(self) -> tuple[float, float, float] | None:
        """The IMU's level as a weak absolute cue (FUS_IMU_SIGMA), or None. Madgwick's level
        is absolute but disturbed by vehicle accelerations: a weak cue that anchors relative
        (skyline) chains without following gusts. In a turn the accelerometer reads the
        apparent vertical, tilted from gravity by atan(v·ω/g) (coordinated turn at speed v,
        yaw rate ω): unless velocity-aided, the anchor is that much weaker
        (FUS_IMU_VMAX), or it would pull the chain toward the bank."""
        sig = self.params.imu_sigma
        if sig <= 0 or self._last_imu is None:
            return None
        var = sig * sig
        v_off = self.aided_sd if self.aided else self.params.imu_vmax
        if v_off > 0 and self._last_gyro is not None:
            wz = abs(float(self._last_gyro[2]))
            var += math.atan(v_off * wz / 9.81) ** 2
        return self._last_imu[0], self._last_imu[1], var

    def _learn_bias(self, cues: list, tau: float, absolute_in: bool = False) -> None:
        """The gyro's residual offset after the boot calibration (its in-run drift, the
        calibration's own error) makes the prediction run ahead of every cue by the same
        sign, and the particle filter, a proportional correction, then sits behind the
        cues. Between two updates the prediction departs from the cues by the residual
        offset × Δt, so −ν/Δt (ν: the inverse-variance mean innovation, cue − prior)
        measures it; low-passed with time constant FUS_BIAS_TAU that is
        b += −ν / FUS_BIAS_TAU per update: the integral term of a PI (Mahony-style)
        observer. Mapped to body rates through the ZYX kinematics, bounded by
        FUS_BIAS_MAX. Slow (minutes), because ν carries the cue's noise; from the absolute
        horizon fast at first (FUS_BIAS_TAU_MIN, growing to FUS_BIAS_TAU_ABS). A constant
        reference error gives no steady innovation, so it is not taken for a bias. While
        the IMU level is velocity-aided Madgwick's ζ term learns the bias instead, from a
        level good to the aiding velocity's error (the flow's: 0.02 rad in a turn), unless
        an absolute vision cue (the ground horizon, a few mrad) is in the update
        (`absolute_in`): then this learns the residual too, at FUS_BIAS_TAU_ABS
        (turning_plain in docs/results/fusion_contract.md)."""
        t_last, self._bias_ns = self._bias_ns, self.t_ns
        if tau <= 0 or (self.aided and not absolute_in) or t_last is None:
            return
        if absolute_in and self.params.bias_tau_min > 0:
            # A growing memory (the recursive mean's 1/n gain): at first the offset is
            # unknown and a few seconds of the horizon say more than the zero it starts
            # from; later its noise would only be learnt (FUS_BIAS_TAU_MIN).
            self._bias_abs_s += min((self.t_ns - t_last) * 1e-9, 0.1)
            tau = min(tau, max(self.params.bias_tau_min, self._bias_abs_s))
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

    def new_reference(self, why: str, resume: tuple | None = None) -> None:
        """The skyline took a new reference; its offset starts again from zero, with the
        reference's own error as its variance, and is tracked as `why` allows:
        - "initial": taken static and level by procedure (the thesis's start): no error,
          and better than an unaided IMU, so not tracked against it;
        - "imu": taken at the IMU's level of that frame (CAM_REF_IMU, after a level
          calibration): that instant's IMU error (FUS_IMU_SIGMA), then tracked against
          the IMU's level like a hand-over, which averages the instant's error away;
        - "heading" (a hand-over at a new heading) and "absolute" (on the ground
          horizon): taken at the fused attitude of its frame (which already has the old
          offset removed), so it inherits the fused estimate's variance; a hand-over is
          tracked (FUS_CHAIN_TAU);
        - "panorama": the view came back to a stored reference (panorama.py); its offset
          resumes from `resume` (ReferenceOffset.snapshot, taken when the view left it),
          or without one starts again like a hand-over."""
        if why == "panorama" and resume is not None:
            self.ref.resume(resume)
            return
        var = 0.0
        kalman = self.params.ref_corr_s > 0
        if why in ("heading", "absolute", "panorama") and self.pf.initialised:
            var = self.level()[2]
            var = var if math.isfinite(var) else 0.0
            if kalman and why != "absolute":
                # taken at the fused attitude, which still holds what is left of the old
                # reference's offset: the new one inherits that uncertainty too
                var = max(var, self.ref.var)
        elif why == "imu":
            var = self.params.imu_sigma**2
            lvl = self._imu_level() if kalman else None
            if lvl is not None:
                var = max(var, lvl[2])  # in a turn, unaided: the bank's term (IMU_VMAX)
        self.ref.restart(var, chained=why in ("heading", "imu", "panorama"))

    def _track_ref_offset(self, r: float, p: float, absolute: list, imu) -> None:
        """Track the skyline reference's offset against the absolute level of this frame:
        its ground cues (inverse-variance mean), or without one the IMU's level (ref_offset.py).

        Which absolute level is trusted, and how fast: with a velocity-aided IMU (absolute
        in turns too, its error fast noise) at FUS_REF_TAU (FUS_REF_TAU_V where the aiding
        velocity is uncertain, the flow's or a cruise speed: its error is slow), the level
        start's reference only once aided for FUS_AID_RUN_S (it is exact until the vehicle
        moves; a short burst of aiding is a spurious flow, and its offset would stay); with
        a ground cue
        in the frame always; otherwise only once the skyline has been handed over at a new
        heading (the first reference, taken static and level, is better than an unaided
        IMU), at FUS_CHAIN_TAU. Its default is a few seconds, not tens: in a hovering rig the
        IMU's error is mostly gusts, which a few seconds of averaging remove, while a
        chain's error wanders below 0.1 Hz, so a crossover of a few seconds takes the
        better of each (the figures behind the default: docs/results/vision.md). The time
        constant shrinks as the absolute level's variance falls below the IMU's."""
        fp = self.params
        base = fp.ref_tau if self.aided else fp.chain_tau
        if self.aided and self.aided_sd > 0 and not absolute:
            base = fp.ref_tau_v  # a velocity good to per cent: its level error is slow
        settled = (
            self.aided
            and self._aided_since is not None
            and self.t_ns - self._aided_since >= fp.aid_run_s * 1e9
        )
        if base <= 0 or not (absolute or settled or self.ref.chained):
            return
        abs_level = combine(absolute) if absolute else imu
        if abs_level is None:
            return
        if fp.ref_abs_max > 0 and abs_level[2] > fp.ref_abs_max**2:
            return  # unsure (a turn, unaided, no ground cue): the offset is frozen
        ref_var = max(fp.imu_sigma**2, 1e-12)
        tau = base * (abs_level[2] / ref_var) ** 0.25
        # the Kalman gain (REF_CORR_S) from a ground cue, or from the aided IMU once its
        # level has had FUS_AID_RUN_S to leave the bank it held before the aiding began
        corr_s = fp.ref_corr_s if (absolute or settled) else 0.0
        self.ref.track(self.t_ns, (r, p), abs_level, tau, corr_s)

    def _gate(self, cues: list, rng: np.random.Generator, trusted: set[str]) -> list:
        """Innovation gate: a cue far outside what the gyro-carried estimate allows is an
        outlier (a skyline at the image edge, a wrong segmentation) and is dropped. If the
        cues keep disagreeing (FUS_GATE_N in a row) the estimate is what is wrong, e.g.
        after a long gap: restart the filter around them.

        A trusted absolute cue (the ground plane) that keeps being dropped while the skyline
        passes says the estimate and the skyline's reference share an error (a chain
        re-referenced at a biased estimate agrees with it): after FUS_GATE_N such frames
        in a row the filter restarts around the absolute cue, and the reference's offset
        is set to the skyline's difference from it."""
        p = self.params
        if p.gate <= 0 or not cues or not self.pf.initialised:
            return cues
        r0, p0, cov = self.pf.estimate()
        spread = float(np.trace(cov) / 2) if np.all(np.isfinite(cov)) else 0.0
        keep = []
        for c in cues:
            _, r, pi, var = c
            d = math.hypot(r - r0, pi - p0)
            if d <= max(p.gate * math.sqrt(var + spread), p.gate_min):
                keep.append(c)
        absolute = [c for c in cues if c[0] in trusted]
        if keep and absolute and not any(c[0] in trusted for c in keep):
            self.abs_rejected_in_row += 1
            self.rejected += len(absolute)
            if self.abs_rejected_in_row >= p.gate_n:
                return self._restart_on(absolute, cues, rng)
            return keep
        if keep:
            self.rejected += len(cues) - len(keep)
            self.rejected_in_row = 0
            if absolute:
                self.abs_rejected_in_row = 0
            return keep
        self.rejected += len(cues)
        self.rejected_in_row += 1
        if self.rejected_in_row >= p.gate_n:
            return self._restart_on(absolute or cues, cues, rng)
        return []

    def _restart_on(self, around: list, cues: list, rng: np.random.Generator) -> list:
        """Restart the filter around the first of `around`; a skyline among `cues` takes
        its difference from it as the reference's offset."""
        self.rejected_in_row = self.abs_rejected_in_row = 0
        self.restarts += 1
        name, r, pi, var = around[0]
        self.pf.reset(r, pi, rng, spread=math.sqrt(var))
        if name == "skyline":
            return cues
        for c in cues:
            if c[0] == "skyline":
                # The skyline had its old offset removed: add the remaining difference.
                off = self.ref.offset + np.array([c[1] - r, c[2] - pi])
                self.ref.reseat((float(off[0]), float(off[1])), var)
        return [(c[0], r, pi, var) if c[0] == "skyline" else c for c in cues]

    def attitude_at(
        self, t_ns: int, now: tuple[float, float] | None = None
    ) -> tuple[float, float, float] | None:
        """(roll, pitch, yaw) at an earlier time t_ns: today's estimate (or `now`'s roll
        and pitch, the IMU's) carried back by the gyro rotation since then (yaw is the
        IMU's). None when t_ns is older than the gyro history or there is no estimate."""
        if now is None and not self.pf.initialised:
            return None
        roll, pitch = now if now is not None else self.level()[:2]
        dR = self.hist.delta(t_ns, self.t_ns)
        if dR is None or not (math.isfinite(roll) and math.isfinite(pitch)):
            return None
        yaw, p, r = rotmat_to_euler_zyx(euler_zyx_to_rotmat(self.yaw, pitch, roll) @ dR.T)
        return r, p, yaw

    def estimate(self) -> AttitudeEstimate:
        roll, pitch, var = self.level()
        fresh = (
            self.last_cue_ns is not None
            and (self.t_ns - self.last_cue_ns) <= self.params.stale_s * 1e9
        )
        valid = fresh and math.isfinite(roll) and math.isfinite(pitch)
        return AttitudeEstimate(self.t_ns, "fusion", roll, pitch, 0.0, var, valid)
