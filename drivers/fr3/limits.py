"""Franka Research 3 joint limits: hardware constants and the configurable scaled set.

Constants are FR3 facts (franka_description ``robots/fr3/joint_limits.yaml``, libfranka
``rate_limiting.h`` and Franka's "Limits for Franka Research 3" page); they are not tunable.
What *is* tunable — how much of them the software uses — is :class:`ScaledLimits` (config).

All arrays are ``(7,)`` float64, joint order ``fr3_joint1`` … ``fr3_joint7``, SI units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oralscan.drivers.config import param

__all__ = [
    "Q_MIN", "Q_MAX", "DQ_MAX", "DDQ_MAX", "DDDQ_MAX", "TAU_MAX",
    "PV_C", "PV_K", "PV_A_UPPER", "PV_A_LOWER",
    "velocity_limits", "ScaledLimits",
]

#: joint position limits (rad)
Q_MIN = np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159])
Q_MAX = np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159])
#: joint velocity limits (rad/s), the position-independent cap
DQ_MAX = np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
#: joint acceleration limit (rad/s^2), libfranka rate limiter
DDQ_MAX = np.full(7, 10.0)
#: joint jerk limit (rad/s^3), libfranka rate limiter
DDDQ_MAX = np.full(7, 5000.0)
#: joint torque limits (N m)
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])

# Position-dependent velocity limits (libfranka, FR3):
#   upper(q) = min(v_max, max(0, -c + sqrt(max(0, k (a  - q)))))
#   lower(q) = max(-v_max, min(0, c - sqrt(max(0, k (a' + q)))))
#: offset c (rad/s)
PV_C = np.array([0.30, 0.20, 0.20, 0.30, 0.35, 0.35, 0.35])
#: gain k (rad/s^2)
PV_K = np.array([12.0, 5.17, 7.00, 8.00, 34.0, 11.0, 34.0])
#: a of the upper curve (rad)
PV_A_UPPER = np.array([2.75010, 1.79180, 2.90650, -0.14580, 2.81010, 4.52050, 3.01960])
#: a' of the lower curve (rad); equal to ``PV_A_UPPER`` except joints 4 and 6
PV_A_LOWER = np.array([2.75010, 1.79180, 2.90650, 3.04810, 2.81010, -0.54092, 3.01960])


def velocity_limits(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """libfranka's position-dependent FR3 velocity limits.

    Args:
        q: (..., 7) rad joint positions (any leading batch shape).

    Returns:
        (lower, upper): (..., 7) rad/s each, ``lower <= 0 <= upper``.

    Raises:
        ValueError: ``q`` has the wrong last dimension or is not finite.
    """
    q = np.asarray(q, dtype=float)
    if q.ndim < 1 or q.shape[-1] != 7:
        raise ValueError(f"q must have shape (..., 7), got {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError(f"q must be finite, got {q}")
    upper = np.minimum(DQ_MAX, np.maximum(0.0, -PV_C + np.sqrt(np.maximum(0.0, PV_K * (PV_A_UPPER - q)))))
    lower = np.maximum(-DQ_MAX, np.minimum(0.0, PV_C - np.sqrt(np.maximum(0.0, PV_K * (PV_A_LOWER + q)))))
    return lower, upper


@dataclass(frozen=True)
class ScaledLimits:
    """How much of the FR3's limits the software may use (config section ``limits``).

    Velocity, acceleration and jerk caps are the hardware limits times ``dynamics_factor``;
    position targets are kept ``position_margin`` inside the hardware position limits. The
    follower (:mod:`oralscan.drivers.fr3.otg`) may lower the per-joint acceleration further so
    that braking from a target at the margin stays under the position-dependent velocity curve.
    """

    dynamics_factor: float = param(1.0, lo=0.0, lo_open=True, hi=1.0,
                                   doc="fraction of FR3 velocity, acceleration and jerk limits used")
    position_margin: float = param(0.05, lo=0.0, hi=0.5, unit="rad",
                                   doc="targets stay this far inside the joint position limits")

    @property
    def q_min(self) -> np.ndarray:
        """(7,) rad lowest allowed target position (hardware limit + margin)."""
        return Q_MIN + self.position_margin

    @property
    def q_max(self) -> np.ndarray:
        """(7,) rad highest allowed target position (hardware limit − margin)."""
        return Q_MAX - self.position_margin

    @property
    def dq_max(self) -> np.ndarray:
        """(7,) rad/s velocity cap."""
        return DQ_MAX * self.dynamics_factor

    @property
    def ddq_max(self) -> np.ndarray:
        """(7,) rad/s^2 acceleration cap (before the follower's braking-curve reduction)."""
        return DDQ_MAX * self.dynamics_factor

    @property
    def dddq_max(self) -> np.ndarray:
        """(7,) rad/s^3 jerk cap."""
        return DDDQ_MAX * self.dynamics_factor
