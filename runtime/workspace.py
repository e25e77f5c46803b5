"""The dental workspace: where the memory grid sits and where the scanner may go.

All positions are in the ``world`` frame, metres. The memory grid is axis-aligned with
``world`` and centred on ``centre`` (the jaw's dental centre in world). The TCP box is given
relative to ``centre`` in world axes; ``d_out`` is the paper's scanpoint-out radius around the
dental centre. A target TCP position is clamped to the box and then to the ``d_out`` ball
(see :func:`clamp_to_workspace`); because the box contains the centre and is convex, scaling a
point toward the centre keeps it inside the box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oralscan.drivers.config import param

__all__ = ["WorkspaceConfig", "clamp_to_workspace"]


@dataclass(frozen=True)
class WorkspaceConfig:
    """Workspace geometry (defaults: the paper's 51 × 55 × 30 grid of 2 mm voxels, d_out 0.08 m)."""

    centre: tuple[float, float, float] = param(
        (0.45, 0.0, 0.2), lo=-2.0, hi=2.0, unit="m",
        doc="dental centre (centre of the crowns' bounding box) in world; the memory grid's centre")
    grid_shape: tuple[int, int, int] = param(
        (51, 55, 30), lo=1, hi=512, doc="memory grid voxel counts along world x, y, z")
    voxel_size: float = param(0.002, lo=1e-4, hi=0.02, unit="m", doc="memory voxel edge length")
    box_lo: tuple[float, float, float] = param(
        (-0.051, -0.055, -0.03), lo=-0.5, hi=0.0, unit="m",
        doc="lower corner of the allowed TCP box, relative to centre, world axes")
    box_hi: tuple[float, float, float] = param(
        (0.051, 0.055, 0.03), lo=0.0, hi=0.5, unit="m",
        doc="upper corner of the allowed TCP box, relative to centre, world axes")
    d_out: float = param(0.08, lo=0.001, hi=0.5, unit="m",
                         doc="largest allowed TCP distance from the dental centre (paper: 0.08 m)")

    @property
    def centre_array(self) -> np.ndarray:
        """(3,) m, the dental centre in world."""
        return np.asarray(self.centre, dtype=np.float64)

    @property
    def grid_origin(self) -> np.ndarray:
        """(3,) m, world position of the grid's minimum corner (corner of voxel (0, 0, 0))."""
        extent = np.asarray(self.grid_shape, dtype=np.float64) * self.voxel_size
        return self.centre_array - 0.5 * extent


def clamp_to_workspace(p_world: np.ndarray, ws: WorkspaceConfig) -> tuple[np.ndarray, bool, bool]:
    """Clamp a TCP position to the workspace box, then to the ``d_out`` ball.

    Args:
        p_world: (3,) m, TCP position in world.
        ws: the workspace.

    Returns:
        (p_clamped (3,) m in world, clamped_by_box, clamped_by_ball).
    """
    c = ws.centre_array
    rel = np.asarray(p_world, dtype=np.float64) - c
    boxed = np.clip(rel, ws.box_lo, ws.box_hi)
    by_box = bool(np.any(boxed != rel))
    r = float(np.linalg.norm(boxed))
    by_ball = r > ws.d_out
    if by_ball:
        boxed = boxed * (ws.d_out / r)
    return c + boxed, by_box, by_ball
