"""Every rotation, camera and frame conversion of the project, in one place.

Conventions (docs/architecture.md, "Conventions"):
- quaternions are stored (w, x, y, z), Hamilton product, active rotations;
- `R_a_b` maps coordinates in frame b to frame a (p_a = R_a_b @ p_b);
- world is ENU (z up); the gimbal body is FLU (x forward along the optical axis, y left,
  z up), REP-103; the camera frame is OpenCV's (x right, y down, z forward);
- Euler angles are ZYX (yaw, pitch, roll): R = Rz(yaw) @ Ry(pitch) @ Rx(roll), thesis
  eqs. 17-20. In FLU a positive roll lowers the right side and a positive pitch lowers the
  optical axis; MAVLink's FRD/NED view is made only in `telemetry/` with `enu_flu_to_ned_frd`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Quat = np.ndarray  # shape (4,), (w, x, y, z)

# R_ned_enu swaps x/y and flips z; R_flu_frd flips y and z.
R_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
R_FLU_FRD = np.diag([1.0, -1.0, -1.0])
# Camera (OpenCV) axes expressed in the FLU body: x_cam = -y_body, y_cam = -z_body, z_cam = x_body.
R_BODY_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"cannot normalise quaternion {q!r}")
    q = q / n
    return q if q[0] >= 0.0 else -q  # canonical hemisphere, w >= 0


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]], dtype=float)


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Shepperd's method: numerically stable for every rotation."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2.0
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2.0
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2.0
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    return quat_normalize(np.array(q))


def axis_angle_to_rotmat(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues' formula R = I + sinθ K + (1 − cosθ) K²."""
    axis = np.asarray(axis, dtype=float)
    n = np.linalg.norm(axis)
    if n < 1e-12:
        return np.eye(3)
    k = axis / n
    K = skew(k)
    return np.eye(3) + math.sin(angle_rad) * K + (1.0 - math.cos(angle_rad)) * (K @ K)


def rotmat_to_axis_angle(R: np.ndarray) -> tuple[np.ndarray, float]:
    """Inverse of Rodrigues, via the quaternion (stable near 0 and π)."""
    q = rotmat_to_quat(R)
    s = float(np.linalg.norm(q[1:]))
    angle = 2.0 * math.atan2(s, q[0])
    if s < 1e-12:
        return np.array([1.0, 0.0, 0.0]), 0.0
    return q[1:] / s, angle


def quat_from_axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    n = np.linalg.norm(axis)
    if n < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    h = 0.5 * angle_rad
    return np.concatenate([[math.cos(h)], math.sin(h) * axis / n])


def skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation R with R @ â = b̂ (Rodrigues alignment, thesis eqs. 13-16)."""
    a = np.asarray(a, dtype=float) / np.linalg.norm(a)
    b = np.asarray(b, dtype=float) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = float(np.linalg.norm(axis))
    c = float(np.clip(np.dot(a, b), -1.0, 1.0))
    if s < 1e-12:
        if c > 0.0:
            return np.eye(3)
        # Antiparallel: rotate π about any axis orthogonal to a.
        ortho = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(ortho) < 1e-6:
            ortho = np.cross(a, [0.0, 1.0, 0.0])
        return axis_angle_to_rotmat(ortho, math.pi)
    return axis_angle_to_rotmat(axis / s, math.atan2(s, c))


def euler_zyx_to_rotmat(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), angles in rad (thesis eqs. 17-20)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def rotmat_to_euler_zyx(R: np.ndarray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in rad; pitch in [−π/2, π/2] (thesis eqs. 17-20)."""
    R = np.asarray(R, dtype=float)
    pitch = math.asin(float(np.clip(-R[2, 0], -1.0, 1.0)))
    if abs(R[2, 0]) < 1.0 - 1e-9:
        yaw = math.atan2(R[1, 0], R[0, 0])
        roll = math.atan2(R[2, 1], R[2, 2])
    else:  # gimbal lock: put everything in yaw
        yaw = math.atan2(-R[0, 1], R[1, 1])
        roll = 0.0
    return yaw, pitch, roll


def euler_zyx_to_quat(yaw: float, pitch: float, roll: float) -> np.ndarray:
    return rotmat_to_quat(euler_zyx_to_rotmat(yaw, pitch, roll))


def quat_to_euler_zyx(q: np.ndarray) -> tuple[float, float, float]:
    """rotmat_to_euler_zyx(quat_to_rotmat(q)) in scalars, with only the five elements of
    R it reads: the IMU path calls it twice a sample."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    r20 = 2 * (x * z - w * y)
    pitch = math.asin(min(1.0, max(-1.0, -r20)))
    if abs(r20) < 1.0 - 1e-9:
        yaw = math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))
        roll = math.atan2(2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
    else:  # gimbal lock: put everything in yaw
        yaw = math.atan2(-2 * (x * y - w * z), 1 - 2 * (x * x + z * z))
        roll = 0.0
    return yaw, pitch, roll


def up_in_body(roll: float, pitch: float) -> np.ndarray:
    """World up (ENU +z) in body coordinates for a ZYX attitude (independent of yaw)."""
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    return np.array([-sp, cp * sr, cp * cr])


def up_in_base(joint_roll: float, joint_pitch: float, roll: float, pitch: float) -> np.ndarray:
    """World up in the gimbal base's coordinates, from the joint angles and the camera's
    (roll, pitch): u_base = Rx(joint_roll) Ry(joint_pitch) u_cam."""
    return rot_x(joint_roll) @ rot_y(joint_pitch) @ up_in_body(roll, pitch)


def roll_pitch_from_up(up_body: np.ndarray) -> tuple[float, float]:
    """Inverse of `up_in_body`: (roll, pitch) of a body whose up vector is `up_body`."""
    u = np.asarray(up_body, dtype=float)
    u = u / np.linalg.norm(u)
    pitch = math.asin(float(np.clip(-u[0], -1.0, 1.0)))
    roll = math.atan2(u[1], u[2])
    return roll, pitch


def gravity_angle(roll1: float, pitch1: float, roll2: float, pitch2: float) -> float:
    """Angle (rad) between the gravity directions two (roll, pitch) pairs imply."""
    c = float(np.dot(up_in_body(roll1, pitch1), up_in_body(roll2, pitch2)))
    return math.acos(max(-1.0, min(1.0, c)))


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    return R_NED_ENU @ np.asarray(v, dtype=float)


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    return R_NED_ENU.T @ np.asarray(v, dtype=float)


def enu_flu_to_ned_frd(q_enu_flu: np.ndarray) -> np.ndarray:
    """Attitude of an FLU body in ENU → attitude of the same body as FRD in NED."""
    R = R_NED_ENU @ quat_to_rotmat(q_enu_flu) @ R_FLU_FRD
    return rotmat_to_quat(R)


def ned_frd_to_enu_flu(q_ned_frd: np.ndarray) -> np.ndarray:
    R = R_NED_ENU.T @ quat_to_rotmat(q_ned_frd) @ R_FLU_FRD.T
    return rotmat_to_quat(R)


@dataclass(frozen=True, slots=True)
class PinholeCamera:
    """Pinhole model in OpenCV's camera frame; pixel centres at integer coordinates."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_fovy(cls, fovy_rad: float, width: int, height: int) -> PinholeCamera:
        """Square pixels, principal point at the image centre (MuJoCo's camera model)."""
        if not (0.0 < fovy_rad < math.pi) or width <= 0 or height <= 0:
            raise ValueError(f"bad camera: fovy={fovy_rad} rad, {width}x{height}")
        f = 0.5 * height / math.tan(0.5 * fovy_rad)
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """Points (N, 3) in the camera frame → pixels (N, 2). Points behind give NaN."""
        p = np.atleast_2d(np.asarray(p_cam, dtype=float))
        z = np.where(p[:, 2] > 1e-12, p[:, 2], np.nan)
        return np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) → unit rays (N, 3) in the camera frame."""
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        rays = np.stack(
            [(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy, np.ones(len(uv))],
            axis=1,
        )
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def scaled(self, width: int, height: int) -> PinholeCamera:
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(
            width,
            height,
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
        )
