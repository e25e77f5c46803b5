"""View cover (privileged): IK-checked greedy set-cover views, no motion limit — the ceiling row.

Not a method: the ceiling every policy is compared to, what the twin's arm could scan if it
could jump from view to view. From privileged ground truth (the jaw mesh, its reference surface
in world, the arm's start configuration):

1. **views**: the reachability check's views of every tooth region
   (:func:`oralscan.runtime.reach.sample_views` on the reference's tooth samples, the jaw mesh
   occluding, the wand capsule at least the clearance shield's ``clearance`` from the jaw mesh,
   so each view is a pose a shielded arm may hold) that DLS IK reaches from the start
   configuration inside the joint margins (:func:`oralscan.runtime.reach.reachable`) and whose
   TCP the session's workspace clamp leaves where it is;
2. **what each view sees**: the reference samples (teeth and tooth-adjacent gum) inside the
   scanner's frustum and depth range, within ``max_incidence_deg`` of the optical axis, with a
   free line of sight through the jaw mesh;
3. **set cover**: greedily the view that sees the most samples not seen yet, until the next one
   would add fewer than ``min_gain`` or ``max_views`` are chosen; the chosen views are visited in
   nearest-neighbour order of their IK solutions from the start joints, each checked with the
   rollout arm's own IK from the previous view's joints (a view it misses is dropped).

Each :meth:`ViewCoverPolicy.act` returns the unclipped action to the next view, then holds still
once every view was visited. The rollout it runs in lifts every motion limit
(:func:`unlimited_rollout_config`): the action clip, the gate's wait, the IK iterations and the
clearance shield. The action is exactly the session's inverse, so with the clip lifted the
target *is* the view. A jump is not a path: the arm's straight joint-space line from one view to
the next often passes through or beside the jaw, and the shield (which checks that line) would
hold it and leave the wand stuck next to the surface for the rest of the tour — only the views
are checked for clearance, not the way between them (with ``--mujoco`` a jump may therefore hit
the jaw and count contacts: the ceiling is the kinematic arm's). A view the arm does not reach in
the gate's wait is left as it got.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import open3d as o3d
import pinocchio as pin

from oralscan.drivers.config import param
from oralscan.runtime.observation import OBS_SPEC
from oralscan.runtime.policy import Policy
from oralscan.runtime.reach import ReachConfig, ReachSurface, reachable, sample_views
from oralscan.runtime.workspace import clamp_to_workspace

from oralscan.sim_twin.reach import REGION_OF_REFERENCE

from .view_filter import tcp_pose_from_proprio

__all__ = ["ViewCoverConfig", "ViewCoverPolicy", "unlimited_rollout_config"]


@dataclass(frozen=True)
class ViewCoverConfig:
    """View-cover planning settings."""

    views: ReachConfig = param(default_factory=lambda: ReachConfig(targets_per_region=3, directions_per_ring=6),
                               doc="candidate views: the reachability check's sampling, denser (its wand_clearance "
                                   "is raised to the rollout's shield clearance where smaller)")
    max_incidence_deg: float = param(65.0, lo=0.0, hi=90.0, unit="deg",
                                     doc="a sample counts as seen within this angle of the optical axis (dropout start)")
    min_gain: int = param(20, lo=1, hi=100_000, doc="stop choosing views adding fewer new samples than this")
    max_views: int = param(140, lo=1, hi=10_000, doc="most views chosen (keep below the horizon)")


def unlimited_rollout_config(cfg):
    """The lockstep settings of the ceiling: ``cfg`` (a RolloutConfig) with the action clip,
    the gate's wait and the IK iterations lifted (a view is one decision away) and the clearance
    shield off (a jump is not a path the shield could check; module docstring). Only the ceiling
    runs under them (``oralscan-eval`` gives every other policy, the planned teacher included,
    the plain settings)."""
    return replace(cfg, session=replace(cfg.session, action_clip=100.0),     # 1 m, 4 rad: any view
                   gate=replace(cfg.gate, max_wait=10.0), arm=replace(cfg.arm, ik_max_iters=1000),
                   shield=replace(cfg.shield, enabled=False))


def _seen(T_world_scanner: np.ndarray, pts: np.ndarray, nrm: np.ndarray, K: np.ndarray, size: tuple[int, int],
          depth_range: tuple[float, float], cos_max: float, scene) -> np.ndarray:
    """Indices of ``pts`` (S, 3) a scanner at ``T_world_scanner`` sees (module docstring, step 2)."""
    R, t = T_world_scanner[:3, :3], T_world_scanner[:3, 3]
    p = (pts - t) @ R
    z = p[:, 2]
    cand = np.flatnonzero((z > depth_range[0]) & (z < depth_range[1]))
    u = K[0, 0] * p[cand, 0] / z[cand] + K[0, 2]
    v = K[1, 1] * p[cand, 1] / z[cand] + K[1, 2]
    W, H = size
    cand = cand[(u >= -0.5) & (u <= W - 0.5) & (v >= -0.5) & (v <= H - 0.5)]
    ray = pts[cand] - t
    dist = np.linalg.norm(ray, axis=1)
    ray /= np.maximum(dist[:, None], 1e-12)
    cand_ok = -np.einsum("ij,ij->i", ray, nrm[cand]) >= cos_max
    cand, ray, dist = cand[cand_ok], ray[cand_ok], dist[cand_ok]
    if len(cand) == 0:
        return cand
    rays = np.concatenate([np.broadcast_to(t, ray.shape), ray], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return cand[hit >= dist - 3e-4]


class ViewCoverPolicy(Policy):
    """The ceiling (module docstring), planned at construction for one lockstep rollout.

    Args:
        rollout: the episode's :class:`~oralscan.sim_twin.rollout.LockstepRollout` (jaw, placement,
            reference in world, scanner, kinematics, start joints) — privileged.
        cfg: planning settings.
    """

    name = "view-cover"

    def __init__(self, rollout, cfg: ViewCoverConfig = ViewCoverConfig()) -> None:
        self.cfg = cfg
        self.workspace = ws = rollout.cfg.workspace
        kin = rollout.kinematics
        ref = rollout.reference
        jaw = rollout.jaw
        R, t = rollout.T_world_jaw[:3, :3], rollout.T_world_jaw[:3, 3]
        verts = jaw.vertices @ R.T + t
        teeth = ~ref.is_gum
        region5 = REGION_OF_REFERENCE[ref.region[teeth]]
        surface = ReachSurface(jaw.id, ref.points[teeth], ref.normals[teeth], ref.tooth[teeth], region5,
                               verts, jaw.faces)
        T_start = rollout.T_world_base @ kin.fk(rollout.q_start, "scanner")
        vcfg = replace(cfg.views, wand_clearance=max(cfg.views.wand_clearance, rollout.cfg.shield.clearance))
        views = sample_views(surface, kin, rollout.T_world_base, vcfg, T_start)
        res = reachable(views, kin, rollout.q_start, vcfg)
        T_sc_tcp = kin.T_scanner_tcp
        keep = [i for i in np.flatnonzero(res.reachable)
                if not any(clamp_to_workspace((res.T_world_scanner[i] @ T_sc_tcp)[:3, 3], ws)[1:])]
        poses, sols = res.T_world_scanner[keep], res.q[keep]
        self.candidates = len(keep)
        """IK-reachable, workspace-kept candidate views."""
        sc = rollout.scanner.config
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(jaw.faces.astype(np.uint32)))
        cos_max = math.cos(math.radians(cfg.max_incidence_deg))
        seen = [_seen(T, ref.points, ref.normals, rollout.scanner.K, (sc.width, sc.height),
                      (sc.depth_min, sc.depth_max), cos_max, scene) for T in poses]
        covered = np.zeros(ref.size, dtype=bool)
        chosen: list[int] = []
        while len(chosen) < cfg.max_views and seen:
            gains = np.array([np.count_nonzero(~covered[s]) for s in seen])
            best = int(np.argmax(gains))
            if gains[best] < cfg.min_gain:
                break
            chosen.append(best)
            covered[seen[best]] = True
        self.planned_coverage = float(covered.mean()) if ref.size else 0.0
        """Fraction of the reference samples the chosen views see (geometric, before the scan)."""
        self.views = self._tour(rollout, [poses[i] @ T_sc_tcp for i in chosen], sols[chosen])
        """(T_world_tcp (4, 4)) the views in visiting order."""
        self.reset()

    @staticmethod
    def _tour(rollout, views: list[np.ndarray], sols: np.ndarray) -> list[np.ndarray]:
        """Visiting order: nearest neighbour in joint space (the views' IK solutions from the
        start), from the start joints; a view the rollout's arm IK (from the previous view's
        joints, its tolerances and iterations) does not reach is dropped, so every kept view is
        one decision away from the last."""
        kin, arm = rollout.kinematics, rollout.cfg.arm
        T_base_world = np.linalg.inv(rollout.T_world_base)
        left = list(range(len(views)))
        q, order = np.asarray(rollout.q_start, dtype=np.float64), []
        while left:
            k = left.pop(int(np.argmin([np.abs(sols[i] - q).max() for i in left])))
            res = kin.solve_ik(q, T_base_world @ views[k], tol_pos=arm.ik_tol_pos, tol_rot=arm.ik_tol_rot,
                               max_iters=arm.ik_max_iters)
            if res.ok:
                q = np.asarray(res.q)
                order.append(views[k])
        return order

    def reset(self) -> None:
        """Start the tour again."""
        self.index = 0

    def act(self, memory: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        """(6,) the unclipped raw action to the next view; zeros once every view was visited."""
        if self.index >= len(self.views):
            return np.zeros(6)
        T_now = tcp_pose_from_proprio(proprio, self.workspace)
        D = np.linalg.inv(T_now) @ self.views[self.index]
        self.index += 1
        s = np.asarray(OBS_SPEC.action_scale, dtype=np.float64)
        return np.concatenate([D[:3, 3] / s[:3], pin.log3(D[:3, :3]) / s[3:]])

