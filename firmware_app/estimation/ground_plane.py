"""Ground-plane cue: absolute roll and pitch from the vanishing line of a flat ground.

The thesis's printed equations (eqs. 5-12) build ground points from the gravity direction
itself, so the fitted normal just returns that direction: they are degenerate. The sound
version (docs/architecture.md) takes the information from the image instead: the far boundary
of a flat ground region is the plane's vanishing line l (homogeneous, l·x = 0), and the
plane normal in the camera frame is n ∝ Kᵀ l.

The visible boundary lies below the vanishing line by the horizon dip. On the Earth it is
acos(R/(R+h)) ≈ √(2h/R) (0.0097 rad at 300 m); the simulator's world is a flat disk of
radius D, whose edge dips by atan(h/D) (GND_DIP_MODEL). The normal is corrected by
rotating it about the horizon direction by the dip, then aligned with the world up by
Rodrigues (thesis eqs. 13-16) and turned into ZYX roll and pitch (eqs. 17-20).

Active only above GND_MIN_ALT (barometer). Over relief the skyline is not the horizon and
this cue would be biased by the skyline's elevation: a boundary that is not straight
within GND_MAX_RMS_PX is refused (over the simulator's mountains it never runs).
"""

from __future__ import annotations

import math

import numpy as np

from firmware_app.estimation.geometry import (
    R_BODY_CAM,
    PinholeCamera,
    axis_angle_to_rotmat,
    rotation_between,
    rotmat_to_euler_zyx,
)
from firmware_app.estimation.skyline import LineFit
from firmware_app.params import Param, ParamGroup
from firmware_app.records import SkyObservation

EARTH_RADIUS_M = 6_371_000.0

PARAMS = ParamGroup(
    "GND_",
    [
        Param(
            "MIN_ALT",
            float,
            300.0,
            range=(0.0, 10000.0),
            units="m",
            doc="the cue runs only above this barometric height above ground",
        ),
        Param(
            "DIP_MODEL",
            int,
            0,
            range=(0, 1),
            units="",
            doc="horizon dip: 0 spherical Earth, 1 flat disk of radius FLAT_R (simulator)",
        ),
        Param(
            "FLAT_R",
            float,
            150_000.0,
            range=(1000.0, 1e7),
            units="m",
            doc="radius of the flat world's ground disk (DIP_MODEL 1)",
        ),
        Param(
            "MAX_RMS_PX",
            float,
            1.0,
            range=(0.05, 50.0),
            units="px",
            doc="boundary fit RMS above this is terrain, not the horizon: invalid",
        ),
        Param(
            "MIN_SPAN",
            float,
            0.6,
            range=(0.0, 1.0),
            units="",
            doc="boundary points must span this fraction of the image width",
        ),
        Param(
            "VAR_FLOOR",
            float,
            3e-6,
            range=(0.0, 1.0),
            units="rad2",
            doc="variance floor: the dip model's error and the line fit's, about 5x the "
            "cue's RMSE on a plain at 400 m (0.2-0.7 mrad); lower, and the particle filter's "
            "finest spread (PF_OMEGA3) cannot follow it",
        ),
    ],
    name="GroundParams",
)
GroundParams = PARAMS.snapshot_class


def horizon_dip(h_m: float, model: int = 0, flat_r_m: float = 150_000.0) -> float:
    """Angle (rad) by which the visible horizon lies below the horizontal at height h."""
    h = max(0.0, h_m)
    if model == 1:
        return math.atan2(h, flat_r_m)
    return math.acos(EARTH_RADIUS_M / (EARTH_RADIUS_M + h))


def normal_from_line(fit: LineFit, cam: PinholeCamera) -> np.ndarray:
    """Unit plane normal in the camera frame from v = m·u + b, pointing up (−y_cam)."""
    l_img = np.array([fit.m, -1.0, fit.b])  # m·u − v + b = 0
    n = cam.K.T @ l_img
    n /= np.linalg.norm(n)
    return n if n[1] < 0 else -n


def attitude_from_line(fit: LineFit, cam: PinholeCamera, dip_rad: float) -> tuple[float, float]:
    """(roll, pitch) in rad of the camera body (FLU) from the horizon line and the dip."""
    n_cam = normal_from_line(fit, cam)
    # The visible line is the horizon of a cone dipped by `dip`: tilt the normal back
    # towards the viewing direction about the horizon's direction in the image.
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(n_cam, z)
    if np.linalg.norm(axis) > 1e-9 and dip_rad != 0.0:
        n_cam = axis_angle_to_rotmat(axis, -dip_rad) @ n_cam
    up_body = R_BODY_CAM @ n_cam
    # Rodrigues alignment of the measured up with the world up (thesis eqs. 13-16): the
    # rotation taking body up to world up is the attitude up to yaw; ZYX angles (17-20).
    R = rotation_between(up_body, np.array([0.0, 0.0, 1.0]))
    _, pitch, roll = rotmat_to_euler_zyx(R)
    return roll, pitch


def ground_observation(
    t_ns: int, fit: LineFit | None, cam: PinholeCamera, height_m: float | None, params=None
) -> SkyObservation:
    p = params or GroundParams()
    bad = SkyObservation(t_ns, "ground", math.nan, math.nan, math.inf, False)
    if fit is None or height_m is None or not math.isfinite(height_m) or height_m < p.min_alt:
        return bad
    u = fit.points[:, 0]
    if fit.rms_px > p.max_rms_px or (u.max() - u.min()) < p.min_span * (cam.width - 1):
        # A curved (mountain) or short boundary is not the flat horizon the cue models.
        return SkyObservation(t_ns, "ground", math.nan, math.nan, math.inf, False, fit.n)
    dip = horizon_dip(height_m, p.dip_model, p.flat_r)
    roll, pitch = attitude_from_line(fit, cam, dip)
    s2 = fit.rms_px**2
    var_m = s2 / max(float(np.sum((u - u.mean()) ** 2)), 1e-9)
    var = max(var_m / (1 + fit.m**2) ** 2, (s2 / fit.n) / cam.fy**2) + p.var_floor
    return SkyObservation(t_ns, "ground", roll, pitch, var, True, fit.n)
