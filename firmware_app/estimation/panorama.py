"""Skyline panorama: the references the skyline has had, by azimuth, for loop closure.

The skyline cue is relative: past SKY_MAX_YAW of heading it hands over to a new reference at
the fused attitude of that moment, and each hand-over adds that moment's error to a chain.
The panorama keeps every reference (its skyline, the attitude and heading it was taken at,
the barometer height, the vehicle's position and its depth in the chain). When the view
turns back to an azimuth it has stored, the skyline is registered against that stored
reference instead of a new hand-over: the chain's error falls back to the stored one's,
and returns to the level start's own error at depth 0. The fusion's estimate of that
reference's offset (ref_offset.py) is stored with it when the view leaves it, and resumes
when the view comes back.

Parallax. A reference is of the view from where it was taken. A ridge at elevation ε and
distance D, approached by d, rises by about tan ε · d / D; sideways motion moves the
ridges at different distances by different angles. `bench/skyline_parallax.py` measures it
on the simulator's mountains (GT masks, the registration the firmware uses): the error
follows tan|ε|·d/3000 m within a factor 0.6–1.0 from 100 m to 1 km of motion, over a floor
of about 0.5 mrad (the registration's own) below 30 m. The gate is that model:
a stored reference is used only while

    tan|ε| · (d + 2 σ_d) / PANO_DIST_M ≤ PANO_PARALLAX

with ε its skyline's median elevation, d the horizontal distance flown since it was taken
and σ_d that distance's uncertainty. d comes from the vehicle's measured velocity (the
optical flow's ground velocity, or the autopilot's) integrated by `Odometer`; where no
velocity covers the time for longer than PANO_GAP_S the position is unknown, and every
stored reference is dropped (a cue that is unsure is not used). With the defaults (1 mrad,
3 km) a skyline at 5° elevation is reusable within about 30 m of where it was taken: a
hovering or slow vehicle, not a fixed wing in S-turns. PANO_ON 2 declares a base that
does not translate (a tripod, a mast): no odometry, no gate. A horizon at the sea or a
plain (ε ≈ the dip) has almost no parallax and stays usable far longer.

Memory is bounded: one stored reference per azimuth bin of SKY_MAX_YAW / 2, the one
nearest the chain's start (lowest depth) kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_app.estimation.geometry import R_BODY_CAM, euler_zyx_to_rotmat, wrap_pi
from firmware_app.params import Param, ParamGroup

PARAMS = ParamGroup(
    "PANO_",
    [
        Param(
            "ON",
            int,
            1,
            range=(0, 2),
            doc="0: every turn hands over; 1: return to stored references within the "
            "parallax gate; 2: the same, the base does not translate (no odometry)",
        ),
        Param(
            "PARALLAX",
            float,
            0.001,
            range=(0.0, 0.1),
            units="rad",
            doc="largest parallax a stored reference may have (the gate's model: "
            "tan|elevation| x distance flown / PANO_DIST_M)",
        ),
        Param(
            "DIST_M",
            float,
            3000.0,
            range=(10.0, 1e6),
            units="m",
            doc="distance of the nearest skyline the gate assumes",
        ),
        Param(
            "GAP_S",
            float,
            1.5,
            range=(0.05, 60.0),
            units="s",
            doc="a time longer than this without a measured velocity: the position is "
            "unknown, stored references are dropped",
        ),
    ],
    name="PanoramaParams",
)

PanoramaParams = PARAMS.snapshot_class


class Odometer:
    """The vehicle's horizontal position (ENU, m) by dead reckoning from measured
    velocities, each over the interval it stands for, with its variance. `covered_ns` is
    the time up to which velocities have covered; `restart` begins a new, unrelated
    origin (the old positions mean nothing against it)."""

    def __init__(self) -> None:
        self.pos = np.zeros(2)
        self.var = 0.0
        self.covered_ns: int | None = None
        self.epoch = 0

    def restart(self) -> None:
        self.pos, self.var, self.covered_ns = np.zeros(2), 0.0, None
        self.epoch += 1

    def advance(self, t0_ns: int, t1_ns: int, v_en: tuple[float, float], sd: float) -> None:
        """A velocity (m/s, east and north) measured over [t0, t1]; only the part of it
        not already covered moves the position."""
        if not (math.isfinite(v_en[0]) and math.isfinite(v_en[1]) and math.isfinite(sd)):
            return
        start = t0_ns if self.covered_ns is None else max(t0_ns, self.covered_ns)
        if t1_ns <= start:
            return
        dt = (t1_ns - start) * 1e-9
        self.pos = self.pos + dt * np.array(v_en, float)
        self.var += (sd * dt) ** 2
        self.covered_ns = t1_ns

    def fresh(self, now_ns: int, gap_s: float) -> bool:
        return self.covered_ns is not None and now_ns - self.covered_ns <= gap_s * 1e9


@dataclass
class PanoramaEntry:
    """A stored skyline reference (the arguments of SkylineTracker.set_reference)."""

    key: int  # its id, for the log and the replay
    fit: object  # skyline.LineFit
    roll: float
    pitch: float
    yaw: float
    alt_m: float | None
    elev: float  # its skyline's median elevation (rad)
    depth: int  # hand-overs between it and the chain's start
    pos: np.ndarray | None  # odometer position when taken (None: PANO_ON 2)
    pos_var: float
    epoch: int  # the odometer's origin it was taken in
    offset: tuple | None = None  # the fusion's offset state when the view last left it
    uses: int = 0


def skyline_elevation(camera: tuple, boundary: np.ndarray, roll: float, pitch: float) -> float:
    """Median elevation (rad) of a skyline's points (u, v in px) seen at camera attitude
    (roll, pitch); `camera` is a vision result's (f_y, c_x, c_y, width), square pixels
    assumed (the gate needs the elevation to a few per cent, not more)."""
    fy, cx, cy = camera[0], camera[1], camera[2]
    b = np.asarray(boundary, float)
    rays = np.c_[(b[:, 0] - cx) / fy, (b[:, 1] - cy) / fy, np.ones(len(b))]
    rays = rays @ (euler_zyx_to_rotmat(0.0, pitch, roll) @ R_BODY_CAM).T
    return float(np.median(np.arctan2(rays[:, 2], np.hypot(rays[:, 0], rays[:, 1]))))


class SkylinePanorama:
    def __init__(self, params: PanoramaParams | None = None) -> None:
        self.params = params or PanoramaParams()
        self.odo = Odometer()
        self.bins: dict[int, PanoramaEntry] = {}
        self._next = 0
        self.dropped = 0  # references dropped because the position was lost

    def velocity(self, t0_ns: int, t1_ns: int, v_en, sd: float) -> None:
        self.odo.advance(t0_ns, t1_ns, (float(v_en[0]), float(v_en[1])), float(sd))

    def _check_odometry(self, now_ns: int) -> bool:
        """Whether positions can be compared now; on a gap the stored references go."""
        if self.params.on == 2:
            return True
        if self.odo.fresh(now_ns, self.params.gap_s):
            return True
        if self.bins:
            self.dropped += len(self.bins)
            self.bins.clear()
        if self.odo.covered_ns is not None:
            self.odo.restart()
        return False

    def add(
        self, camera: tuple, fit, roll, pitch, yaw, alt_m, depth: int, now_ns: int, max_yaw: float
    ) -> PanoramaEntry | None:
        """Store a new reference (None: the panorama is off, or the position unknown)."""
        p = self.params
        if p.on == 0 or yaw is None or not self._check_odometry(now_ns):
            return None
        b = fit.boundary if fit.boundary is not None else fit.points
        e = PanoramaEntry(
            self._next, fit, roll, pitch, yaw, alt_m, skyline_elevation(camera, b, roll, pitch),
            depth, None if p.on == 2 else self.odo.pos.copy(), self.odo.var, self.odo.epoch,
        )  # fmt: skip
        self._next += 1
        k = self._bin(yaw, max_yaw)
        old = self.bins.get(k)
        if old is None or depth <= old.depth or not self._usable(old):
            self.bins[k] = e
        return e

    def find(self, yaw: float, now_ns: int, max_yaw: float) -> PanoramaEntry | None:
        """The stored reference to return to at heading `yaw`: within max_yaw / 2 of it,
        inside the parallax gate, the lowest depth (then the nearest azimuth); or None."""
        if self.params.on == 0 or not self._check_odometry(now_ns):
            return None
        best = None
        for e in self.bins.values():
            dy = abs(wrap_pi(yaw - e.yaw))
            if dy > 0.5 * max_yaw or not self._usable(e):
                continue
            if best is None or (e.depth, dy) < (best[0].depth, best[1]):
                best = (e, dy)
        return None if best is None else best[0]

    def parallax(self, e: PanoramaEntry) -> float:
        """The gate's parallax bound of a stored reference now (rad; inf: not comparable)."""
        if self.params.on == 2:
            return 0.0
        if e.pos is None or e.epoch != self.odo.epoch:
            return math.inf
        d = float(np.linalg.norm(self.odo.pos - e.pos))
        sd = math.sqrt(max(self.odo.var - e.pos_var, 0.0))
        return math.tan(abs(e.elev)) * (d + 2.0 * sd) / self.params.dist_m

    def _usable(self, e: PanoramaEntry) -> bool:
        return self.parallax(e) <= self.params.parallax

    @staticmethod
    def _bin(yaw: float, max_yaw: float) -> int:
        return int(math.floor(wrap_pi(yaw) / max(0.5 * max_yaw, 1e-3)))
