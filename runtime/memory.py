"""Tri-state geometric memory (the paper's σ_t) and the accumulated, downsampled point cloud.

Grid: ``WorkspaceConfig.grid_shape`` voxels of ``voxel_size`` along world (x, y, z),
axis-aligned, centred on the workspace centre; voxel (i, j, k) spans
``origin + [i, i+1)·voxel_size`` on x (same for y, z).

States (paper, Sec. "Geometric memory-based observation"):

- *occupied*: the voxel holds ≥ 1 accumulated point. Occupied wins over free, for ever.
- *free*: a line of sight from the optical centre to an observed point crossed the voxel.
- *unknown*: the rest.

No-return pixels (NaN) and finite depths outside the valid range [0.001, 0.022] m carry **no
evidence**: no point and no free space. An intraoral scanner reports no return for surfaces
outside its working range, at grazing angles, on specular or wet enamel and in shadows, so a
NaN does not prove the line of sight empty; treating it as free up to the maximum range would
carve free space through real tooth surfaces and erase frontiers the policy must still visit.

Free-space method (fast, projective): instead of walking each of the 17 280 rays, the memory
tests a lattice of sample points at ``voxel_size / lattice_subdivisions`` spacing (voxel
corners, edge and face midpoints and centres for the default 2) inside the frame's frustum
bounding box. A sample point is in free space when it lies in front of the camera
(z > 0), projects into the image onto a pixel with a valid depth d, and z < d. A voxel
becomes free when any of its (s+1)³ lattice points is in free space. The scanner's rays are far
denser than the voxels (≈ 0.1 mm apart at 11.5 mm versus 2 mm voxels), so this is the set of
voxels the rays cross up to a sliver at the frustum walls. The exact Amanatides–Woo traversal in
``tests/test_memory.py`` is the reference: the two agree on ≥ 99.5 % of voxels over random
scenes (measured 99.93–99.97 % of the grid, ≈ 98 % of the voxels either marks) and exactly on
occupied voxels. Everything is vectorised numpy (releases the GIL); no
per-ray Python loop.

Accumulated cloud: a point is kept when it is the first to fall into its fine cell of
``cloud_voxel`` (default 0.25 mm, nested exactly 8 per voxel edge), so the occupied set computed
from the kept cloud equals the one from all raw points. Only points inside the grid are kept
(the grid covers the whole dental workspace); points outside are counted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oralscan.drivers.config import ConfigError, param
from oralscan.runtime.observation import DEPTH_MAX, DEPTH_MIN, check_depth, check_intrinsics
from oralscan.runtime.workspace import WorkspaceConfig

__all__ = ["UNKNOWN", "FREE", "OCCUPIED", "MemoryConfig", "UpdateStats", "TriStateMemory", "frontier_mask"]

UNKNOWN, FREE, OCCUPIED = 0, 1, 2
"""Voxel states; also the channel index of each state in the one-hot tensor."""


def frontier_mask(states: np.ndarray) -> np.ndarray:
    """(nx, ny, nz) bool: the frontier of voxel states (nx, ny, nz) uint8: unknown voxels with a
    free 6-neighbour, the boundary of the explored volume (the volumetric and frontier NBV
    baselines' candidates, the operator view's frontier cubes)."""
    states = np.asarray(states)
    free = states == FREE
    near = np.zeros_like(free)
    near[1:] |= free[:-1]
    near[:-1] |= free[1:]
    near[:, 1:] |= free[:, :-1]
    near[:, :-1] |= free[:, 1:]
    near[:, :, 1:] |= free[:, :, :-1]
    near[:, :, :-1] |= free[:, :, 1:]
    return near & (states == UNKNOWN)

_FLOOR_OFFSET = 1048576.0  # fine cells (2**20); see TriStateMemory.update
_MAX_REACH = 100.0  # m; a camera farther from the grid is a bad pose (and would overflow the cell maths)


@dataclass(frozen=True)
class MemoryConfig:
    """Tri-state memory settings."""

    cloud_voxel: float = param(0.00025, lo=1e-5, hi=0.002, unit="m",
                               doc="fine cell of the accumulated cloud; voxel_size / cloud_voxel: a power of two")
    lattice_subdivisions: int = param(2, lo=1, hi=4,
                                      doc="free-space sample points per voxel edge (spacing voxel/s)")
    depth_min: float = param(DEPTH_MIN, lo=0.0, hi=0.1, unit="m", doc="nearest valid depth")
    depth_max: float = param(DEPTH_MAX, lo=0.0, hi=0.1, unit="m", doc="farthest valid depth")
    cloud_capacity: int = param(65536, lo=1024, hi=50_000_000,
                                doc="initial capacity of the cloud buffer (grows by doubling)")

    def __post_init__(self) -> None:
        if self.depth_max <= self.depth_min:
            raise ConfigError(f"depth_max = {self.depth_max} must exceed depth_min = {self.depth_min}")


@dataclass(frozen=True)
class UpdateStats:
    """What one frame changed.

    Attributes:
        n_valid: pixels with a depth inside the valid range (each one an observed point).
        n_no_return: NaN pixels.
        n_out_of_range: finite pixels outside [depth_min, depth_max] (ignored).
        n_outside_grid: valid points outside the memory grid (not kept).
        n_new_points: points added to the accumulated cloud.
        n_new_occupied: voxels that became occupied.
        n_new_free: voxels that became free.
    """

    n_valid: int
    n_no_return: int
    n_out_of_range: int
    n_outside_grid: int
    n_new_points: int
    n_new_occupied: int
    n_new_free: int


class TriStateMemory:
    """The accumulated tri-state voxel memory of one scan session.

    Args:
        workspace: grid placement and size.
        cfg: memory settings.
    """

    def __init__(self, workspace: WorkspaceConfig, cfg: MemoryConfig = MemoryConfig()) -> None:
        ratio = workspace.voxel_size / cfg.cloud_voxel
        f = int(round(ratio))
        if abs(ratio - f) > 1e-6 or f < 1 or f & (f - 1):
            raise ConfigError(f"memory.cloud_voxel = {cfg.cloud_voxel} must divide workspace.voxel_size = "
                              f"{workspace.voxel_size} into a power-of-two number of cells (got {ratio:.4f})")
        self._fine_per_voxel = f
        self._fine_shift = f.bit_length() - 1
        self.workspace = workspace
        self.cfg = cfg
        self._shape = tuple(int(n) for n in workspace.grid_shape)
        self._origin = workspace.grid_origin
        self._voxel = float(workspace.voxel_size)
        self._fine_shape = np.array(self._shape, dtype=np.int64) * self._fine_per_voxel
        n_fine = int(np.prod(self._fine_shape))
        if n_fine >= 2**31:
            raise ConfigError(f"memory grid of {n_fine} fine cells exceeds 2**31; use a coarser cloud_voxel")
        # np.empty + reset() fills every page now, so the first frames pay no page faults.
        self._state = np.empty(self._shape, dtype=np.uint8)
        self._onehot = np.empty((3, *self._shape), dtype=np.float32)
        self._fine_bits = np.empty((n_fine + 63) // 64, dtype=np.uint64)
        self._cloud = np.empty((cfg.cloud_capacity, 3), dtype=np.float32)
        self._occ_centres = np.empty((4096, 3), dtype=np.float64)
        self._ray_cache: tuple[bytes, np.ndarray] | None = None
        self.reset()

    def reset(self) -> None:
        """Forget everything: all voxels unknown, empty cloud (buffers are reused)."""
        self._state.fill(UNKNOWN)
        self._onehot.fill(0.0)
        self._onehot[UNKNOWN] = 1.0
        self._fine_bits.fill(0)
        self._cloud.fill(0.0)
        self._occ_centres.fill(0.0)
        self._n_cloud = 0
        self._n_occ = 0
        self._n_free = 0
        self._last_q = np.empty((3, 0), dtype=np.float64)

    # ----------------------------------------------------------------------------- read access
    @property
    def shape(self) -> tuple[int, int, int]:
        """(nx, ny, nz) voxel counts."""
        return self._shape

    @property
    def n_occupied(self) -> int:
        """Number of occupied voxels."""
        return self._n_occ

    @property
    def n_free(self) -> int:
        """Number of free voxels."""
        return self._n_free

    def states(self) -> np.ndarray:
        """(nx, ny, nz) uint8 read-only view of the voxel states (UNKNOWN, FREE, OCCUPIED)."""
        v = self._state.view()
        v.flags.writeable = False
        return v

    def onehot(self) -> np.ndarray:
        """(3, nx, ny, nz) float32 one-hot, channels (unknown, free, occupied).

        A read-only view of the memory's own buffer, valid until the next :meth:`update`; copy
        it to keep it.
        """
        v = self._onehot.view()
        v.flags.writeable = False
        return v

    def binary(self) -> np.ndarray:
        """(1, nx, ny, nz) float32 binary occupancy (1 = occupied), the paper's ablation input.

        Read-only view, valid until the next :meth:`update`.
        """
        return self.onehot()[OCCUPIED:OCCUPIED + 1]

    def cloud(self) -> np.ndarray:
        """(N, 3) float32 m, the accumulated downsampled cloud in world (read-only view)."""
        v = self._cloud[:self._n_cloud].view()
        v.flags.writeable = False
        return v

    def last_points(self) -> np.ndarray:
        """(n, 3) float64 m, every valid point of the latest frame in world (before downsampling)."""
        return self._to_world(self._last_q)

    def occupied_centres(self) -> np.ndarray:
        """(n_occupied, 3) float64 m, world centres of the occupied voxels (read-only view)."""
        v = self._occ_centres[:self._n_occ].view()
        v.flags.writeable = False
        return v

    def nearest_occupied_distance(self, p_world: np.ndarray) -> float:
        """m, distance from ``p_world`` (3,) to the nearest occupied voxel centre (inf if none)."""
        if self._n_occ == 0:
            return float("inf")
        d = self._occ_centres[:self._n_occ] - np.asarray(p_world, dtype=np.float64)
        return float(np.sqrt(np.min(np.einsum("ij,ij->i", d, d))))

    # ----------------------------------------------------------------------------- update
    def update(self, depth: np.ndarray, K: np.ndarray, T_world_camera: np.ndarray) -> UpdateStats:
        """Integrate one depth frame.

        Args:
            depth: (H, W) float32 m z-depth, NaN = no return (any H, W; the scanner's is 120 × 144).
            K: (3, 3) pinhole intrinsics of ``depth``.
            T_world_camera: (4, 4) pose of the optical frame at capture time.

        Returns:
            :class:`UpdateStats`. Raises :class:`~oralscan.runtime.observation.DepthError` for a
            malformed frame and ValueError for a bad pose; the memory is unchanged then.
        """
        depth = check_depth(depth, shape=np.shape(depth))
        K = check_intrinsics(K)
        T = np.asarray(T_world_camera, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_camera must be a finite (4, 4) matrix, got shape {T.shape}")
        R, t = T[:3, :3], T[:3, 3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6:
            raise ValueError("T_world_camera has a non-orthonormal rotation")
        if np.abs(t - self._origin).max() > _MAX_REACH:
            raise ValueError(f"T_world_camera position {t.tolist()} m is more than {_MAX_REACH} m from the grid")

        flat = depth.ravel()
        n_nan = int(np.count_nonzero(np.isnan(flat)))
        valid = (depth >= self.cfg.depth_min) & (depth <= self.cfg.depth_max)
        idx = np.flatnonzero(valid)
        n_oor = flat.size - n_nan - idx.size

        # Points in "offset fine-cell units" q = (p_world - origin) / cloud_voxel + OFFSET,
        # component-major (3, n) (numpy reduces and indexes contiguous rows far faster than
        # the columns of an (n, 3) array). The offset makes truncation equal floor for any point
        # within 1e6 cells of the grid, so cells = trunc(q) - OFFSET.
        inv = 1.0 / self.cfg.cloud_voxel
        q = np.take((R * inv) @ self._rays(depth.shape, K), idx, axis=1)  # take: 4x faster than [:, idx]
        q *= np.take(flat, idx).astype(np.float64)
        q += ((t - self._origin) * inv + _FLOOR_OFFSET)[:, None]
        self._last_q = q
        cells = q.astype(np.int32)
        cells -= int(_FLOOR_OFFSET)

        n_out, n_new_pts, n_new_occ = self._add_points(q, cells)
        n_new_free = self._carve_free(depth, valid, K, R, t, q) if idx.size else 0
        return UpdateStats(int(idx.size), n_nan, int(n_oor), n_out, n_new_pts, n_new_occ, n_new_free)

    def _to_world(self, q: np.ndarray) -> np.ndarray:
        """(3, n) offset fine-cell units → (n, 3) float64 m in world."""
        return (q.T - _FLOOR_OFFSET) * self.cfg.cloud_voxel + self._origin

    def _rays(self, shape: tuple[int, int], K: np.ndarray) -> np.ndarray:
        """(3, H·W) per-pixel viewing rays (x/z, y/z, 1) in the camera frame, cached per (shape, K)."""
        key = np.asarray(shape, dtype=np.int64).tobytes() + K.tobytes()
        if self._ray_cache is None or self._ray_cache[0] != key:
            H, W = shape
            v, u = np.mgrid[0:H, 0:W].astype(np.float64)
            ry = (v - K[1, 2]) / K[1, 1]
            rx = (u - K[0, 2] - K[0, 1] * ry) / K[0, 0]
            self._ray_cache = (key, np.stack([rx.ravel(), ry.ravel(), np.ones(H * W)]))
        return self._ray_cache[1]

    def _add_points(self, q: np.ndarray, cells: np.ndarray) -> tuple[int, int, int]:
        """Keep first-in-fine-cell points, mark their voxels occupied.

        Args:
            q: (3, n) points in offset fine-cell units (see :meth:`update`).
            cells: (3, n) int64 fine-cell indices of ``q``.

        Returns:
            (points outside the grid, new cloud points, new occupied voxels).
        """
        fs = [int(n) for n in self._fine_shape]
        sb = self._fine_shift
        # Negative indices wrap to huge unsigned values, so one compare per axis tests both ends.
        cu = cells.view(np.uint32)
        inside = (cu[0] < fs[0]) & (cu[1] < fs[1]) & (cu[2] < fs[2])
        n = cells.shape[1]
        sel = np.flatnonzero(inside)
        n_out = int(n - sel.size)
        if sel.size < n:
            cells = np.take(cells, sel, axis=1)
        # Voxel-major cell key: the f^3 cells of one voxel are adjacent bits (one cache line for
        # f = 8), so a frame touches only a few hundred lines of the bit set.
        vox = cells >> sb
        sub = cells & (self._fine_per_voxel - 1)
        nx, ny, nz = self._shape
        vflat = (vox[0] * ny + vox[1]) * nz + vox[2]
        key = (vflat << (3 * sb)) | (sub[0] << (2 * sb)) | (sub[1] << sb) | sub[2]
        kept = self._first_unseen(key)
        if kept.size == 0:
            return n_out, 0, 0
        self._append_cloud(q, sel[kept] if sel.size < n else kept)

        # A voxel can only become occupied through a cell never seen before.
        st = self._state.reshape(-1)
        vk = vflat[kept]
        newly = np.sort(vk[st[vk] != OCCUPIED])
        if newly.size > 1:
            newly = newly[np.concatenate(([True], newly[1:] != newly[:-1]))]
        self._n_free -= int(np.count_nonzero(st[newly] == FREE))
        st[newly] = OCCUPIED
        oh = self._onehot.reshape(3, -1)
        oh[UNKNOWN, newly] = 0.0
        oh[FREE, newly] = 0.0
        oh[OCCUPIED, newly] = 1.0
        self._append_occ(newly)
        return n_out, int(kept.size), int(newly.size)

    def _first_unseen(self, key: np.ndarray) -> np.ndarray:
        """Indices into ``key`` (n,) of the first point of every fine cell not seen before, in
        key order; marks those cells seen.

        Sort-based and exact: (key, index) pairs packed into one int64 sort together, so the
        first of each run of equal keys is the cell's lowest point index (raster order).
        """
        word = key >> 6
        bit = (key & 63).astype(np.uint64)
        fresh = np.flatnonzero(((self._fine_bits[word] >> bit) & np.uint64(1)) == 0)
        if fresh.size == 0:
            return fresh
        shift = max(1, int(key.size).bit_length())
        packed = (key[fresh].astype(np.int64) << shift) | fresh
        packed.sort()
        cell = packed >> shift
        first = np.empty(packed.size, dtype=bool)
        first[0] = True
        np.not_equal(cell[1:], cell[:-1], out=first[1:])
        cell = cell[first]
        np.bitwise_or.at(self._fine_bits, cell >> 6,
                         np.left_shift(np.uint64(1), (cell & 63).astype(np.uint64)))
        return packed[first] & ((1 << shift) - 1)

    def _append_cloud(self, q: np.ndarray, which: np.ndarray) -> None:
        """Append points ``q[:, which]`` (offset fine-cell units, (3, n)) to the cloud, in world m."""
        need = self._n_cloud + which.size
        if need > self._cloud.shape[0]:
            grown = np.empty((max(need, 2 * self._cloud.shape[0]), 3), dtype=np.float32)
            grown[:self._n_cloud] = self._cloud[:self._n_cloud]
            self._cloud = grown
        dst = self._cloud[self._n_cloud:need]
        for i in range(3):
            dst[:, i] = (np.take(q[i], which) - _FLOOR_OFFSET) * self.cfg.cloud_voxel + self._origin[i]
        self._n_cloud = need

    def _append_occ(self, vflat: np.ndarray) -> None:
        need = self._n_occ + vflat.size
        if need > self._occ_centres.shape[0]:
            grown = np.empty((max(need, 2 * self._occ_centres.shape[0]), 3))
            grown[:self._n_occ] = self._occ_centres[:self._n_occ]
            self._occ_centres = grown
        ijk = np.stack(np.unravel_index(vflat, self._shape), axis=1)
        self._occ_centres[self._n_occ:need] = self._origin + (ijk + 0.5) * self._voxel
        self._n_occ = need

    def _carve_free(self, depth: np.ndarray, valid: np.ndarray, K: np.ndarray, R: np.ndarray,
                    t: np.ndarray, q: np.ndarray) -> int:
        """Mark voxels crossed by lines of sight free (lattice test, see module docstring).

        Args:
            depth: (H, W) float32 m; valid: (H, W) bool, its pixels inside the valid range.
            K, R, t: intrinsics and camera pose (R (3, 3), t (3,) m in world).
            q: (3, n) the valid points in offset fine-cell units.

        Every line of sight lies in the convex hull of the optical centre and the observed
        points, so the lattice spans only their bounding box.
        """
        H, W = depth.shape
        f = self._fine_per_voxel
        cam = (t - self._origin) / self._voxel
        lo = np.floor(np.minimum((q.min(axis=1) - _FLOOR_OFFSET) / f, cam)).astype(np.int64)
        hi = np.floor(np.maximum((q.max(axis=1) - _FLOOR_OFFSET) / f, cam)).astype(np.int64) + 1
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, self._shape)
        if np.any(hi <= lo):
            return 0
        s = self.cfg.lattice_subdivisions
        h = self._voxel / s
        n = (hi - lo) * s + 1
        # Depth padded by one invalid (0) pixel on each side: a lattice point projecting outside
        # the image lands on the border and is never free.
        dz = np.zeros((H + 2, W + 2), dtype=np.float32)
        np.copyto(dz[1:-1, 1:-1], depth, where=valid)
        dz = dz.ravel()
        # Homogeneous pixel coordinates [U, V, Z] = K' X_camera of lattice point (a, b, c) are
        # affine in (a, b, c): X_camera = R^T (origin + lo·voxel + (a, b, c)·h - t). K' shifts the
        # principal point by +1.5 px (border + round-half-up), so trunc(U / Z) is the padded column.
        Kp = K.copy()
        Kp[0, 2] += 1.5
        Kp[1, 2] += 1.5
        M = Kp @ R.T
        base = (M @ (self._origin + lo * self._voxel - t)).astype(np.float32)
        step = (M * h).astype(np.float32)
        ax = [np.arange(n[i], dtype=np.float32) for i in range(3)]
        grids = []
        for row in range(3):
            g = (base[row] + ax[0][:, None, None] * step[row, 0]) + (
                ax[1][None, :, None] * step[row, 1] + ax[2][None, None, :] * step[row, 2])
            grids.append(g)
        U, V, Z = grids
        Zc = np.maximum(Z, np.float32(1e-9))
        u = np.clip(U / Zc, 0.0, W + 1.0).astype(np.int32)
        v = np.clip(V / Zc, 0.0, H + 1.0).astype(np.int32)
        v *= W + 2
        v += u
        free_pt = Z < np.take(dz, v)
        free_pt &= Z > 0
        # A voxel is free when any of its (s+1)^3 lattice points is.
        m = free_pt
        for axis in range(3):
            k = (m.shape[axis] - 1) // s
            acc = None
            for o in range(s + 1):
                sl = [slice(None)] * 3
                sl[axis] = slice(o, o + s * k, s)
                acc = m[tuple(sl)] if acc is None else (acc | m[tuple(sl)])
            m = acc
        box = tuple(slice(int(l), int(h_)) for l, h_ in zip(lo, hi))
        sub = self._state[box]
        newly = m & (sub == UNKNOWN)
        count = int(np.count_nonzero(newly))
        if count:
            sub[newly] = FREE
            oh = self._onehot[(slice(None), *box)]
            oh[UNKNOWN][newly] = 0.0
            oh[FREE][newly] = 1.0
            self._n_free += count
        return count
