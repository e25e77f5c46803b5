"""Configuration of ``oralscan-calibrate`` (one TOML file, every section optional) and the phantom.

Sections: top-level ``robot_id`` / ``scanner_id`` (written into the calibration file) ·
``[phantom]`` the reference phantom's mesh and where it sits in the robot base · ``[plan]``
(:class:`~oralscan.calibration.plan.PlanConfig`) · ``[collect]``
(:class:`~oralscan.calibration.collect.CollectConfig`) · ``[solve]`` the solver, with
``[solve.handeye]``, ``[solve.views]`` and ``[solve.refine]`` · ``[verify]`` the acceptance
bounds of ``verify``. The motion path's own settings (control, trajectory, safety, workspace,
bus) come from the runtime config, so the calibration moves exactly as the runtime would.

Defaults fit the twin: the phantom is the twin's jaw placed with its dental centre at
(0.5, 0.0, 0.2) m in base, unrotated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from oralscan.drivers.config import ConfigError, load_toml, param
from oralscan.drivers.transforms import make_pose, matrix_from_quat_wxyz

from .collect import CollectConfig
from .handeye import METHODS, HandEyeConfig
from .plan import PlanConfig
from .refine import RefineConfig
from .views import Phantom, ViewRegistrationConfig

__all__ = ["PhantomConfig", "SolveConfig", "VerifyConfig", "CalibrateConfig",
           "load_calibrate_config", "load_phantom"]


@dataclass(frozen=True)
class PhantomConfig:
    """The reference phantom (section ``phantom``)."""

    mesh: str = param("", doc="phantom mesh file (PLY, STL, OBJ, OFF, GLTF) in the phantom frame, "
                              "+z up; empty: the mesh recorded by the collect run")
    mesh_scale: float = param(1.0, lo=1e-6, hi=1e3,
                              doc="mesh coordinates × this = metres (0.001 for a mesh in mm)")
    position: tuple[float, float, float] = param(
        (0.5, 0.0, 0.2), lo=-10.0, hi=10.0, unit="m", doc="phantom frame origin in the robot base")
    quaternion_wxyz: tuple[float, float, float, float] = param(
        (1.0, 0.0, 0.0, 0.0), lo=-1.0, hi=1.0,
        doc="phantom frame orientation in the robot base, unit quaternion (w, x, y, z)")
    n_samples: int = param(100_000, lo=1000, hi=10_000_000,
                           doc="surface samples of the ICP target")

    def __post_init__(self) -> None:
        norm = math.sqrt(sum(c * c for c in self.quaternion_wxyz))
        if abs(norm - 1.0) > 1e-6:
            raise ValueError(f"quaternion_wxyz = {list(self.quaternion_wxyz)} is not a unit "
                             f"quaternion (norm {norm:.9g})")

    @property
    def T_base_phantom(self) -> np.ndarray:
        """(4, 4) the phantom's pose in base, m."""
        return make_pose(matrix_from_quat_wxyz(np.array(self.quaternion_wxyz)), np.array(self.position))


@dataclass(frozen=True)
class SolveConfig:
    """How ``solve`` turns a recording into X (section ``solve``)."""

    method: str = param("park_martin", choices=METHODS, doc="AX = XB solver before the refinement")
    max_frames_per_view: int = param(3, lo=1, hi=100,
                                     doc="depth frames of one view used (their points concatenated)")
    max_view_speed: float = param(0.01, lo=1e-5, hi=1.0, unit="rad/s",
                                  doc="a view whose measured joint speed exceeded this is left out")
    max_view_spread: float = param(1e-4, lo=1e-7, hi=0.1, unit="rad",
                                   doc="a view whose measured joints moved more than this is left out")
    handeye: HandEyeConfig = param(default_factory=HandEyeConfig, doc="degenerate-motion checks")
    views: ViewRegistrationConfig = param(default_factory=ViewRegistrationConfig,
                                          doc="per-view ICP registration to the phantom")
    refine: RefineConfig = param(default_factory=RefineConfig, doc="joint ICP refinement")


@dataclass(frozen=True)
class VerifyConfig:
    """When ``verify`` accepts a calibration on fresh views (section ``verify``)."""

    max_translation: float = param(1e-4, lo=1e-7, hi=0.05, unit="m",
                                   doc="largest accepted median disagreement of a view's own X "
                                       "with the calibration, translation")
    max_rotation: float = param(math.radians(0.05), lo=1e-7, hi=0.5, unit="rad",
                                doc="largest accepted median disagreement, rotation")
    inlier_distance: float = param(5e-4, lo=1e-6, hi=0.01, unit="m",
                                   doc="surface distance within which a point counts in the "
                                       "per-view RMS under the calibration")


@dataclass(frozen=True)
class CalibrateConfig:
    """Everything ``oralscan-calibrate`` reads from its TOML file."""

    robot_id: str = param("fr3", doc="identifier of the robot arm, written into the calibration")
    scanner_id: str = param("intraoral-scanner", doc="identifier of the scanner, written into "
                                                     "the calibration")
    phantom: PhantomConfig = param(default_factory=PhantomConfig, doc="reference phantom")
    plan: PlanConfig = param(default_factory=PlanConfig, doc="calibration views")
    collect: CollectConfig = param(default_factory=CollectConfig, doc="settle and capture")
    solve: SolveConfig = param(default_factory=SolveConfig, doc="solver")
    verify: VerifyConfig = param(default_factory=VerifyConfig, doc="verification bounds")

    def __post_init__(self) -> None:
        for name in ("robot_id", "scanner_id"):
            if not getattr(self, name).strip():
                raise ValueError(f"{name} must not be empty")


def load_calibrate_config(path: str | Path | None) -> CalibrateConfig:
    """The tool's config from ``path`` (None: all defaults). Raises ConfigError naming the key."""
    return CalibrateConfig() if path is None else load_toml(CalibrateConfig, path)


def load_phantom(path: str | Path, scale: float = 1.0, n_samples: int = 100_000) -> Phantom:
    """Read a phantom mesh file (open3d) and scale it to metres.

    Raises:
        ConfigError: the file is missing, unreadable or holds no triangles (names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"phantom mesh {path} does not exist")
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise ConfigError(f"phantom mesh {path} has no triangles (not a mesh file open3d reads?)")
    mesh.scale(scale, center=np.zeros(3))
    return Phantom(mesh, n_samples=n_samples)
