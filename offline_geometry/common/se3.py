"""Rigid transforms: 4×4 matrices with `p_tgt = T·p_src` (Open3D's convention), unit
quaternions (w, x, y, z unless the name says xyzw), and the registration error metrics."""

from __future__ import annotations

import math

import numpy as np


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_xyzw_to_rotmat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return quat_to_rotmat(np.array([w, x, y, z]))


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) with w ≥ 0 (Shepperd's method: stable for every rotation)."""
    R = np.asarray(R, np.float64)
    t = np.trace(R)
    if t > 0:
        s = 2.0 * math.sqrt(t + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.array(q)
    return q * (1 if q[0] >= 0 else -1) / np.linalg.norm(q)


def axis_angle_to_rotmat(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def so3_exp(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        return np.eye(3) + K
    return axis_angle_to_rotmat(w / th, th)


def random_rotation(rng: np.random.Generator, max_angle_rad: float = math.pi) -> np.ndarray:
    """A rotation about a uniformly random axis by an angle uniform in [0, max]."""
    axis = rng.normal(size=3)
    return axis_angle_to_rotmat(axis, float(rng.uniform(0.0, max_angle_rad)))


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def transform(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


def rotation_error_deg(R_gt: np.ndarray, R_est: np.ndarray) -> float:
    """RE = acos((tr(R_gtᵀ R_est) − 1) / 2), in degrees."""
    c = (np.trace(R_gt.T @ R_est) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def translation_error(t_gt: np.ndarray, t_est: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(t_gt) - np.asarray(t_est)))


def success_3dmatch_style(T_gt, T_est, re_deg: float = 15.0, te_m: float = 0.30) -> bool:
    """The RE < 15°, TE < 30 cm rule (units of the data: metres)."""
    return (
        rotation_error_deg(T_gt[:3, :3], T_est[:3, :3]) < re_deg
        and translation_error(T_gt[:3, 3], T_est[:3, 3]) < te_m
    )


def rmse_under_info(T_gt: np.ndarray, T_est: np.ndarray, info: np.ndarray) -> float:
    """3DMatch's official error: the RMSE of the ground-truth correspondences under the
    estimate, from the 6×6 information matrix of gt.info: sqrt(ξᵀ Σ ξ / Σ[0,0]), with
    ξ = (t, −q_xyz) of T_gt⁻¹·T_est (the 3DMatch toolkit's definition, after Choi et al.;
    success when the squared error is below 0.2² m²)."""
    d = np.linalg.inv(T_gt) @ T_est
    q = rotmat_to_quat(d[:3, :3])
    xi = np.concatenate([d[:3, 3], -q[1:]])
    return float(math.sqrt(max(xi @ info @ xi / info[0, 0], 0.0)))
