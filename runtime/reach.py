"""Reachability of the views that see each tooth region: sampling, clearance and the IK check.

The question this module answers for a jaw placement: of the scanner poses that would see a
tooth region well, how many can the arm actually take? It is shared by the twin's
``oralscan-reach`` command (views sampled on the twin's jaw meshes) and the runtime's
``scan/start`` check (views sampled on a standard-arch phantom, :func:`standard_arch`, placed
where the calibration says the jaw is), so both apply one definition.

A **view** looks at a target point on a tooth region from the scanner's working distance
(``working_distance``: the optical origin → target along the optical axis, the TCP offset), its
optical axis within ``max_incidence_deg`` of the region's surface normal. Per tooth and region
(:data:`REGION_NAMES`) up to ``targets_per_region`` target samples are taken (spread out:
farthest-point order), each seen along the region's mean normal and along ``directions_per_ring``
directions tilted ``max_incidence_deg`` from it. A view is **clear** when

- the line of sight from the optical origin to the target is free (the jaw mesh occludes), and
- for at least one roll about the optical axis (``rolls`` evenly spaced) the wand capsule (the
  scanner mount's collision capsule, on the flange's +z axis, :mod:`oralscan.drivers.fr3.description`)
  keeps ``wand_clearance`` from the jaw mesh.

A clear view is **reachable** when DLS IK (:meth:`Kinematics.ik_step`, the runtime's solver)
reaches the scanner pose of one of its clear rolls (best ``max_rolls_tried``, the wand shaft
pointing most upward and toward the robot first) inside the joint limits less ``joint_margin``,
starting from the start configuration, or from it with joint 7 turned ±``wrist_retry``.

Frames: every pose and point here is in ``world`` (m); the robot base is at ``T_world_base``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from oralscan.drivers.config import param
from oralscan.drivers.fr3.description import load_mount
from oralscan.runtime.kinematics import Kinematics

__all__ = ["REGION_NAMES", "ReachConfig", "ReachSurface", "ViewSet", "ReachResult", "sample_views",
           "reachable", "standard_arch", "placement_T_world_jaw", "ReachCheckConfig", "PlacementReach",
           "check_placement"]

REGION_NAMES = ("occlusal", "buccal", "lingual", "mesial", "distal")
"""Tooth regions of the reachability check (index = ``ReachSurface.region``)."""


@dataclass(frozen=True)
class ReachConfig:
    """View sampling, clearance and IK settings of the reachability check (section ``reach``)."""

    working_distance: float = param(0.0115, lo=0.001, hi=0.05, unit="m",
                                    doc="optical origin → target along the optical axis (the TCP offset)")
    max_incidence_deg: float = param(45.0, lo=0.0, hi=80.0, unit="deg",
                                     doc="largest angle between the optical axis and the region's normal")
    targets_per_region: int = param(2, lo=1, hi=64, doc="target samples per tooth region (spread out)")
    directions_per_ring: int = param(6, lo=0, hi=64,
                                     doc="view directions tilted max_incidence_deg around the normal (plus the normal)")
    rolls: int = param(8, lo=1, hi=72, doc="rolls about the optical axis checked for wand clearance")
    max_rolls_tried: int = param(2, lo=1, hi=72, doc="clear rolls of a view tried with IK, best first")
    wand_clearance: float = param(0.0005, lo=0.0, hi=0.02, unit="m",
                                  doc="smallest distance from the wand capsule's surface to the jaw mesh")
    wand_step: float = param(0.002, lo=0.0002, hi=0.02, unit="m",
                             doc="spacing of the points along the wand axis that the clearance is checked at")
    los_tolerance: float = param(0.0003, lo=0.0, hi=0.005, unit="m",
                                 doc="a line of sight may end this much short of the target (surface sampling)")
    joint_margin: float = param(0.05, lo=0.0, hi=0.5, unit="rad",
                                doc="IK solutions must stay this far inside every joint limit")
    wrist_retry: float = param(1.5, lo=0.0, hi=3.0, unit="rad",
                               doc="IK retried from the start with joint 7 turned by ± this (0: no retry)")
    ik_max_iters: int = param(40, lo=1, hi=10_000,
                              doc="DLS iterations per IK attempt (converged ones take 5-15; a slow one is retried from the next seed)")
    ik_max_step: float = param(0.2, lo=0.001, hi=1.0, unit="rad", doc="bound on one DLS step per joint")
    ik_damping: float = param(0.01, lo=0.0, hi=1.0, doc="DLS damping lambda (the paper's 0.01)")
    ik_tol_pos: float = param(1e-4, lo=1e-6, hi=0.01, unit="m", doc="IK position tolerance")
    ik_tol_rot: float = param(1e-3, lo=1e-6, hi=0.1, unit="rad", doc="IK rotation tolerance")


@dataclass(frozen=True, eq=False)
class ReachSurface:
    """Labelled surface samples of one jaw and the mesh that occludes them (world, m).

    Attributes:
        name: the jaw's id (for reports).
        points: (S, 3) m; normals: (S, 3) unit outward normals.
        tooth: (S,) int FDI number; region: (S,) int index into :data:`REGION_NAMES`.
        vertices: (N, 3) m and faces: (M, 3) int of the occluding mesh.
    """

    name: str
    points: np.ndarray
    normals: np.ndarray
    tooth: np.ndarray
    region: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.points)
        for key, a, shape in (("points", self.points, (n, 3)), ("normals", self.normals, (n, 3)),
                              ("tooth", self.tooth, (n,)), ("region", self.region, (n,))):
            if np.shape(a) != shape:
                raise ValueError(f"ReachSurface {self.name}: {key} must have shape {shape}, got {np.shape(a)}")
        if n == 0:
            raise ValueError(f"ReachSurface {self.name}: no surface samples")
        if np.ndim(self.vertices) != 2 or np.shape(self.vertices)[1] != 3 or np.ndim(self.faces) != 2 \
                or np.shape(self.faces)[1] != 3:
            raise ValueError(f"ReachSurface {self.name}: vertices must be (N, 3) and faces (M, 3)")
        if np.any((self.region < 0) | (self.region >= len(REGION_NAMES))):
            raise ValueError(f"ReachSurface {self.name}: region indices must be in 0..{len(REGION_NAMES) - 1}")

    def transformed(self, T_new_old: np.ndarray) -> "ReachSurface":
        """The same surface mapped by ``T_new_old`` (4, 4), e.g. jaw frame → world."""
        T = np.asarray(T_new_old, dtype=np.float64)
        R, t = T[:3, :3], T[:3, 3]
        return ReachSurface(self.name, self.points @ R.T + t, self.normals @ R.T, self.tooth, self.region,
                            self.vertices @ R.T + t, self.faces)


@dataclass(frozen=True, eq=False)
class ViewSet:
    """Views of a jaw's tooth regions (see the module docstring), V views with K roll candidates.

    Attributes:
        jaw: the surface's name.
        tooth: (V,) int FDI number of the tooth each view looks at.
        region: (V,) int index into :data:`REGION_NAMES`.
        target: (V, 3) m, the surface point on the optical axis (world).
        T_world_scanner: (V, 4, 4) the view's best clear roll (the first candidate), world.
        candidates: (V, K, 4, 4) scanner poses of the clear rolls, best first (padded with the first).
        n_clear_rolls: (V,) int, how many of ``candidates`` are clear; 0 = the view is not clear.
        T_world_base: (4, 4) the robot base the poses are meant for.
    """

    jaw: str
    tooth: np.ndarray
    region: np.ndarray
    target: np.ndarray
    T_world_scanner: np.ndarray
    candidates: np.ndarray
    n_clear_rolls: np.ndarray
    T_world_base: np.ndarray

    @property
    def clear(self) -> np.ndarray:
        """(V,) bool: free line of sight and a wand-clear roll."""
        return self.n_clear_rolls > 0

    def __len__(self) -> int:
        return len(self.tooth)


@dataclass(frozen=True, eq=False)
class ReachResult:
    """The IK check of a :class:`ViewSet`.

    Attributes:
        views: the views checked.
        reachable: (V,) bool, a clear roll IK reached inside the joint margins (False if not clear).
        q: (V, 7) rad joint solution of reachable views (NaN otherwise).
        T_world_scanner: (V, 4, 4) the roll that was reached (the first candidate otherwise).
    """

    views: ViewSet
    reachable: np.ndarray
    q: np.ndarray
    T_world_scanner: np.ndarray

    def table(self) -> list[tuple[int, str, int, int]]:
        """Per tooth and region with clear views: (FDI, region name, clear views, reachable views)."""
        v, rows = self.views, []
        clear = v.clear
        for t in np.unique(v.tooth):
            for r, name in enumerate(REGION_NAMES):
                sel = clear & (v.tooth == t) & (v.region == r)
                if sel.any():
                    rows.append((int(t), name, int(sel.sum()), int(self.reachable[sel].sum())))
        return rows

    @property
    def n_clear(self) -> int:
        """Clear views."""
        return int(self.views.clear.sum())

    @property
    def n_reachable(self) -> int:
        """Reachable views."""
        return int(self.reachable.sum())

    @property
    def fraction(self) -> float:
        """Reachable / clear views (1.0 when no view is clear)."""
        return self.n_reachable / self.n_clear if self.n_clear else 1.0

    def worst_region_fraction(self) -> float:
        """The smallest reachable fraction over tooth regions with clear views (1.0 if none)."""
        return min((ok / n for _, _, n, ok in self.table()), default=1.0)

    def below(self, threshold: float) -> list[tuple[int, str, float]]:
        """(FDI, region, fraction) of every tooth region whose reachable fraction is below ``threshold``."""
        return [(t, r, ok / n) for t, r, n, ok in self.table() if ok / n < threshold]


def placement_T_world_jaw(centre, dental_centre_jaw=(0.0, 0.0, 0.0), R_world_jaw: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) jaw pose whose dental centre (``dental_centre_jaw`` (3,) m, jaw frame) sits at
    ``centre`` (3,) m in world, jaw axes rotated by ``R_world_jaw`` (3, 3; default: world axes)."""
    T = np.eye(4)
    T[:3, :3] = np.eye(3) if R_world_jaw is None else np.asarray(R_world_jaw, dtype=np.float64)
    T[:3, 3] = np.asarray(centre, dtype=np.float64) - T[:3, :3] @ np.asarray(dental_centre_jaw, dtype=np.float64)
    return T


# ------------------------------------------------------------------------------------ sampling
def _farthest(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of up to ``k`` of ``points`` (n, 3): the one nearest their centroid, then farthest-point order."""
    first = int(np.argmin(np.linalg.norm(points - points.mean(axis=0), axis=1)))
    chosen = [first]
    d = np.linalg.norm(points - points[first], axis=1)
    while len(chosen) < min(k, len(points)):
        nxt = int(np.argmax(d))
        chosen.append(nxt)
        d = np.minimum(d, np.linalg.norm(points - points[nxt], axis=1))
    return np.array(chosen)


def _perpendicular(z: np.ndarray) -> np.ndarray:
    """(n, 3) unit vectors perpendicular to the unit rows of ``z`` (n, 3)."""
    helper = np.where(np.abs(z[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    x = np.cross(helper, z)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _cone(n: np.ndarray, angle: float, count: int) -> np.ndarray:
    """(1 + count, 3) unit directions: ``n`` and ``count`` tilted ``angle`` rad around it."""
    dirs = [n]
    if count and angle > 0.0:
        a = _perpendicular(n[None])[0]
        b = np.cross(n, a)
        for k in range(count):
            phi = 2.0 * math.pi * k / count
            dirs.append(math.cos(angle) * n + math.sin(angle) * (math.cos(phi) * a + math.sin(phi) * b))
    return np.array(dirs)


def _wand_axis(kinematics: Kinematics, step: float) -> tuple[np.ndarray, float]:
    """((P, 4) homogeneous points along the wand capsule's axis in the scanner frame, radius m)."""
    mount = load_mount()
    r, length = mount.wand_radius, mount.wand_length
    n = max(2, int(math.ceil((length - 2.0 * r) / step)) + 1)
    z = np.linspace(r, length - r, n)
    pts_flange = np.stack([np.zeros(n), np.zeros(n), z, np.ones(n)], axis=1)
    T_scanner_flange = np.linalg.inv(kinematics.T_flange_scanner)
    return pts_flange @ T_scanner_flange.T, float(r)


def _scene(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)))
    return scene


def sample_views(surface: ReachSurface, kinematics: Kinematics, T_world_base: np.ndarray = np.eye(4),
                 cfg: ReachConfig = ReachConfig(), T_world_start: np.ndarray | None = None) -> ViewSet:
    """Sample the views of every tooth region of ``surface`` (module docstring) and check them
    geometrically (line of sight, wand clearance); no IK here.

    Args:
        surface: the jaw's labelled samples and occluding mesh, in world.
        kinematics: the robot model (its flange → scanner mount places the wand).
        T_world_base: (4, 4) robot base in world.
        cfg: sampling and clearance settings.
        T_world_start: (4, 4) the scanner (or TCP) at the start pose: rolls whose wand shaft
            points most upward plus most like the start pose's are tried first (default: the
            shaft toward the robot base instead of the start pose's).

    Returns:
        The :class:`ViewSet` (every sampled view; ``clear`` marks the usable ones).
    """
    T_world_base = np.asarray(T_world_base, dtype=np.float64)
    limit = math.radians(cfg.max_incidence_deg)
    targets, dirs, teeth, regions = [], [], [], []
    for t in np.unique(surface.tooth):
        for r in range(len(REGION_NAMES)):
            sel = np.flatnonzero((surface.tooth == t) & (surface.region == r))
            if len(sel) == 0:
                continue
            n_mean = surface.normals[sel].sum(axis=0)
            if np.linalg.norm(n_mean) < 1e-9:
                continue
            n_mean /= np.linalg.norm(n_mean)
            cone = _cone(n_mean, limit, cfg.directions_per_ring)
            for i in sel[_farthest(surface.points[sel], cfg.targets_per_region)]:
                ok = cone @ surface.normals[i] >= math.cos(limit) - 1e-9   # within the limit of the sample too
                for d in cone[ok]:
                    targets.append(surface.points[i])
                    dirs.append(d)
                    teeth.append(int(t))
                    regions.append(r)
    V = len(targets)
    target = np.asarray(targets, dtype=np.float64).reshape(V, 3)
    d = np.asarray(dirs, dtype=np.float64).reshape(V, 3)
    scene = _scene(surface.vertices, surface.faces)
    origin = target + cfg.working_distance * d
    rays = np.concatenate([origin, -d], axis=1).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy() if V else np.zeros(0)
    sight = t_hit >= cfg.working_distance - cfg.los_tolerance

    # roll candidates: scanner z = −d, x turned about it
    z = -d
    x0 = _perpendicular(z) if V else np.zeros((0, 3))
    y0 = np.cross(z, x0)
    K = cfg.rolls
    phi = 2.0 * math.pi * np.arange(K) / K
    c, s = np.cos(phi)[None, :, None], np.sin(phi)[None, :, None]
    X = c * x0[:, None] + s * y0[:, None]                  # (V, K, 3)
    Z = np.broadcast_to(z[:, None], X.shape)
    Y = np.cross(Z, X)
    T = np.zeros((V, K, 4, 4))
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2] = X, Y, Z
    T[..., :3, 3] = origin[:, None]
    T[..., 3, 3] = 1.0
    axis, radius = _wand_axis(kinematics, cfg.wand_step)
    pts = np.einsum("vkij,pj->vkpi", T[..., :3, :], axis)   # (V, K, P, 3)
    clear_roll = np.zeros((V, K), dtype=bool)
    if V:
        check = np.repeat(sight, K)
        flat = pts.reshape(V * K, -1, 3)[check]
        dist = scene.compute_distance(o3d.core.Tensor(flat.reshape(-1, 3).astype(np.float32))).numpy()
        ok = dist.reshape(len(flat), -1).min(axis=1) >= radius + cfg.wand_clearance
        clear_roll.reshape(-1)[np.flatnonzero(check)] = ok
    # order rolls: the wand shaft (scanner −y, head → flange) up and like the start pose's first
    if T_world_start is None:
        hint = T_world_base[:3, 3][None] - target
        hint[:, 2] = 0.0
    else:
        hint = np.broadcast_to(-np.asarray(T_world_start, dtype=np.float64)[:3, 1], target.shape).copy()
    hint /= np.maximum(np.linalg.norm(hint, axis=1, keepdims=True), 1e-9)
    shaft = -Y
    score = shaft[..., 2] + np.einsum("vki,vi->vk", shaft, hint) + 10.0 * clear_roll
    order = np.argsort(-score, axis=1, kind="stable")
    cand = np.take_along_axis(T, order[:, :, None, None], axis=1)
    return ViewSet(jaw=surface.name, tooth=np.asarray(teeth, dtype=np.int32), region=np.asarray(regions, dtype=np.int8),
                   target=target, T_world_scanner=cand[:, 0].copy() if V else np.zeros((0, 4, 4)),
                   candidates=cand, n_clear_rolls=clear_roll.sum(axis=1).astype(np.int32),
                   T_world_base=T_world_base.copy())


# ------------------------------------------------------------------------------------ IK
def _ik(kinematics: Kinematics, q0: np.ndarray, T_base_scanner: np.ndarray, lo: np.ndarray, hi: np.ndarray,
        cfg: ReachConfig) -> np.ndarray | None:
    """The runtime's DLS IK for the scanner frame, kept inside [lo, hi]; the solution (7,) or None."""
    q = np.clip(q0, lo, hi)
    for i in range(cfg.ik_max_iters + 1):
        err = kinematics.pose_error(q, T_base_scanner, "scanner")
        if err[0] <= cfg.ik_tol_pos and err[1] <= cfg.ik_tol_rot:
            return q
        if i < cfg.ik_max_iters:
            q = kinematics.ik_step(q, T_base_scanner, cfg.ik_damping, cfg.ik_max_step, "scanner", bounds=(lo, hi))
    return None


def reachable(views: ViewSet, kinematics: Kinematics, q_start: np.ndarray, cfg: ReachConfig = ReachConfig(),
              mask: np.ndarray | None = None) -> ReachResult:
    """IK-check the clear views (module docstring).

    Args:
        views: from :func:`sample_views` (its ``T_world_base`` places the robot).
        kinematics: the robot model (the runtime's, with the calibrated mount).
        q_start: (7,) rad the start configuration every solve begins from.
        cfg: IK settings (joint margin, wrist retry, iterations, rolls tried).
        mask: (V,) bool, check only these views (default: every clear view).

    Returns:
        The :class:`ReachResult`.
    """
    q_start = np.asarray(q_start, dtype=np.float64)
    if q_start.shape != (7,) or not np.all(np.isfinite(q_start)):
        raise ValueError(f"q_start must be finite with shape (7,), got {q_start.shape}")
    lo, hi = kinematics.q_min + cfg.joint_margin, kinematics.q_max - cfg.joint_margin
    seeds = [q_start]
    for turn in ((cfg.wrist_retry, -cfg.wrist_retry) if cfg.wrist_retry > 0.0 else ()):
        s = q_start.copy()
        s[6] += turn
        if lo[6] <= s[6] <= hi[6]:
            seeds.append(s)
    T_base_world = np.linalg.inv(views.T_world_base)
    V = len(views)
    ok = np.zeros(V, dtype=bool)
    q = np.full((V, 7), np.nan)
    T_used = views.T_world_scanner.copy()
    todo = views.clear if mask is None else views.clear & np.asarray(mask, dtype=bool)
    for v in np.flatnonzero(todo):
        for k in range(min(int(views.n_clear_rolls[v]), cfg.max_rolls_tried)):
            T = T_base_world @ views.candidates[v, k]
            for seed in seeds:
                sol = _ik(kinematics, seed, T, lo, hi, cfg)
                if sol is not None:
                    ok[v], q[v], T_used[v] = True, sol, views.candidates[v, k]
                    break
            if ok[v]:
                break
    return ReachResult(views, ok, q, T_used)


# ------------------------------------------------------------------------------------ phantom
# Standard crown dimensions (mm) by position 1..7 (central incisor .. second molar): mesiodistal
# width, buccolingual width, crown height (dental-anatomy table means, as the twin's generator).
_CROWNS_MM = {
    "lower": ((5.0, 6.0, 9.0), (5.5, 6.5, 9.5), (7.0, 7.5, 11.0), (7.0, 7.5, 8.5), (7.0, 8.0, 8.0),
              (11.0, 10.5, 7.5), (10.5, 10.0, 7.0)),
    "upper": ((8.5, 7.0, 10.5), (6.5, 6.0, 9.0), (7.5, 8.0, 10.0), (7.0, 9.0, 8.5), (7.0, 9.0, 8.5),
              (10.0, 11.0, 7.5), (9.0, 11.0, 7.0)),
}
_INTERMOLAR_MM = {"lower": 51.7, "upper": 53.8}   # first-molar cusp-tip width, cohort means


def _ellipsoid(n_lat: int, n_lon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit-sphere grid: (vertices (n, 3), faces (m, 3) outward, normals (n, 3))."""
    lat = np.linspace(-0.5 * math.pi, 0.5 * math.pi, n_lat + 1)[1:-1]
    lon = np.linspace(0.0, 2.0 * math.pi, n_lon, endpoint=False)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    ring = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], axis=-1).reshape(-1, 3)
    v = np.vstack([[0.0, 0.0, -1.0], ring, [0.0, 0.0, 1.0]])
    idx = lambda i, j: 1 + i * n_lon + (j % n_lon)  # noqa: E731
    faces = []
    for j in range(n_lon):
        faces.append((0, idx(0, j + 1), idx(0, j)))
        faces.append((len(v) - 1, idx(len(lat) - 1, j), idx(len(lat) - 1, j + 1)))
        for i in range(len(lat) - 1):
            faces.append((idx(i, j), idx(i, j + 1), idx(i + 1, j + 1)))
            faces.append((idx(i, j), idx(i + 1, j + 1), idx(i + 1, j)))
    return v, np.asarray(faces, dtype=np.int64), v.copy()


def standard_arch(arch: str = "lower") -> ReachSurface:
    """A standard-arch phantom in the jaw frame (+z occlusal, +y anterior, dental centre at 0).

    Fourteen crowns (central incisor .. second molar per side) as ellipsoids of the standard
    crown sizes, placed with their mesiodistal widths along a parabolic arch whose first molars
    sit at the cohort-mean intermolar width; samples above the crowns' cervical line (a quarter
    of the crown height below the crown centre). Regions from the sample normal in the crown's
    (mesial, buccal, occlusal) axes. FDI quadrants: the jaw's +x side is quadrant 4 (lower) / 2 (upper).

    Args:
        arch: "lower" | "upper".

    Returns:
        The phantom's :class:`ReachSurface` (name ``"standard_<arch>"``).
    """
    if arch not in _CROWNS_MM:
        raise ValueError(f"arch must be 'lower' or 'upper', got {arch!r}")
    crowns = np.asarray(_CROWNS_MM[arch]) * 1e-3
    md = crowns[:, 0]
    centres_s = np.cumsum(md) - 0.5 * md            # arc length of each crown centre from the midline

    def layout(k: float) -> tuple[np.ndarray, np.ndarray]:
        u = np.linspace(0.0, 0.06, 6001)
        y = -k * u * u
        s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(u), np.diff(y)))])
        uc = np.interp(centres_s, s, u)
        return np.stack([uc, -k * uc * uc], axis=1), uc

    target_x = 0.5 * _INTERMOLAR_MM[arch] * 1e-3 - 0.4 * crowns[5, 1]
    lo_k, hi_k = 1.0, 100.0                          # 1/m: a flatter arch puts the molars farther out
    for _ in range(60):
        k = 0.5 * (lo_k + hi_k)
        if layout(k)[1][5] > target_x:
            lo_k = k
        else:
            hi_k = k
    xy, u = layout(k)
    unit_v, unit_f, unit_n = _ellipsoid(10, 20)
    right, left = (4, 3) if arch == "lower" else (2, 1)
    V, F, P, N, T, R = [], [], [], [], [], []
    for side, quadrant in ((1.0, right), (-1.0, left)):
        for i in range(len(crowns)):
            w_md, w_bl, h = crowns[i]
            mesial = -np.array([side, -2.0 * k * u[i], 0.0])        # toward the midline along the arch
            mesial /= np.linalg.norm(mesial)
            buccal = np.array([side * 2.0 * k * u[i], 1.0, 0.0])    # outward normal of y = -k x^2
            buccal /= np.linalg.norm(buccal)
            axes = np.stack([mesial, buccal, np.array([0.0, 0.0, 1.0])], axis=1)   # columns
            semi = np.array([0.5 * w_md, 0.5 * w_bl, 0.5 * h])
            centre = np.array([side * xy[i, 0], xy[i, 1], 0.5 * h])
            faces = unit_f if np.linalg.det(axes) > 0.0 else unit_f[:, ::-1]   # keep outward winding
            F.append(faces + sum(len(v) for v in V))
            V.append((unit_v * semi) @ axes.T + centre)
            local_n = unit_n / semi
            local_n /= np.linalg.norm(local_n, axis=1, keepdims=True)
            above = unit_v[:, 2] > -0.5
            P.append(((unit_v * semi) @ axes.T + centre)[above])
            N.append((local_n @ axes.T)[above])
            ln = local_n[above]
            occl = ln[:, 2] > math.sqrt(0.5)
            bucc = ~occl & (ln[:, 1] >= np.abs(ln[:, 0]))
            ling = ~occl & (-ln[:, 1] >= np.abs(ln[:, 0]))
            R.append(np.where(occl, 0, np.where(bucc, 1, np.where(ling, 2, np.where(ln[:, 0] > 0.0, 3, 4)))))
            T.append(np.full(int(above.sum()), 10 * quadrant + i + 1))
    verts = np.vstack(V)
    P_all = np.vstack(P)
    shift = 0.5 * (P_all.min(axis=0) + P_all.max(axis=0))   # dental centre: the crowns' bounding box
    return ReachSurface(f"standard_{arch}", P_all - shift, np.vstack(N), np.concatenate(T),
                        np.concatenate(R).astype(np.int8), verts - shift, np.vstack(F))


# ------------------------------------------------------------------------------------ runtime check
def _phantom_views() -> ReachConfig:
    return ReachConfig(targets_per_region=1, directions_per_ring=0, rolls=6)


@dataclass(frozen=True)
class ReachCheckConfig:
    """The runtime's reachability check at ``scan/start`` (section ``reach``)."""

    enabled: bool = param(True, doc="check the calibrated placement before a scan starts")
    min_fraction: float = param(
        0.98, lo=0.0, hi=1.0,
        doc="scan/start is refused when any tooth region of the standard-arch phantom has a smaller "
            "fraction of its clear views reachable (the twin's placement goal: 0.98)")
    arch: str = param("both", choices=("lower", "upper", "both"),
                      doc="standard arch(es) placed at the workspace centre, jaw axes along world")
    views: ReachConfig = param(default_factory=_phantom_views,
                               doc="view sampling, clearance and IK of the check (default: one target per region seen "
                                   "along its normal, about 1 s of IK; oralscan-reach samples more)")


@dataclass(frozen=True)
class PlacementReach:
    """The check's outcome for one placement.

    Attributes:
        clear, reachable: view counts over the phantom arch(es).
        worst: the smallest reachable fraction of a tooth region.
        below: ``"<arch> <FDI> <region> <percent>"`` per tooth region below ``min_fraction``.
        min_fraction: the threshold it was checked against.
    """

    clear: int
    reachable: int
    worst: float
    below: tuple[str, ...]
    min_fraction: float

    @property
    def fraction(self) -> float:
        """Reachable / clear views."""
        return self.reachable / self.clear if self.clear else 1.0

    @property
    def ok(self) -> bool:
        """No tooth region below the threshold."""
        return not self.below

    def message(self) -> str:
        """One line: the fraction and, when refused, the unreachable teeth."""
        text = (f"reachability {100 * self.fraction:.1f} % of {self.clear} clear phantom views, "
                f"worst tooth region {100 * self.worst:.1f} % (threshold {100 * self.min_fraction:.1f} %)")
        if self.below:
            teeth = sorted({b.split()[1] for b in self.below})
            text += f"; unreachable teeth {', '.join(teeth)} ({'; '.join(self.below)})"
        return text


_CHECKS: dict[bytes, PlacementReach] = {}


def check_placement(kinematics: Kinematics, T_world_base: np.ndarray, centre, q_start: np.ndarray,
                    cfg: ReachCheckConfig = ReachCheckConfig()) -> PlacementReach:
    """Reachability of the standard-arch phantom(s) with the dental centre at ``centre`` (3,) m in
    world, jaw axes along world, from the start joints ``q_start`` (7,) rad.

    Results are kept per process for the same placement, mount and settings (the check costs
    seconds of IK; a service built again with the same calibration does not pay twice).
    """
    T_world_base = np.asarray(T_world_base, dtype=np.float64)
    key = b"".join(np.ascontiguousarray(a, dtype=np.float64).tobytes() for a in
                   (T_world_base, np.asarray(centre, dtype=np.float64), q_start, kinematics.T_flange_scanner,
                    kinematics.T_scanner_tcp)) + repr(cfg).encode()
    if key in _CHECKS:
        return _CHECKS[key]
    arches = ("lower", "upper") if cfg.arch == "both" else (cfg.arch,)
    clear = ok = 0
    worst, below = 1.0, []
    for arch in arches:
        surface = standard_arch(arch).transformed(placement_T_world_jaw(centre))
        T_world_start = T_world_base @ kinematics.fk(q_start, "scanner")
        views = sample_views(surface, kinematics, T_world_base, cfg.views, T_world_start)
        res = reachable(views, kinematics, q_start, cfg.views)
        clear, ok = clear + res.n_clear, ok + res.n_reachable
        worst = min(worst, res.worst_region_fraction())
        below += [f"{arch} {t} {r} {100 * f:.0f} %" for t, r, f in res.below(cfg.min_fraction)]
    result = PlacementReach(clear, ok, worst, tuple(below), cfg.min_fraction)
    _CHECKS[key] = result
    return result
