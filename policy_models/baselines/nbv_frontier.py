"""Surface-Frontier NBV: views of the observed surface's boundary, replanned every step.

As the paper's appendix describes it: the planner works on the reconstructed surface cache (here
the occupied voxels of the memory, the only reconstruction a policy sees), extracts **frontier
seeds** — observed surface points whose neighbourhood borders unknown or low-density regions —
generates **standoff views along the estimated surface normal**, and picks the valid candidate
maximising

    G_frontier(a) = Σ_{b ∈ B_front} w(b) · 1[b ∈ Frustum(a)] · 1[normal(b) faces the scanner].

Per occupied voxel b, from its 26 neighbours (offsets o, unit ô):

- **normal** n(b) ∝ Σ ô · 1[neighbour free]: it points into the space the scanner has seen
  through, i.e. outward; voxels without a free neighbour have no normal and are not seeds;
- **unknown fraction** u(b): of the neighbours not behind the surface (cos(ô, n) >
  −``behind_cos``), the fraction that is *observable* unknown (unknown with a free 6-neighbour,
  :func:`~oralscan.runtime.memory.frontier_mask`): space next to
  the seen surface that no line of sight has reached yet. (Unknown voxels behind the surface,
  inside the tooth, border every surface voxel and never become known, so they are not counted;
  counting them makes every surface voxel a frontier and the planner parks.)
- **low density** l(b) = max(0, 1 − occupied neighbours / ``dense_neighbours``);
- weight w(b) = u(b) + l(b); b is a frontier seed when w(b) > 0.

Candidates: the ``n_seeds`` heaviest seeds (ties: nearer the TCP first) × ``standoffs`` views
looking along −n(b) with b at z-depth ``standoff`` (3 × 64 = 192 by default). "Faces the
scanner": n(b) · (c − b) > ``facing_cos`` · ‖c − b‖ for the camera centre c. The shared checks
(workspace, support region, field of view, working distance, IK) filter the candidates; with no
valid candidate the policy holds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oralscan.drivers.config import param
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.memory import FREE, OCCUPIED, UNKNOWN, frontier_mask
from oralscan.runtime.policy import Policy
from oralscan.runtime.workspace import WorkspaceConfig

from .view_filter import (ViewFilter, ViewFilterConfig, relative_action, tcp_pose_from_proprio,
                          view_poses, voxel_centres)

__all__ = ["FrontierNBVConfig", "FrontierNBVPolicy", "FrontierSeeds", "frontier_seeds"]

_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                     if (i, j, k) != (0, 0, 0)], dtype=np.int64)
_UNIT = _OFFSETS / np.linalg.norm(_OFFSETS, axis=1, keepdims=True)


@dataclass(frozen=True)
class FrontierNBVConfig:
    """Surface-frontier planner settings."""

    behind_cos: float = param(0.5, lo=-1.0, hi=1.0,
                              doc="neighbours with cos(offset, normal) <= -this lie behind the surface and are not counted")
    dense_neighbours: int = param(6, lo=1, hi=26, doc="occupied neighbours at which a surface voxel counts as fully dense")
    n_seeds: int = param(64, lo=1, hi=4096, doc="heaviest frontier seeds that get candidate views")
    standoffs: tuple[float, ...] = param(
        (0.0085, 0.0115, 0.0145), lo=0.001, hi=0.05, unit="m", doc="z-depths of a seed in its candidate views")
    facing_cos: float = param(0.2, lo=-1.0, hi=1.0, doc="a seed faces the scanner when cos(normal, seed→camera) exceeds this")
    max_score_seeds: int = param(1024, lo=16, hi=1_000_000, doc="heaviest seeds counted in the score")
    filter: ViewFilterConfig = param(default_factory=ViewFilterConfig, doc="shared candidate-view checks")


@dataclass(frozen=True)
class FrontierSeeds:
    """Frontier seeds of one memory: ``points`` (n, 3) m world, ``normals`` (n, 3) unit,
    ``weights`` (n,) > 0."""

    points: np.ndarray
    normals: np.ndarray
    weights: np.ndarray


def frontier_seeds(states: np.ndarray, workspace: WorkspaceConfig, cfg: FrontierNBVConfig = FrontierNBVConfig()) -> FrontierSeeds:
    """The frontier set B_front of a voxel-state grid (nx, ny, nz) uint8 (module docstring)."""
    shape = np.asarray(states.shape)
    pad = np.full(tuple(shape + 2), UNKNOWN, dtype=np.uint8)
    pad[1:-1, 1:-1, 1:-1] = states
    occ = np.argwhere(states == OCCUPIED)
    if len(occ) == 0:
        empty = np.zeros((0, 3))
        return FrontierSeeds(empty, empty, np.zeros(0))
    strides = np.array([(shape[1] + 2) * (shape[2] + 2), shape[2] + 2, 1], dtype=np.int64)
    flat = (occ + 1) @ strides
    nb = pad.reshape(-1)[flat[:, None] + _OFFSETS @ strides]          # (M, 26) neighbour states
    n = (nb == FREE).astype(np.float64) @ _UNIT
    norm = np.linalg.norm(n, axis=1)
    has = norm > 1e-9
    n = n[has] / norm[has, None]
    nb, occ, flat = nb[has], occ[has], flat[has]
    obs = np.zeros(pad.shape, dtype=bool)
    obs[1:-1, 1:-1, 1:-1] = frontier_mask(states)
    front_side = n @ _UNIT.T > -cfg.behind_cos          # not behind the surface
    u = np.count_nonzero(front_side & obs.reshape(-1)[flat[:, None] + _OFFSETS @ strides], axis=1) \
        / np.maximum(np.count_nonzero(front_side, axis=1), 1)
    dens = np.maximum(0.0, 1.0 - np.count_nonzero(nb == OCCUPIED, axis=1) / cfg.dense_neighbours)
    w = u + dens
    keep = w > 0
    return FrontierSeeds(voxel_centres(workspace, occ[keep]), n[keep], w[keep])


def _facing(cam: np.ndarray, P: np.ndarray, N: np.ndarray, min_cos: float) -> np.ndarray:
    """(n, m) bool: N_m · (c_n − P_m) > min_cos · ‖c_n − P_m‖ for cameras (n, 3), points and
    unit normals (m, 3); expanded into (n, m) sums so no (n, m, 3) array is built (coordinates
    are taken relative to the points' centroid to keep float32 cancellation small)."""
    centre = P.mean(axis=0)
    cam, P = cam - centre, P - centre
    dot = sum(cam[:, k:k + 1] * N[:, k] for k in range(3)) - np.einsum("ij,ij->i", N, P)
    d2 = (np.einsum("ij,ij->i", cam, cam)[:, None] + np.einsum("ij,ij->i", P, P)
          - 2.0 * sum(cam[:, k:k + 1] * P[:, k] for k in range(3)))
    return dot > min_cos * np.sqrt(np.maximum(d2, 0.0))


class FrontierNBVPolicy(Policy):
    """The surface-frontier NBV planner (module docstring).

    Args:
        workspace: the dental workspace (memory grid placement).
        kinematics: robot model for the IK checks (its own instance).
        cfg: planner settings.
        T_world_base: (4, 4) robot base in world.
    """

    name = "nbv-frontier"

    def __init__(self, workspace: WorkspaceConfig, kinematics: Kinematics | None = None,
                 cfg: FrontierNBVConfig = FrontierNBVConfig(), T_world_base: np.ndarray = np.eye(4)) -> None:
        self.cfg = cfg
        self.workspace = workspace
        self.filter = ViewFilter(workspace, kinematics or Kinematics(), cfg.filter, T_world_base=T_world_base)
        self.reset()

    def reset(self) -> None:
        """Clear the per-episode counters."""
        self.no_candidate_steps = 0
        """Steps on which no candidate passed the checks (the policy held still)."""
        self.last_view: np.ndarray | None = None

    def act(self, memory: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        """Plan the next frontier view and move toward it (module docstring)."""
        c = self.cfg
        T_now = tcp_pose_from_proprio(proprio, self.workspace)
        states = np.argmax(np.asarray(memory), axis=0).astype(np.uint8)
        seeds = frontier_seeds(states, self.workspace, c)
        if len(seeds.weights) == 0:
            self.no_candidate_steps += 1
            return np.zeros(6)
        d2 = np.einsum("ij,ij->i", seeds.points - T_now[:3, 3], seeds.points - T_now[:3, 3])
        rank = np.lexsort((d2, -seeds.weights))          # heaviest first, then nearest
        chosen = rank[:c.n_seeds]
        scored = rank[:c.max_score_seeds]
        P, N = seeds.points[chosen], seeds.normals[chosen]
        standoff = np.asarray(c.standoffs)
        targets = np.repeat(P, len(standoff), axis=0)
        dirs = -np.repeat(N, len(standoff), axis=0)
        depth = np.tile(standoff, len(P))
        views = view_poses(targets, dirs, depth, T_now[:3, 0], self.filter.tcp_offset)
        Sp, Sn, Sw = seeds.points[scored], seeds.normals[scored], seeds.weights[scored]
        inside = self.filter.in_frustum(views, Sp)
        _, cam = self.filter.camera_frames(views)
        facing = _facing(cam.astype(np.float32), Sp.astype(np.float32), Sn.astype(np.float32), c.facing_cos)
        scores = (inside & facing).astype(np.float64) @ Sw
        valid = self.filter.geometric_ok(views, targets)
        best = self.filter.select(np.asarray(proprio[:7], dtype=np.float64), views, scores, valid)
        if best is None:
            self.no_candidate_steps += 1
            self.last_view = None
            return np.zeros(6)
        self.last_view = views[best]
        return relative_action(T_now, views[best])
