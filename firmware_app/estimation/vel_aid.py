"""Velocity aiding of the IMU level: the accelerometer of a turning vehicle reads gravity
plus the flight path's acceleration, and Madgwick (like any gravity-vector AHRS) takes that
apparent vertical for the true one: in a coordinated turn at speed v and turn rate ω its
level is off by atan(v·ω/g), the bank angle. ArduPilot's DCM removes the vehicle's
acceleration, the derivative of the GPS velocity, before the accelerometer corrects the
attitude. Here the velocity and heading come from the autopilot (MAVLink
AUTOPILOT_STATE_FOR_GIMBAL_DEVICE, which PX4 sends a gimbal device):

    f_aided = f − R_levelᵀ(roll, pitch) · Rz(heading)ᵀ · a_path

a_path (ENU) is the path's acceleration. By default (AHRS_VEL_MATCH = 1) the
autopilot's velocity aids the level the way ArduPilot's DCM uses GPS: `MatchedVertical`
averages the accelerometer over the velocity's window with the weights the velocity's
least-squares slope gives its derivative, and subtracts that slope, so both describe the
same stretch of time and every acceleration in the velocity cancels. The rest of this text
is the older way (AHRS_VEL_MATCH = 0), kept for comparison and for the cruise and flow
sources, which have no velocity stream to differentiate. Differentiating a velocity that
carries the EKF's noise (0.1 m/s at 50 Hz is 7 m/s² sample to sample) needs a window, and a window
lags: in an S-turn the acceleration changes by 0.5 m/s³, so half a second of lag is a
30 mrad error. `PathAcceleration` takes the best of both: the turn-rate model
ω_z ẑ × v, which has no lag, plus the velocity derivative's low-frequency correction of
it, the slope over AHRS_VEL_ACC_S of v − ∫ω_z ẑ × v dt. The model alone is right only
while the body keeps its heading along the track: a multicopter that yaws relative to its
track at rate ψ̇_c (orbiting while it turns its camera) has ω_z = ω_track + ψ̇_c, and
ψ̇_c ẑ × v is its error (2 m/s² at 25 m/s and 4.5 °/s). The derivative removes that,
and along-track acceleration and climbs too. The correction is kept in the track frame
(a turn-rate term δω ẑ × v, an along-track and a vertical one): a steady crab's error
turns with the track, and in ENU the window's lag would leave |δω·v|·ω·window/2 of it.

v is the autopilot's ENU velocity, the heading the vehicle's (a roll/pitch gimbal has no
yaw joint: the camera looks along the vehicle heading), ω_z the autopilot's yaw rate (its
EKF has removed its gyro's bias) or our gyro's about the vertical. What it does not
remove: gusts faster than the window (zero-mean, which the filter's low gain averages)
and the lever arm of the gimbal about the vehicle's centre.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from firmware_app.estimation.geometry import euler_zyx_to_rotmat, skew

MIN_TRACK_SPEED = 1.0  # m/s: below this the correction is kept in ENU, not along a track


def enu_in_body(a_enu, heading_enu: float, roll: float, pitch: float) -> np.ndarray:
    """An ENU vector in the IMU's body (FLU) frame, for a body at (roll, pitch) whose
    heading is the vehicle's."""
    c, s = math.cos(heading_enu), math.sin(heading_enu)
    ax, ay, az = (float(x) for x in a_enu)
    a_level = np.array([c * ax + s * ay, -s * ax + c * ay, az])  # the level heading frame
    return euler_zyx_to_rotmat(0.0, pitch, roll).T @ a_level


def turn_rate_up(roll: float, pitch: float, gyro_rad_s) -> float:
    """Our gyro's rate about the world vertical (rad/s, ENU): the turn rate when the
    autopilot sends none. Its vertical-axis offset no accelerometer can observe (a
    0.16 °/s offset at 25 m/s is 0.07 m/s², 7 mrad), so the autopilot's, whose EKF has
    removed its gyro's bias, is preferred."""
    return float((euler_zyx_to_rotmat(0.0, pitch, roll) @ np.asarray(gyro_rad_s, float))[2])


def turn_acceleration(v_enu, wz: float) -> np.ndarray:
    """ω_z ẑ × v: the acceleration of a path that turns at the body's yaw rate (ENU)."""
    return np.array([-wz * float(v_enu[1]), wz * float(v_enu[0]), 0.0])


def push_velocity(samples: deque, item: tuple, window_ns: int) -> str | None:
    """Append a velocity sample (its time first) to a window of them and drop those older
    than window_ns. None: the same sample again (it is read every IMU tick), not added;
    "gap": the window was emptied first (the old samples describe another flight)."""
    t_ns = item[0]
    last = samples[-1][0] if samples else None
    if last is not None and t_ns <= last:
        return None
    gap = last is not None and t_ns - last > window_ns
    if gap:
        samples.clear()
    samples.append(item)
    while samples[0][0] < t_ns - window_ns:
        samples.popleft()
    return "gap" if gap else "added"


def window_filled(samples: deque, window_ns: int) -> bool:
    """The window holds five samples over at least nine tenths of its length."""
    return len(samples) >= 5 and samples[-1][0] - samples[0][0] >= 0.9 * window_ns


class PathAcceleration:
    """The path's acceleration (ENU): the turn-rate model corrected at low frequency by the
    velocity's derivative (see the module's text). Feed `model(dt, a_model)` every IMU
    sample and `velocity(t_ns, v)` every new autopilot velocity."""

    def __init__(self, window_s: float = 1.0) -> None:
        self.window_ns = int(window_s * 1e9)
        self.u = np.zeros(3)  # ∫ a_model dt since the start
        self.samples: deque[tuple[int, np.ndarray, np.ndarray]] = deque()  # (t, v, v − u)
        # The correction in the track frame: (turn rate, along-track, vertical) m/s², or
        # in ENU when the vehicle is nearly still (no track to speak of).
        self.correction: tuple[str, np.ndarray] | None = None

    def reset(self) -> None:
        self.__init__(self.window_ns * 1e-9)

    def model(self, dt_s: float, a_model: np.ndarray) -> None:
        self.u = self.u + np.asarray(a_model, float) * dt_s

    def velocity(self, t_ns: int, v_enu) -> None:
        v = np.asarray(v_enu, float)
        pushed = push_velocity(self.samples, (t_ns, v, v - self.u), self.window_ns)
        if pushed is None:
            return
        if pushed == "gap":
            self.correction = None
        if not window_filled(self.samples, self.window_ns):
            return
        t = np.array([s[0] for s in self.samples], float) * 1e-9
        r = np.array([s[2] for s in self.samples])
        tc = t - t.mean()
        c = (tc @ (r - r.mean(axis=0))) / float(tc @ tc)  # least-squares slope, ENU
        # The slope describes the window's centre, where the track pointed elsewhere: in a
        # steady turn a constant error of the model (a steady crab rate) rotates with the
        # track, so it is kept in the track frame, as a turn-rate and an along-track term.
        vc = np.mean([s[1] for s in self.samples], axis=0)
        speed = math.hypot(vc[0], vc[1])
        if speed < MIN_TRACK_SPEED:
            self.correction = ("enu", c)
            return
        along = vc[:2] / speed
        left = np.array([-along[1], along[0]])
        self.correction = ("track", np.array([c[:2] @ left / speed, c[:2] @ along, c[2]]))

    def accel(self, a_model: np.ndarray) -> np.ndarray | None:
        """The corrected path acceleration, or None until the window has filled."""
        if self.correction is None:
            return None
        kind, c = self.correction
        if kind == "enu" or not self.samples:
            return np.asarray(a_model, float) + c
        v = self.samples[-1][1]
        speed = math.hypot(v[0], v[1])
        if speed < MIN_TRACK_SPEED:
            return np.asarray(a_model, float)
        along = v[:2] / speed
        dw, da, dz = c
        corr = np.array(
            [-dw * v[1] + da * along[0], dw * v[0] + da * along[1], dz]
        )  # δω ẑ × v + a_t v̂ + a_z ẑ
        return np.asarray(a_model, float) + corr


class GyroFrame:
    """A frame that the gyro alone integrates, R ← R·exp([ω]× dt): `R` maps the body's
    axes into it. Nothing else turns it, so vectors kept in it are free of every attitude
    estimate's corrections; it drifts only by the gyro's residual offset."""

    def __init__(self) -> None:
        self.R = np.eye(3)
        self._n = 0  # steps since R was last re-orthonormalised

    def step(self, gyro, dt_s: float) -> None:
        """One gyro sample (body rad/s, bias removed) over dt_s."""
        wx, wy, wz = (float(x) for x in gyro)
        n = math.sqrt(wx * wx + wy * wy + wz * wz)
        a = n * dt_s
        # Rodrigues in scalars, R ← R·exp([ω]× dt): geometry.axis_angle_to_rotmat's
        # formula without its numpy calls, which cost most of this step in the imu task
        if a > 1e-12:
            x, y, z = wx / n, wy / n, wz / n
            s, c = math.sin(a), 1.0 - math.cos(a)
            dR = np.array(
                [
                    [1 - c * (y * y + z * z), -s * z + c * x * y, s * y + c * x * z],
                    [s * z + c * x * y, 1 - c * (x * x + z * z), -s * x + c * y * z],
                    [-s * y + c * x * z, s * x + c * y * z, 1 - c * (x * x + y * y)],
                ]
            )
            self.R = self.R @ dR
            self._n += 1
            if self._n >= 1000:  # rounding: keep R a rotation
                u, _, vt = np.linalg.svd(self.R)
                self.R, self._n = u @ vt, 0


class MatchedVertical:
    """The measured vertical as ArduPilot's DCM takes it from GPS: the accelerometer's
    specific force averaged over the velocity's window with exactly the weights that the
    velocity's least-squares slope gives its derivative, less that slope. Both sides then
    describe the same stretch of time, so every acceleration the velocity holds (gusts,
    the turn, a crab, a climb) cancels, whatever its frequency, with no model of the path.
    `PathAcceleration` instead subtracts, from the accelerometer of now, a derivative
    centred half a window (and the autopilot's delay) ago: a gust of 0.5-1 Hz, a quarter
    to half a period out of step, passes almost whole into the level.

    Each sample is carried into the current body axes by the gyro alone (a frame the gyro
    integrates, `sample`), never by the attitude estimate: the estimate's own corrections
    over the window would otherwise come back a quarter second late as a measurement of
    its error, a delayed loop that Madgwick's constant-rate step turns into a limit cycle
    (β × the delay; ten times that while boosted). Only the slope, a world vector, is
    turned into the body by the estimate (`now`): an error of the estimate moves it by
    that error × |a|/g, second order. Feed `sample` every IMU sample and `velocity` every
    new autopilot velocity, stamped at its estimate's time (the arrival less the 286's
    v_estimated_delay_us).

    The weights: with v_k = v_0 + ∫a, the slope Σ c_k v_k (c_k = (t_k − t̄)/Σ(t_j − t̄)²)
    is ∫ a(t)·W(t) dt with W(t) = Σ_{t_k > t} c_k, a staircase close to a parabola that
    integrates to one over the window."""

    # samples the ring holds per second of window and margin: a 400 Hz IMU at most
    RATE_MAX_HZ = 400

    def __init__(self, window_s: float = 0.5) -> None:
        self.window_ns = int(window_s * 1e9)
        self.frame = GyroFrame()  # body → the gyro's frame
        cap = int((window_s + 0.6) * self.RATE_MAX_HZ) + 8
        self._t = np.zeros(cap, np.int64)  # a ring: sample times (ns)
        self._f = np.zeros((cap, 3))  # and specific forces in the gyro's frame
        self._head = 0  # where the next sample goes
        self._count = 0
        self.v: deque[tuple[int, np.ndarray]] = deque()  # (t, velocity ENU)
        self.force: np.ndarray | None = None  # the window's mean specific force, gyro frame
        self.slope: np.ndarray | None = None  # the window's mean acceleration, ENU

    def reset(self) -> None:
        self.__init__(self.window_ns * 1e-9)

    def sample(self, t_ns: int, gyro, dt_s: float, f_body) -> None:
        """One IMU sample: the gyro (body rad/s, bias removed) over dt_s, and the
        accelerometer's specific force (body m/s²)."""
        self.frame.step(gyro, dt_s)
        cap = len(self._t)
        self._t[self._head] = t_ns
        self._f[self._head] = self.frame.R @ np.asarray(f_body, float)
        self._head = (self._head + 1) % cap
        self._count = min(self._count + 1, cap)

    def _samples(self) -> tuple[np.ndarray, np.ndarray]:
        """The ring's samples, oldest first."""
        cap = len(self._t)
        idx = (self._head - self._count + np.arange(self._count)) % cap
        return self._t[idx], self._f[idx]

    def velocity(self, t_ns: int, v_enu) -> None:
        pushed = push_velocity(self.v, (t_ns, np.asarray(v_enu, float)), self.window_ns)
        if pushed is None:
            return
        if pushed == "gap":
            self.force = self.slope = None
        if not window_filled(self.v, self.window_ns) or self._count == 0:
            return
        t0_ns, t1_ns = self.v[0][0], self.v[-1][0]
        ts, fs = self._samples()
        if ts[0] > t0_ns or ts[-1] < t1_ns:
            return  # the accelerometer does not cover the window (yet)
        inside = (ts >= t0_ns) & (ts < t1_ns)
        if np.count_nonzero(inside) < len(self.v):
            return  # fewer accelerometer samples than velocities: a stalled IMU
        t = (np.array([s[0] for s in self.v], np.int64) - t0_ns) * 1e-9
        tc = t - t.mean()
        c = tc / float(tc @ tc)
        slope = c @ np.array([s[1] for s in self.v])
        tf = (ts[inside] - t0_ns) * 1e-9
        # each sample stands for the time to the next (the last: to the window's end)
        dt = np.diff(np.append(tf, t[-1]))
        # W(t) = Σ_{t_k > t} c_k: the suffix sums of c, looked up at each sample's time
        suffix = np.cumsum(c[::-1])[::-1]
        w = suffix[np.searchsorted(t, tf, side="right")] * dt
        sw = float(w.sum())
        if not sw > 0:
            return
        self.force, self.slope = (w @ fs[inside]) / sw, slope

    def now(self, heading_enu: float, roll: float, pitch: float) -> np.ndarray | None:
        """The vertical (gravity's specific force) in the current body axes, the body at
        the estimate's (roll, pitch) and the vehicle's heading; None until a window has
        been seen."""
        if self.force is None or self.slope is None:
            return None
        f_now = self.frame.R.T @ self.force
        return f_now - enu_in_body(self.slope, heading_enu, roll, pitch)


class FlowScale:
    """The optical flow's speed scale k, the true ground speed over the flow's, measured by
    the accelerometer. The flow's speed is its image motion times the height over a flat
    ground (FLOW_GROUND_ALT); over relief the corners lie higher or lower than that, and
    the speed is off by a factor that changes with the terrain in view (3-15 % over the
    mountains of `turning_nofc`). The turn-rate model ω_z ẑ × v then carries that factor
    into the aided level: k − 1 of the bank, 20-50 mrad in a 20° bank.

    The accelerometer sees the true path acceleration. In a frame that the gyro alone
    integrates (`GyroFrame`, R: body → that frame), gravity's specific force G is constant
    but for the gyro's drift, so over blocks of BLOCK_S

        mean(R f) = G + k · mean(R a_model) + mean(R) · c + gusts

    with a_model the flow's turn-rate model in the body and c an acceleration fixed in the
    body's horizontal axes: the accelerometer's offset, and the gyro's vertical offset
    times the speed (a 1 °/s offset is 0.44 m/s² of turn at 25 m/s, until FLOW_BIAS_TAU
    has learnt it). In the gyro's frame a turn's acceleration turns with the track and
    reverses with the turn, c turns with the heading, and G stays: S-turns tell all three
    apart; a steady circle tells k from c only by their priors; level flight says nothing
    of either. A Kalman filter on (G, e, k, c) holds them. e is the gyro's residual offset
    (body), which turns the frame and so G: dG/dt = −[G]× R e (a boot in flight leaves up
    to 1 °/s in the gyro), linearised at the current G; a random walk on G alone
    (FLOW_SCALE_QG) takes the rest. k is a random walk for the terrain's change under the
    flow's corners (FLOW_SCALE_Q), c one at C_Q, the blocks' noise the gusts'
    (FLOW_SCALE_SD). The filter sees the plain accelerometer and the flow's unscaled
    model, but that model is turned into the body (and its turn rate taken about the
    vertical) at Madgwick's level, which the scale aids: one path by which k feeds back,
    by the level's error (13-20 mrad in turning_nofc). Blocks in which the flow does not aid
    are skipped; the variances grow over them.

    k is updated only while the model's acceleration in the body has varied over the last
    EXCITE_S: its blocks' spread (RMS about their mean) above the blocks' noise
    (FLOW_SCALE_SD) and above EXCITE_REL of their RMS. In a steady circle it is fixed in
    the body, as c is, and k·a_model + c is all the accelerometer can say (the simulator's
    orbit: spread 0.1-0.5 m/s² of 4; S-turns: 0.7-2.7 of 2.5-3.3). A Kalman filter
    should then leave k at its prior, yet in the simulator's steady orbit this one ran k to
    K_MIN within 15 s (why is not found; docs/results/turns.md, "A steady orbit").
    Outside that test k is a Schmidt "consider" state: its gain
    is zero, its variance grows with FLOW_SCALE_Q and its covariance with the rest is kept
    (the Joseph update holds for any gain), so the other states still take the blocks.
    """

    BLOCK_S = 0.5
    K_MIN, K_MAX = 0.5, 2.0  # a scale outside is a failed flow, not relief: k is held there
    G_LOST_VAR = 100.0  # (m/s²)²: G after the frame was lost, as good as unknown
    K_SD0 = 0.1  # the prior on k
    C_SD0 = 0.3  # m/s²: the prior on c (accelerometer offset, gyro offset × speed)
    C_Q = 0.03  # m/s² per √s: c's random walk (the vertical offset being learnt)
    E_SD0 = 0.02  # rad/s: the prior on the gyro's residual offset (1 °/s: no boot calibration)
    E_Q = 1e-4  # rad/s per √s: its random walk (the offset's drift with temperature)
    EXCITE_S = 20.0  # the window over which the model's variation is judged
    EXCITE_REL = 0.15  # the spread, relative to the model's RMS, that tells k from c
    N = 9  # the state: G (3, the gyro's frame), e (3, body), k, c (body x, y)
    IK, IC = 6, 7  # where k and c sit in it

    def __init__(self, q_k: float, sd_acc: float, q_g: float) -> None:
        self.q_k, self.sd_acc, self.q_g = q_k, sd_acc, q_g
        self.frame = GyroFrame()
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.updates = 0
        self._t_update: int | None = None
        self._body = deque()  # (t_ns, the block's mean model acceleration in the body)
        self._clear_block()

    def _clear_block(self) -> None:
        self._t0: int | None = None
        self._sf = np.zeros(3)
        self._sa = np.zeros(3)
        self._sb = np.zeros(2)
        self._sR = np.zeros((3, 3))
        self._n = 0

    def excited(self) -> bool:
        """The model's acceleration in the body has varied enough over the last EXCITE_S
        to tell k from c (S-turns), not a steady circle or level flight."""
        if len(self._body) < 2:
            return False
        b = np.array([v for _, v in self._body])
        spread = math.sqrt(float(np.mean(np.sum((b - b.mean(axis=0)) ** 2, axis=1))))
        rms = math.sqrt(float(np.mean(np.sum(b**2, axis=1))))
        return spread > max(self.sd_acc, self.EXCITE_REL * rms)

    @property
    def k(self) -> float:
        return 1.0 if self.x is None else float(self.x[self.IK])

    @property
    def k_sd(self) -> float:
        if self.P is None:
            return self.K_SD0
        return math.sqrt(max(float(self.P[self.IK, self.IK]), 0.0))

    @property
    def c(self) -> np.ndarray:
        """The body-fixed horizontal acceleration (m/s², body x, y, 0)."""
        if self.x is None:
            return np.zeros(3)
        return np.array([self.x[self.IC], self.x[self.IC + 1], 0.0])

    def sample(self, t_ns: int, gyro, dt_s: float, f_body, a_model_body) -> bool:
        """One IMU sample: the gyro (body rad/s, bias removed), the accelerometer (body
        m/s²) and the flow's modelled path acceleration in the body (m/s², unscaled), or
        None while the flow does not aid the level. True when it updated k."""
        self.frame.step(gyro, dt_s)
        if a_model_body is None:
            self._clear_block()
            return False
        if not all(math.isfinite(float(v)) for v in (*f_body, *a_model_body)):
            self._clear_block()  # a bad sample spoils its block, not the filter
            return False
        R = self.frame.R
        if self._t0 is None:
            self._t0 = t_ns
        self._sf += R @ np.asarray(f_body, float)
        self._sa += R @ np.asarray(a_model_body, float)
        self._sb += (float(a_model_body[0]), float(a_model_body[1]))
        self._sR += R
        self._n += 1
        if t_ns - self._t0 < self.BLOCK_S * 1e9:
            return False
        n = self._n
        z, h, Rm = self._sf / n, self._sa / n, self._sR / n
        self._body.append((t_ns, self._sb / n))
        while self._body and t_ns - self._body[0][0] > self.EXCITE_S * 1e9:
            self._body.popleft()
        self._clear_block()
        self._update(t_ns, z, h, Rm)
        return True

    def _update(self, t_ns: int, z: np.ndarray, h: np.ndarray, Rm: np.ndarray) -> None:
        r2 = self.sd_acc**2
        N, IK, IC = self.N, self.IK, self.IC
        H = np.zeros((3, N))
        H[:, :3] = np.eye(3)
        H[:, IK] = h
        H[:, IC : IC + 2] = Rm[:, :2]
        if self.x is None:
            # G from this block, given the priors of e (0), k (1) and c (0)
            self.x = np.zeros(N)
            self.x[:3] = z - h
            self.x[IK] = 1.0
            P = np.zeros((N, N))
            P[3:6, 3:6] = np.eye(3) * self.E_SD0**2
            P[IK, IK] = self.K_SD0**2
            P[IC : IC + 2, IC : IC + 2] = np.eye(2) * self.C_SD0**2
            B = -H[:, IK:]  # G = z − k·h − Rm·c
            Pkc = P[IK:, IK:]
            P[:3, :3] = np.eye(3) * r2 + B @ Pkc @ B.T
            P[:3, IK:] = B @ Pkc
            P[IK:, :3] = P[:3, IK:].T
            self.P = P
            self._t_update = t_ns
            return
        T = max((t_ns - self._t_update) * 1e-9, 0.0)
        self._t_update = t_ns
        # the frame drifts by the gyro's residual offset e: dG/dt = (R e) × G = −[G]× R e
        F = np.eye(N)
        F[:3, 3:6] = -T * skew(self.x[:3]) @ Rm
        self.x[:3] = self.x[:3] + F[:3, 3:6] @ self.x[3:6]
        q = [self.q_g**2] * 3 + [self.E_Q**2] * 3 + [self.q_k**2] + [self.C_Q**2] * 2
        P = F @ self.P @ F.T + np.diag(q) * T
        S = H @ P @ H.T + np.eye(3) * r2
        K = P @ H.T @ np.linalg.inv(S)
        if not self.excited():
            K[IK, :] = 0.0  # k is not observable in these blocks: considered, not updated
        self.x = self.x + K @ (z - H @ self.x)
        A = np.eye(N) - K @ H
        self.P = A @ P @ A.T + K @ K.T * r2  # Joseph form
        self.x[IK] = min(max(self.x[IK], self.K_MIN), self.K_MAX)
        self.updates += 1

    def new_gyro_offset(self) -> None:
        """The offset removed from the gyro changed (its calibration completed, a
        restart): the residual e is unknown again; G, k and c are kept."""
        if self.x is None:
            return
        self.x[3:6] = 0.0
        self.P[3:6, :] = 0.0
        self.P[:, 3:6] = 0.0
        self.P[3:6, 3:6] = np.eye(3) * self.E_SD0**2

    def lose_frame(self) -> None:
        """The gyro's frame is broken (a gap in the samples, a restart): G is unknown again;
        e, k, c and their variances are kept (the gyro, the terrain and the offsets have
        not changed; a restart's new gyro offset is `new_gyro_offset`'s)."""
        self.frame = GyroFrame()
        self._clear_block()
        if self.P is not None:
            P = np.zeros((self.N, self.N))
            P[:3, :3] = np.eye(3) * self.G_LOST_VAR
            P[3:, 3:] = self.P[3:, 3:]
            self.P = P
