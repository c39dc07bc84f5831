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

from firmware_app.estimation.geometry import euler_zyx_to_rotmat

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
        self.R = np.eye(3)  # body → the gyro's frame
        self._n_int = 0  # samples since R was last re-orthonormalised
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
            self._n_int += 1
            if self._n_int >= 1000:  # rounding: keep R a rotation
                u, _, vt = np.linalg.svd(self.R)
                self.R, self._n_int = u @ vt, 0
        cap = len(self._t)
        self._t[self._head] = t_ns
        self._f[self._head] = self.R @ np.asarray(f_body, float)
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
        f_now = self.R.T @ self.force
        return f_now - enu_in_body(self.slope, heading_enu, roll, pitch)
