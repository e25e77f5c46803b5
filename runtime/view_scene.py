"""Geometry of the operator view (``oralscan-view``): frustum, voxels, cloud colours — numpy only.

The live view (:mod:`oralscan.runtime.live_view`) turns bus messages into Foxglove scene content
with these functions; none of them touches the bus or the WebSocket, so each is tested alone. The
runtime's perception worker uses :func:`memory_voxel_indices` for its ``MemoryVoxels`` message.

- :func:`frustum_segments`: the scanner's viewing frustum between the near and far working
  distances, as line segments in the ``scanner`` optical frame (z along the view, x right, y down).
- :func:`memory_voxel_indices` (with :func:`oralscan.runtime.memory.frontier_mask`): the memory's *occupied* and *frontier*
  voxels from its voxel states (``TriStateMemory.states()``). The paper says "the boundary between
  occupied and unknown regions implicitly encodes the unexplored frontiers" and
  ``runtime/memory.py`` defines no frontier set of its own, so the frontier here is the boundary
  of the explored free space: **unknown voxels with a free 6-neighbour** — space next to what the
  scanner has seen through that no line of sight has reached yet (the same set as the
  volumetric NBV baseline's candidates). Unknown voxels that border only occupied
  ones (inside the teeth, behind every scanned surface) never become known, so they are not
  frontier.
- :func:`evenly`: an even subsample of a voxel list, to cap the cubes the view draws.
- :func:`point_density`: per cloud point, how many cloud points share its voxel (observation
  density: a voxel seen from more directions and distances fills more of its 0.25 mm cells).
- :func:`nearest_tooth_coverage`: per cloud point, the coverage of the nearest tooth centroid
  (twin: ``ToothCoverage``), NaN farther than ``max_distance`` from every centroid.
- :func:`colour_ramp`: values in [0, 1] → RGBA bytes (red → yellow → green; NaN → grey).
"""

from __future__ import annotations

import numpy as np

from oralscan.runtime.memory import OCCUPIED, frontier_mask
from oralscan.runtime.workspace import WorkspaceConfig

__all__ = ["frustum_segments", "memory_voxel_indices", "evenly", "voxel_indices",
           "point_density", "nearest_tooth_coverage", "colour_ramp", "NO_VALUE_RGBA"]

NO_VALUE_RGBA = (150, 150, 150, 255)
"""Colour of a point without a value (no tooth near it)."""

_RAMP = np.array([[215, 48, 39], [254, 224, 139], [26, 152, 80]], dtype=np.float64)  # red, yellow, green


def frustum_segments(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """Line segments of the viewing frustum in the ``scanner`` optical frame.

    Args:
        K: (3, 3) intrinsics, px. width, height: image size, px.
        near, far: z-depths of the working range, m (0 < near < far).

    Returns:
        (16, 2, 3) float64 m: the near rectangle (4), the far rectangle (4), the 4 edges joining
        them and 4 rays from the optical centre to the near corners.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not (0.0 < near < far):
        raise ValueError(f"frustum needs K (3, 3) and 0 < near < far, got {K.shape}, {near}, {far}")
    corners_px = np.array([[0.0, 0.0, 1.0], [width, 0.0, 1.0], [width, height, 1.0], [0.0, height, 1.0]])
    rays = corners_px @ np.linalg.inv(K).T            # (4, 3), z = 1
    n, f = rays * near, rays * far
    nxt = [1, 2, 3, 0]
    segs = [(n[i], n[nxt[i]]) for i in range(4)] + [(f[i], f[nxt[i]]) for i in range(4)]
    segs += [(n[i], f[i]) for i in range(4)] + [(np.zeros(3), n[i]) for i in range(4)]
    return np.asarray(segs, dtype=np.float64)


def voxel_indices(points: np.ndarray, ws: WorkspaceConfig) -> tuple[np.ndarray, np.ndarray]:
    """Voxel (i, j, k) of each point and whether it lies inside the grid.

    Args:
        points: (N, 3) m in world.
    Returns:
        ``(ijk (N, 3) int64, inside (N,) bool)``.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ijk = np.floor((P - ws.grid_origin) / ws.voxel_size).astype(np.int64)
    inside = np.all((ijk >= 0) & (ijk < np.asarray(ws.grid_shape)), axis=1)
    return ijk, inside


def memory_voxel_indices(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(occupied (n,) uint32, frontier (m,) uint32)``: ascending flat C-order indices
    ``(i·ny + j)·nz + k`` of the occupied and the frontier voxels of states (nx, ny, nz) uint8."""
    st = np.asarray(states)
    if st.ndim != 3 or st.size >= 2**32:
        raise ValueError(f"states must be a (nx, ny, nz) grid of < 2^32 voxels, got shape {st.shape}")
    occupied = np.flatnonzero(st == OCCUPIED).astype(np.uint32)
    frontier = np.flatnonzero(frontier_mask(st)).astype(np.uint32)
    return occupied, frontier


def evenly(values: np.ndarray, cap: int) -> np.ndarray:
    """``values`` (n, ...) when n <= ``cap``, else every ⌈n / cap⌉-th row (at most ``cap`` rows)."""
    if len(values) <= cap:
        return values
    return values[::int(np.ceil(len(values) / cap))]


def point_density(points: np.ndarray, ws: WorkspaceConfig) -> np.ndarray:
    """(N,) float32: for each point (N, 3) m, the number of points in its voxel (0 outside the grid)."""
    ijk, inside = voxel_indices(points, ws)
    out = np.zeros(len(ijk), dtype=np.float32)
    if inside.any():
        shape = np.asarray(ws.grid_shape, dtype=np.int64)
        flat = (ijk[inside, 0] * shape[1] + ijk[inside, 1]) * shape[2] + ijk[inside, 2]
        _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
        out[inside] = counts[inverse.reshape(-1)]
    return out


def nearest_tooth_coverage(points: np.ndarray, centroids: np.ndarray, coverage: np.ndarray,
                           max_distance: float) -> np.ndarray:
    """(N,) float32: coverage of the tooth whose centroid is nearest each point, NaN when none
    lies within ``max_distance``.

    Args:
        points: (N, 3) m. centroids: (K, 3) m, same frame. coverage: (K,) 0..1.
        max_distance: m.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    C = np.asarray(centroids, dtype=np.float64).reshape(-1, 3)
    cov = np.asarray(coverage, dtype=np.float32).reshape(-1)
    if len(C) != len(cov):
        raise ValueError(f"{len(C)} centroids but {len(cov)} coverage values")
    out = np.full(len(P), np.nan, dtype=np.float32)
    if len(C) == 0 or len(P) == 0:
        return out
    best_d2 = np.full(len(P), np.inf)
    best = np.zeros(len(P), dtype=np.int64)
    for k in range(len(C)):                          # K <= 32 teeth: no (N, K) temporary
        d2 = np.sum((P - C[k]) ** 2, axis=1)
        closer = d2 < best_d2
        best_d2[closer], best[closer] = d2[closer], k
    near = best_d2 <= max_distance ** 2
    out[near] = cov[best[near]]
    return out


def colour_ramp(values: np.ndarray) -> np.ndarray:
    """(N, 4) uint8 RGBA of values (N,) in [0, 1] (clipped): red at 0, yellow at 0.5, green at 1;
    NaN → :data:`NO_VALUE_RGBA`."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    out = np.empty((len(v), 4), dtype=np.uint8)
    nan = np.isnan(v)
    t = np.clip(np.where(nan, 0.0, v), 0.0, 1.0) * 2.0
    lo = np.minimum(t.astype(np.int64), 1)
    frac = (t - lo)[:, None]
    rgb = _RAMP[lo] * (1.0 - frac) + _RAMP[lo + 1] * frac
    out[:, :3] = np.rint(rgb).astype(np.uint8)
    out[:, 3] = 255
    out[nan] = NO_VALUE_RGBA
    return out
