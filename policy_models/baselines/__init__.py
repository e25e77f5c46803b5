"""oralscan.policy_models.baselines — the paper's scripted planners behind the Policy interface.

- :class:`DenseSweepPolicy` (``dense-sweep``): Anatomy-Guided Dense Sweep, privileged jaw model;
- :class:`VolumetricNBVPolicy` (``nbv-volumetric``): Volumetric Information-Gain NBV;
- :class:`FrontierNBVPolicy` (``nbv-frontier``): Surface-Frontier NBV;
- :class:`PlannedTeacherPolicy` (``planned-teacher``): privileged planned teacher (jaw model and
  the twin's true coverage state; simulation only, the label source for training);
- :class:`HoldPolicy` (``hold``): the do-nothing reference (zero action every step);
- :class:`ViewCoverPolicy` (``view-cover``, privileged): IK-checked greedy set-cover views with
  the motion limits lifted — the ceiling row, not a method.

All filter their candidate views with :mod:`.view_filter`.
"""

import numpy as np

from oralscan.runtime.policy import Policy

from .dense_sweep import DenseSweepConfig, DenseSweepPolicy
from .nbv_frontier import FrontierNBVConfig, FrontierNBVPolicy
from .nbv_volumetric import VolumetricNBVConfig, VolumetricNBVPolicy
from .planned_teacher import PlannedTeacherConfig, PlannedTeacherPolicy
from .view_cover import ViewCoverConfig, ViewCoverPolicy, unlimited_rollout_config
from .view_filter import ViewFilter, ViewFilterConfig, relative_action


class HoldPolicy(Policy):
    """Never moves: the zero action every step (the floor every planner must beat)."""

    name = "hold"

    def reset(self) -> None:
        """Nothing to forget."""

    def act(self, memory: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        """(6,) zeros."""
        return np.zeros(6)


__all__ = ["DenseSweepConfig", "DenseSweepPolicy", "FrontierNBVConfig", "FrontierNBVPolicy",
           "VolumetricNBVConfig", "VolumetricNBVPolicy", "PlannedTeacherConfig", "PlannedTeacherPolicy", "ViewFilter",
           "ViewFilterConfig", "relative_action", "HoldPolicy", "ViewCoverConfig", "ViewCoverPolicy",
           "unlimited_rollout_config"]
