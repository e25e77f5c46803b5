"""The clearance shield: keeps the scanner wand away from every surface the memory has seen.

Pure, synchronous, no I/O and no clock (stamps come in). Two parts:

* :class:`ClearanceField` — distance fields (m) over the memory grid to the nearest obstacle
  voxel centre, refreshed after each memory update (20 Hz), in two channels: the *seen*
  surface (occupied voxels) and, the cautious treatment of unknown space next to the jaw, the
  *unknown band*: every voxel that was unknown while within ``unknown_band`` 6-connected steps
  of an occupied one (a seen surface may continue into the unseen space beside it). Each
  channel has its own clearance (``clearance``, ``unknown_clearance``). Obstacles are never
  removed during a scan (occupied wins for ever in the memory; an unknown-band voxel seen free
  later stays an obstacle, the conservative choice, at most ``unknown_band`` voxels thick).
  Because the obstacle sets only grow, a refresh is incremental: the squared distances of the
  *new* obstacles, computed by a separable band-limited transform over their bounding box grown
  by the band, are folded into the field with ``min``. Distances beyond ``band_voxels`` voxels
  read as ``band_voxels`` voxels ("at least that far"), which the configuration keeps above
  every distance the check compares.
* :class:`ClearanceShield` — the wand's collision geometry (the scanner mount's capsule, split
  into a head at the window end and the shaft, :class:`WandGeometry`) sampled along its axis at
  precomputed points in the ``scanner`` frame, checked against the field along one commanded
  motion ``T_from → T_to`` per control tick (100 Hz): :meth:`ClearanceShield.check_motion`.

Distance bounds used by the check (all conservative, from the field being 1-Lipschitz): two axis
points ``a, b`` at spacing ``s`` with field values ``d_a, d_b`` bound the distance of every
point of the segment between them by ``sqrt(min(d_a, d_b)² − s²/4)``; the same bound covers a
sample point moving from its pose at ``T_from`` to its pose at ``T_to`` (per tick the motion is
nearly straight). A point outside the box of voxel centres by ``e`` is at least
``sqrt(e² + f(clamped)²)`` from every obstacle (every obstacle centre lies in that convex box, so
the point's projection onto it makes an obtuse angle with each). The field is interpolated trilinearly between
voxel centres: exact at the centres, and between them it can overestimate a distance function
by a term of second order in voxel size over distance (about 0.15 mm for 2 mm voxels at the
13 mm an axis point is from a surface at the clearance). The clearance is measured to voxel *centres*: a measured surface point
lies within ``√3/2 · voxel_size`` (1.73 mm for 2 mm voxels) of its voxel's centre, which the
configured clearance must cover (docs/safety.md).

Decision (:class:`ShieldVerdict`): the motion passes when the wand's clearance along it is at
least ``clearance`` from the seen surface and ``unknown_clearance`` from the unknown band, or
when, for the channel that falls short, it does not bring the wand closer: the clearance at ``T_to`` is no
smaller than at ``T_from`` (moving away, or standing still, is always allowed, so a wand that
ended up close can always back off). Otherwise the motion is **held**: the caller keeps the
last commanded pose (the supervisor's HOLD; the lockstep arm stops on its line) and records
the activation with its distance. Nothing is clipped or deflected silently.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from oralscan.drivers.config import ConfigError, param
from oralscan.drivers.fr3.description import ScannerMountConfig, T_flange_scanner
from oralscan.runtime.workspace import WorkspaceConfig

__all__ = ["ClearanceConfig", "WandGeometry", "ClearanceField", "ShieldVerdict", "ClearanceShield",
           "MotionShield"]

_OCCUPIED, _UNKNOWN = 2, 0   # runtime.memory's voxel states (kept numeric: no import cycle)


@dataclass(frozen=True)
class ClearanceConfig:
    """The clearance shield (config section ``safety.clearance``)."""

    enabled: bool = param(True, doc="check every commanded motion against the memory (False only for "
                                    "evaluation ablations, oralscan-eval --no-shield)")
    clearance: float = param(
        0.003, lo=0.0005, hi=0.02, unit="m",
        doc="smallest allowed distance from the wand's capsule surface to an obstacle voxel centre; "
            "covers the 1.73 mm a seen surface may lie from its voxel's centre")
    unknown_band: int = param(
        1, lo=0, hi=4,
        doc="unknown voxels within this many 6-connected steps of an occupied voxel are obstacles of "
            "their own (the seen surface may continue into the unseen space beside it); 0: unknown is free")
    unknown_clearance: float = param(
        0.0015, lo=0.0, hi=0.02, unit="m",
        doc="smallest allowed distance from the wand's capsule surface to an unknown-band voxel centre "
            "(0 with unknown_band > 0: the wand may touch, never enter, the band)")
    head_length: float = param(
        0.04, lo=0.005, hi=0.2, unit="m",
        doc="the wand's last this-many metres (window end) are reported as its 'head', the rest as "
            "'shaft' (both are checked)")
    sample_spacing: float = param(
        0.002, lo=0.0005, hi=0.01, unit="m",
        doc="spacing of the check points along the wand axis (the segment bound loses "
            "spacing²/(8 d), 0.04 mm at 2 mm and d = 13 mm)")
    lookahead_s: float = param(
        0.05, lo=0.0, hi=0.5, unit="s",
        doc="the motion checked each tick runs from the last command to the proposal extrapolated "
            "this far along its velocity (covers the stopping distance of a hold)")
    band_voxels: int = param(
        9, lo=2, hi=16,
        doc="the field resolves distances up to this many voxels (larger ones read as this); must "
            "exceed wand radius + clearance + one voxel, checked by ClearanceShield")

    def __post_init__(self) -> None:
        if self.head_length < self.sample_spacing:
            raise ConfigError(f"clearance.head_length = {self.head_length} m must be at least "
                              f"sample_spacing = {self.sample_spacing} m")


@dataclass(frozen=True, eq=False)
class WandGeometry:
    """The wand's capsules in the ``scanner`` frame (from the scanner mount, as in the URDF).

    Attributes:
        radius: m, capsule radius. head, shaft: ((3,), (3,)) axis end points, m, scanner frame;
        the head ends at the wand tip, the shaft at the flange face.
    """

    radius: float
    head: tuple[np.ndarray, np.ndarray]
    shaft: tuple[np.ndarray, np.ndarray]

    @classmethod
    def from_mount(cls, mount: ScannerMountConfig, head_length: float) -> "WandGeometry":
        """The URDF's wand capsule (flange +z from ``r`` to ``wand_length − r``) split
        ``head_length`` from the tip.

        Raises:
            ConfigError: the head is longer than the capsule's axis.
        """
        r, length = mount.wand_radius, mount.wand_length
        z_head = length - r - head_length
        if z_head <= r:
            raise ConfigError(f"clearance.head_length = {head_length} m leaves no shaft on a "
                              f"{length} m wand of radius {r} m")
        T_sf = np.linalg.inv(T_flange_scanner(mount))

        def at(z: float) -> np.ndarray:
            return (T_sf @ np.array([0.0, 0.0, z, 1.0]))[:3]
        return cls(float(r), (at(z_head), at(length - r)), (at(r), at(z_head)))


def _band_edt_sq(seeds: np.ndarray, b: int) -> np.ndarray:
    """Squared distances (voxels²) from every voxel of a box to the nearest True of ``seeds``
    (bool, (c, nx, ny, nz): the leading axis holds independent channels), exact up to ``b``
    voxels; anything farther reads ``(b + 1)²``.

    Separable: along x, then y, then z, each pass ``g(i) = min_{|k| <= b} g(i + k) + k²``.
    Exact within the band because a nearest seed within ``b`` voxels is within ``b`` along
    every axis. Each pass runs along the array's outermost spatial axis (the array is rotated
    ``(c, x, y, z) → (c, y, z, x) → (c, z, x, y)`` between passes), so every shifted slice is one
    long contiguous run per channel rather than many short rows. The values are small integers,
    computed in the narrowest unsigned type that holds ``cap + b²`` (uint8 up to ``b`` = 10).

    Returns:
        (c, nx, ny, nz) squared distances, uint8 or uint16.
    """
    dtype = np.uint8 if (b + 1) ** 2 + b * b <= np.iinfo(np.uint8).max else np.uint16
    cap = dtype((b + 1) ** 2)
    g = np.where(seeds, dtype(0), cap)
    for rotation in range(3):
        if rotation:
            g = np.ascontiguousarray(g.transpose(0, 2, 3, 1))
        n = g.shape[1]
        out = g.copy()
        tmp = np.empty_like(g)
        for k in range(1, min(b, n - 1) + 1):
            kk = dtype(k * k)
            t = tmp[:, :n - k]
            np.add(g[:, :n - k], kk, out=t)
            np.minimum(out[:, k:], t, out=out[:, k:])
            np.add(g[:, k:], kk, out=t)
            np.minimum(out[:, :n - k], t, out=out[:, :n - k])
        g = out
    return g.transpose(0, 2, 3, 1)         # (c, z, x, y) → (c, x, y, z); a pass only lowers values: <= cap


def _dilate6(mask: np.ndarray, steps: int) -> np.ndarray:
    """``mask`` (3-D bool) grown by ``steps`` 6-connected voxel steps."""
    out = mask.copy()
    for _ in range(steps):
        grown = out.copy()
        grown[1:] |= out[:-1]
        grown[:-1] |= out[1:]
        grown[:, 1:] |= out[:, :-1]
        grown[:, :-1] |= out[:, 1:]
        grown[:, :, 1:] |= out[:, :, :-1]
        grown[:, :, :-1] |= out[:, :, 1:]
        out = grown
    return out


class ClearanceField:
    """Distance fields (m) over the memory grid to the nearest obstacle voxel centre, in two
    channels: 0 the *seen* surface (occupied voxels), 1 *unknown space next to it* (voxels that
    were unknown within ``unknown_band`` 6-connected steps of an occupied voxel).

    Args:
        workspace: the memory grid (placement, shape, voxel size).
        cfg: the shield settings (``unknown_band``, ``band_voxels``).

    Threading: :meth:`refresh` (the perception worker) only lowers distances in place, so a
    reader on another thread (the control loop) sees each voxel before or after a refresh, both
    valid bounds from what had been seen; :meth:`reset` swaps in new arrays.
    """

    def __init__(self, workspace: WorkspaceConfig, cfg: ClearanceConfig = ClearanceConfig()) -> None:
        self.workspace = workspace
        self.cfg = cfg
        self.shape = tuple(int(n) for n in workspace.grid_shape)
        self.voxel = float(workspace.voxel_size)
        self.origin = workspace.grid_origin + 0.5 * self.voxel     # centre of voxel (0, 0, 0), m
        self.cap = cfg.band_voxels * self.voxel
        """m, the fields' ceiling: a value equal to it means "at least this far"."""
        if min(self.shape) < 2:
            raise ConfigError(f"workspace.grid_shape = {self.shape} must have at least 2 voxels along each axis")
        self._hi = np.asarray(self.shape, dtype=np.float64) - 1.0
        self._i0_max = np.asarray(self.shape, dtype=np.intp) - 2
        nx, ny, nz = self.shape
        self._strides = np.array([ny * nz, nz, 1], dtype=np.intp)
        self._half_diagonal = np.float32(0.5 * math.sqrt(3.0) * self.voxel)
        self._corner_offsets = np.array([dx * ny * nz + dy * nz + dz for dx in (0, 1) for dy in (0, 1)
                                         for dz in (0, 1)], dtype=np.intp)
        self.reset()

    def reset(self) -> None:
        """No obstacles: both channels read ``cap`` everywhere."""
        self._obstacles = np.zeros((2, *self.shape), dtype=bool)
        self._occupied = np.zeros(self.shape, dtype=bool)
        self._sq = np.full((2, *self.shape), np.float32(self.cfg.band_voxels ** 2))
        self._dist = np.full((*self.shape, 2), np.float32(self.cap))   # channels last: one gather
        self.n_obstacles = [0, 0]
        self.refreshes = 0

    @property
    def distances(self) -> np.ndarray:
        """(nx, ny, nz, 2) float32 m, distance of each voxel centre to the nearest obstacle
        centre of each channel (seen, unknown band), capped at :attr:`cap`; read-only."""
        v = self._dist.view()
        v.flags.writeable = False
        return v

    @property
    def obstacles(self) -> np.ndarray:
        """(2, nx, ny, nz) bool, the obstacle voxels of each channel (read-only)."""
        v = self._obstacles.view()
        v.flags.writeable = False
        return v

    def refresh(self, states: np.ndarray) -> int:
        """Fold the memory's current voxel states into the fields.

        Only voxels near newly occupied ones can become obstacles (an unknown-band voxel is
        within ``unknown_band`` steps of an occupied voxel that, once occupied, stays so), so
        everything past the comparison with the last refresh works on the bounding box of the
        new occupied voxels.

        Args:
            states: (nx, ny, nz) uint8 voxel states (``TriStateMemory.states()``).

        Returns:
            the number of new obstacle voxels (both channels).

        Raises:
            ValueError: ``states`` does not have the grid's shape.
        """
        states = np.asarray(states)
        if states.shape != self.shape:
            raise ValueError(f"states shape {states.shape} must be the grid's {self.shape}")
        self.refreshes += 1
        occ = states == _OCCUPIED
        new_occ = occ & ~self._occupied
        core = self._box(new_occ)
        if core is None:
            return 0
        self._occupied = occ
        k, b = self.cfg.unknown_band, self.cfg.band_voxels
        box = self._grow(core, k)               # where new obstacles of either channel can lie
        sub = self._grow(core, k + b)           # where distances can change
        rel = tuple(slice(bx.start - sb.start, bx.stop - sb.start) for bx, sb in zip(box, sub))
        seeds = np.zeros((2, *(sb.stop - sb.start for sb in sub)), dtype=bool)
        seeds[0][rel] = new_occ[box]
        if k:
            seeds[1][rel] = _dilate6(occ[box], k) & (states[box] == _UNKNOWN) & ~self._obstacles[1][box]
        counts = [int(np.count_nonzero(seeds[0])), int(np.count_nonzero(seeds[1]))]
        self._obstacles[(slice(None), *box)] |= seeds[(slice(None), *rel)]
        sq = self._sq[(slice(None), *sub)]
        np.minimum(sq, _band_edt_sq(seeds, b), out=sq)
        # distances only ever decrease during a scan: a reader on another thread that sees part
        # of this write sees each voxel before or after it
        self._dist[sub] = np.moveaxis(np.sqrt(sq), 0, -1) * np.float32(self.voxel)
        self.n_obstacles = [self.n_obstacles[0] + counts[0], self.n_obstacles[1] + counts[1]]
        return counts[0] + counts[1]

    def _box(self, mask: np.ndarray) -> tuple[slice, slice, slice] | None:
        """The bounding box of ``mask`` (3-D bool, the grid's shape), None when it is empty."""
        idx = np.flatnonzero(mask)
        if len(idx) == 0:
            return None
        _, ny, nz = self.shape
        yz = idx % (ny * nz)
        y, z = yz // nz, yz % nz
        return (slice(int(idx[0]) // (ny * nz), int(idx[-1]) // (ny * nz) + 1),
                slice(int(y.min()), int(y.max()) + 1), slice(int(z.min()), int(z.max()) + 1))

    def _grow(self, box: tuple[slice, slice, slice], by: int) -> tuple[slice, slice, slice]:
        """``box`` grown by ``by`` voxels on every side, clipped to the grid."""
        return tuple(slice(max(0, sl.start - by), min(n, sl.stop + by)) for sl, n in zip(box, self.shape))

    def lookup(self, points: np.ndarray) -> np.ndarray:
        """Distances (m) of both channels at ``points`` (N, 3) world m: (N, 2), lower bounds for
        points off the grid.

        Trilinear interpolation between voxel centres inside the grid; a point outside the
        centres' box by ``e`` reads ``sqrt(e² + f(clamped)²)``. Values inside the grid are
        capped at :attr:`cap`; off the grid the bound may exceed it.
        """
        u = (np.asarray(points, dtype=np.float64) - self.origin) * (1.0 / self.voxel)
        uc = np.minimum(np.maximum(u, 0.0), self._hi)
        off = u - uc
        e2 = np.einsum("ij,ij->i", off, off)[:, None] * (self.voxel * self.voxel)
        i0 = np.minimum(uc.astype(np.intp), self._i0_max)               # corner (0, 0, 0) of the cell
        w1 = uc - i0                                                     # (N, 3) in [0, 1]
        w = np.stack([1.0 - w1, w1], axis=2)                             # (N, 3, 2): axis, corner side
        W = (w[:, 0, :, None, None] * w[:, 1, None, :, None] * w[:, 2, None, None, :]).reshape(-1, 8)
        corners = (i0 @ self._strides)[:, None] + self._corner_offsets   # (N, 8) flat indices
        f = np.einsum("nk,nkc->nc", W, self._dist.reshape(-1, 2)[corners])
        return np.sqrt(e2 + f * f)

    def lookup_nearest(self, points: np.ndarray) -> np.ndarray:
        """Lower bounds (m) of both channels' distances at ``points`` (N, 3) world m: (N, 2).

        The value at the nearest voxel centre less the most a point can lie from it
        (``√3/2`` voxel; the field is 1-Lipschitz), with the same off-grid bound as
        :meth:`lookup`. Looser than :meth:`lookup` by up to 1.73 mm for 2 mm voxels, and a third
        of its operations: the shield's first, coarse pass.
        """
        u = (np.asarray(points, dtype=np.float64) - self.origin) * (1.0 / self.voxel)
        uc = np.minimum(np.maximum(u, 0.0), self._hi)
        off = u - uc
        e2 = np.einsum("ij,ij->i", off, off)[:, None] * (self.voxel * self.voxel)
        f = self._dist.reshape(-1, 2)[np.rint(uc).astype(np.intp) @ self._strides] - self._half_diagonal
        np.maximum(f, 0.0, out=f)
        return np.sqrt(e2 + f * f)


@dataclass(frozen=True)
class ShieldVerdict:
    """One motion check.

    ok: the motion may be commanded. clearance: m, the wand's smallest clearance along the
    motion from the channel that decided (capsule surface to obstacle centre; ceiling minus the
    radius when nothing is near). clearance_from / clearance_to: m, the same at the start and
    end pose. part: "head" or "shaft", where it is smallest ("" when clear). surface: "seen"
    or "unknown" (the unknown band next to it). limit: m, the configured clearance of that
    channel. detail: text for the safety event.
    """

    ok: bool
    clearance: float
    clearance_from: float
    clearance_to: float
    part: str = ""
    surface: str = "seen"
    limit: float = 0.0
    detail: str = ""


class ClearanceShield:
    """The wand against the clearance field (module docstring).

    Args:
        workspace: the memory grid.
        cfg: the shield settings.
        mount: the scanner mount (the wand's capsule; default: the shipped one).

    Raises:
        ConfigError: ``band_voxels`` does not reach radius + clearance + one voxel.
    """

    def __init__(self, workspace: WorkspaceConfig, cfg: ClearanceConfig = ClearanceConfig(),
                 mount: ScannerMountConfig | None = None) -> None:
        self.cfg = cfg
        self.wand = WandGeometry.from_mount(mount or ScannerMountConfig(), cfg.head_length)
        self.field = self._field(workspace)
        pts, parts = [], []
        for name, (a, b) in (("shaft", self.wand.shaft), ("head", self.wand.head)):
            n = max(1, math.ceil(float(np.linalg.norm(b - a)) / cfg.sample_spacing))
            t = np.linspace(0.0, 1.0, n + 1)[:, None]
            seg = a + t * (b - a)
            pts.append(seg if not pts else seg[1:])      # the shaft's last point is the head's first
            parts += [name] * len(pts[-1])
        self._points_h = np.hstack([np.vstack(pts), np.ones((len(parts), 1))])   # (N, 4) scanner frame
        self._part = np.asarray(parts)
        self._gap2 = (np.sum(np.diff(self._points_h[:, :3], axis=0) ** 2, axis=1) / 4.0)[:, None]  # (N-1, 1)
        self._need = np.array([cfg.clearance, cfg.unknown_clearance])
        coarse = np.unique(np.r_[np.arange(0, len(parts), 4), len(parts) - 1])
        self._coarse_h = self._points_h[coarse]
        self._coarse_gap2 = (np.sum(np.diff(self._coarse_h[:, :3], axis=0) ** 2, axis=1) / 4.0)[:, None]
        self.activations = 0
        """Motions held since the last :meth:`reset`."""

    def _field(self, workspace: WorkspaceConfig) -> ClearanceField:
        need = self.wand.radius + max(self.cfg.clearance, self.cfg.unknown_clearance) + workspace.voxel_size
        if self.cfg.band_voxels * workspace.voxel_size < need:
            raise ConfigError(f"clearance.band_voxels = {self.cfg.band_voxels} "
                              f"({self.cfg.band_voxels * workspace.voxel_size} m) must reach wand radius + "
                              f"clearance + one voxel = {need:.4f} m")
        return ClearanceField(workspace, self.cfg)

    @property
    def points(self) -> np.ndarray:
        """(N, 3) m, the check points on the wand axis in the ``scanner`` frame."""
        return self._points_h[:, :3].copy()

    def reset(self, workspace: WorkspaceConfig | None = None) -> None:
        """A new scan: the field forgets every obstacle (and moves to ``workspace``'s grid if
        given and different)."""
        if workspace is not None and workspace != self.field.workspace:
            self.field = self._field(workspace)
        else:
            self.field.reset()
        self.activations = 0

    def refresh(self, states: np.ndarray) -> int:
        """After each memory update: fold ``states`` (nx, ny, nz) uint8 into the field; returns
        the new obstacle count."""
        return self.field.refresh(states)

    def _axis(self, T_world_scanner: np.ndarray) -> np.ndarray:
        return self._points_h @ np.asarray(T_world_scanner, dtype=np.float64)[:3].T

    def _pose_clearance(self, d: np.ndarray) -> np.ndarray:
        """(2,) m, the capsule's clearance per channel from axis-point distances d (N, 2)."""
        seg = np.minimum(d[:-1], d[1:]) ** 2 - self._gap2
        return np.sqrt(np.maximum(seg.min(axis=0), 0.0)) - self.wand.radius

    def clearance_at(self, T_world_scanner: np.ndarray) -> tuple[float, float]:
        """m, the wand's clearance (seen surface, unknown band) at one pose (4, 4) T_world_scanner."""
        c = self._pose_clearance(self.field.lookup(self._axis(T_world_scanner)))
        return float(c[0]), float(c[1])

    def _motion(self, pts_h: np.ndarray, gap2: np.ndarray, T_from: np.ndarray, T_to: np.ndarray,
                lookup: Callable[[np.ndarray], np.ndarray]):
        """Bounds for check points ``pts_h`` (N, 4) with axis gaps² ``gap2`` (N-1, 1) moving from
        ``T_from`` to ``T_to``, from the field's ``lookup`` (exact or nearest-centre bound):
        (c_from (2,), c_to (2,), c along the motion (2,), d_from (N, 2), d_to (N, 2)), m."""
        A = pts_h @ np.asarray(T_from, dtype=np.float64)[:3].T
        B = pts_h @ np.asarray(T_to, dtype=np.float64)[:3].T
        n = len(A)
        step = B - A
        length = np.sqrt(np.einsum("ij,ij->i", step, step))
        cuts = max(1, math.ceil(float(length.max()) / self.cfg.sample_spacing))
        if cuts == 1:
            P = np.vstack([A, B])
        else:
            P = (A + np.linspace(0.0, 1.0, cuts + 1)[:, None, None] * step).reshape(-1, 3)
        d = lookup(P).reshape(cuts + 1, n, 2)
        seg = np.minimum(d[:, :-1], d[:, 1:]) ** 2 - gap2               # (cuts+1, N-1, 2) along the axis
        piece = np.minimum(d[:-1], d[1:]) ** 2 - ((length / (2.0 * cuts)) ** 2)[:, None]   # along the paths
        r = self.wand.radius
        c_from = np.sqrt(np.maximum(seg[0].min(axis=0), 0.0)) - r
        c_to = np.sqrt(np.maximum(seg[-1].min(axis=0), 0.0)) - r
        c = np.sqrt(np.maximum(np.minimum(seg.min(axis=(0, 1)), piece.min(axis=(0, 1))), 0.0)) - r
        return c_from, c_to, c, d[0], d[-1]

    def check_motion(self, T_from: np.ndarray, T_to: np.ndarray) -> ShieldVerdict:
        """Check the wand moving from ``T_from`` to ``T_to`` ((4, 4) T_world_scanner, m).

        Each check point's path is taken as the straight segment between its two positions,
        cut into pieces no longer than ``sample_spacing`` (the wand at the cuts is checked like
        a pose); a piece of length ``s`` between field values ``d_1, d_2`` is bounded by
        ``sqrt(min(d_1, d_2)² − s²/4)``. Coarse to fine: every fourth check point first (the
        same bound over their wider gaps is looser, never wrong); only a motion that this does
        not clear is checked at every point. The coarse pass reads the field at the nearest voxel
        centres less half a voxel diagonal (:meth:`ClearanceField.lookup_nearest`), the fine pass
        interpolates (:meth:`ClearanceField.lookup`).

        Returns the verdict (module docstring); a held motion counts one activation.
        """
        if not any(self.field.n_obstacles):          # nothing seen yet (a scan's approach)
            cap = self.field.cap - self.wand.radius
            return ShieldVerdict(True, cap, cap, cap, limit=self.cfg.clearance)
        c_from, c_to, c, _, _ = self._motion(self._coarse_h, self._coarse_gap2, T_from, T_to,
                                             self.field.lookup_nearest)
        if (c - self._need).min() >= 0.0:
            return ShieldVerdict(True, float(c[0]), float(c_from[0]), float(c_to[0]), limit=self.cfg.clearance)
        c_from, c_to, c, da, db = self._motion(self._points_h, self._gap2, T_from, T_to, self.field.lookup)
        margin = c - self._need
        if margin.min() >= 0.0:
            return ShieldVerdict(True, float(c[0]), float(c_from[0]), float(c_to[0]), limit=self.cfg.clearance)
        closer = (margin < 0.0) & (c_to < c_from)        # falls short and comes closer: held
        ch = int(np.flatnonzero(closer)[0]) if closer.any() else int(np.argmin(margin))
        surface = ("seen", "unknown")[ch]
        part = str(self._part[int(np.argmin(np.minimum(da[:, ch], db[:, ch])))])
        what = "seen surface" if ch == 0 else "unknown space next to the seen surface"
        if not closer.any():
            return ShieldVerdict(True, float(c[ch]), float(c_from[ch]), float(c_to[ch]), part, surface,
                                 float(self._need[ch]), f"wand {part} {c[ch] * 1e3:.2f} mm from the {what}, moving away")
        self.activations += 1
        return ShieldVerdict(False, float(c[ch]), float(c_from[ch]), float(c_to[ch]), part, surface,
                             float(self._need[ch]), f"wand {part} would come {c[ch] * 1e3:.2f} mm from the {what} (clearance "
                             f"{self._need[ch] * 1e3:.1f} mm; now {c_from[ch] * 1e3:.2f} mm): held")


class MotionShield:
    """The shield in joint space, for the loops that command joints (lockstep arm, supervisor).

    Args:
        shield: the clearance shield.
        scanner_pose: forward kinematics q (7,) rad → (4, 4) T_world_scanner.

    ``check(q_from, q_to, dq_to)`` checks the wand from ``q_from`` (the last command) to
    ``q_to + dq_to · lookahead_s`` (the proposal extrapolated along its velocity).
    """

    def __init__(self, shield: ClearanceShield, scanner_pose: Callable[[np.ndarray], np.ndarray]) -> None:
        self.shield = shield
        self.scanner_pose = scanner_pose

    def check(self, q_from: np.ndarray, q_to: np.ndarray, dq_to: np.ndarray | None = None,
              lookahead_s: float | None = None) -> ShieldVerdict:
        """The verdict for commanding ``q_to`` (7,) rad at ``dq_to`` (7,) rad/s after ``q_from``
        (no forward kinematics while the field holds no obstacle); ``lookahead_s`` overrides
        the configured extrapolation (a caller that knows where the motion stops, e.g. the end
        of the lockstep arm's line, passes the time left to it when that is shorter)."""
        if not any(self.shield.field.n_obstacles):
            cap = self.shield.field.cap - self.shield.wand.radius
            return ShieldVerdict(True, cap, cap, cap, limit=self.shield.cfg.clearance)
        q_end = np.asarray(q_to, dtype=np.float64)
        ahead = self.shield.cfg.lookahead_s if lookahead_s is None else min(float(lookahead_s),
                                                                           self.shield.cfg.lookahead_s)
        if dq_to is not None and ahead > 0.0:
            q_end = q_end + ahead * np.asarray(dq_to, dtype=np.float64)
        return self.shield.check_motion(self.scanner_pose(q_from), self.scanner_pose(q_end))
