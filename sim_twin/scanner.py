"""The simulated intraoral scanner: a pinhole depth camera ray-cast with open3d.

Image H × W = 120 × 144 (rows × columns) float32 z-depth in metres along the optical axis, NaN
for no return; a return is kept only inside [depth_min, depth_max] = [0.001, 0.022] m. Optical
frame ``scanner``: z along the viewing direction, x right (columns), y down (rows). Pixel (u, v)
(column, row) has its centre on the ray ((u − cx)/fx, (v − cy)/fy, 1).

Field of view: square pixels with ``fx = fy = (W / 2) · mid_range / (fov_width / 2)``, so the
default (fov_width 16 mm at mid_range 11.5 mm) sees 16.0 × 13.3 mm at 11.5 mm (H-FOV 69.6°,
V-FOV 60.2°, f = 103.5 px). Noise model (``noise = true``): Gaussian z-depth noise (σ = 10 µm,
the point stays on its pixel ray) and grazing-angle dropout whose probability rises linearly
from 0 at ``dropout_start_deg`` to 1 at ``max_incidence_deg`` (the angle between the ray and the
surface normal). With ``noise = false`` depth is exact and only returns beyond
``max_incidence_deg`` or from back faces are dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from oralscan.drivers.config import ConfigError, param

__all__ = ["SimScannerConfig", "CameraInfo", "SimScanner", "depth_to_points", "intrinsics"]


@dataclass(frozen=True)
class SimScannerConfig:
    """Simulated scanner optics, range and noise."""

    width: int = param(144, lo=8, hi=4096, unit="px", doc="image columns W")
    height: int = param(120, lo=8, hi=4096, unit="px", doc="image rows H")
    fov_width: float = param(0.016, lo=0.002, hi=0.1, unit="m", doc="width of the field of view at mid_range")
    mid_range: float = param(0.0115, lo=0.001, hi=0.05, unit="m", doc="z-depth at which fov_width is measured")
    depth_min: float = param(0.001, lo=0.0, hi=0.05, unit="m", doc="nearest valid z-depth")
    depth_max: float = param(0.022, lo=0.001, hi=0.1, unit="m", doc="farthest valid z-depth")
    noise: bool = param(True, doc="enable depth noise and grazing-angle dropout")
    depth_noise_sd: float = param(1.0e-5, lo=0.0, hi=1.0e-3, unit="m", doc="sd of the Gaussian z-depth noise")
    dropout_start_deg: float = param(65.0, lo=0.0, hi=90.0, unit="deg", doc="incidence angle where dropout starts (probability 0)")
    max_incidence_deg: float = param(85.0, lo=1.0, hi=90.0, unit="deg", doc="incidence angle beyond which nothing returns (dropout probability 1)")

    def __post_init__(self) -> None:
        if self.depth_min >= self.depth_max:
            raise ConfigError(f"depth_min = {self.depth_min} must be < depth_max = {self.depth_max}")
        if self.dropout_start_deg > self.max_incidence_deg:
            raise ConfigError(f"dropout_start_deg = {self.dropout_start_deg} must be <= "
                              f"max_incidence_deg = {self.max_incidence_deg}")


def intrinsics(cfg: SimScannerConfig) -> np.ndarray:
    """(3, 3) pinhole matrix K (pixels) for ``cfg``: square pixels, principal point at the
    image centre ((W − 1)/2, (H − 1)/2)."""
    f = 0.5 * cfg.width * cfg.mid_range / (0.5 * cfg.fov_width)
    return np.array([[f, 0.0, 0.5 * (cfg.width - 1)],
                     [0.0, f, 0.5 * (cfg.height - 1)],
                     [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class CameraInfo:
    """What a ``sensor_msgs/CameraInfo`` carries for this scanner (no distortion).

    Attributes:
        width, height: image size (px); K: (3, 3) intrinsics; frame_id: optical frame name;
        depth_min, depth_max: valid z-depth range (m).
    """

    width: int
    height: int
    K: np.ndarray
    frame_id: str
    depth_min: float
    depth_max: float

    @property
    def distortion_model(self) -> str:
        return "plumb_bob"

    @property
    def D(self) -> np.ndarray:
        """(5,) zeros: the simulated optics have no distortion."""
        return np.zeros(5)


def depth_to_points(depth: np.ndarray, K: np.ndarray, return_pixels: bool = False):
    """Back-project the finite pixels of a z-depth image.

    Args:
        depth: (H, W) float m, NaN for no return. K: (3, 3) intrinsics.
        return_pixels: also return the (P, 2) int (row, column) of each point.

    Returns:
        (P, 3) float64 points in the optical frame (row-major pixel order)[, (P, 2) pixels].
    """
    depth = np.asarray(depth)
    rows, cols = np.nonzero(np.isfinite(depth))
    z = depth[rows, cols].astype(np.float64)
    x = (cols - K[0, 2]) / K[0, 0] * z
    y = (rows - K[1, 2]) / K[1, 1] * z
    pts = np.stack([x, y, z], axis=-1)
    if return_pixels:
        return pts, np.stack([rows, cols], axis=-1)
    return pts


class SimScanner:
    """Ray-cast depth frames of one triangle mesh (the jaw in the world frame).

    Usage::

        scanner = SimScanner(SimScannerConfig())
        scanner.set_mesh(jaw.vertices, jaw.faces)          # world = jaw frame here
        depth = scanner.render(T_world_scanner, rng)        # (120, 144) float32, NaN = none
    """

    def __init__(self, config: SimScannerConfig | None = None) -> None:
        self.config = config or SimScannerConfig()
        self.K = intrinsics(self.config)
        c = self.config
        u, v = np.meshgrid(np.arange(c.width), np.arange(c.height))
        self._rays_cam = np.stack([(u - self.K[0, 2]) / self.K[0, 0],
                                   (v - self.K[1, 2]) / self.K[1, 1],
                                   np.ones_like(u, dtype=np.float64)], axis=-1).reshape(-1, 3)
        self._inv_norm = 1.0 / np.linalg.norm(self._rays_cam, axis=1)
        self._scene: o3d.t.geometry.RaycastingScene | None = None
        self._cos_max = math.cos(math.radians(c.max_incidence_deg))
        self._cos_start = math.cos(math.radians(c.dropout_start_deg))

    @property
    def camera_info(self) -> CameraInfo:
        c = self.config
        return CameraInfo(c.width, c.height, self.K.copy(), "scanner", c.depth_min, c.depth_max)

    def set_mesh(self, vertices_world: np.ndarray, faces: np.ndarray) -> None:
        """Replace the scene by one mesh: vertices (N, 3) m in world, faces (M, 3) int."""
        v = np.ascontiguousarray(vertices_world, dtype=np.float32)
        f = np.ascontiguousarray(faces, dtype=np.uint32)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise ValueError(f"vertices_world must be (N, 3) with N > 0, got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or int(f.max()) >= len(v):
            raise ValueError(f"faces must be (M, 3) indices into {len(v)} vertices")
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
        self._scene = scene

    def render(self, T_world_scanner: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """One depth frame seen from ``T_world_scanner`` (4, 4).

        Args:
            rng: source of the noise and dropout draws (a fresh default_rng() if None and
                noise is on).

        Returns:
            (H, W) float32 z-depth in metres, NaN where nothing valid returned.
        """
        if self._scene is None:
            raise RuntimeError("SimScanner.render called before set_mesh")
        c = self.config
        T = np.asarray(T_world_scanner, dtype=np.float64)
        R, o = T[:3, :3], T[:3, 3]
        d_world = self._rays_cam @ R.T
        rays = np.empty((len(d_world), 6), dtype=np.float32)
        rays[:, :3] = o
        rays[:, 3:] = d_world
        hit = self._scene.cast_rays(o3d.core.Tensor(rays))
        z = hit["t_hit"].numpy().astype(np.float64)       # = z-depth: ray z component is 1
        normal = hit["primitive_normals"].numpy().astype(np.float64)
        cos_inc = -np.einsum("ij,ij->i", normal, d_world) * self._inv_norm
        valid = np.isfinite(z) & (cos_inc > self._cos_max)   # front faces within the max angle
        if c.noise:
            rng = rng if rng is not None else np.random.default_rng()
            ramp = (self._cos_start - cos_inc) / max(self._cos_start - self._cos_max, 1e-12)
            p_drop = np.clip(ramp, 0.0, 1.0)
            valid &= rng.random(len(z)) >= p_drop
            z = z + c.depth_noise_sd * rng.standard_normal(len(z))
        valid &= (z >= c.depth_min) & (z <= c.depth_max)
        depth = np.where(valid, z, np.nan).astype(np.float32)
        return depth.reshape(c.height, c.width)
