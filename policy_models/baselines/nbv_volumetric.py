"""Volumetric Information-Gain NBV: the classical next-best-view planner on the voxel memory.

As the paper's appendix describes it, replanned at every step:

1. the unknown-volume query set V_unk = {v | σ_t(v) = unknown} is read from the memory tensor;
2. a **local target** is computed from the unknown-volume distribution: the centroid of the
   *observable* unknown voxels (unknown voxels 6-adjacent to free space, i.e. the boundary of
   the explored volume) within ``local_radius`` of the current TCP (all of them if none is that
   close), then **bounded** to the dental support box around the dental centre;
3. **192 candidate views** on a fixed grid around the target — ``n_azimuth`` azimuths ×
   ``elevations_deg`` × ``radii`` (12 × 4 × 4): the camera sits at ``target + r · d(az, el)``
   looking at the target (z-depth r), roll closest to the current one;
4. **score** G_vol(a) = Σ_{v ∈ V_unk} 1[v ∈ Frustum(a)] (no occlusion reasoning, as in the
   formula), counted on at most ``max_score_voxels`` unknown voxels near the target (a fixed
   stride subsample when there are more; the ranking of candidates is what matters);
5. the best candidate passing the shared checks (workspace, support region, field of view,
   working distance, IK) becomes the relative action. With no valid candidate the policy holds.

Known behaviour (it is the formula's): unknown voxels behind observed surfaces — inside the
teeth and the gum — never become known, yet they count toward G_vol, so the planner keeps
choosing views into the solid jaw near where it already is and coverage stalls after a few
dozen steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oralscan.drivers.config import ConfigError, param
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.memory import UNKNOWN, frontier_mask
from oralscan.runtime.policy import Policy
from oralscan.runtime.workspace import WorkspaceConfig

from .view_filter import (ViewFilter, ViewFilterConfig, relative_action, tcp_pose_from_proprio,
                          view_poses, voxel_centres)

__all__ = ["VolumetricNBVConfig", "VolumetricNBVPolicy"]


@dataclass(frozen=True)
class VolumetricNBVConfig:
    """Volumetric information-gain planner settings (defaults: 12 × 4 × 4 = 192 candidates)."""

    n_azimuth: int = param(12, lo=1, hi=72, doc="azimuths of the candidate grid, evenly spaced over 360°")
    elevations_deg: tuple[float, ...] = param(
        (25.0, 45.0, 65.0, 85.0), lo=0.0, hi=90.0, unit="deg",
        doc="elevations of the candidate grid (camera above the target's horizontal plane)")
    radii: tuple[float, ...] = param(
        (0.008, 0.0115, 0.015, 0.019), lo=0.001, hi=0.05, unit="m",
        doc="camera-to-target distances (z-depth of the target) of the candidate grid")
    local_radius: float = param(0.02, lo=0.001, hi=0.2, unit="m",
                                doc="observable unknown voxels this close to the TCP define the local target")
    score_radius: float = param(0.03, lo=0.005, hi=0.2, unit="m",
                                doc="unknown voxels farther than this from the target are not scored")
    max_score_voxels: int = param(1024, lo=64, hi=1_000_000, doc="unknown voxels scored per plan (stride subsample)")
    filter: ViewFilterConfig = param(default_factory=ViewFilterConfig, doc="shared candidate-view checks")

    def __post_init__(self) -> None:
        if self.n_azimuth * len(self.elevations_deg) * len(self.radii) < 1:
            raise ConfigError("the candidate grid is empty")


def _ball_voxels(ws: WorkspaceConfig, mask: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """(n, 3) m world centres of the voxels of ``mask`` (nx, ny, nz) bool whose centres lie
    within ``radius`` of ``centre`` (3,) m; only the enclosing sub-box is searched."""
    lo = np.floor((centre - radius - ws.grid_origin) / ws.voxel_size).astype(int)
    hi = np.floor((centre + radius - ws.grid_origin) / ws.voxel_size).astype(int) + 1
    lo, hi = np.maximum(lo, 0), np.minimum(hi, mask.shape)
    if np.any(hi <= lo):
        return np.zeros((0, 3))
    ijk = np.argwhere(mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]) + lo
    pts = voxel_centres(ws, ijk)
    d = pts - centre
    return pts[np.einsum("ij,ij->i", d, d) <= radius * radius]


class VolumetricNBVPolicy(Policy):
    """The volumetric information-gain NBV planner (module docstring).

    Args:
        workspace: the dental workspace (memory grid placement).
        kinematics: robot model for the IK checks (its own instance).
        cfg: planner settings.
        T_world_base: (4, 4) robot base in world.
    """

    name = "nbv-volumetric"

    def __init__(self, workspace: WorkspaceConfig, kinematics: Kinematics | None = None,
                 cfg: VolumetricNBVConfig = VolumetricNBVConfig(), T_world_base: np.ndarray = np.eye(4)) -> None:
        self.cfg = cfg
        self.workspace = workspace
        self.filter = ViewFilter(workspace, kinematics or Kinematics(), cfg.filter, T_world_base=T_world_base)
        az = np.arange(cfg.n_azimuth) * (2.0 * math.pi / cfg.n_azimuth)
        el = np.radians(np.asarray(cfg.elevations_deg))
        A, E, Rr = np.meshgrid(az, el, np.asarray(cfg.radii), indexing="ij")
        self._dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)
        self._radii = Rr.reshape(-1)
        self.reset()

    @property
    def n_candidates(self) -> int:
        """Candidate views per plan (192 with the defaults)."""
        return len(self._radii)

    def reset(self) -> None:
        """Clear the per-episode counters."""
        self.no_candidate_steps = 0
        """Steps on which no candidate passed the checks (the policy held still)."""
        self.last_target: np.ndarray | None = None
        self.last_view: np.ndarray | None = None

    def local_target(self, states: np.ndarray, p_tcp: np.ndarray) -> np.ndarray | None:
        """(3,) m world local target (module docstring, step 2), None when nothing is unknown."""
        ws = self.workspace
        obs = frontier_mask(states)
        pts = _ball_voxels(ws, obs, p_tcp, self.cfg.local_radius)
        if len(pts) == 0:
            everywhere = np.argwhere(obs) if obs.any() else np.argwhere(states == UNKNOWN)
            if len(everywhere) == 0:
                return None
            pts = voxel_centres(ws, everywhere)
        fc = self.cfg.filter
        return ws.centre_array + np.clip(pts.mean(axis=0) - ws.centre_array, fc.support_lo, fc.support_hi)

    def candidates(self, target: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
        """(n_candidates, 4, 4) T_world_tcp views of ``target`` (3,) m on the fixed grid."""
        return view_poses(np.broadcast_to(target, self._dirs.shape), -self._dirs, self._radii, x_hint,
                          self.filter.tcp_offset)

    def act(self, memory: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        """Plan the next best view and move toward it (module docstring)."""
        T_now = tcp_pose_from_proprio(proprio, self.workspace)
        states = np.argmax(np.asarray(memory), axis=0).astype(np.uint8)
        target = self.local_target(states, T_now[:3, 3])
        if target is None:
            self.no_candidate_steps += 1
            return np.zeros(6)
        views = self.candidates(target, T_now[:3, 0])
        pts = _ball_voxels(self.workspace, states == UNKNOWN, target, self.cfg.score_radius)
        if len(pts) > self.cfg.max_score_voxels:
            pts = pts[::int(math.ceil(len(pts) / self.cfg.max_score_voxels))]
        scores = self.filter.in_frustum(views, pts).sum(axis=1).astype(np.float64)
        valid = self.filter.geometric_ok(views, np.broadcast_to(target, (len(views), 3)))
        best = self.filter.select(np.asarray(proprio[:7], dtype=np.float64), views, scores, valid)
        self.last_target = target
        if best is None:
            self.no_candidate_steps += 1
            self.last_view = None
            return np.zeros(6)
        self.last_view = views[best]
        return relative_action(T_now, views[best])
