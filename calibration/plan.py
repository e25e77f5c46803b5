"""The calibration pose plan: varied scanner views of the phantom that the safe motion path can reach.

Every planned view aims the scanner's optical axis at a point on the phantom's top surface (the
crowns, where the surface is curved enough to fix a registration), with the TCP (scanpoint)
``standoff`` in front of that point. Orientations start from the runtime's scan-start
orientation (scanner looking down world −z, scanner x = world x), are rolled about the view axis
by up to ``max_roll`` and tilted about a horizontal axis by ``min_tilt`` … ``max_tilt``, so that
the flange motions between views rotate about many different axes (what AX = XB needs).

A candidate view is kept only if, with the *nominal* hand-eye transform (the truth is what the
calibration is for), all of these hold:

1. its TCP target passes the safety supervisor's target check (workspace box and ``d_out``);
2. DLS IK reaches it from the IK seed, inside the joint limits less the trajectory's margin;
3. a ray cast of the scanner's pixel grid at that pose returns at least ``min_view_points``
   valid depths on the phantom (so the view can be registered);
4. the scanner wand (the mount's collision capsule) keeps ``clearance`` from the phantom surface.

From the feasible candidates ``n_poses`` are chosen greedily for the largest spread of
orientations, then ordered as a nearest-neighbour tour. Between two consecutive views the TCP
moves on a straight line with the orientation interpolated on SO(3) (what the control loop's
Cartesian setpoint does); where that path would bring the wand within ``clearance`` of the
phantom, the move goes over the top instead (up to ``lift_height`` above the workspace centre,
across, down). Every waypoint lies in the workspace box and ball, which are convex, so the whole
path does. Finally the chosen views' flange motions must pass the hand-eye degenerate-motion
check (:func:`oralscan.calibration.handeye.check_motions`).

Frames: every pose here is in ``base`` (``T_base_tcp`` (4, 4), m); the phantom is placed at
``T_base_phantom``; "up" is world +z expressed in base.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oralscan.drivers.config import param
from oralscan.drivers.fr3 import limits as fr3
from oralscan.drivers.fr3.description import ScannerMountConfig
from oralscan.drivers.transforms import invert_pose, make_pose, rotation_angle, so3_exp, so3_log
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.safety import SafetyConfig, Supervisor, WorkspaceFrame

from .handeye import HandEyeConfig, HandEyeDegenerateError, check_motions, relative_motions
from .views import Phantom

__all__ = ["PlanConfig", "PlanError", "PlannedPose", "CalibrationPlan", "plan_poses",
           "wand_points", "path_samples", "predicted_view_points"]

#: the runtime's scan-start orientation in world: scanner x = world x, z (view) = world −z
R_WORLD_LOOK_DOWN = np.diag([1.0, -1.0, -1.0])


class PlanError(RuntimeError):
    """No usable calibration plan: too few feasible views, or their motions are degenerate."""


@dataclass(frozen=True)
class PlanConfig:
    """How the calibration views are chosen (config section ``plan``)."""

    n_poses: int = param(14, lo=3, hi=200, doc="views in the plan")
    n_candidates: int = param(400, lo=10, hi=100_000,
                              doc="random candidate views examined before choosing")
    min_tilt: float = param(math.radians(8.0), lo=0.0, hi=math.pi / 3, unit="rad",
                            doc="smallest tilt of the view axis away from straight down")
    max_tilt: float = param(math.radians(30.0), lo=0.0, hi=math.pi / 3, unit="rad",
                            doc="largest tilt of the view axis away from straight down")
    max_roll: float = param(math.radians(70.0), lo=0.0, hi=math.pi, unit="rad",
                            doc="largest roll about the view axis away from the scan-start roll")
    standoff: float = param(0.001, lo=-0.008, hi=0.008, unit="m",
                            doc="TCP (scanpoint) this far in front of the aimed surface point, "
                                "along the view axis (the scanner sees it at tcp_offset + standoff)")
    top_band: float = param(0.006, lo=0.0005, hi=0.05, unit="m",
                            doc="aim points are phantom surface points within this height of its "
                                "top (phantom +z), facing up")
    max_aim_normal_angle: float = param(math.radians(50.0), lo=0.0, hi=math.pi / 2, unit="rad",
                                        doc="aim points' surface normals are within this angle "
                                            "of phantom +z")
    min_view_points: int = param(3000, lo=10, hi=10_000_000,
                                 doc="a view must be predicted to return at least this many "
                                     "valid depth pixels on the phantom")
    view_pixel_stride: int = param(4, lo=1, hi=64,
                                   doc="predict views from every n-th pixel row and column")
    clearance: float = param(0.003, lo=0.0005, hi=0.05, unit="m",
                             doc="smallest distance of the scanner wand's surface to the phantom "
                                 "at any view and along every move")
    lift_height: float = param(0.02, lo=0.0, hi=0.2, unit="m",
                               doc="moves that would pass too close go over the top: TCP up to "
                                   "this height above the workspace centre (world +z)")
    orientation_weight: float = param(0.02, lo=1e-4, hi=1.0, unit="m/rad",
                                      doc="metres of TCP travel counted as one radian of rotation "
                                          "when choosing spread-out views and ordering them")
    ik_tol_pos: float = param(1e-4, lo=1e-6, hi=0.01, unit="m", doc="IK position tolerance")
    ik_tol_rot: float = param(1e-3, lo=1e-6, hi=0.1, unit="rad", doc="IK rotation tolerance")
    ik_max_iters: int = param(300, lo=1, hi=10_000, doc="IK iterations per candidate")
    seed: int = param(0, lo=0, hi=2**31 - 1, doc="seed of the candidate sampling")

    def __post_init__(self) -> None:
        if self.min_tilt > self.max_tilt:
            raise ValueError(f"min_tilt = {self.min_tilt} must be <= max_tilt = {self.max_tilt}")


@dataclass(frozen=True, eq=False)
class PlannedPose:
    """One planned view.

    Attributes:
        T_base_tcp: (4, 4) TCP target in base, m.
        q: (7,) rad, the IK solution with the nominal hand-eye (for checks; the arm gets there
            by the control loop's own IK steps).
        via: TCP poses (4, 4) in base passed on the way from the previous view (empty: a
            straight move).
        aim_point: (3,) m, the phantom surface point the view axis aims at, base frame.
        predicted_points: valid depth pixels the ray cast predicts.
        clearance: m, smallest wand-to-phantom distance on the move to and at this view.
    """

    T_base_tcp: np.ndarray
    q: np.ndarray
    via: tuple[np.ndarray, ...]
    aim_point: np.ndarray
    predicted_points: int
    clearance: float


@dataclass(frozen=True, eq=False)
class CalibrationPlan:
    """The views in execution order, the approach above the first and the retract after the last.

    Attributes:
        poses: the views.
        q_approach: (7,) rad, joint target of the approach (TCP ``lift_height`` above the workspace
            centre over the first view), reached in joint space before the views start.
        T_base_approach: (4, 4) the TCP pose at ``q_approach``.
        T_base_retract: (4, 4) where the TCP goes straight up to after the last view.
        rejected: how many candidates failed each check (by name).
    """

    poses: tuple[PlannedPose, ...]
    q_approach: np.ndarray
    T_base_approach: np.ndarray
    T_base_retract: np.ndarray
    rejected: dict[str, int]


# --------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------

def wand_points(mount: ScannerMountConfig, T_flange_scanner: np.ndarray, spacing: float = 0.004) -> np.ndarray:
    """Points (K, 3) m on the wand capsule's axis, in the scanner frame, ``spacing`` apart.

    The wand is the mount's collision capsule: flange +z from ``wand_radius`` to
    ``wand_length - wand_radius`` (the end spheres' centres), radius ``wand_radius``.
    """
    r, length = mount.wand_radius, mount.wand_length
    n = max(2, int(math.ceil((length - 2 * r) / spacing)) + 1)
    z = np.linspace(r, length - r, n)
    flange = np.stack([np.zeros(n), np.zeros(n), z, np.ones(n)], axis=1)
    return (flange @ invert_pose(T_flange_scanner).T)[:, :3]


def path_samples(T_a: np.ndarray, T_b: np.ndarray, max_step: float, reach: float) -> np.ndarray:
    """Poses (S, 4, 4) along the straight move from ``T_a`` to ``T_b`` (both ends included).

    Position linear, rotation along the geodesic (``R_a Exp(s log(R_aᵀ R_b))``), as the control
    loop's Cartesian setpoint moves. Spaced so that no point within ``reach`` (m) of the TCP moves
    more than ``max_step`` (m) between samples.
    """
    w = so3_log(T_a[:3, :3].T @ T_b[:3, :3])
    travel = float(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3])) + reach * float(np.linalg.norm(w))
    n = max(2, int(math.ceil(travel / max_step)) + 1)
    out = np.empty((n, 4, 4))
    for k, s in enumerate(np.linspace(0.0, 1.0, n)):
        out[k] = make_pose(T_a[:3, :3] @ so3_exp(s * w), (1 - s) * T_a[:3, 3] + s * T_b[:3, 3])
    return out


def predicted_view_points(phantom: Phantom, T_phantom_scanner: np.ndarray, K: np.ndarray,
                          width: int, height: int, depth_range: tuple[float, float],
                          stride: int = 1) -> int:
    """Valid depth pixels a pinhole scanner at ``T_phantom_scanner`` (4, 4) would see.

    Args:
        K: (3, 3) intrinsics (px); width, height: image size (px).
        depth_range: (min, max) valid z-depth, m.
        stride: cast every ``stride``-th row and column and scale the count up by ``stride²``.
    """
    u, v = np.meshgrid(np.arange(0, width, stride), np.arange(0, height, stride))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)],
                    axis=-1).reshape(-1, 3)
    R, t = T_phantom_scanner[:3, :3], T_phantom_scanner[:3, 3]
    z = phantom.cast(np.tile(t, (len(rays), 1)), rays @ R.T)  # rays have unit z: t_hit = z-depth
    ok = np.isfinite(z) & (z >= depth_range[0]) & (z <= depth_range[1])
    return int(ok.sum()) * stride * stride


def _aim_points(phantom: Phantom, config: PlanConfig) -> np.ndarray:
    """Phantom-frame surface samples (A, 3) near the top, facing up."""
    xyz, nrm = np.asarray(phantom.samples.points), np.asarray(phantom.samples.normals)
    top = xyz[:, 2].max()
    keep = (xyz[:, 2] >= top - config.top_band) & (nrm[:, 2] >= math.cos(config.max_aim_normal_angle))
    if keep.sum() < 10:
        raise PlanError(f"only {int(keep.sum())} phantom surface points lie within "
                        f"{config.top_band * 1e3:.1f} mm of its top facing up: raise plan.top_band "
                        f"or check the phantom's orientation (+z must point up)")
    return xyz[keep]


# --------------------------------------------------------------------------------------------
# Planner
# --------------------------------------------------------------------------------------------

class _Checker:
    """Feasibility checks of single poses and moves (see the module docstring)."""

    def __init__(self, kin: Kinematics, phantom: Phantom, T_base_phantom: np.ndarray,
                 mount: ScannerMountConfig, safety: SafetyConfig, workspace: WorkspaceFrame,
                 position_margin: float, camera: tuple[np.ndarray, int, int, tuple[float, float]],
                 config: PlanConfig) -> None:
        self.kin, self.phantom, self.cfg = kin, phantom, config
        self.T_phantom_base = invert_pose(T_base_phantom)
        self.T_scanner_tcp = kin.T_scanner_tcp
        self.T_tcp_scanner = invert_pose(self.T_scanner_tcp)
        self.wand = wand_points(mount, kin.T_flange_scanner, spacing=min(0.004, config.clearance))
        self.wand_radius = mount.wand_radius
        self.reach = float(np.linalg.norm(self.wand - self.T_scanner_tcp[:3, 3], axis=1).max())
        self.supervisor = Supervisor(safety, 0.01)
        self.workspace = workspace
        self.q_lo, self.q_hi = fr3.Q_MIN + position_margin, fr3.Q_MAX - position_margin
        self.camera = camera

    def in_workspace(self, T_base_tcp: np.ndarray) -> bool:
        return self.supervisor.check_target(T_base_tcp, self.workspace).ok

    def clearance(self, T_base_tcp: np.ndarray) -> float:
        """Smallest wand-surface distance (m) to the phantom over TCP poses (S, 4, 4) or (4, 4)."""
        T = np.asarray(T_base_tcp).reshape(-1, 4, 4)
        M = np.einsum("ij,njk,kl->nil", self.T_phantom_base, T, self.T_tcp_scanner)
        pts = (np.einsum("nij,kj->nki", M[:, :3, :3], self.wand) + M[:, None, :3, 3]).reshape(-1, 3)
        closest, _ = self.phantom.closest(pts)
        return float(np.linalg.norm(pts - closest, axis=1).min()) - self.wand_radius

    def move_clearance(self, T_a: np.ndarray, T_b: np.ndarray) -> float:
        return self.clearance(path_samples(T_a, T_b, 0.5 * self.cfg.clearance, self.reach))

    def view_points(self, T_base_tcp: np.ndarray) -> int:
        K, w, h, rng = self.camera
        T_ps = self.T_phantom_base @ T_base_tcp @ self.T_tcp_scanner
        return predicted_view_points(self.phantom, T_ps, K, w, h, rng, self.cfg.view_pixel_stride)

    def ik(self, q_seed: np.ndarray, T_base_tcp: np.ndarray) -> np.ndarray | None:
        c = self.cfg
        res = self.kin.solve_ik(q_seed, T_base_tcp, tol_pos=c.ik_tol_pos, tol_rot=c.ik_tol_rot,
                                max_iters=c.ik_max_iters)
        if not res.ok or np.any(res.q < self.q_lo) or np.any(res.q > self.q_hi):
            return None
        return res.q


def _lifted(T: np.ndarray, up: np.ndarray, z_lift: float) -> np.ndarray:
    """``T`` with its position moved along ``up`` (3,) to height ``z_lift`` (m, along ``up``)."""
    out = T.copy()
    out[:3, 3] += (z_lift - float(up @ T[:3, 3])) * up
    return out


def plan_poses(kin: Kinematics, phantom: Phantom, T_base_phantom: np.ndarray,
               mount: ScannerMountConfig, safety: SafetyConfig, workspace: WorkspaceFrame,
               q_seed: np.ndarray, camera: tuple[np.ndarray, int, int, tuple[float, float]],
               position_margin: float = 0.05, config: PlanConfig = PlanConfig(),
               handeye_config: HandEyeConfig = HandEyeConfig()) -> CalibrationPlan:
    """Plan the calibration views (see the module docstring).

    Args:
        kin: kinematics with the nominal hand-eye transform.
        phantom: the reference phantom (mesh in its own frame, +z up).
        T_base_phantom: (4, 4) where the phantom sits in base (m).
        mount: the nominal scanner mount (wand geometry for the clearance checks).
        safety: the supervisor's config (workspace box and ``d_out``).
        workspace: the dental workspace in base (centre and world axes).
        q_seed: (7,) rad IK seed (the runtime's ``control.seed_q``).
        camera: (K (3, 3) px, width px, height px, (depth_min, depth_max) m) of the scanner.
        position_margin: rad, joint solutions must stay this far inside the FR3 limits.
        config: plan settings.
        handeye_config: the degenerate-motion thresholds the plan must pass.

    Returns:
        The plan.

    Raises:
        PlanError: fewer than ``n_poses`` feasible views (names the check that failed most), or
            the chosen views' motions are degenerate.
    """
    cfg = config
    chk = _Checker(kin, phantom, T_base_phantom, mount, safety, workspace, position_margin, camera, cfg)
    rng = np.random.default_rng(cfg.seed)
    R_base_world = np.asarray(workspace.R_base_world, float)
    up = R_base_world @ np.array([0.0, 0.0, 1.0])
    z_lift = float(up @ np.asarray(workspace.p_base_centre, float)) + cfg.lift_height
    aims = _aim_points(phantom, cfg) @ T_base_phantom[:3, :3].T + T_base_phantom[:3, 3]
    rejected = {"workspace": 0, "view": 0, "clearance": 0, "ik": 0, "path": 0}
    q_seed = np.asarray(q_seed, float)

    feasible: list[tuple[np.ndarray, np.ndarray, np.ndarray, int, float]] = []
    for _ in range(cfg.n_candidates):
        aim = aims[rng.integers(len(aims))]
        tilt, azimuth = rng.uniform(cfg.min_tilt, cfg.max_tilt), rng.uniform(-math.pi, math.pi)
        roll = rng.uniform(-cfg.max_roll, cfg.max_roll)
        axis = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
        R_world = so3_exp(tilt * axis) @ so3_exp(np.array([0.0, 0.0, roll])) @ R_WORLD_LOOK_DOWN
        R = R_base_world @ R_world
        T = make_pose(R, aim - cfg.standoff * R[:, 2])
        if not chk.in_workspace(T) or not chk.in_workspace(_lifted(T, up, z_lift)):
            rejected["workspace"] += 1
            continue
        n_view = chk.view_points(T)
        if n_view < cfg.min_view_points:
            rejected["view"] += 1
            continue
        gap = min(chk.clearance(T), chk.move_clearance(_lifted(T, up, z_lift), T))
        if gap < cfg.clearance:
            rejected["clearance"] += 1
            continue
        q = chk.ik(q_seed, T)
        if q is None:
            rejected["ik"] += 1
            continue
        feasible.append((T, q, aim, n_view, gap))
    if len(feasible) < cfg.n_poses:
        worst = max(rejected, key=rejected.get)
        raise PlanError(f"only {len(feasible)} of {cfg.n_candidates} candidate views are feasible "
                        f"(need plan.n_poses = {cfg.n_poses}); rejected: {rejected} — most by the "
                        f"{worst!r} check: widen plan.max_tilt / plan.max_roll, raise "
                        f"plan.n_candidates, or check the phantom placement")

    def distance(a: np.ndarray, b: np.ndarray) -> float:
        return (float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
                + cfg.orientation_weight * rotation_angle(a[:3, :3].T @ b[:3, :3]))

    # greedy farthest-point choice in orientation (position as a tie-breaker via the metric)
    start = make_pose(R_base_world @ R_WORLD_LOOK_DOWN, np.asarray(workspace.p_base_centre, float))
    chosen = [min(range(len(feasible)), key=lambda i: distance(feasible[i][0], start))]
    while len(chosen) < cfg.n_poses:
        best = max((i for i in range(len(feasible)) if i not in chosen),
                   key=lambda i: min(rotation_angle(feasible[i][0][:3, :3].T @ feasible[j][0][:3, :3])
                                     for j in chosen))
        chosen.append(best)
    # nearest-neighbour tour from the view nearest the scan start
    order = [chosen[0]]
    left = set(chosen[1:])
    while left:
        nxt = min(left, key=lambda i: distance(feasible[i][0], feasible[order[-1]][0]))
        order.append(nxt)
        left.remove(nxt)

    T0 = feasible[order[0]][0]
    T_approach = _lifted(T0, up, z_lift)
    q_approach = chk.ik(feasible[order[0]][1], T_approach)
    if q_approach is None:
        raise PlanError(f"the approach pose {np.round(T_approach[:3, 3], 4).tolist()} m (base) "
                        f"above the first view is not reachable: lower plan.lift_height")
    poses: list[PlannedPose] = []
    prev = T_approach
    for i in order:
        T, q, aim, n_view, gap = feasible[i]
        via: tuple[np.ndarray, ...] = ()
        move_gap = chk.move_clearance(prev, T)
        if move_gap < cfg.clearance:
            via = (_lifted(prev, up, z_lift), _lifted(T, up, z_lift))
            legs = (prev,) + via + (T,)
            move_gap = min(chk.move_clearance(a, b) for a, b in zip(legs[:-1], legs[1:]))
            if move_gap < cfg.clearance:
                rejected["path"] += 1
                continue
        poses.append(PlannedPose(T, q, via, aim, n_view, min(gap, move_gap)))
        prev = T
    if len(poses) < 3:
        raise PlanError(f"only {len(poses)} views can be connected by clear moves (need 3): "
                        f"raise plan.lift_height or plan.n_poses")
    T_retract = _lifted(poses[-1].T_base_tcp, up, z_lift)
    F = np.array([kin.fk(p.q, "flange") for p in poses])
    C = np.array([invert_pose(T_base_phantom) @ f @ kin.T_flange_scanner for f in F])
    A, _, _ = relative_motions(F, C, handeye_config.pairs)
    try:
        check_motions(A, handeye_config)
    except HandEyeDegenerateError as exc:
        raise PlanError(f"the planned views cannot determine the hand-eye transform: {exc}; "
                        f"widen plan.max_tilt / plan.max_roll") from None
    return CalibrationPlan(tuple(poses), q_approach, kin.fk(q_approach, "tcp"), T_retract, rejected)
