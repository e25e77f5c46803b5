"""Shared candidate-view geometry and checks for the scripted baselines.

Every baseline proposes *views*: a TCP (scanpoint) pose in ``world`` whose optical axis (TCP
z) is the viewing direction. The checks every baseline applies (paper, appendix "Implementation
Details of Compared Baselines"), in :meth:`ViewFilter.geometric_ok` and :meth:`ViewFilter.select`:

- **workspace**: the TCP position lies inside the workspace box and within ``d_out`` of the
  dental centre (:class:`~oralscan.runtime.workspace.WorkspaceConfig`), so the session's clamp
  never moves the view;
- **support region**: the TCP position lies in the dental support box around the dental
  centre (``support_lo`` … ``support_hi``), where the teeth are expected;
- **field of view**: the view's target point projects inside the image, ``fov_margin`` of the
  half field kept clear at the border;
- **working distance**: the target's z-depth in the scanner frame lies in the valid depth range
  shrunk by ``depth_margin``;
- **IK feasibility**: damped-least-squares IK from the current joints reaches the view within
  (``ik_tol_pos``, ``ik_tol_rot``). IK is the expensive check, so :meth:`ViewFilter.select`
  runs it lazily, best score first, on at most ``max_ik_checks`` candidates.

A chosen view becomes the 6-D relative action with :func:`relative_action`: the motion
``T_world_tcp⁻¹ · T_world_view`` in the TCP frame, translation over 0.01 m and rotation vector
over 0.04 rad, each block scaled down as a whole to fit [−1, 1] (its direction is kept), so all
methods move through the same control path as a learned policy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from oralscan.drivers.config import ConfigError, param
from oralscan.drivers.transforms import matrix_from_quat_wxyz
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.observation import DEPTH_MAX, DEPTH_MIN, DEPTH_SHAPE, OBS_SPEC
from oralscan.runtime.workspace import WorkspaceConfig
from oralscan.sim_twin.scanner import SimScannerConfig, intrinsics

__all__ = ["ViewFilterConfig", "ViewFilter", "tcp_pose_from_proprio",
           "view_poses", "relative_action", "voxel_centres"]


@dataclass(frozen=True)
class ViewFilterConfig:
    """Candidate-view checks shared by every baseline."""

    support_lo: tuple[float, float, float] = param(
        (-0.045, -0.04, -0.015), lo=-0.5, hi=0.0, unit="m",
        doc="lower corner of the dental support box for a view's TCP, relative to the dental centre, world axes")
    support_hi: tuple[float, float, float] = param(
        (0.045, 0.04, 0.02), lo=0.0, hi=0.5, unit="m",
        doc="upper corner of the dental support box for a view's TCP, relative to the dental centre, world axes")
    fov_margin: float = param(0.1, lo=0.0, hi=0.9,
                              doc="fraction of the half field of view that must stay clear around the target")
    depth_margin: float = param(0.001, lo=0.0, hi=0.01, unit="m",
                                doc="the target's depth must lie this far inside the valid depth range")
    ik_tol_pos: float = param(0.001, lo=1e-5, hi=0.01, unit="m", doc="IK position tolerance of a feasible view")
    ik_tol_rot: float = param(0.02, lo=1e-4, hi=0.2, unit="rad", doc="IK rotation tolerance of a feasible view")
    ik_max_iters: int = param(60, lo=1, hi=1000, doc="DLS iterations per IK feasibility check")
    max_ik_checks: int = param(6, lo=1, hi=192, doc="candidates tried with IK per plan, best score first")

    def __post_init__(self) -> None:
        for i in range(3):
            if self.support_lo[i] >= self.support_hi[i]:
                raise ConfigError(f"support_lo[{i}] = {self.support_lo[i]} must be < support_hi[{i}] = "
                                  f"{self.support_hi[i]}")


def tcp_pose_from_proprio(proprio: np.ndarray, workspace: WorkspaceConfig) -> np.ndarray:
    """(4, 4) T_world_tcp from the 21-D proprioception (slices 14:17 position relative to the
    dental centre, 17:21 quaternion (w, x, y, z) in world)."""
    p = np.asarray(proprio, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat_wxyz(p[17:21])
    T[:3, 3] = p[14:17] + workspace.centre_array
    return T


def voxel_centres(workspace: WorkspaceConfig, ijk: np.ndarray) -> np.ndarray:
    """(n, 3) m world centres of voxels ``ijk`` (n, 3) int."""
    return workspace.grid_origin + (np.asarray(ijk, dtype=np.float64) + 0.5) * workspace.voxel_size


def view_poses(targets: np.ndarray, view_dirs: np.ndarray, depth, x_hint: np.ndarray,
               tcp_offset: float) -> np.ndarray:
    """TCP poses that look at ``targets`` along ``view_dirs`` from z-depth ``depth``.

    Args:
        targets: (n, 3) m points in world to look at (on the optical axis).
        view_dirs: (n, 3) viewing directions (scanner +z), normalised here.
        depth: scalar or (n,) m, z-depth of the target in the scanner frame.
        x_hint: (3,) the desired scanner x axis (e.g. the current one); the roll about the
            optical axis is the one whose x axis is closest to it (minimal roll change).
        tcp_offset: m, the TCP (scanpoint) along scanner +z.

    Returns:
        (n, 4, 4) T_world_tcp: TCP at ``target + (tcp_offset − depth) · dir``.
    """
    t = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    z = np.asarray(view_dirs, dtype=np.float64).reshape(-1, 3)
    z = z / np.linalg.norm(z, axis=1, keepdims=True)
    h = np.broadcast_to(np.asarray(x_hint, dtype=np.float64), z.shape)
    x = h - np.einsum("ij,ij->i", h, z)[:, None] * z
    norm = np.linalg.norm(x, axis=1)
    bad = norm < 1e-6                   # hint along the view: any perpendicular axis
    if np.any(bad):
        alt = np.where(np.abs(z[bad, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
        x[bad] = alt - np.einsum("ij,ij->i", alt, z[bad])[:, None] * z[bad]
        norm[bad] = np.linalg.norm(x[bad], axis=1)
    x /= norm[:, None]
    y = np.cross(z, x)
    T = np.zeros((len(t), 4, 4))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = x, y, z
    T[:, :3, 3] = t + (tcp_offset - np.asarray(depth, dtype=np.float64).reshape(-1, 1)) * z
    T[:, 3, 3] = 1.0
    return T


def relative_action(T_world_tcp: np.ndarray, T_world_goal: np.ndarray,
                    scale=OBS_SPEC.action_scale) -> np.ndarray:
    """(6,) raw action in [−1, 1] that moves the TCP toward ``T_world_goal`` (4, 4).

    The motion ``T_world_tcp⁻¹ · T_world_goal`` = [R | v] gives (v, log R) in the TCP frame;
    each block is divided by its scale and, if any element exceeds 1, scaled down as a whole.
    Unclamped it is exactly the session's inverse: ``T_world_tcp · [Exp(ω) | v] = T_world_goal``.
    """
    D = np.linalg.inv(np.asarray(T_world_tcp, dtype=np.float64)) @ np.asarray(T_world_goal, dtype=np.float64)
    s = np.asarray(scale, dtype=np.float64)
    a = np.concatenate([D[:3, 3] / s[:3], pin.log3(D[:3, :3]) / s[3:]])
    for blk in (slice(0, 3), slice(3, 6)):
        m = float(np.max(np.abs(a[blk])))
        if m > 1.0:
            a[blk] /= m
    return a


class ViewFilter:
    """The shared checks (module docstring) for one robot and workspace.

    Args:
        workspace: the dental workspace.
        kinematics: the robot model (its own instance: not thread-safe); TCP offset from it.
        cfg: the check settings.
        K: (3, 3) scanner intrinsics (default: the simulated scanner's).
        image_shape: (H, W) pixels.
        depth_range: (min, max) m valid z-depth.
        T_world_base: (4, 4) robot base in world.
    """

    def __init__(self, workspace: WorkspaceConfig, kinematics: Kinematics,
                 cfg: ViewFilterConfig = ViewFilterConfig(), K: np.ndarray | None = None,
                 image_shape: tuple[int, int] = DEPTH_SHAPE,
                 depth_range: tuple[float, float] = (DEPTH_MIN, DEPTH_MAX),
                 T_world_base: np.ndarray = np.eye(4)) -> None:
        self.workspace = workspace
        self.kinematics = kinematics
        self.cfg = cfg
        self.K = intrinsics(SimScannerConfig()) if K is None else np.asarray(K, dtype=np.float64)
        self.image_shape = tuple(int(v) for v in image_shape)
        self.depth_range = (float(depth_range[0]), float(depth_range[1]))
        self.T_world_base = np.asarray(T_world_base, dtype=np.float64)
        self.T_base_world = np.linalg.inv(self.T_world_base)
        self.tcp_offset = float(kinematics.T_scanner_tcp[2, 3])
        self.ik_checks = 0
        """IK feasibility checks run so far (for diagnostics)."""

    def camera_frames(self, T_world_tcp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R (n, 3, 3), origin (n, 3)) of the scanner optical frames of TCP poses (n, 4, 4)."""
        T = np.asarray(T_world_tcp, dtype=np.float64).reshape(-1, 4, 4)
        R = T[:, :3, :3]
        return R, T[:, :3, 3] - self.tcp_offset * R[:, :, 2]

    def in_frustum(self, T_world_tcp: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(n, m) bool: point m inside view n's frustum (FOV with margin, depth with margin).

        Args:
            T_world_tcp: (n, 4, 4) views; points: (m, 3) m in world.
        """
        R, o = self.camera_frames(T_world_tcp)
        P = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        R32 = R.astype(np.float32)
        off = np.einsum("nik,ni->nk", R, o).astype(np.float32)       # o_n in its own camera axes
        # camera coordinate k of point m in view n: Σ_i R[n, i, k] p_m[i] - off[n, k], as (n, m);
        # three broadcast products, not BLAS (a 3-long inner dimension is slow there)
        x, y, z = ((R32[:, 0, k:k + 1] * P[:, 0] + R32[:, 1, k:k + 1] * P[:, 1] + R32[:, 2, k:k + 1] * P[:, 2])
                   - off[:, k:k + 1] for k in range(3))
        return self._visible(x, y, z)

    def _visible(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """bool, same shape as the camera-frame coordinates x, y, z (m); division-free pixel bounds."""
        c = self.cfg
        H, W = self.image_shape
        fx, sk, cu = float(self.K[0, 0]), float(self.K[0, 1]), float(self.K[0, 2] - 0.5 * (W - 1))
        fy, cv = float(self.K[1, 1]), float(self.K[1, 2] - 0.5 * (H - 1))
        ok = (z >= self.depth_range[0] + c.depth_margin) & (z <= self.depth_range[1] - c.depth_margin)
        # |u - centre| <= half_u  <=>  |fx x + s y + (cx - centre) z| <= half_u z   (z > 0)
        half_u = (1.0 - c.fov_margin) * 0.5 * W
        half_v = (1.0 - c.fov_margin) * 0.5 * H
        ok &= np.abs(fx * x + sk * y + cu * z) <= half_u * z
        ok &= np.abs(fy * y + cv * z) <= half_v * z
        return ok

    def geometric_ok(self, T_world_tcp: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """(n,) bool: workspace, support-region, field-of-view and working-distance checks.

        Args:
            T_world_tcp: (n, 4, 4) candidate views; targets: (n, 3) m the point each one looks at.
        """
        T = np.asarray(T_world_tcp, dtype=np.float64).reshape(-1, 4, 4)
        ws, c = self.workspace, self.cfg
        rel = T[:, :3, 3] - ws.centre_array
        ok = np.all((rel >= np.asarray(ws.box_lo)) & (rel <= np.asarray(ws.box_hi)), axis=1)
        ok &= np.linalg.norm(rel, axis=1) <= ws.d_out
        ok &= np.all((rel >= np.asarray(c.support_lo)) & (rel <= np.asarray(c.support_hi)), axis=1)
        R, o = self.camera_frames(T)
        X = np.einsum("nij,ni->nj", R, np.asarray(targets, dtype=np.float64).reshape(-1, 3) - o)
        return ok & self._visible(X[:, 0], X[:, 1], X[:, 2])

    def ik(self, q: np.ndarray, T_world_tcp: np.ndarray) -> tuple[bool, np.ndarray]:
        """(feasible, q_solution (7,) rad): DLS IK from ``q`` (7,) rad to a TCP pose (4, 4)."""
        c = self.cfg
        self.ik_checks += 1
        res = self.kinematics.solve_ik(q, self.T_base_world @ T_world_tcp, tol_pos=c.ik_tol_pos,
                                       tol_rot=c.ik_tol_rot, max_iters=c.ik_max_iters)
        return bool(res.ok), res.q

    def select(self, q: np.ndarray, T_world_tcp: np.ndarray, scores: np.ndarray,
               valid: np.ndarray) -> int | None:
        """Index of the best-scoring valid, IK-feasible candidate, or None.

        Args:
            q: (7,) rad current joints (IK seed).
            T_world_tcp: (n, 4, 4) candidates; scores: (n,); valid: (n,) bool geometric checks.

        Candidates with a score ≤ 0 are never chosen (they gain nothing). Ties keep the
        candidate order (a stable sort), so a plan is deterministic.
        """
        s = np.where(np.asarray(valid, dtype=bool), np.asarray(scores, dtype=np.float64), -np.inf)
        order = np.argsort(-s, kind="stable")
        for i in order[:self.cfg.max_ik_checks]:
            if not s[i] > 0.0:
                return None
            ok, _ = self.ik(q, T_world_tcp[i])
            if ok:
                return int(i)
        return None
