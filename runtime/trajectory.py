"""The runtime's per-cycle joint trajectory generation (100 Hz), built from config.

A thin, configured layer over :class:`oralscan.drivers.fr3.otg.JointFollower` (the same ruckig
follower the driver's 1 kHz streamer runs), so the setpoints the runtime sends are ones the
streamer can follow exactly: same limits, same braking-curve scheme. See that module for why
every output respects the FR3 position, position-dependent velocity, acceleration and jerk
limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oralscan.drivers.config import param
from oralscan.drivers.fr3.limits import ScaledLimits
from oralscan.drivers.fr3.otg import FollowerSample, JointFollower

__all__ = ["TrajectoryConfig", "TrajectoryGenerator", "FollowerSample"]


@dataclass(frozen=True)
class TrajectoryConfig:
    """Config section ``trajectory``: how the runtime shapes joint setpoints."""

    dynamics_factor: float = param(0.5, lo=0.0, lo_open=True, hi=1.0,
                                   doc="fraction of FR3 velocity/acceleration/jerk limits the runtime "
                                       "commands (the streamer runs at up to 1.0, so it can follow)")
    position_margin: float = param(0.06, lo=0.0, hi=0.5, unit="rad",
                                   doc="joint targets stay this far inside the FR3 position limits "
                                       "(>= the supervisor's margin + 5 mrad)")
    dt: float = param(0.01, lo=0.0001, hi=0.1, unit="s", doc="control cycle (100 Hz)")

    @property
    def limits(self) -> ScaledLimits:
        """The :class:`ScaledLimits` this config selects."""
        return ScaledLimits(dynamics_factor=self.dynamics_factor, position_margin=self.position_margin)


class TrajectoryGenerator:
    """Per-cycle joint setpoints toward the IK's joint targets (one arm).

    Args:
        config: the trajectory config (default: :class:`TrajectoryConfig` defaults).
    """

    def __init__(self, config: TrajectoryConfig | None = None) -> None:
        self.config = config or TrajectoryConfig()
        self._follower = JointFollower(self.config.dt, self.config.limits)

    @property
    def follower(self) -> JointFollower:
        """The underlying follower (limits in use: ``q_lo``, ``q_hi``, ``dq_max``, ``ddq_max``…)."""
        return self._follower

    def reset(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        """Start from the measured joint state: ``q`` (7,) rad, ``dq`` (7,) rad/s (default 0)."""
        self._follower.reset(q, dq)

    def step(self, q_target: np.ndarray, dq_target: np.ndarray | None = None) -> FollowerSample:
        """One cycle toward ``q_target`` (7,) rad [with ``dq_target`` (7,) rad/s]: the setpoint
        (q, dq, ddq) one ``dt`` ahead. Non-finite targets raise ValueError (state unchanged)."""
        return self._follower.step(q_target, dq_target)

    def brake(self) -> FollowerSample:
        """One cycle of a jerk-limited stop (hold reaction)."""
        return self._follower.brake()

    @property
    def state(self) -> FollowerSample:
        """The last setpoint."""
        return self._follower.state
