"""Which surface samples of a jaw a scanner could ever see (the geometric reference surface).

A sample s (outward unit normal n) is **visible** if some scanner pose sees it, whatever the
arm: the scanner's optical axis passes through s from a camera centre c = s + D·u at the
working distance D (``ScannerMountConfig.tcp_offset``, the mid working distance, 11.5 mm), the
incidence angle acos(n·u) is within the limit (``SimScannerConfig.max_incidence_deg`` less a
margin, see ``VisibilityConfig.cone_fraction``), and

1. **line of sight**: the segment from s to c hits no triangle of the occluder;
2. **wand clearance**: at one of ``n_roll`` rolls about the optical axis, the wand head (the
   tip end of the wand's collision capsule, radius ``wand_radius``, the last ``head_length``
   of its axis, from ``ScannerMountConfig``) touches no triangle of the occluder (tested with
   rays, ``wand_head_probes``).

The occluder is the jaw mesh closed into tissue (``tissue_occluder``): below the gum sheet lies
tissue, not free space, so nothing is seen from under the gum.

View directions u: the normal itself and ``n_rings`` rings of directions tilted from it
(ring k at ``cone_fraction``·limit·k/n_rings, ``n_azimuth`` directions on the outer ring and
proportionally fewer inside), in a tangent frame fixed by the normal alone, so the result is
deterministic. The test never asks what an arm or a planner reaches: a placement or planner
problem cannot shrink the reference.

What this removes on a procedural jaw: closed and near-closed interproximal contacts (no line
of sight, or the wand cannot get its window close enough), crown surface below the gum line
(the gum sheet blocks the line of sight) and gum tucked under the crowns' bulge.

``visible_views`` is the hook for reachability reports: besides the (S,) mask it returns one
witness scanner pose per visible sample (``witness_pose``), so "visible but unreachable" can be
told apart from "never visible".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from oralscan.drivers.config import param
from oralscan.drivers.fr3.description import ScannerMountConfig, T_flange_scanner
from oralscan.sim_twin.scanner import SimScannerConfig

__all__ = ["VisibilityConfig", "VisibleViews", "visible_views", "view_directions", "tissue_occluder",
           "witness_pose", "wand_head_probes"]


@dataclass(frozen=True)
class VisibilityConfig:
    """Resolution and limits of the visibility test (working distance, incidence limit and wand
    geometry come from the scanner and mount configs passed to ``visible_views``)."""

    n_rings: int = param(4, lo=0, hi=32, doc="rings of tilted view directions around the normal")
    n_azimuth: int = param(16, lo=3, hi=128, doc="view directions on the outermost ring")
    cone_fraction: float = param(0.9, lo=0.1, hi=1.0, doc="outermost ring tilt as a fraction of the scanner's max incidence angle")
    n_roll: int = param(8, lo=1, hi=64, doc="scanner rolls about the optical axis tried for the wand clearance")
    head_length: float = param(0.04, lo=0.0, hi=0.5, unit="m", doc="length of the wand capsule's axis, from its tip end, checked for clearance")
    axis_step: float = param(0.004, lo=0.0005, hi=0.05, unit="m", doc="spacing of the radial clearance-ray fans along the wand axis")
    n_fan: int = param(8, lo=3, hi=64, doc="radial clearance rays per fan (and rays along the capsule side)")
    los_margin: float = param(2e-6, lo=0.0, hi=1e-3, unit="m", doc="ray start offset along the normal (avoids hitting the sample's own triangle)")


@dataclass(frozen=True)
class VisibleViews:
    """Result of ``visible_views`` for S samples.

    Attributes:
        visible: (S,) bool, some scanner pose sees the sample.
        direction: (S, 3) unit vector from the sample toward the witness camera centre (NaN
            where not visible).
        roll: (S,) rad, roll of the witness pose about its optical axis (NaN where not visible).
        distance: working distance D (m) of every witness pose.
    """

    visible: np.ndarray
    direction: np.ndarray
    roll: np.ndarray
    distance: float

    @property
    def excluded_fraction(self) -> float:
        """Fraction of the samples no scanner pose sees."""
        return float(1.0 - self.visible.mean()) if len(self.visible) else 0.0


def _tangents(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t1 (S, 3), t2 (S, 3)): a right-handed tangent frame (t1, t2, n) fixed by n alone."""
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    t1 = np.cross(helper, n)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(n, t1)


def view_directions(cfg: VisibilityConfig, max_incidence_deg: float) -> np.ndarray:
    """(V, 3) unit view directions in a local frame whose +z is the surface normal: +z first,
    then the rings from the innermost out (ring k tilted cone_fraction·limit·k/n_rings)."""
    out = [np.array([[0.0, 0.0, 1.0]])]
    outer = np.radians(cfg.cone_fraction * max_incidence_deg)
    for k in range(1, cfg.n_rings + 1):
        tilt = outer * k / cfg.n_rings
        m = max(3, int(round(cfg.n_azimuth * np.sin(tilt) / np.sin(outer))))
        az = 2.0 * np.pi * (np.arange(m) + 0.5 * (k % 2)) / m       # staggered rings
        out.append(np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az),
                             np.full(m, np.cos(tilt))], axis=1))
    return np.concatenate(out)


def wand_head_probes(cfg: VisibilityConfig,
                     mount: ScannerMountConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The wand-head clearance test as rays in the scanner frame: (origins (R, 3) m, unit
    directions (R, 3), lengths (R,) m). The head is clear when no ray hits the mesh within its
    length. Rays: from ``J`` points on the capsule axis (tip end back ``head_length``, every
    ``axis_step``) ``n_fan`` radial rays of the capsule radius each; one ray from the tip end
    along the axis out of the tip; ``n_fan`` rays along the capsule's side (at the inscribed
    radius) over the head length; ordered tip ray, fans from the tip back, side rays. A surface can reach into the capsule between rays by at most
    about r·(1 − cos(π/n_fan)) (0.76 mm for r = 10 mm, n_fan = 8)."""
    T_sf = np.linalg.inv(T_flange_scanner(mount))
    r = float(mount.wand_radius)
    tip = (T_sf @ np.array([0.0, 0.0, mount.wand_length - r, 1.0]))[:3]
    base = (T_sf @ np.array([0.0, 0.0, r, 1.0]))[:3]
    axis = (base - tip) / np.linalg.norm(base - tip)              # from the tip toward the flange
    length = min(cfg.head_length, float(np.linalg.norm(base - tip)))
    along = np.linspace(0.0, length, int(np.ceil(length / cfg.axis_step)) + 1)
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    ang = 2.0 * np.pi * np.arange(cfg.n_fan) / cfg.n_fan
    radial = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2          # (F, 3)
    axis_pts = tip + along[:, None] * axis                                     # (J, 3)
    o = [tip[None, :], np.repeat(axis_pts, cfg.n_fan, axis=0),
         tip + r * np.cos(np.pi / cfg.n_fan) * radial]
    d = [-axis[None, :], np.tile(radial, (len(along), 1)), np.tile(axis, (cfg.n_fan, 1))]
    lengths = [[r], np.full(len(along) * cfg.n_fan, r), np.full(cfg.n_fan, max(length, 1e-6))]
    return np.concatenate(o), np.concatenate(d), np.concatenate(lengths)


def tissue_occluder(vertices: np.ndarray, faces: np.ndarray, floor_depth: float = 0.005,
                    floor_half_width: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """The jaw mesh closed into tissue: (vertices (N', 3) m, faces (M', 3)) for occlusion tests.

    A procedural jaw is an open sheet of gum with crowns standing in it; under the sheet lies
    tissue (bone, mucosa), not free space. Every boundary edge (an edge of one face: the band's
    buccal, lingual and distal borders, crown rims) gets a wall straight down (−z, the jaw
    frame's apical direction) to a floor ``floor_depth`` below the lowest vertex, and the floor
    is a square of half-width ``floor_half_width`` around the mesh, so no line of sight or wand
    can pass under the gum.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(edges, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    border = edges[counts[inv.reshape(-1)] == 1]
    z_floor = float(v[:, 2].min()) - floor_depth
    n = len(v)
    below = v[border.reshape(-1)].copy()
    below[:, 2] = z_floor
    a, b = border[:, 0], border[:, 1]
    a2 = n + 2 * np.arange(len(border))
    b2 = a2 + 1
    walls = np.concatenate([np.stack([a, b, b2], axis=1), np.stack([a, b2, a2], axis=1)])
    c = 0.5 * (v.min(axis=0) + v.max(axis=0))
    h = floor_half_width
    floor_v = np.array([[c[0] - h, c[1] - h, z_floor], [c[0] + h, c[1] - h, z_floor],
                        [c[0] + h, c[1] + h, z_floor], [c[0] - h, c[1] + h, z_floor]])
    m = n + len(below)
    floor_f = np.array([[m, m + 2, m + 1], [m, m + 3, m + 2]])
    return np.concatenate([v, below, floor_v]), np.concatenate([f, walls, floor_f])


def witness_pose(point: np.ndarray, direction: np.ndarray, roll: float, distance: float) -> np.ndarray:
    """(4, 4) T_jaw_scanner: camera centre at point + distance·direction, optical axis (+z)
    through ``point``, rolled by ``roll`` (rad) about it from the tangent frame of ``direction``."""
    u = np.asarray(direction, dtype=np.float64).reshape(1, 3)
    z = -u
    t1, t2 = _tangents(z)
    c, s = np.cos(roll), np.sin(roll)
    x = c * t1[0] + s * t2[0]
    y = np.cross(z[0], x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z[0]], axis=1)
    T[:3, 3] = np.asarray(point, dtype=np.float64) + distance * u[0]
    return T


def visible_views(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, normals: np.ndarray,
                  cfg: VisibilityConfig | None = None, scanner: SimScannerConfig | None = None,
                  mount: ScannerMountConfig | None = None) -> VisibleViews:
    """Which of the samples some scanner pose sees (module docstring); deterministic.

    Args:
        vertices: (N, 3) m and faces (M, 3) int: the jaw mesh (any frame; samples in the same).
        points: (S, 3) m samples on the mesh; normals: (S, 3) their unit outward normals.
        cfg: sampling resolution; scanner: its ``max_incidence_deg`` is the incidence limit;
            mount: wand geometry and working distance (``tcp_offset``); defaults:
            ``VisibilityConfig()``, ``SimScannerConfig()``, ``ScannerMountConfig()``.

    Returns:
        VisibleViews with the mask and one witness pose per visible sample.
    """
    cfg = cfg or VisibilityConfig()
    scanner = scanner or SimScannerConfig()
    mount = mount or ScannerMountConfig()
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    nrm = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    if len(pts) != len(nrm):
        raise ValueError(f"points ({len(pts)}) and normals ({len(nrm)}) must have the same length")
    D, r = float(mount.tcp_offset), float(mount.wand_radius)
    occ_v, occ_f = tissue_occluder(vertices, faces)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(occ_v.astype(np.float32)), o3d.core.Tensor(occ_f.astype(np.uint32)))
    S = len(pts)
    visible = np.zeros(S, dtype=bool)
    direction = np.full((S, 3), np.nan)
    roll = np.full(S, np.nan)
    if S == 0:
        return VisibleViews(visible, direction, roll, D)
    t1, t2 = _tangents(nrm)
    p_o, p_d, p_len = wand_head_probes(cfg, mount)                 # scanner frame
    near = 1 + 2 * cfg.n_fan                # tip ray and the two fans nearest the window first
    stages = (slice(0, near), slice(near, len(p_o)))
    rolls = 2.0 * np.pi * np.arange(cfg.n_roll) / cfg.n_roll
    for local in view_directions(cfg, scanner.max_incidence_deg):
        todo = np.flatnonzero(~visible)
        if len(todo) == 0:
            break
        u = local[0] * t1[todo] + local[1] * t2[todo] + local[2] * nrm[todo]
        rays = np.concatenate([pts[todo] + cfg.los_margin * nrm[todo], u], axis=1).astype(np.float32)
        clear = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy() > D
        cand, u = todo[clear], u[clear]
        if len(cand) == 0:
            continue
        # roll-free necessary condition: the wand's depth behind the window (2 r along −z, the
        # chord through its axis) lies inside the capsule at every roll
        cam = pts[cand] + D * u
        back = np.concatenate([cam, u], axis=1).astype(np.float32)
        free = scene.cast_rays(o3d.core.Tensor(back))["t_hit"].numpy() > 2.0 * r
        cand, u, cam = cand[free], u[free], cam[free]
        z = -u                                                   # optical axis
        a1, a2 = _tangents(z)
        for ang in rolls:
            idx = np.flatnonzero(~visible[cand])
            if len(idx) == 0:
                break
            x = np.cos(ang) * a1[idx] + np.sin(ang) * a2[idx]
            R = np.stack([x, np.cross(z[idx], x), z[idx]], axis=1)          # (n, 3, 3): rows = axes
            for sl in stages:                                  # cheap rays first, drop failures
                o = cam[idx, None, :] + p_o[None, sl] @ R
                d = p_d[None, sl] @ R
                rays = np.concatenate([o, d], axis=2).reshape(-1, 6).astype(np.float32)
                t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(len(idx), -1)
                ok = np.all(t_hit > p_len[None, sl], axis=1)
                idx, R = idx[ok], R[ok]
                if len(idx) == 0:
                    break
            hit = cand[idx]
            visible[hit] = True
            direction[hit] = u[idx]
            roll[hit] = ang
    return VisibleViews(visible, direction, roll, D)
