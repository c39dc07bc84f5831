"""Foxglove's well-known schemas, as the flight log and the live view write them (JSON).

Foxglove recognises a message by its schema name, so these three topics open in its
panels without any set-up (docs/foxglove.md, and the layout beside it):
- `/tf`, `foxglove.FrameTransforms`: world → vehicle → gimbal → camera. The camera's
  attitude is the estimate the controller uses (fusion, or the IMU's alone); the gimbal's
  joints are the servos' measured positions; the vehicle is what they leave,
  R_world_base = R_world_cam · (Rx(q_roll) · Ry(q_pitch))ᵀ (control/gimbal_controller.py).
  World is ENU and the bodies FLU (x forward, z up), as in the 3D panel; the frames share
  one origin (the log knows no lever arms).
- `/log`, `foxglove.Log`: every status event, its MAVLink severity mapped to Foxglove's
  levels (the Log panel filters by them).
- `/camera/annotations`, `foxglove.ImageAnnotations`, stamped like the frame it belongs to
  on `/camera/image`: the segmenter's sky/ground boundary (yellow points), the line fitted
  to it (green) and the horizon of the estimated attitude (blue; what overlay videos
  draw into pixels).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from firmware_app.estimation.geometry import euler_zyx_to_rotmat, rot_x, rot_y, rotmat_to_quat

FRAME_TRANSFORMS = "foxglove.FrameTransforms"
LOG = "foxglove.Log"
IMAGE_ANNOTATIONS = "foxglove.ImageAnnotations"
TF_TOPIC, LOG_TOPIC, ANNOTATIONS_TOPIC = "/tf", "/log", "/camera/annotations"
TF_HZ = 20.0  # the 3D panel needs no more
BOUNDARY_POINTS = 160  # the boundary is subsampled to at most this many points

_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_POINT2 = {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}}}
_FRAME_TRANSFORM = {
    "title": "foxglove.FrameTransform",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VEC3,
        "rotation": _QUAT,
    },
}
SCHEMAS: dict[str, dict[str, Any]] = {
    FRAME_TRANSFORMS: {
        "title": FRAME_TRANSFORMS,
        "type": "object",
        "properties": {"transforms": {"type": "array", "items": _FRAME_TRANSFORM}},
    },
    LOG: {
        "title": LOG,
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "level": {
                "type": "integer",
                "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal",
            },
            "message": {"type": "string"},
            "name": {"type": "string"},
            "file": {"type": "string"},
            "line": {"type": "integer"},
        },
    },
    IMAGE_ANNOTATIONS: {
        "title": IMAGE_ANNOTATIONS,
        "type": "object",
        "properties": {
            "circles": {"type": "array"},
            "points": {
                "type": "array",
                "items": {
                    "title": "foxglove.PointsAnnotation",
                    "type": "object",
                    "properties": {
                        "timestamp": _TIME,
                        "type": {"type": "integer", "description": "1 points, 3 line strip"},
                        "points": {"type": "array", "items": _POINT2},
                        "outline_color": _COLOR,
                        "outline_colors": {"type": "array", "items": _COLOR},
                        "fill_color": _COLOR,
                        "thickness": {"type": "number"},
                    },
                },
            },
            "texts": {"type": "array"},
        },
    },
}

# MAVLink severity (events.Severity: 0 emergency … 7 debug) → Foxglove's Log level
_LEVELS = {0: 5, 1: 5, 2: 4, 3: 4, 4: 3, 5: 2, 6: 2, 7: 1}
_POINTS, _LINE_STRIP = 1, 3
YELLOW = {"r": 1.0, "g": 0.85, "b": 0.1, "a": 1.0}
GREEN = {"r": 0.1, "g": 0.9, "b": 0.2, "a": 1.0}
BLUE = {"r": 0.2, "g": 0.5, "b": 1.0, "a": 1.0}
_CLEAR = {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0}


def stamp(t_ns: int) -> dict[str, int]:
    t_ns = int(t_ns)
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _tf(t: dict, parent: str, child: str, q_wxyz: np.ndarray) -> dict[str, Any]:
    w, x, y, z = (float(v) for v in q_wxyz)
    return {
        "timestamp": t,
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
        "rotation": {"x": x, "y": y, "z": z, "w": w},
    }


def frame_transforms(
    t_ns: int, roll: float, pitch: float, yaw: float, joint_roll: float, joint_pitch: float
) -> dict[str, Any] | None:
    """world → vehicle → gimbal → camera from the camera's attitude and the joints (rad);
    None when any of them is not finite (no transform is better than a made-up one)."""
    vals = (roll, pitch, yaw, joint_roll, joint_pitch)
    if not all(math.isfinite(v) for v in vals):
        return None
    j_roll, j_pitch = rot_x(joint_roll), rot_y(joint_pitch)
    R_world_cam = euler_zyx_to_rotmat(yaw, pitch, roll)
    R_world_base = R_world_cam @ (j_roll @ j_pitch).T
    t = stamp(t_ns)
    return {
        "transforms": [
            _tf(t, "world", "vehicle", rotmat_to_quat(R_world_base)),
            _tf(t, "vehicle", "gimbal", rotmat_to_quat(j_roll)),
            _tf(t, "gimbal", "camera", rotmat_to_quat(j_pitch)),
        ]
    }


def log_message(t_ns: int, severity: int, text: str, kind: str) -> dict[str, Any]:
    return {
        "timestamp": stamp(t_ns),
        "level": _LEVELS.get(int(severity), 0),
        "message": text,
        "name": kind,
        "file": "",
        "line": 0,
    }


def horizon_line(roll: float, pitch: float, fy: float, cx: float, cy: float, width: int):
    """The image line of the horizon of a camera at (roll, pitch), v = m·u + b, at u = 0
    and u = width − 1: ((u0, v0), (u1, v1)), or None for a camera rolled ±90°. The
    inverse of skyline.LineFit.angles: m = −tan φ, b = c_y + tan φ·c_x − f_y·tan θ / cos φ."""
    c = math.cos(roll)
    if abs(c) < 1e-6 or not (math.isfinite(roll) and math.isfinite(pitch)):
        return None
    m = -math.tan(roll)
    b = cy - m * cx - fy * math.tan(pitch) / c
    return (0.0, b), (float(width - 1), m * (width - 1) + b)


def _points(t: dict, kind: int, pts, color: dict, thickness: float) -> dict[str, Any]:
    return {
        "timestamp": t,
        "type": kind,
        "points": [{"x": float(u), "y": float(v)} for u, v in pts],
        "outline_color": color,
        "outline_colors": [],
        "fill_color": _CLEAR,
        "thickness": thickness,
    }


def image_annotations(
    t_ns: int,
    width: int,
    fit=None,
    camera: tuple[float, float, float] | None = None,
    attitude: tuple[float, float] | None = None,
) -> dict[str, Any]:
    """The frame's annotations: `fit` a skyline.LineFit (its boundary and line),
    `camera` (f_y, c_x, c_y) and `attitude` (roll, pitch) for the estimated horizon."""
    t = stamp(t_ns)
    out = []
    if fit is not None:
        b = fit.boundary
        if b is not None and len(b):
            step = max(1, int(math.ceil(len(b) / BOUNDARY_POINTS)))
            out.append(_points(t, _POINTS, np.asarray(b)[::step], YELLOW, 2.0))
        if math.isfinite(fit.m) and math.isfinite(fit.b):
            u1 = float(width - 1)
            out.append(
                _points(t, _LINE_STRIP, [(0.0, fit.b), (u1, fit.m * u1 + fit.b)], GREEN, 2.0)
            )
    if camera is not None and attitude is not None:
        h = horizon_line(attitude[0], attitude[1], *camera, width)
        if h is not None:
            out.append(_points(t, _LINE_STRIP, h, BLUE, 2.0))
    return {"circles": [], "points": out, "texts": []}


class TransformPublisher:
    """Writes `/tf` at TF_HZ from the control task (the estimate it used, the joints)."""

    def __init__(self, hz: float = TF_HZ) -> None:
        self.period_ns = int(1e9 / hz)
        self.last_ns: int | None = None

    def maybe(self, log, t_ns: int, est, joint_roll: float, joint_pitch: float) -> None:
        if log is None or est is None:
            return
        if self.last_ns is not None and t_ns - self.last_ns < self.period_ns:
            return
        tf = frame_transforms(
            t_ns, est.roll_rad, est.pitch_rad, est.yaw_rad, joint_roll, joint_pitch
        )
        if tf is not None:
            self.last_ns = t_ns
            log.write_json(TF_TOPIC, FRAME_TRANSFORMS, tf, t_ns, SCHEMAS[FRAME_TRANSFORMS])
