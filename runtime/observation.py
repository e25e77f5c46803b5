"""The policy's observation: depth-frame contract, the 21-D proprioception vector, the spec.

Depth frames (the scanner's output): ``depth`` (H, W) = (120, 144) float32, metres of z-depth
along the scanner's optical axis, NaN = no return, valid range 0.001–0.022 m. Pixel (row v,
column u) has its centre at image coordinates (u, v) (OpenCV convention): a point
``X_s = (x, y, z)`` in the ``scanner`` frame images at ``u = K[0,0]·x/z + K[0,1]·y/z + K[0,2]``,
``v = K[1,1]·y/z + K[1,2]``.

Proprioception (21,) float32, in this order (:data:`PROPRIO_LAYOUT`):

====== ===== ===============================================================================
slice  size  meaning
====== ===== ===============================================================================
0:7    7     joint positions q, rad
7:14   7     joint velocities dq, rad/s
14:17  3     TCP (scanpoint) position minus the workspace centre, world axes, m
17:21  4     TCP orientation in world, unit quaternion (w, x, y, z), w ≥ 0
====== ===== ===============================================================================

The memory tensor is (3, 51, 55, 30) float32 one-hot over (unknown, free, occupied) along world
(x, y, z) (:mod:`oralscan.runtime.memory`). :data:`OBS_SPEC` is what an ONNX policy's metadata
must match (:mod:`oralscan.runtime.policy`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oralscan.drivers.transforms import quat_wxyz_from_matrix

__all__ = [
    "DEPTH_SHAPE", "DEPTH_MIN", "DEPTH_MAX", "DepthError", "DepthFrame", "check_depth",
    "check_intrinsics", "PROPRIO_LAYOUT", "PROPRIO_DIM", "ObservationSpec", "OBS_SPEC",
    "build_proprio",
]

DEPTH_SHAPE: tuple[int, int] = (120, 144)
"""(H, W) rows × columns of every depth frame."""
DEPTH_MIN: float = 0.001
"""m, nearest valid z-depth."""
DEPTH_MAX: float = 0.022
"""m, farthest valid z-depth."""

PROPRIO_LAYOUT: tuple[tuple[str, int], ...] = (
    ("q_rad", 7), ("dq_rad_s", 7), ("tcp_pos_rel_centre_world_m", 3), ("tcp_quat_wxyz_world", 4))
"""(name, size) of each block of the proprioception vector, in order."""
PROPRIO_DIM: int = sum(n for _, n in PROPRIO_LAYOUT)


class DepthError(ValueError):
    """A depth frame or its intrinsics are malformed (shape, dtype, ±inf, negative depth)."""


@dataclass(frozen=True)
class DepthFrame:
    """One depth image with its capture stamp.

    Attributes:
        stamp_ns: capture time, int ns (the clock of the joint states).
        depth: (H, W) float32 m z-depth, NaN = no return.
        K: (3, 3) pinhole intrinsics, pixels.
    """

    stamp_ns: int
    depth: np.ndarray
    K: np.ndarray


def check_intrinsics(K: np.ndarray) -> np.ndarray:
    """Validate a pinhole matrix: (3, 3) finite, upper triangular, fx, fy > 0, K[2,2] = 1.

    Returns:
        K as (3, 3) float64. Raises :class:`DepthError` otherwise.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise DepthError(f"intrinsics must be a finite (3, 3) matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise DepthError(f"intrinsics must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                         f"got {K.tolist()}")
    return K


def check_depth(depth: np.ndarray, shape: tuple[int, int] = DEPTH_SHAPE) -> np.ndarray:
    """Validate a depth image: ``shape``, float32, no ±inf, no negative values (NaN allowed).

    Finite values outside [DEPTH_MIN, DEPTH_MAX] are legal input but carry no evidence: the
    memory ignores them and counts them.

    Returns:
        depth as a C-contiguous float32 array. Raises :class:`DepthError` otherwise.
    """
    if not isinstance(depth, np.ndarray):
        raise DepthError(f"depth must be a numpy array, got {type(depth).__name__}")
    if depth.shape != tuple(shape):
        raise DepthError(f"depth has shape {depth.shape}, expected {tuple(shape)}")
    if depth.dtype != np.float32:
        raise DepthError(f"depth has dtype {depth.dtype}, expected float32 (metres)")
    if np.isinf(depth).any():
        raise DepthError(f"depth holds {int(np.isinf(depth).sum())} infinite values (NaN = no return)")
    if (depth < 0).any():
        raise DepthError(f"depth holds {int((depth < 0).sum())} negative values, min {np.nanmin(depth)} m")
    return np.ascontiguousarray(depth)


@dataclass(frozen=True)
class ObservationSpec:
    """What the runtime feeds a policy and expects back (the contract an ONNX file must declare)."""

    grid_shape: tuple[int, int, int] = (51, 55, 30)
    voxel_size: float = 0.002
    channels: tuple[str, ...] = ("unknown", "free", "occupied")
    proprio_layout: tuple[tuple[str, int], ...] = PROPRIO_LAYOUT
    action_dim: int = 6
    action_scale: tuple[float, ...] = (0.01, 0.01, 0.01, 0.04, 0.04, 0.04)
    action_frame: str = "tcp"

    @property
    def memory_shape(self) -> tuple[int, int, int, int]:
        """(C, nx, ny, nz) of the memory tensor."""
        return (len(self.channels), *self.grid_shape)

    @property
    def proprio_dim(self) -> int:
        """Length of the proprioception vector."""
        return sum(n for _, n in self.proprio_layout)


OBS_SPEC = ObservationSpec()
"""The one observation spec of this project (docs/architecture.md, "Observation and policy I/O")."""


def build_proprio(q: np.ndarray, dq: np.ndarray, T_world_tcp: np.ndarray,
                  centre_world: np.ndarray) -> np.ndarray:
    """The 21-D proprioception vector (layout in the module docstring).

    Args:
        q: (7,) rad joint positions.
        dq: (7,) rad/s joint velocities.
        T_world_tcp: (4, 4) TCP pose in world.
        centre_world: (3,) m workspace (dental) centre in world.

    Returns:
        (21,) float32. Raises ValueError for wrong shapes or non-finite input.
    """
    q = np.asarray(q, dtype=np.float64)
    dq = np.asarray(dq, dtype=np.float64)
    T = np.asarray(T_world_tcp, dtype=np.float64)
    c = np.asarray(centre_world, dtype=np.float64)
    if q.shape != (7,) or dq.shape != (7,) or T.shape != (4, 4) or c.shape != (3,):
        raise ValueError(f"build_proprio: shapes q {q.shape}, dq {dq.shape}, T {T.shape}, "
                         f"centre {c.shape}; expected (7,), (7,), (4, 4), (3,)")
    out = np.concatenate([q, dq, T[:3, 3] - c, quat_wxyz_from_matrix(T[:3, :3])])
    if not np.all(np.isfinite(out)):
        raise ValueError(f"build_proprio: non-finite proprioception {out.tolist()}")
    return out.astype(np.float32)
