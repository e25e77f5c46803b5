"""Geometry of the operator view (``oralscan-view``): frustum, voxels, cloud colours — numpy only.

The live view (:mod:`oralscan.runtime.live_view`) turns bus messages into Foxglove scene content
with these functions; none of them touches the bus or the WebSocket, so each is tested alone.

- :func:`frustum_segments`: the scanner's viewing frustum between the near and far working
  distances, as line segments in the ``scanner`` optical frame (z along the view, x right, y down).
- :func:`voxel_indices` / :func:`occupied_voxels`: the memory's *occupied* voxels, derived from
  the accumulated cloud. This is exact: the memory marks a voxel occupied when a point falls in it
  and the cloud keeps the first point of every 0.25 mm cell, so the occupied set of the kept
  cloud equals the memory's (``runtime/memory.py``).
- :func:`rim_voxels`: the cloud-only *frontier*: occupied voxels with fewer than
  ``dense_neighbours`` occupied 26-neighbours — the rim of the scanned surface, where occupied
  meets unknown along the surface (the paper: "the boundary between occupied and unknown regions
  encodes the unexplored frontiers"). It is the low-density term of the surface-frontier seeds
  (``policy_models/baselines/nbv_frontier.py``); the free-space part needs the memory's free
  channel, which is not on the bus.
- :func:`point_density`: per cloud point, how many cloud points share its voxel (observation
  density: a voxel seen from more directions and distances fills more of its 0.25 mm cells).
- :func:`nearest_tooth_coverage`: per cloud point, the coverage of the nearest tooth centroid
  (twin: ``ToothCoverage``), NaN farther than ``max_distance`` from every centroid.
- :func:`colour_ramp`: values in [0, 1] → RGBA bytes (red → yellow → green; NaN → grey).
"""

from __future__ import annotations

import numpy as np

from oralscan.runtime.workspace import WorkspaceConfig

__all__ = ["frustum_segments", "voxel_indices", "occupied_voxels", "rim_voxels", "voxel_centres",
           "point_density", "nearest_tooth_coverage", "colour_ramp", "NO_VALUE_RGBA"]

NO_VALUE_RGBA = (150, 150, 150, 255)
"""Colour of a point without a value (no tooth near it)."""

_RAMP = np.array([[215, 48, 39], [254, 224, 139], [26, 152, 80]], dtype=np.float64)  # red, yellow, green
_NEIGHBOURS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                        if (i, j, k) != (0, 0, 0)], dtype=np.int64)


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


def occupied_voxels(points: np.ndarray, ws: WorkspaceConfig) -> np.ndarray:
    """(M, 3) int64, the distinct voxels holding at least one of ``points`` (N, 3) m, sorted."""
    ijk, inside = voxel_indices(points, ws)
    flat = np.unique(np.ravel_multi_index(tuple(ijk[inside].T), ws.grid_shape))
    return np.stack(np.unravel_index(flat, ws.grid_shape), axis=1).astype(np.int64)


def rim_voxels(occupied: np.ndarray, shape: tuple[int, int, int], dense_neighbours: int = 6) -> np.ndarray:
    """(M,) bool: which of the ``occupied`` voxels (M, 3) have fewer than ``dense_neighbours``
    occupied 26-neighbours (the scanned surface's rim; see the module docstring)."""
    occ = np.asarray(occupied, dtype=np.int64).reshape(-1, 3)
    if len(occ) == 0:
        return np.zeros(0, dtype=bool)
    grid = np.zeros(tuple(np.asarray(shape) + 2), dtype=bool)
    grid[tuple((occ + 1).T)] = True
    nb = occ[:, None, :] + 1 + _NEIGHBOURS[None, :, :]          # (M, 26, 3) in the padded grid
    count = grid[nb[..., 0], nb[..., 1], nb[..., 2]].sum(axis=1)
    return count < dense_neighbours


def voxel_centres(ijk: np.ndarray, ws: WorkspaceConfig) -> np.ndarray:
    """(M, 3) m world centres of voxels ``ijk`` (M, 3)."""
    return ws.grid_origin + (np.asarray(ijk, dtype=np.float64) + 0.5) * ws.voxel_size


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
