"""Planned teacher (privileged, simulation only): a rotation-aware sweep plus coverage-driven gap views.

The label source for training. It sees what no deployed policy sees — the jaw model and the
twin's *true* coverage state (:class:`~oralscan.sim_twin.coverage.CoverageTracker`) — but moves
exactly as every policy does: each :meth:`PlannedTeacherPolicy.act` returns one finite raw 6-D
action in [−1, 1], which the session clips to ±1, scales by (0.01 m ×3, 0.04 rad ×3) in the TCP
frame and clamps to the workspace.

Why this shape. The per-step rotation limit is the budget killer: a 90° tilt costs ~40 of 150
steps, so scattered views ordered greedily waste the horizon on orientation changes. The plan
therefore has two parts:

1. **Backbone** (planned once, before the episode): the dense sweep's structure with few
   orientation families, ordered along the arch — an occlusal run from the start (anterior
   teeth) to the first distal end (no rotation), a buccal pass along the whole arch at
   ``buccal_tilt_deg`` from the crown axis, a turn over the last tooth's crown, and a lingual pass
   back at ``lingual_tilt_deg``. Along a pass the view direction turns with the arch; with small
   tilts from the crown axis it turns by ≈ π·sin(tilt) rather than π, so a pass costs ~40 steps,
   not ~80. Keyframes whose IK (chained from the start joints) fails are retried at smaller
   tilts, then dropped; a keyframe whose wand would touch the jaw counts as infeasible.
2. **Gap views** (re-planned from the true coverage state): candidate views
   (:func:`candidate_views`: occlusal, buccal, lingual, mesial and distal views of every tooth
   region at the working distance; kept when they pass the shared workspace / field-of-view /
   depth checks and keep the scanner wand ``wand_margin`` clear of the jaw mesh; reachability is learnt in the episode: a view the arm stalls on is marked
   failed) each see
   a precomputed set of reference samples (ray-cast against the jaw mesh, front-facing within
   ``max_incidence_deg``). When the backbone is done, and again whenever a gap view is reached
   or fails, the next view is the one with the best gain / (steps to reach it + 1), gain =
   uncovered samples it sees weighted up on teeth below ``needy_coverage`` (the tooth-level
   success criterion q_T^0.1 ≥ 0.85 is decided by the worst teeth). The score is one sparse
   product over the candidates, so a re-plan costs ~1 ms.

Motion (both parts). A path is a list of poses whose consecutive steps each fit one action:
position and rotation are interpolated together (linear / geodesic, synced) and the segment is
cut into ``ceil(cost / step_fill)`` pieces, cost = max over the six TCP-frame components of
|Δ| / limit — the session's clip is per component, so a rotation about a diagonal of the TCP x–y
plane moves √2 faster; the roll of every keyframe is chosen so the view's turn lies on such a
diagonal. Each act takes the farthest path pose within one action of the *measured* pose
(closed loop: a lagging arm just gets the nearer pose). When the arm makes no progress for
``stall_steps`` decisions (IK failure, joint limit), the current keyframe / gap view is marked
failed and the rest is re-planned from the measured pose.

:func:`candidate_views` is the only view sampler; it is a plain function of the jaw so a shared
reachability sampler can replace it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import pinocchio as pin

from oralscan.drivers.config import param
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.observation import OBS_SPEC
from oralscan.runtime.policy import Policy
from oralscan.runtime.workspace import WorkspaceConfig
from oralscan.sim_twin.coverage import CoverageTracker
from oralscan.sim_twin.jaws import JawModel, ReferenceSurfaces
from oralscan.sim_twin.jaws.reference import REGIONS

from .view_filter import ViewFilter, ViewFilterConfig, tcp_pose_from_proprio

__all__ = ["PlannedTeacherConfig", "PlannedTeacherPolicy", "ViewCandidates", "candidate_views",
           "step_cost", "FAMILIES"]

FAMILIES = ("occlusal", "buccal", "lingual", "mesial", "distal")
"""View families of :func:`candidate_views` (index = ``ViewCandidates.family``)."""

_SCALE = np.asarray(OBS_SPEC.action_scale, dtype=np.float64)


@dataclass(frozen=True)
class PlannedTeacherConfig:
    """Planned-teacher settings."""

    working_distance: float = param(0.0115, lo=0.003, hi=0.02, unit="m",
                                    doc="z-depth of the aimed surface point in the scanner frame (scanner mid range)")
    buccal_tilt_deg: float = param(25.0, lo=0.0, hi=80.0, unit="deg",
                                   doc="backbone buccal pass: view tilt from the crown axis toward the buccal side")
    lingual_tilt_deg: float = param(25.0, lo=0.0, hi=80.0, unit="deg",
                                    doc="backbone lingual pass: view tilt from the crown axis toward the lingual side")
    tilt_retry_deg: float = param(15.0, lo=1.0, hi=45.0, unit="deg",
                                  doc="an IK-infeasible backbone keyframe is retried this much closer to the crown axis")
    keyframe_spacing: float = param(0.008, lo=0.001, hi=0.03, unit="m",
                                    doc="backbone keyframes along a tooth's mesiodistal axis, at most this far apart")
    axis_blends: tuple[float, ...] = param((0.0, 0.5), lo=0.0, hi=1.0,
                                           doc="candidate views look against a region's mean normal blended this much toward the crown axis")
    min_region_samples: int = param(8, lo=1, hi=1000, doc="tooth regions with fewer reference samples get no candidate views")
    occlusion_margin: float = param(5.0e-4, lo=0.0, hi=0.005, unit="m",
                                    doc="a sample counts as unoccluded when the ray hits the mesh at most this much before it")
    max_incidence_deg: float = param(80.0, lo=10.0, hi=89.0, unit="deg",
                                     doc="a candidate sees a sample only within this angle between ray and normal")
    needy_coverage: float = param(0.9, lo=0.0, hi=1.0,
                                  doc="teeth below this coverage have their uncovered samples weighted by needy_weight")
    needy_weight: float = param(4.0, lo=1.0, hi=100.0, doc="gain weight of uncovered samples on needy teeth")
    min_gain: float = param(20.0, lo=0.0, hi=1e6, doc="gap views gaining less (weighted samples) are not worth a trip")
    passes: tuple[str, ...] = param(("occlusal", "buccal", "lingual"), choices=("occlusal", "buccal", "lingual"),
                                    doc="backbone passes in order (occlusal: anterior teeth to the first distal end)")
    smooth_window: int = param(3, lo=0, hi=20, doc="backbone view directions are averaged over this many keyframes each side")
    step_fill: float = param(0.95, lo=0.3, hi=1.0,
                             doc="planned steps use at most this fraction of the per-component action limit")
    stall_steps: int = param(2, lo=1, hi=50, doc="stalled decisions in a row before a keyframe / view counts as failed")
    stall_cost: float = param(0.5, lo=0.01, hi=1.0,
                              doc="a commanded pose still more than this many actions away at the next decision is a stall")
    gap_shortlist: int = param(24, lo=1, hi=1000, doc="gap views with the highest gains whose motion cost is scored")
    lookahead: int = param(12, lo=1, hi=200, doc="path poses searched ahead for the farthest one within one action")
    sample_stride: int = param(2, lo=1, hi=64, doc="every n-th reference sample is used for the gap-view gains")
    wand_axis: tuple[float, float, float, float] = param(
        (0.005, -0.07, -0.01, 0.01), lo=-0.5, hi=0.5, unit="m",
        doc="scanner wand checked for jaw clearance: (y start, y end, z, radius) of its axis in the scanner "
            "frame (the shipped URDF's scanner_wand cylinder, the part near the mouth)")
    wand_margin: float = param(0.001, lo=0.0, hi=0.01, unit="m",
                               doc="views and keyframes keep the wand this far from the jaw mesh")
    filter: ViewFilterConfig = param(default_factory=ViewFilterConfig,
                                     doc="workspace, field-of-view, depth and IK checks of views and keyframes")


# ------------------------------------------------------------------------------------- geometry
def step_cost(T_from: np.ndarray, T_to: np.ndarray) -> float:
    """Actions needed for the motion ``T_from⁻¹ · T_to`` (4, 4): max over its six TCP-frame
    components (translation, rotation vector) of |component| / per-step limit (0.01 m, 0.04 rad)."""
    R = T_from[:3, :3]
    v = R.T @ (T_to[:3, 3] - T_from[:3, 3])
    w = pin.log3(R.T @ T_to[:3, :3])
    return float(max(np.max(np.abs(v)) / _SCALE[0], np.max(np.abs(w)) / _SCALE[3]))


def _action(T_from: np.ndarray, T_to: np.ndarray) -> np.ndarray:
    """(6,) raw action toward ``T_to``; position and rotation scaled down together (synced)."""
    R = T_from[:3, :3]
    a = np.concatenate([R.T @ (T_to[:3, 3] - T_from[:3, 3]), pin.log3(R.T @ T_to[:3, :3])]) / _SCALE
    m = float(np.max(np.abs(a)))
    return a / m if m > 1.0 else a


def _frame(d: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """(3, 3) rotation with z = d and x the hint made orthogonal to it."""
    z = d / np.linalg.norm(d)
    x = x_hint - (x_hint @ z) * z
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _pose(target: np.ndarray, R: np.ndarray, depth: float, tcp_offset: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = target + (tcp_offset - depth) * R[:, 2]
    return T


def _smooth_rolls(dirs: np.ndarray, x0: np.ndarray, window: int) -> np.ndarray:
    """(n, 3, 3) frames looking along ``dirs`` (n, 3), moving-averaged over ``window``
    neighbours each side, with the minimal roll change from the scanner x axis ``x0`` (3,)."""
    n = len(dirs)
    csum = np.concatenate([np.zeros((1, 3)), np.cumsum(dirs, axis=0)])
    lo, hi = np.maximum(np.arange(n) - window, 0), np.minimum(np.arange(n) + window + 1, n)
    sm = (csum[hi] - csum[lo]) / (hi - lo)[:, None]
    out = np.zeros((n, 3, 3))
    x_prev = np.asarray(x0, dtype=np.float64)
    for k in range(n):
        out[k] = _frame(sm[k], x_prev)
        x_prev = out[k][:, 0]
    return out


def _densify(T_start: np.ndarray, keyframes: list[np.ndarray], fill: float) -> tuple[np.ndarray, np.ndarray]:
    """Path through ``keyframes`` from ``T_start``: (poses (n, 4, 4), keyframe index of each pose
    (n,) int). Consecutive poses are at most ``fill`` actions apart (position and rotation
    interpolated together)."""
    poses, owner = [], []
    T_a = T_start
    for j, T_b in enumerate(keyframes):
        n = max(1, math.ceil(step_cost(T_a, T_b) / fill))
        w = pin.log3(T_a[:3, :3].T @ T_b[:3, :3])
        for i in range(1, n + 1):
            u = i / n
            T = np.eye(4)
            T[:3, :3] = T_a[:3, :3] @ pin.exp3(u * w)
            T[:3, 3] = (1 - u) * T_a[:3, 3] + u * T_b[:3, 3]
            poses.append(T)
            owner.append(j)
        T_a = T_b
    if not poses:
        return np.zeros((0, 4, 4)), np.zeros(0, dtype=np.int64)
    return np.asarray(poses), np.asarray(owner, dtype=np.int64)


def _arch_order(jaw: JawModel) -> list[int]:
    """FDI numbers with tooth frames, from one distal end to the other (arch angle about the
    dental centre)."""
    ids = [t for t in jaw.tooth_ids if t in jaw.tooth_frames]
    if not ids:
        raise ValueError(f"jaw {jaw.id}: no tooth frames to plan views from")
    o = np.array([jaw.tooth_frames[t][:3, 3] for t in ids])
    return [ids[k] for k in np.argsort(np.arctan2(o[:, 0], o[:, 1]), kind="stable")]


def _tooth_box(jaw: JawModel, tooth: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R (3, 3), origin (3,), local bounds (2, 3)) of a tooth in its tooth frame."""
    T = jaw.tooth_frames[tooth]
    local = (jaw.tooth_vertices(tooth) - T[:3, 3]) @ T[:3, :3]
    return T[:3, :3], T[:3, 3], np.stack([local.min(axis=0), local.max(axis=0)])


def _side_view(side: float, tilt: float) -> tuple[np.ndarray, np.ndarray]:
    """(view direction (3,), aim point factors (y, z) of the crown's side / top) in the tooth
    frame for a view tilted ``tilt`` rad from the crown axis toward ``side`` (+1 buccal, −1 lingual)."""
    d = -np.array([0.0, side * math.sin(tilt), math.cos(tilt)])
    return d, np.array([0.35 + 0.45 * math.sin(tilt), 1.0 - 0.45 * math.sin(tilt)])


@dataclass(frozen=True)
class ViewCandidates:
    """Candidate views in world.

    Attributes:
        T: (n, 4, 4) T_world_tcp (TCP at ``working_distance`` − TCP offset before the target).
        target: (n, 3) m the aimed surface point.
        tooth: (n,) int FDI of the tooth viewed; family: (n,) int index into ``FAMILIES``.
    """

    T: np.ndarray
    target: np.ndarray
    tooth: np.ndarray
    family: np.ndarray

    def subset(self, keep: np.ndarray) -> "ViewCandidates":
        """The candidates where ``keep`` (n,) bool holds."""
        return ViewCandidates(self.T[keep], self.target[keep], self.tooth[keep], self.family[keep])


def candidate_views(jaw: JawModel, T_world_jaw: np.ndarray, reference: ReferenceSurfaces, tcp_offset: float,
                    cfg: PlannedTeacherConfig = PlannedTeacherConfig()) -> ViewCandidates:
    """Views of every tooth region (no IK yet).

    Per tooth and local region of the reference (occlusal, buccal, lingual halves, mesial,
    distal; regions under ``min_region_samples`` samples are skipped) the region's samples are
    split in two along the tooth's mesiodistal axis; each half gives views aimed at its centroid
    from ``working_distance``, looking against its mean normal blended toward the crown axis by
    each of ``axis_blends`` (0: straight on; larger: from above, easier to reach, grazing).

    Args:
        jaw: the jaw in its own frame; T_world_jaw: (4, 4) its placement.
        reference: the jaw's reference surfaces in world (privileged).
        tcp_offset: m, the TCP along scanner +z (``Kinematics.T_scanner_tcp``).
        cfg: view settings.
    """
    Tw = np.asarray(T_world_jaw, dtype=np.float64)
    Ts, targets, teeth, fams = [], [], [], []
    family_of = {r: FAMILIES.index(r.split("_")[0]) for r in REGIONS}
    for t in _arch_order(jaw):
        R = Tw[:3, :3] @ jaw.tooth_frames[t][:3, :3]
        axis, mesiodistal = R[:, 2], R[:, 0]
        for j, region in enumerate(REGIONS):
            sel = np.flatnonzero((reference.tooth == t) & (reference.region == j) & ~reference.is_gum)
            if len(sel) < cfg.min_region_samples:
                continue
            x = reference.points[sel] @ mesiodistal
            for half in (x <= np.median(x), x > np.median(x)):
                if half.sum() < cfg.min_region_samples // 2:
                    continue
                p = reference.points[sel[half]].mean(axis=0)
                n = reference.normals[sel[half]].mean(axis=0)
                n /= max(np.linalg.norm(n), 1e-9)
                for beta in cfg.axis_blends:
                    d = -((1.0 - beta) * n + beta * axis)
                    Ts.append(_pose(p, _frame(d / np.linalg.norm(d), mesiodistal), cfg.working_distance, tcp_offset))
                    targets.append(p)
                    teeth.append(t)
                    fams.append(family_of[region])
    return ViewCandidates(np.asarray(Ts).reshape(-1, 4, 4), np.asarray(targets).reshape(-1, 3),
                          np.asarray(teeth, dtype=np.int64), np.asarray(fams, dtype=np.int64))


# ------------------------------------------------------------------------------------- policy
class PlannedTeacherPolicy(Policy):
    """The privileged planned teacher (module docstring).

    Args:
        jaw: the jaw model in its own frame (privileged).
        T_world_jaw: (4, 4) the jaw's placement in world.
        workspace: the dental workspace (the proprioception's TCP is relative to its centre).
        tracker: the twin's coverage tracker of this jaw (privileged: the true coverage state;
            the rollout resets and feeds it).
        q_start: (7,) rad the joints every episode starts from (the plan is made now, once).
        kinematics: robot model for the IK checks (its own instance).
        cfg: teacher settings.
        T_world_base: (4, 4) robot base in world.
    """

    name = "planned-teacher"

    def __init__(self, jaw: JawModel, T_world_jaw: np.ndarray, workspace: WorkspaceConfig,
                 tracker: CoverageTracker, q_start: np.ndarray, kinematics: Kinematics | None = None,
                 cfg: PlannedTeacherConfig = PlannedTeacherConfig(), T_world_base: np.ndarray = np.eye(4)) -> None:
        self.cfg = cfg
        self.workspace = workspace
        self.tracker = tracker
        self.filter = ViewFilter(workspace, kinematics or Kinematics(), cfg.filter, T_world_base=T_world_base)
        self.T_world_jaw = np.asarray(T_world_jaw, dtype=np.float64)
        Rw, tw = self.T_world_jaw[:3, :3], self.T_world_jaw[:3, 3]
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor((jaw.vertices @ Rw.T + tw).astype(np.float32)),
                                  o3d.core.Tensor(np.asarray(jaw.faces, dtype=np.uint32)))
        q0 = np.asarray(q_start, dtype=np.float64).reshape(7)
        T0 = self.filter.T_world_base @ self.filter.kinematics.fk(q0, "tcp")
        self.backbone = self._backbone(jaw, q0, T0)
        """list of (4, 4) T_world_tcp keyframes of the sweep, IK-feasible as a chain."""
        self._T0 = T0
        self._backbone_path = _densify(T0, self.backbone, cfg.step_fill)
        views = candidate_views(jaw, self.T_world_jaw, tracker.reference, self.filter.tcp_offset, cfg)
        self.views = views.subset(self.filter.geometric_ok(views.T, views.target) & self._clear(views.T))
        """The gap-view candidates passing the geometric and wand-clearance checks (unreachable
        ones fail by stalling)."""
        self._sample_idx, self._vis = self._visibility()
        self.reset()

    # ------------------------------------------------------------------------- planning
    def _backbone(self, jaw: JawModel, q0: np.ndarray, T0: np.ndarray) -> list[np.ndarray]:
        """Sweep keyframes (module docstring, 1), IK chained from ``q0``."""
        c, vf = self.cfg, self.filter
        Rw, tw = self.T_world_jaw[:3, :3], self.T_world_jaw[:3, 3]
        order = _arch_order(jaw)
        boxes = {t: _tooth_box(jaw, t) for t in order}

        def run(teeth: list[int], side: float, tilt: float) -> list[tuple[int, float, float, float]]:
            """(tooth, local x, side, tilt) keyframes along ``teeth`` in that order."""
            out = []
            for k, t in enumerate(teeth):
                R, _, (lo, hi) = boxes[t]
                along = boxes[teeth[min(k + 1, len(teeth) - 1)]][1] - boxes[teeth[max(k - 1, 0)]][1]
                n = max(1, math.ceil((hi[0] - lo[0]) / c.keyframe_spacing))
                xs = lo[0] + (np.arange(n) + 0.5) * (hi[0] - lo[0]) / n
                out += [(t, float(x), side, tilt) for x in (xs if R[:, 0] @ along >= 0 else xs[::-1])]
            return out

        def view(t: int, x: float, side: float, tilt: float) -> tuple[np.ndarray, np.ndarray]:
            """(aim point (3,), view direction (3,)) in world."""
            R, o, (lo, hi) = boxes[t]
            if side == 0.0:
                d, p = np.array([0.0, 0.0, -1.0]), np.array([x, 0.0, hi[2]])
            else:
                d, (fy, fz) = _side_view(side, tilt)
                p = np.array([x, fy * (hi[1] if side > 0 else lo[1]), fz * hi[2]])
            return Rw @ (o + R @ p) + tw, Rw @ (R @ d)

        anterior_half = order[: (len(order) + 1) // 2][::-1]        # anterior teeth → first distal end
        plan, forward = [], True
        for name in c.passes:
            if name == "occlusal":
                plan += run(anterior_half, 0.0, 0.0)
                continue
            teeth = order if forward else order[::-1]
            side, tilt = (1.0, c.buccal_tilt_deg) if name == "buccal" else (-1.0, c.lingual_tilt_deg)
            plan += run(teeth, side, math.radians(tilt))
            forward = not forward
        if not plan:
            return []
        rolls = _smooth_rolls(np.array([view(*k)[1] for k in plan]), T0[:3, 0], c.smooth_window)
        kept, q = [], q0
        for (t, x, side, tilt), R in zip(plan, rolls):
            tilts = [tilt] if side == 0.0 else sorted({max(0.0, tilt - k * math.radians(c.tilt_retry_deg))
                                                        for k in range(4)}, reverse=True)
            for tl in tilts:
                p, d = view(t, x, side, tl)
                T = _pose(p, R if tl == tilt else _frame(d, R[:, 0]), c.working_distance, vf.tcp_offset)
                if not (vf.geometric_ok(T[None], p[None])[0] and self._clear(T)[0]):
                    continue
                ok, q_sol = vf.ik(q, T)
                if ok:
                    kept.append(T)
                    q = q_sol
                    break
        return kept

    def _clear(self, T_world_tcp: np.ndarray) -> np.ndarray:
        """(n,) bool: the wand of each TCP pose (n, 4, 4) keeps ``wand_margin`` from the jaw mesh."""
        T = np.asarray(T_world_tcp, dtype=np.float64).reshape(-1, 4, 4)
        if not len(T):
            return np.zeros(0, dtype=bool)
        y0, y1, z, radius = self.cfg.wand_axis
        ys = np.linspace(y0, y1, max(2, math.ceil(abs(y1 - y0) / 0.005) + 1))
        R, o = self.filter.camera_frames(T)
        pts = o[:, None, :] + ys[None, :, None] * R[:, None, :, 1] + z * R[:, None, :, 2]
        d = self._scene.compute_distance(o3d.core.Tensor(pts.reshape(-1, 3).astype(np.float32))).numpy()
        return np.all(d.reshape(len(T), -1) >= radius + self.cfg.wand_margin, axis=1)

    def _visibility(self) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """(sample indices used (m,), (candidate (v,), position into the used samples (v,)) of
        every candidate–sample pair it sees): in the frustum, front-facing within
        ``max_incidence_deg`` and not occluded by the jaw mesh."""
        c = self.cfg
        ref = self.tracker.reference
        idx = np.arange(0, ref.size, c.sample_stride)
        pts, nrm = ref.points[idx], ref.normals[idx]
        scene = self._scene
        cos_max = math.cos(math.radians(c.max_incidence_deg))
        vis = []
        n = len(self.views.T)
        inside = self.filter.in_frustum(self.views.T, pts) if n else np.zeros((0, len(pts)), dtype=bool)
        _, origins = self.filter.camera_frames(self.views.T)
        for i in range(n):
            cand = np.flatnonzero(inside[i])
            ray = pts[cand] - origins[i]
            dist = np.linalg.norm(ray, axis=1)
            u = ray / dist[:, None]
            facing = -np.einsum("ij,ij->i", u, nrm[cand]) > cos_max
            cand, u, dist = cand[facing], u[facing], dist[facing]
            rays = np.concatenate([np.repeat(origins[i][None], len(cand), axis=0), u], axis=1).astype(np.float32)
            hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            vis.append(cand[hit >= dist - c.occlusion_margin])
        owner = np.repeat(np.arange(n), [len(v) for v in vis])
        return idx, (owner, np.concatenate(vis) if vis else np.zeros(0, dtype=np.int64))

    def _path_to(self, T_now: np.ndarray, keyframes: list[np.ndarray]) -> None:
        self._path, self._owner = _densify(T_now, keyframes, self.cfg.step_fill)
        self._keyframes = keyframes
        self._i = -1                       # index of the last path pose commanded

    def _next_gap_view(self, T_now: np.ndarray) -> str:
        """Choose the next gap view from the true coverage state: "chosen" or "none" (nothing
        worth a trip). No IK here (act() stays cheap): a view the arm cannot reach stalls and is
        marked failed by the stall check, which re-plans."""
        c, tr = self.cfg, self.tracker
        unc = ~tr.covered[self._sample_idx]
        needy = np.nan_to_num(tr.tooth_coverage, nan=1.0) < c.needy_coverage
        ti = tr.reference.tooth_index[self._sample_idx]
        w = unc * np.where(~tr.reference.is_gum[self._sample_idx] & needy[ti], c.needy_weight, 1.0)
        owner, seen = self._vis
        gains = np.bincount(owner, weights=w[seen], minlength=len(self.views.T))
        gains[self._spent] = 0.0
        order = np.argsort(-gains, kind="stable")[:c.gap_shortlist]
        order = order[gains[order] >= c.min_gain]
        if not len(order):
            return "none"
        scores = gains[order] / (np.array([step_cost(T_now, self.views.T[i]) for i in order]) + 1.0)
        best = int(order[int(np.argmax(scores))])
        self._view = best
        self._path_to(T_now, [self.views.T[best]])
        return "chosen"

    # ------------------------------------------------------------------------- Policy
    def reset(self) -> None:
        """Start a new episode: the backbone first, then gap views."""
        self._phase = "start"
        self._keyframes: list[np.ndarray] = []
        self._path = np.zeros((0, 4, 4))
        self._owner = np.zeros(0, dtype=np.int64)
        self._i = -1
        self._view: int | None = None
        self._spent = np.zeros(len(self.views.T), dtype=bool)     # gap views visited or failed
        self._stall = 0
        self.replans = 0
        """Re-plans after a failed keyframe or view in this episode."""

    @property
    def phase(self) -> str:
        """"start" (before the first act), "backbone", "gaps" or "done"."""
        return self._phase

    def act(self, memory: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        """(6,) raw action toward the farthest path pose within one action of the measured
        pose (module docstring); ``memory`` is unused (the teacher reads the true coverage)."""
        c = self.cfg
        T_now = tcp_pose_from_proprio(proprio, self.workspace)
        if self._phase == "start":
            self._phase = "backbone"
            if step_cost(T_now, self._T0) <= 1.0:      # at the planned start: the path made at construction
                self._path, self._owner = self._backbone_path
                self._keyframes, self._i = list(self.backbone), -1
            else:
                self._path_to(T_now, list(self.backbone))
        # did the arm get to the pose commanded last step? (no: IK failure, joint limit)
        if self._i >= 0:
            reached = step_cost(T_now, self._path[self._i]) <= c.stall_cost
            self._stall = 0 if reached else self._stall + 1
            if self._stall >= c.stall_steps:
                self._skip(T_now)
        while True:
            if self._i + 1 >= len(self._path):
                if not self._advance_phase(T_now):
                    return np.zeros(6)
                continue
            hi = min(len(self._path), self._i + 1 + c.lookahead)
            k = self._i + 1
            for j in range(self._i + 1, hi):
                if step_cost(T_now, self._path[j]) <= 1.0:
                    k = j
                elif j > k + 1:
                    break
            self._i = k
            return _action(T_now, self._path[k])

    def _advance_phase(self, T_now: np.ndarray) -> bool:
        """The path is done: plan the next gap view (False: hold still this decision)."""
        if self._phase in ("backbone", "gaps"):
            self._phase = "gaps"
            self._path, self._i = np.zeros((0, 4, 4)), -1
            if self._view is not None:            # a visited view is never chosen again
                self._spent[self._view] = True
            if self._next_gap_view(T_now) == "chosen":
                return True
        self._phase = "done"
        self._path, self._i = np.zeros((0, 4, 4)), -1
        return False

    def _skip(self, T_now: np.ndarray) -> None:
        """The arm stalls: mark the current keyframe / view failed and re-plan from ``T_now``."""
        self.replans += 1
        self._stall = 0
        if self._phase == "backbone":
            rest = self._keyframes[int(self._owner[self._i]) + 1:]
            self._path_to(T_now, rest)
        else:
            if self._view is not None:
                self._spent[self._view] = True
            self._path = np.zeros((0, 4, 4))
            self._i = -1
