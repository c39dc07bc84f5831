"""Adaptive multi-resolution particle filter on the roll/pitch manifold (thesis Algorithm 1,
the thesis, and eq. 21, line 873), in the sound form docs/architecture.md describes.

- A particle is born at the centre of a cell at one of three resolutions Ω1 > Ω2 > Ω3 and
  carries its resolution and birth time. It then moves continuously with the gyro.
  (Snapping every 10 ms move back onto the grid, as a literal reading would, needs process
  noise of half a cell per step for a particle to move at all: a 1.25°/√s random walk at
  Ω2 = 0.25°, which swamps cues good to 0.1°. The resolution still sets the particle's
  likelihood width, Ω²/12; demotion coarsens it without moving it.)
- The distance between two particles, or a particle and a measurement, is the angle between
  the gravity directions the two (roll, pitch) pairs imply.
- Prediction adds the attitude increment of the (bias-corrected) gyro, the residual bias
  offset b·dt and process noise PF_Q·√dt. The increment comes from the body rates through
  the ZYX kinematics, not from differences of the Madgwick estimate: those carry the
  accelerometer's corrections, which in turbulence follow the gusts (a 3× worse fusion on
  roll_test01 in replay).
- Weights use a Gaussian likelihood of that distance, exp(−d²/2σ²). (The printed
  `exp(s − S)` is a typo: it does not decay with distance.)
- One cue spawns children on Ω2 around it; two cues spawn children on Ω3 around the
  inverse-variance fused mean (each weighted by how far its cell centre is from its draw,
  see `_spawn`) μ_f = δ_f (μ1/δ1 + μ2/δ2), δ_f = (1/δ1 + 1/δ2)⁻¹. (The
  printed eq. 21 drops the δ_f factor, which makes μ_f scale with 1/δ.)
- Particles older than PF_LIFE_S are demoted to the next coarser cells; coarse ones that old
  are culled (then refilled by resampling).
- Systematic resampling from the injected generator when ESS < PF_ESS·N.
- Output: the weighted manifold mean (mean gravity direction) and its 2×2 covariance.
- Roll and pitch are bounded by the mechanical limits (parameters).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from firmware_app.params import Param, ParamGroup

PARAMS = ParamGroup(
    "PF_",
    [
        Param("N", int, 400, range=(50, 5000), units="", doc="number of particles"),
        Param(
            "OMEGA1",
            float,
            math.radians(1.0),
            range=(1e-4, 0.2),
            units="rad",
            doc="coarse cell size",
        ),
        Param(
            "OMEGA2",
            float,
            math.radians(0.25),
            range=(1e-4, 0.1),
            units="rad",
            doc="medium cell size (children of one cue)",
        ),
        Param(
            "OMEGA3",
            float,
            math.radians(0.05),
            range=(1e-5, 0.05),
            units="rad",
            doc="fine cell size (children of two cues)",
        ),
        Param(
            "Q",
            float,
            0.0006,
            range=(0.0, 1.0),
            units="rad/sqrt(s)",
            doc="process noise: twice the gyro's angle random walk (BNO055, with quantisation)",
        ),
        Param(
            "SPAWN",
            float,
            0.2,
            range=(0.0, 0.9),
            units="",
            doc="fraction respawned per cue update",
        ),
        Param("LIFE_S", float, 1.0, range=(0.05, 60.0), units="s", doc="age before demotion"),
        Param("ESS", float, 0.5, range=(0.0, 1.0), units="", doc="resample below ESS/N"),
        Param(
            "LIM",
            float,
            math.radians(60.0),
            range=(0.1, 1.5),
            units="rad",
            doc="|roll|, |pitch| bound of the camera attitude",
        ),
        Param(
            "BIAS_R", float, 0.0, range=(-0.2, 0.2), units="rad/s", doc="roll-rate bias offset b"
        ),
        Param(
            "BIAS_P", float, 0.0, range=(-0.2, 0.2), units="rad/s", doc="pitch-rate bias offset b"
        ),
    ],
)


PfParams = PARAMS.snapshot_class  # the typed Params: one declaration (PARAMS above)


def omegas(p) -> np.ndarray:
    """Cell size per level index (0 unused, then Ω1, Ω2, Ω3)."""
    return np.array([0.0, p.omega1, p.omega2, p.omega3])


@dataclass
class PfState:
    x: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (roll, pitch) rad
    level: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # 1, 2, 3
    born_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    w: np.ndarray = field(default_factory=lambda: np.zeros(0))
    t_s: float = 0.0
    resamples: int = 0


def up_vectors(x: np.ndarray) -> np.ndarray:
    """Gravity (world up) in the camera body for each (roll, pitch) row, shape (n, 3)."""
    r, p = x[:, 0], x[:, 1]
    cp = np.cos(p)
    return np.stack([-np.sin(p), cp * np.sin(r), cp * np.cos(r)], axis=1)


def gravity_distance(x: np.ndarray, z: tuple[float, float]) -> np.ndarray:
    u = up_vectors(x)
    v = up_vectors(np.array([z], float))[0]
    return np.arccos(np.clip(u @ v, -1.0, 1.0))


def fuse_gaussians(mu1, var1, mu2, var2) -> tuple[np.ndarray, float]:
    """Inverse-variance fusion, thesis eq. 21 with its δ_f factor restored."""
    var_f = 1.0 / (1.0 / var1 + 1.0 / var2)
    mu_f = var_f * (np.asarray(mu1) / var1 + np.asarray(mu2) / var2)
    return mu_f, var_f


class ParticleFilter:
    def __init__(self, params: PfParams | None = None) -> None:
        self.params = params or PfParams()
        self.state = PfState()
        self._est: tuple | None = None  # (state, roll, pitch, cov) until the state changes
        # _age's pass changes nothing before this filter time unless a weight changed
        # (update, spawn, resample and reset set it to −inf): no particle turns older than
        # LIFE_S before it. Most samples then skip the pass (it was a sixth of a sample).
        self._age_due = -math.inf

    def reset(
        self, roll: float, pitch: float, rng: np.random.Generator, spread: float = 0.05
    ) -> None:
        p = self.params
        x = np.array([roll, pitch]) + rng.normal(0.0, spread, (p.n, 2))
        self.state = PfState(
            x=self._snap(x, np.ones(p.n, int)),
            level=np.ones(p.n, int),
            born_s=np.zeros(p.n),
            w=np.full(p.n, 1.0 / p.n),
        )
        self._est = None
        self._age_due = -math.inf

    def _snap(self, x: np.ndarray, level: np.ndarray) -> np.ndarray:
        om = omegas(self.params)[level][:, None]
        lim = self.params.lim
        q = np.round(np.clip(x, -lim, lim) / om)
        q = np.where(np.abs(q * om) > lim, q - np.sign(q), q)  # the nearest cell inside
        return q * om

    @property
    def initialised(self) -> bool:
        return len(self.state.w) > 0

    def predict(self, d_roll: float, d_pitch: float, dt_s: float, rng: np.random.Generator) -> None:
        """Move every particle by the IMU increment plus bias offset and noise."""
        st, p = self.state, self.params
        if (
            not self.initialised
            or not (math.isfinite(d_roll) and math.isfinite(d_pitch))
            or dt_s <= 0
        ):
            return
        st.t_s += dt_s
        drift = np.array([d_roll + p.bias_r * dt_s, d_pitch + p.bias_p * dt_s])
        x = st.x + drift
        x += rng.normal(0.0, p.q * math.sqrt(dt_s), x.shape)
        st.x = np.clip(x, -p.lim, p.lim, out=x)
        if st.t_s >= self._age_due:
            self._age()
        self._est = None

    def _age(self) -> None:
        st, p = self.state, self.params
        old = (st.t_s - st.born_s) > p.life_s
        demote = old & (st.level > 1)
        st.level[demote] -= 1
        st.born_s[demote] = st.t_s  # (its position stays: re-centring on the coarser grid
        # would jump it by up to half a coarse cell, 0.5°, and bias the mean)
        cull = old & (st.level == 1) & (st.w < 0.5 / len(st.w)) & (st.w > 0.0)
        if cull.any() and not (cull | (st.w == 0.0)).all():
            st.w[cull] = 0.0
            st.w /= st.w.sum()
        # Until a particle not old now turns old, a pass finds what this one left: the old
        # demoted (born now), the old at level 1 culled or kept by weights that only an
        # update changes. The margin keeps rounding from ever skipping a real change.
        young = st.born_s[~old | demote]
        self._age_due = (float(young.min()) + p.life_s - 1e-9) if len(young) else math.inf

    def update(
        self,
        cues: list[tuple[float, float, float]],
        rng: np.random.Generator,
        anchor: tuple[float, float, float] | None = None,
    ) -> None:
        """Weight by each cue (roll, pitch, variance rad²) and spawn children (Ω2 or Ω3).
        `anchor` (the IMU's absolute level, large variance) weights but spawns nothing."""
        st, p = self.state, self.params
        cues = [c for c in cues if all(math.isfinite(v) for v in c) and c[2] > 0]
        if not self.initialised or not cues:
            return
        om = omegas(p)[st.level]
        logw = np.log(np.maximum(st.w, 1e-300))
        weigh = list(cues)
        if anchor is not None and all(math.isfinite(v) for v in anchor) and anchor[2] > 0:
            weigh.append(anchor)
        for r, pi, var in weigh:
            d = gravity_distance(st.x, (r, pi))
            logw += -0.5 * d**2 / (var + om**2 / 12.0)
        logw -= logw.max()
        w = np.exp(logw)
        st.w = w / w.sum()
        if len(cues) >= 2:
            mu, var = fuse_gaussians(cues[0][:2], cues[0][2], cues[1][:2], cues[1][2])
            self._spawn(mu, var, 3, rng)
        else:
            self._spawn(np.array(cues[0][:2]), cues[0][2], 2, rng)
        ess = 1.0 / np.sum(st.w**2)
        if ess < p.ess * len(st.w):
            self._resample(rng)
        self._est = None
        self._age_due = -math.inf

    def _spawn(self, mu: np.ndarray, var: float, level: int, rng: np.random.Generator) -> None:
        st, p = self.state, self.params
        k = int(p.spawn * len(st.w))
        if k <= 0:
            return
        worst = np.argsort(st.w)[:k]  # replace the least likely particles
        x = mu + rng.normal(0.0, math.sqrt(var), (k, 2))
        lv = np.full(k, level)
        born = self._snap(x, lv)
        # Children are drawn from the cue, then born at their cells' centres. Given the
        # mean weight each, a cue far sharper than a cell (the skyline's 1 mrad against
        # Ω2's 4.4) put a fifth of the cloud on the nearest cell centre and pulled the
        # estimate up to 0.4 mrad toward it (the fusion-contract test's roll sequences:
        # pitch 1.16× the skyline's). The likelihood ratio of the centre to the draw
        # undoes that pull: the mean weight times exp(−(d_born² − d_drawn²)/2σ²).
        sig2 = var + omegas(p)[lv] ** 2 / 12.0
        d_born = gravity_distance(born, (float(mu[0]), float(mu[1])))
        d_drawn = gravity_distance(x, (float(mu[0]), float(mu[1])))
        ratio = np.exp(-0.5 * (d_born**2 - d_drawn**2) / sig2)
        # A draw beyond the limits is born at them, far from the cue by construction: no
        # centre inside is nearer, so it keeps the mean weight (the limits decide there).
        ratio = np.where(np.all(np.abs(x) <= p.lim, axis=1), ratio, 1.0)
        st.x[worst] = born
        st.level[worst] = lv
        st.born_s[worst] = st.t_s
        st.w[worst] = ratio / len(st.w)
        st.w /= st.w.sum()

    def _resample(self, rng: np.random.Generator) -> None:
        """Systematic resampling (Kitagawa 1996) with one uniform draw from `rng`."""
        st = self.state
        n = len(st.w)
        positions = (rng.random() + np.arange(n)) / n
        cum = np.cumsum(st.w)
        cum[-1] = 1.0
        idx = np.searchsorted(cum, positions)
        st.x, st.level, st.born_s = st.x[idx].copy(), st.level[idx].copy(), st.born_s[idx].copy()
        st.w = np.full(n, 1.0 / n)
        st.resamples += 1

    def estimate(self) -> tuple[float, float, np.ndarray]:
        """Weighted manifold mean (roll, pitch) and the 2×2 covariance (rad²). Kept until
        the next predict/update/reset: the loop asks for it several times a sample."""
        st = self.state
        if not self.initialised:
            return math.nan, math.nan, np.full((2, 2), math.nan)
        memo = self._est
        if memo is not None and memo[0] is st:
            return memo[1], memo[2], memo[3].copy()
        # The weighted mean of the up vectors (up_vectors), one dot product a component.
        w, xr, xp = st.w, st.x[:, 0], st.x[:, 1]
        cp = np.cos(xp)
        ux = -float(w @ np.sin(xp))
        uy, uz = float(w @ (cp * np.sin(xr))), float(w @ (cp * np.cos(xr)))
        pitch = math.asin(min(1.0, max(-1.0, -ux / math.sqrt(ux * ux + uy * uy + uz * uz))))
        roll = math.atan2(uy, uz)
        dr = (xr - roll + math.pi) % (2 * math.pi) - math.pi
        dp = xp - pitch
        wdr = w * dr
        c_rp = float(wdr @ dp)
        cov = np.array([[float(wdr @ dr) + 1e-12, c_rp], [c_rp, float((w * dp) @ dp) + 1e-12]])
        self._est = (st, roll, pitch, cov)
        return roll, pitch, cov.copy()
