"""The fused level's fine stage (FUS_FINE = 1): a Kalman filter on roll and pitch, with
the gyro's residual offset in its state, that runs beside the particle filter and gives
the fusion's output.

Why two stages. The particle filter (particle_filter.py) is what makes the fusion robust:
its cloud holds several hypotheses after a gap, its gate and restarts deal with wrong
cues, and its cells (Ω1 > Ω2 > Ω3) decide how finely it looks. It is not precise below its
cells: a child is born at a cell centre (Ω2 is 4.4 mrad, Ω3 0.87 mrad), its likelihood is
widened by Ω²/12, and a few hundred particles resolve the posterior's mean only to a
fraction of its spread. Where the cue is sharper than that (the skyline's line fit and
the ground horizon, a few tenths of a mrad) the particles' mean is noisier than the cue
it fuses (docs/results/fusion_contract.md).

So the cues the particle filter accepted (after its gate) also update this filter, whose
prediction is the same gyro increment. The particle filter watches it: whenever the two
disagree by more than FUS_FINE_K joint standard deviations, or the particle filter
restarts, this filter's angles are seeded again from the particles' mean and spread. The
fine stage therefore never decides which cue to believe, only how precisely to combine
those believed.

Its noise figures are not the sensors' datasheet values. The cues report variances with
floors several times their frame-to-frame error (the skyline 1.1 mrad against 0.13–0.55,
the ground horizon 1.7 against 0.2, on the contract's fixtures), floors the particles
need; the process noise FUS_FINE_Q (3.3 mrad/√s, five times the particles' PF_Q) keeps
the ratio of the two, which sets the gain, where the cues' true errors put it.

Roll and pitch each have their own state. The cues' variance is isotropic (one value for
both axes) and so is the process noise, so one covariance serves both axes.
"""

from __future__ import annotations

import math

from firmware_app.estimation.geometry import wrap_pi


class FineLevel:
    """A Kalman filter per axis on (angle, rate offset): roll and pitch, each with the
    gyro's residual offset in that Euler rate. One 2×2 covariance serves both axes (the
    cues' variance and the process noise are the same for both).

    The offset state is there because the largest error of the gyro's prediction over a
    cue's latency (60–110 ms) is not its noise but its residual offset: a few mrad/s after
    the boot calibration, up to 10 mrad/s in a run that starts in flight (measured on the
    contract's fixtures, docs/results/fusion_contract.md). The fusion's own offset learning
    (FUS_BIAS_TAU, minutes) is too slow for that."""

    def __init__(self) -> None:
        self.roll = math.nan
        self.pitch = math.nan
        self.b_roll = 0.0  # rad/s: the gyro's residual offset in the roll rate, subtracted
        self.b_pitch = 0.0
        self.p = [[math.nan, 0.0], [0.0, 0.0]]  # covariance of (angle, offset), each axis
        self.seeds = 0  # times seeded from the particle filter (counted, not yet logged)

    @property
    def var(self) -> float:
        return self.p[0][0]

    @property
    def ready(self) -> bool:
        return math.isfinite(self.p[0][0])

    def clear(self) -> None:
        self.p = [[math.nan, 0.0], [0.0, 0.0]]
        self.b_roll = self.b_pitch = 0.0

    def forget_offsets(self, b_var: float) -> None:
        """The gyro's removed offset changed (ImuUpdate.gyro_epoch): the residual
        learnt so far is void."""
        self.b_roll = self.b_pitch = 0.0
        if self.ready:
            paa = self.p[0][0]
            self.p = [[paa, 0.0], [0.0, b_var]]

    def seed(self, roll: float, pitch: float, var: float, b_var: float) -> None:
        """Start the angles again at (roll, pitch) with variance `var`; the offsets are
        kept from before (they are the gyro's, not the estimate's), or start at zero with
        variance `b_var` the first time."""
        if not (math.isfinite(roll) and math.isfinite(pitch) and math.isfinite(var)):
            self.clear()
            return
        pbb = self.p[1][1] if self.ready else b_var
        self.roll, self.pitch = roll, pitch
        self.p = [[max(var, 1e-12), 0.0], [0.0, pbb]]
        self.seeds += 1

    def predict(
        self, d_roll: float, d_pitch: float, dt_s: float, q_var: float, qb_var: float
    ) -> None:
        """Move by the gyro's increment less the offsets; `q_var` (rad²) is the
        increment's random walk over the step, `qb_var` ((rad/s)²) the offsets'."""
        if not self.ready or not (math.isfinite(d_roll) and math.isfinite(d_pitch)):
            return
        self.roll += d_roll - self.b_roll * dt_s
        self.pitch += d_pitch - self.b_pitch * dt_s
        (paa, pab), (_, pbb) = self.p
        paa = paa - 2.0 * dt_s * pab + dt_s * dt_s * pbb + q_var
        pab = pab - dt_s * pbb
        pbb = pbb + qb_var
        self.p = [[paa, pab], [pab, pbb]]

    def update(self, roll: float, pitch: float, var: float, offsets: bool = True) -> None:
        """A cue of (roll, pitch) with variance `var`. `offsets` False: the cue may move
        the angles but says nothing of the gyro's offsets (its own error changes with
        time, as a chained skyline reference's tracked offset does), so their gain is
        zero (a consider update)."""
        if not self.ready or not (var > 0 and math.isfinite(roll) and math.isfinite(pitch)):
            return
        (paa, pab), (_, pbb) = self.p
        s = paa + var
        ka, kb = paa / s, (pab / s if offsets else 0.0)
        # roll is an angle: the innovation is taken the short way round
        nu_r = wrap_pi(roll - self.roll)
        nu_p = pitch - self.pitch
        self.roll += ka * nu_r
        self.pitch += ka * nu_p
        self.b_roll += kb * nu_r
        self.b_pitch += kb * nu_p
        # Joseph form (I − KH) P (I − KH)ᵀ + K var Kᵀ: right for any gain, kb = 0 too
        paa2 = (1.0 - ka) ** 2 * paa + ka * ka * var
        pab2 = (1.0 - ka) * (pab - kb * paa) + ka * kb * var
        pbb2 = pbb - 2.0 * kb * pab + kb * kb * s
        self.p = [[paa2, pab2], [pab2, pbb2]]

    def agrees(self, roll: float, pitch: float, var: float, k_sigma: float) -> bool:
        """Whether (roll, pitch) with variance `var` lies within k_sigma joint standard
        deviations of this filter's estimate."""
        if not self.ready:
            return False
        d = math.hypot(wrap_pi(roll - self.roll), pitch - self.pitch)
        return d <= k_sigma * math.sqrt(self.var + max(var, 0.0))
