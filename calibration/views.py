"""Per-view registration of depth points to the reference phantom → scanner-in-phantom poses.

Each calibration view gives the scanner's points ``(P, 3)`` m in the scanner frame. A coarse pose
guess ``T_phantom_scanner ≈ inv(T_base_phantom) · FK(q) · X_nominal`` places them near the
phantom; open3d point-to-plane ICP (coarse-to-fine correspondence distances) against a dense
normal-carrying sample of the phantom mesh refines the pose. Quality is then measured against
the exact mesh surface (open3d ``RaycastingScene`` closest points), not the sample:

- ``fitness``: fraction of the view's points within ``inlier_distance`` of the surface;
- ``rmse``: RMS point-to-surface distance (m) of those inliers;
- ``normal_spread``: smallest eigenvalue of the inlier normals' scatter matrix (0 for a flat
  patch, whose in-plane position ICP cannot fix).

A view that falls short on any of these, or has too few points, is rejected with a reason; its
pose must not enter AX = XB.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import open3d as o3d

from oralscan.drivers.config import param

from .handeye import invert_pose

__all__ = ["Phantom", "ViewRegistrationConfig", "ViewRegistration", "register_view",
           "register_views", "coarse_guesses"]


class Phantom:
    """The reference phantom: its mesh (phantom frame, m), a dense sample with normals for ICP,
    and a raycasting scene for exact closest points and normals on the surface."""

    def __init__(self, mesh: o3d.geometry.TriangleMesh, n_samples: int = 100_000, seed: int = 0):
        """Args:
            mesh: triangle mesh in the phantom frame, metres (at least one triangle).
            n_samples: points sampled uniformly on the surface for open3d ICP targets.
            seed: sampling seed (reproducible registration).
        """
        if len(mesh.triangles) == 0:
            raise ValueError("phantom mesh has no triangles")
        if n_samples < 1000:
            raise ValueError(f"phantom n_samples = {n_samples} is too few: need >= 1000")
        self.mesh = o3d.geometry.TriangleMesh(mesh)
        self.mesh.compute_triangle_normals()
        o3d.utility.random.seed(seed)
        self.samples = self.mesh.sample_points_uniformly(n_samples, use_triangle_normal=True)
        self._xyz = np.asarray(self.samples.points)
        self._normals = np.asarray(self.samples.normals)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(self.mesh))

    def crop(self, points: np.ndarray, margin: float) -> o3d.geometry.PointCloud:
        """The surface samples (with normals) within ``margin`` (m) of the bounding sphere of
        ``points: (P, 3)`` (phantom frame): a small ICP target whose search tree builds fast."""
        centre = points.mean(axis=0)
        radius = float(np.linalg.norm(points - centre, axis=1).max()) + margin
        near = np.einsum("ki,ki->k", self._xyz - centre, self._xyz - centre) <= radius * radius
        target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self._xyz[near]))
        target.normals = o3d.utility.Vector3dVector(self._normals[near])
        return target

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest surface points and their face normals for ``points: (P, 3)`` m (phantom frame).

        Returns:
            (closest (P, 3) m, unit normals (P, 3)), float64.
        """
        query = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
        ans = self._scene.compute_closest_points(query)
        return (ans["points"].numpy().astype(np.float64),
                ans["primitive_normals"].numpy().astype(np.float64))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Ray parameter of the first hit (P,) for rays ``origins + t · directions`` (phantom
        frame, (P, 3) each); ``inf`` where a ray misses."""
        rays = np.hstack([origins, directions]).astype(np.float32)
        ans = self._scene.cast_rays(o3d.core.Tensor(rays))
        return ans["t_hit"].numpy().astype(np.float64)


@dataclass(frozen=True)
class ViewRegistrationConfig:
    """ICP schedule and acceptance thresholds for one view's registration to the phantom."""

    correspondence_distances: tuple[float, ...] = param(
        (5e-3, 1.5e-3, 5e-4), lo=1e-5, hi=0.05, unit="m",
        doc="max correspondence distance of each coarse-to-fine ICP stage; the first must "
            "exceed the coarse guess's error")
    iterations_per_stage: int = param(40, lo=1, hi=1000, doc="ICP iterations in each stage")
    inlier_distance: float = param(3e-4, lo=1e-6, hi=0.01, unit="m",
                                   doc="a registered point within this distance of the phantom "
                                       "surface is an inlier (fitness, rmse)")
    min_points: int = param(300, lo=6, hi=10_000_000,
                            doc="a view with fewer valid points is rejected")
    min_fitness: float = param(0.85, lo=0.0, hi=1.0,
                               doc="reject a view whose inlier fraction is lower")
    max_rmse: float = param(1e-4, lo=1e-7, hi=0.01, unit="m",
                            doc="reject a view whose inlier RMS surface distance is larger")
    min_normal_spread: float = param(2e-3, lo=0.0, hi=1.0 / 3.0,
                                     doc="reject a view whose surface is this flat (smallest "
                                         "eigenvalue of the normals' scatter matrix)")


@dataclass(frozen=True)
class ViewRegistration:
    """One view's registration result.

    Attributes:
        T_phantom_scanner: (4, 4) registered scanner pose in the phantom frame.
        fitness: inlier fraction in [0, 1].
        rmse: RMS surface distance of inliers, m.
        normal_spread: smallest eigenvalue of the inlier normals' scatter matrix.
        n_points: valid points in the view.
        accepted: whether the pose may be used for AX = XB.
        reason: why it was rejected ("" when accepted).
    """

    T_phantom_scanner: np.ndarray
    fitness: float
    rmse: float
    normal_spread: float
    n_points: int
    accepted: bool
    reason: str


def _valid_points(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"view points must be (P, 3) metres, got shape {pts.shape}")
    return pts[np.isfinite(pts).all(axis=1)]


def register_view(points: np.ndarray, phantom: Phantom, T_phantom_scanner_guess: np.ndarray,
                  config: ViewRegistrationConfig = ViewRegistrationConfig()) -> ViewRegistration:
    """Register one view to the phantom.

    Args:
        points: (P, 3) m, scanner frame (rows with NaN are dropped).
        phantom: the reference phantom.
        T_phantom_scanner_guess: (4, 4) coarse scanner pose in the phantom frame.
        config: ICP schedule and acceptance thresholds.

    Returns:
        ViewRegistration (``accepted`` False with a reason for a poor view).
    """
    pts = _valid_points(points)
    guess = np.asarray(T_phantom_scanner_guess, dtype=float)
    if guess.shape != (4, 4) or not np.all(np.isfinite(guess)):
        raise ValueError(f"T_phantom_scanner_guess must be a finite (4, 4) pose, got {guess.shape}")
    n = len(pts)
    if n < config.min_points:
        return ViewRegistration(guess, 0.0, float("inf"), 0.0, n, False,
                                f"only {n} valid points (need {config.min_points})")
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    T = guess.copy()
    estimator = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    for dist in config.correspondence_distances:  # target cropped with room to move in a stage
        criteria = o3d.pipelines.registration.ICPConvergenceCriteria(
            relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=config.iterations_per_stage)
        result = o3d.pipelines.registration.registration_icp(
            source, phantom.crop(pts @ T[:3, :3].T + T[:3, 3], 1.5 * dist), dist, T, estimator,
            criteria)
        T = np.asarray(result.transformation, dtype=float)
    world = pts @ T[:3, :3].T + T[:3, 3]
    closest, normals = phantom.closest(world)
    surface_dist = np.linalg.norm(world - closest, axis=1)
    inl = surface_dist <= config.inlier_distance
    fitness = float(inl.mean())
    rmse = float(np.sqrt(np.mean(surface_dist[inl] ** 2))) if inl.any() else float("inf")
    spread = float(np.linalg.eigvalsh(normals[inl].T @ normals[inl] / inl.sum())[0]) if inl.any() else 0.0
    reason = ""
    if fitness < config.min_fitness:
        reason = (f"fitness {fitness:.2f} < {config.min_fitness:.2f}: only {inl.sum()} of {n} "
                  f"points lie within {config.inlier_distance * 1e3:.2f} mm of the phantom "
                  f"(view misses the phantom or the coarse guess is too far off)")
    elif rmse > config.max_rmse:
        reason = (f"rmse {rmse * 1e6:.1f} µm > {config.max_rmse * 1e6:.1f} µm: the points do not "
                  f"fit the phantom surface (misregistered, or not this phantom)")
    elif spread < config.min_normal_spread:
        reason = (f"surface too flat (normal spread {spread:.1e} < {config.min_normal_spread:.1e}): "
                  f"the view cannot fix the in-plane position; aim at a curved part of the phantom")
    return ViewRegistration(T, fitness, rmse, spread, n, reason == "", reason)


def register_views(points: Sequence[np.ndarray], phantom: Phantom,
                   guesses: Sequence[np.ndarray] | np.ndarray,
                   config: ViewRegistrationConfig = ViewRegistrationConfig()) -> list[ViewRegistration]:
    """:func:`register_view` for every view; ``points[i]`` (P_i, 3) m, ``guesses`` (N, 4, 4)."""
    if len(points) != len(guesses):
        raise ValueError(f"{len(points)} views but {len(guesses)} pose guesses")
    return [register_view(p, phantom, g, config) for p, g in zip(points, guesses)]


def coarse_guesses(T_base_flange: Sequence[np.ndarray] | np.ndarray,
                   T_flange_scanner_nominal: np.ndarray,
                   T_base_phantom: np.ndarray) -> np.ndarray:
    """Coarse scanner-in-phantom poses (N, 4, 4): ``inv(T_base_phantom) · F_i · X_nominal``."""
    F = np.asarray(T_base_flange, dtype=float)
    return np.einsum("ij,njk,kl->nil", invert_pose(np.asarray(T_base_phantom, dtype=float)), F,
                     np.asarray(T_flange_scanner_nominal, dtype=float))
