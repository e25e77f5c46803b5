"""Rigid-transform helpers shared by every package: SO(3) exp/log, poses, quaternions.

Conventions: a transform ``T_a_b`` (4, 4) maps points in frame b into frame a; rotation vectors
are (3,) rad; quaternions carry their component order in their names: ``*_quat_wxyz`` (w first: MuJoCo and
the proprioception) and ``*_quat_xyzw`` (w last, the ROS message order);
both with ``w >= 0``. This module is the project's one home for them.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["skew", "so3_exp", "so3_log", "rotation_angle", "make_pose", "invert_pose", "pose_error",
           "quat_wxyz_from_matrix", "matrix_from_quat_wxyz", "quat_xyzw_from_matrix", "matrix_from_quat_xyzw"]



def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix of ``v: (3,)`` so that ``skew(v) @ u == cross(v, u)``; (3, 3)."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of the rotation vector ``w: (3,)`` rad (Rodrigues)."""
    w = np.asarray(w, dtype=float)
    theta = float(np.linalg.norm(w))
    K = skew(w)
    if theta < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + (math.sin(theta) / theta) * K + ((1.0 - math.cos(theta)) / theta**2) * K @ K


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) rad of the rotation matrix ``R: (3, 3)``; angle in [0, π]."""
    R = np.asarray(R, dtype=float)
    vee = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    theta = math.atan2(float(np.linalg.norm(vee)), 0.5 * (np.trace(R) - 1.0))
    if theta < 1e-6:
        return vee
    if theta < math.pi - 1e-4:
        return vee * (theta / math.sin(theta))
    # near π: axis from the symmetric part, sign from the (small) antisymmetric part
    B = 0.5 * (R + np.eye(3))
    k = int(np.argmax(np.diag(B)))
    axis = B[:, k] / math.sqrt(max(B[k, k], 1e-300))
    if axis @ vee < 0.0:
        axis = -axis
    return axis * theta


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad, in [0, π]) of the rotation matrix ``R: (3, 3)``."""
    sin_t = 0.5 * math.sqrt((R[2, 1] - R[1, 2]) ** 2 + (R[0, 2] - R[2, 0]) ** 2
                            + (R[1, 0] - R[0, 1]) ** 2)
    return math.atan2(sin_t, 0.5 * (float(np.trace(R)) - 1.0))


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous transform (4, 4) from rotation ``R: (3, 3)`` and translation ``t: (3,)`` m."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of the rigid transform ``T: (..., 4, 4)``."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def pose_error(T_est: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error rad) between two poses (4, 4)."""
    dt = float(np.linalg.norm(T_est[:3, 3] - T_ref[:3, 3]))
    dr = rotation_angle(T_est[:3, :3].T @ T_ref[:3, :3])
    return dt, dr


def quat_wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (4,) ``(w, x, y, z)`` with ``w >= 0`` of the rotation ``R: (3, 3)``."""
    R = np.asarray(R, dtype=float)
    tr = float(np.trace(R))
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s,
                      (R[1, 0] - R[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = np.empty(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q /= np.linalg.norm(q)
    return -q if q[0] < 0.0 else q


def matrix_from_quat_wxyz(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of the quaternion ``q: (4,)`` ``(w, x, y, z)`` (normalised here)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_xyzw_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (4,) ``(x, y, z, w)`` (ROS order) with ``w >= 0`` of the rotation ``R: (3, 3)``."""
    return np.roll(quat_wxyz_from_matrix(R), -1)


def matrix_from_quat_xyzw(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of the quaternion ``q: (4,)`` ``(x, y, z, w)`` (normalised here)."""
    return matrix_from_quat_wxyz(np.roll(np.asarray(q, dtype=float), 1))
