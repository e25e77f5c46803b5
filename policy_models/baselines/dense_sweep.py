"""Anatomy-Guided Dense Sweep: a scripted full-arch scan path from privileged jaw geometry.

As the paper's appendix describes it: the planner orders the teeth along the dental arch,
samples target points on each tooth's occlusal, buccal and lingual regions, places the scanner at
a valid working distance oriented toward the local tooth surface, and executes the resulting
sequence as a fixed trajectory, without reconstruction feedback.

Here (jaw frame and tooth frames of :class:`~oralscan.sim_twin.jaws.JawModel`; on hardware, a
registered phantom model):

- **tooth order**: teeth sorted by the arch angle ``atan2(x, y)`` of their tooth-frame origins
  about the dental centre (one distal end to the other);
- **targets**: per tooth, ``ceil(mesiodistal width / target_spacing)`` points spread along the
  tooth's mesiodistal axis (tooth x) in each region — occlusal at the crown top, buccal and
  lingual at ``side_height`` of the crown height on the outermost / innermost crown surface;
- **orientation**: the view looks against the region's surface direction in the tooth frame:
  occlusal −z; buccal −(cos t · y + sin t · z), lingual −(−cos t · y + sin t · z) with t =
  ``side_tilt_deg`` (looking partly down onto the side so the cusp ridge stays in view); the
  target sits at the mid working distance (the TCP is on the target); the roll about the optical
  axis follows the previous waypoint's (minimal roll change, starting from the current pose);
- **order of passes**: occlusal along the arch, buccal back, lingual forward again;
- **filtering**: every waypoint must pass the shared checks
  (:mod:`~oralscan.policy_models.baselines.view_filter`); IK is chained from the current joints
  through the kept waypoints, so the path is feasible as a sequence.

The plan needs the joints the episode starts from: given as ``q_plan`` it is made once at
construction and reused by every episode; otherwise it is made on the first
:meth:`DenseSweepPolicy.act` of each episode from the joints then (≈ 0.05–0.1 s once). Each act
moves toward the current waypoint (clamped to the action scale) and advances when it is reached
within (``reach_pos``, ``reach_rot``) or after ``max_steps_per_waypoint`` steps; after the last
waypoint the policy holds still.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oralscan.drivers.config import param
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.policy import Policy
from oralscan.runtime.session import pose_distance
from oralscan.runtime.workspace import WorkspaceConfig
from oralscan.sim_twin.jaws import JawModel

from .view_filter import ViewFilter, ViewFilterConfig, relative_action, tcp_pose_from_proprio, view_poses

__all__ = ["DenseSweepConfig", "DenseSweepPolicy"]


@dataclass(frozen=True)
class DenseSweepConfig:
    """Dense-sweep path settings."""

    target_spacing: float = param(0.006, lo=0.001, hi=0.03, unit="m",
                                  doc="spacing of target points along a tooth's mesiodistal axis")
    side_tilt_deg: float = param(35.0, lo=0.0, hi=80.0, unit="deg",
                                 doc="buccal/lingual views look this far down from horizontal (tooth frame)")
    side_height: float = param(0.5, lo=0.0, hi=1.0, doc="buccal/lingual target height as a fraction of the crown height")
    reach_pos: float = param(0.001, lo=1e-4, hi=0.01, unit="m", doc="a waypoint counts as reached within this distance")
    reach_rot: float = param(0.04, lo=1e-3, hi=0.5, unit="rad", doc="… and within this rotation")
    max_steps_per_waypoint: int = param(12, lo=1, hi=1000, doc="give up on a waypoint after this many steps")
    filter: ViewFilterConfig = param(default_factory=ViewFilterConfig, doc="shared candidate-view checks")


_REGIONS = ("occlusal", "buccal", "lingual")


class DenseSweepPolicy(Policy):
    """The scripted sweep (module docstring).

    Args:
        jaw: the jaw model in its own frame (privileged).
        T_world_jaw: (4, 4) the jaw's placement in world.
        workspace: the dental workspace (the proprioception's TCP is relative to its centre).
        kinematics: robot model for the IK checks (its own instance).
        cfg: path settings.
        T_world_base: (4, 4) robot base in world.
        q_plan: (7,) rad the joints every episode starts from (plan once, now), or None (plan
            on each episode's first act).
    """

    name = "dense-sweep"

    def __init__(self, jaw: JawModel, T_world_jaw: np.ndarray, workspace: WorkspaceConfig,
                 kinematics: Kinematics | None = None, cfg: DenseSweepConfig = DenseSweepConfig(),
                 T_world_base: np.ndarray = np.eye(4), q_plan: np.ndarray | None = None) -> None:
        self.cfg = cfg
        self.workspace = workspace
        self.filter = ViewFilter(workspace, kinematics or Kinematics(), cfg.filter, T_world_base=T_world_base)
        self.T_world_jaw = np.asarray(T_world_jaw, dtype=np.float64)
        self._targets = self._targets_world(jaw)
        self._fixed: tuple[list[np.ndarray], int] | None = None
        if q_plan is not None:
            q = np.asarray(q_plan, dtype=np.float64)
            T_now = self.filter.T_world_base @ self.filter.kinematics.fk(q, "tcp")
            self._fixed = self._plan(q, T_now)
        self.reset()

    # ------------------------------------------------------------------------- planning
    def _targets_world(self, jaw: JawModel) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per pass (occlusal, buccal, lingual): (points (n, 3), view dirs (n, 3)) in world, in
        execution order."""
        c = self.cfg
        ids = [t for t in jaw.tooth_ids if t in jaw.tooth_frames]
        if not ids:
            raise ValueError(f"jaw {jaw.id}: no tooth frames to plan a sweep from")
        origins = np.array([jaw.tooth_frames[t][:3, 3] for t in ids])
        order = np.argsort(np.arctan2(origins[:, 0], origins[:, 1]), kind="stable")
        tilt = math.radians(c.side_tilt_deg)
        per_region: dict[str, tuple[list, list]] = {r: ([], []) for r in _REGIONS}
        for k in order:
            T = jaw.tooth_frames[ids[k]]
            R, o = T[:3, :3], T[:3, 3]
            local = (jaw.tooth_vertices(ids[k]) - o) @ R
            x_lo, x_hi = local[:, 0].min(), local[:, 0].max()
            n = max(1, math.ceil((x_hi - x_lo) / c.target_spacing))
            xs = x_lo + (np.arange(n) + 0.5) * (x_hi - x_lo) / n
            top = local[:, 2].max()
            z_side = c.side_height * top
            y_b, y_l = local[:, 1].max(), local[:, 1].min()
            dirs = {"occlusal": np.array([0.0, 0.0, -1.0]),
                    "buccal": -np.array([0.0, math.cos(tilt), math.sin(tilt)]),
                    "lingual": -np.array([0.0, -math.cos(tilt), math.sin(tilt)])}
            pts = {"occlusal": [(x, 0.0, top) for x in xs],
                   "buccal": [(x, y_b, z_side) for x in xs],
                   "lingual": [(x, y_l, z_side) for x in xs]}
            for r in _REGIONS:
                p_jaw = o + np.asarray(pts[r]) @ R.T
                per_region[r][0].append(p_jaw)
                per_region[r][1].append(np.repeat((R @ dirs[r])[None], len(p_jaw), axis=0))
        Rw, tw = self.T_world_jaw[:3, :3], self.T_world_jaw[:3, 3]
        passes = []
        for r, reverse in zip(_REGIONS, (False, True, False)):
            p = np.concatenate(per_region[r][0]) @ Rw.T + tw
            d = np.concatenate(per_region[r][1]) @ Rw.T
            passes.append((p[::-1], d[::-1]) if reverse else (p, d))
        return passes

    def _plan(self, q: np.ndarray, T_now: np.ndarray) -> tuple[list[np.ndarray], int]:
        """(kept waypoints, each (4, 4) T_world_tcp; number of targets the checks dropped), IK
        chained from ``q`` (7,) rad, rolls starting from the current pose ``T_now`` (4, 4)."""
        vf = self.filter
        waypoints = []
        rejected = 0
        x_hint = T_now[:3, 0]
        q_prev = q
        for points, dirs in self._targets:
            for p, d in zip(points, dirs):
                T = view_poses(p[None], d[None], vf.tcp_offset, x_hint, vf.tcp_offset)
                if not vf.geometric_ok(T, p[None])[0]:
                    rejected += 1
                    continue
                ok, q_sol = vf.ik(q_prev, T[0])
                if not ok:
                    rejected += 1
                    continue
                waypoints.append(T[0])
                x_hint, q_prev = T[0, :3, 0], q_sol
        return waypoints, rejected

    # ------------------------------------------------------------------------- Policy
    def reset(self) -> None:
        """Start the path again (without ``q_plan`` the next act plans anew)."""
        self.waypoints: list[np.ndarray] | None = None if self._fixed is None else list(self._fixed[0])
        self.rejected = 0 if self._fixed is None else self._fixed[1]
        """Sampled targets dropped by the checks in this episode's plan."""
        self.index = 0
        self._steps_here = 0

    @property
    def finished(self) -> bool:
        """True once every waypoint was visited (or given up)."""
        return self.waypoints is not None and self.index >= len(self.waypoints)

    def act(self, memory: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        """Move toward the current waypoint (see the module docstring). ``memory`` is unused."""
        T_now = tcp_pose_from_proprio(proprio, self.workspace)
        if self.waypoints is None:
            self.waypoints, self.rejected = self._plan(np.asarray(proprio[:7], dtype=np.float64), T_now)
        c = self.cfg
        while self.index < len(self.waypoints):
            dp, dr = pose_distance(T_now, self.waypoints[self.index])
            if (dp <= c.reach_pos and dr <= c.reach_rot) or self._steps_here >= c.max_steps_per_waypoint:
                self.index += 1
                self._steps_here = 0
                continue
            break
        if self.index >= len(self.waypoints):
            return np.zeros(6)
        self._steps_here += 1
        return relative_action(T_now, self.waypoints[self.index])
