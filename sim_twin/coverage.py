"""Incremental coverage of a jaw's reference surfaces by scanned points.

A reference sample s counts as covered once some observed point p lies within τ_cov of it
(‖p − s‖ ≤ τ_cov) in a frame that passes the visibility gate. Coverage is monotone, so the
tracker only tests not-yet-covered samples and the result equals the appendix definition
Cov(P̄_t, S'; τ_cov) on the accumulated cloud P̄_t = ∪ P_τ (with ``gate = "none"``).

Visibility gate (``gate = "normal"``, the default for rewards): in a frame seen from camera
centre c, only samples whose outward normal faces the camera, n·(c − s) > gate_min_cos·‖c − s‖,
may be covered. It stops points on one face of a thin edge (an incisal edge, a cusp ridge)
from covering the opposite face.

Per update (exact, no approximation): (1) candidates are uncovered, gated samples inside the
frame's bounding box ± τ; (2) a candidate whose fine cell (edge τ/√3, diagonal τ) holds a point
is covered; (3) the rest are resolved by exact distances to the points in the 2 × 2 × 2 block
of coarse cells (edge 2τ) that contains the sample's τ-ball (points bucketed by a counting
table per frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oralscan.drivers.config import param
from oralscan.sim_twin.jaws.reference import BUCCAL, LINGUAL, REGIONS, ReferenceSurfaces

__all__ = ["CoverageConfig", "CoverageTracker", "CoverageUpdate"]


@dataclass(frozen=True)
class CoverageConfig:
    """Coverage threshold and visibility gate."""

    tau_cov: float = param(0.0003, lo=1e-5, hi=0.005, unit="m", doc="coverage distance threshold τ_cov (see docs/simulation.md)")
    gate: str = param("normal", choices=("normal", "none"), doc="visibility gate: 'normal' = sample normal must face the camera; 'none' = appendix coverage")
    gate_min_cos: float = param(0.0, lo=0.0, hi=0.99, doc="gate passes when cos(angle between normal and direction to camera) > this")
    min_region_samples: int = param(8, lo=1, hi=1000, doc="local regions with fewer samples are reported as NaN (paper: 8)")


@dataclass(frozen=True)
class CoverageUpdate:
    """What one update changed.

    Attributes:
        new: (n,) int64 indices of the samples covered by this frame.
        c_bar, c_teeth, c_adj_gum: coverage after the update (fractions in [0, 1]).
    """

    new: np.ndarray
    c_bar: float
    c_teeth: float
    c_adj_gum: float


_BLOCK = np.array([(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.int64)


class CoverageTracker:
    """Coverage of ``reference`` (moved into world by ``T_world_ref``) as frames arrive.

    Outputs (after any number of ``update`` calls): ``covered`` (S,) bool; ``c_teeth``,
    ``c_adj_gum``, ``c_bar`` = ½(c_teeth + c_adj_gum); ``tooth_coverage`` (K,) c_k over each
    tooth's surface; ``tooth_gum_coverage`` (K,) over each tooth with its adjacent gum (the
    paper's milestone / equity convention); ``buccal_coverage`` / ``lingual_coverage`` (K,);
    ``region_coverage`` (K, len(REGIONS)), NaN where a tooth has too few samples in a region or
    side. Teeth are ordered as ``reference.tooth_ids``.
    """

    def __init__(self, reference: ReferenceSurfaces, config: CoverageConfig | None = None,
                 T_world_ref: np.ndarray | None = None) -> None:
        self.config = config or CoverageConfig()
        ref = reference if T_world_ref is None else reference.transformed(T_world_ref)
        self.reference = ref
        tau = self.config.tau_cov
        self._tau2 = tau * tau
        self._h = 2.0 * tau
        self._hf = tau / np.sqrt(3.0) * (1.0 - 1e-9)
        pts = ref.points
        self._origin = pts.min(axis=0) - 2.0 * self._h
        self._dims = np.floor((pts.max(axis=0) + 2.0 * self._h - self._origin) / self._h).astype(np.int64) + 2
        # the tau-ball of a sample lies inside the 2 x 2 x 2 block of coarse cells nearest to it
        base = np.floor((pts - self._origin) / self._h - 0.5).astype(np.int64)
        self._block = self._lin(base[:, None, :] + _BLOCK[None, :, :])
        self._fine_key = self._fine(pts)
        self._cols = tuple(np.ascontiguousarray(pts[:, k]) for k in range(3))
        # points inside [inner_lo, inner_hi] have valid coarse and fine cells
        self._inner_lo = self._origin + 1.01 * self._h
        self._inner_hi = self._origin + (self._dims - 1.01) * self._h
        ncell = int(np.prod(self._dims))
        self._start = np.zeros(ncell, dtype=np.int64)
        self._count = np.zeros(ncell, dtype=np.int64)
        K, J = ref.num_teeth, len(REGIONS)
        ti, gum = ref.tooth_index, ref.is_gum
        self._grp_tooth = np.where(gum, K, ti)             # 0..K-1 tooth k, K = gum
        self._grp_region = np.where(ref.region >= 0, ti * J + ref.region, K * J)
        side_code = np.where(ref.side == BUCCAL, 0, np.where(ref.side == LINGUAL, 1, 2))
        self._grp_side = np.where(gum, 3 * K, ti * 3 + side_code)
        self._tot_teeth = np.bincount(self._grp_tooth, minlength=K + 1)
        self._tot_owner = np.bincount(ti, minlength=K)
        # FDI -> (rows, reduceat starts, non-empty rows, neighbour indices): that tooth's CSR rows
        self._tooth_rows: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        self._tot_region = np.bincount(self._grp_region, minlength=K * J + 1)[:K * J].reshape(K, J)
        self._tot_side = np.bincount(self._grp_side, minlength=3 * K + 1)[:3 * K].reshape(K, 3)
        self.reset()

    # -- grid helpers -------------------------------------------------------------------
    def _lin(self, c: np.ndarray) -> np.ndarray:
        return (c[..., 0] * self._dims[1] + c[..., 1]) * self._dims[2] + c[..., 2]

    def _fine(self, p: np.ndarray) -> np.ndarray:
        q = np.floor((p - self._origin) / self._hf).astype(np.int64)
        return (q[:, 0] * (4 * self._dims[1] + 8) + q[:, 1]) * (4 * self._dims[2] + 8) + q[:, 2]

    def reset(self) -> None:
        """Forget all coverage (a new episode on the same jaw)."""
        S, K, J = self.reference.size, self.reference.num_teeth, len(REGIONS)
        self._covered = np.zeros(S, dtype=bool)
        self._cnt_teeth = np.zeros(K + 1, dtype=np.int64)
        self._cnt_owner = np.zeros(K, dtype=np.int64)
        self._cnt_region = np.zeros(K * J + 1, dtype=np.int64)
        self._cnt_side = np.zeros(3 * K + 1, dtype=np.int64)

    # -- update ---------------------------------------------------------------------------
    def update(self, points_world: np.ndarray, camera: np.ndarray | None = None) -> CoverageUpdate:
        """Add one frame.

        Args:
            points_world: (P, 3) m observed points in world (NaN rows are ignored).
            camera: the camera centre (3,) m or ``T_world_scanner`` (4, 4); required when
                the gate is on.

        Returns:
            CoverageUpdate with the newly covered sample indices.
        """
        P = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        P = P[np.all(np.isfinite(P), axis=1)]
        new = self._newly_covered(P, camera)
        if len(new):
            self._covered[new] = True
            self._cnt_teeth += np.bincount(self._grp_tooth[new], minlength=len(self._cnt_teeth))
            self._cnt_owner += np.bincount(self.reference.tooth_index[new], minlength=len(self._cnt_owner))
            self._cnt_region += np.bincount(self._grp_region[new], minlength=len(self._cnt_region))
            self._cnt_side += np.bincount(self._grp_side[new], minlength=len(self._cnt_side))
        return CoverageUpdate(new, self.c_bar, self.c_teeth, self.c_adj_gum)

    def _newly_covered(self, P: np.ndarray, camera) -> np.ndarray:
        tau = self.config.tau_cov
        if len(P) == 0:
            return np.zeros(0, dtype=np.int64)
        lo, hi = P.min(axis=0), P.max(axis=0)
        if np.any(lo < self._inner_lo) or np.any(hi > self._inner_hi):
            x, y, z = P[:, 0], P[:, 1], P[:, 2]        # farther points cover nothing
            ok = ((x >= self._inner_lo[0]) & (x <= self._inner_hi[0]) & (y >= self._inner_lo[1])
                  & (y <= self._inner_hi[1]) & (z >= self._inner_lo[2]) & (z <= self._inner_hi[2]))
            P = P[ok]
            if len(P) == 0:
                return np.zeros(0, dtype=np.int64)
            lo, hi = P.min(axis=0), P.max(axis=0)
        lo, hi = lo - tau, hi + tau
        rx, ry, rz = self._cols
        inside = ((rx >= lo[0]) & (rx <= hi[0]) & (ry >= lo[1]) & (ry <= hi[1])
                  & (rz >= lo[2]) & (rz <= hi[2]) & ~self._covered)
        cand = np.flatnonzero(inside)
        ref = self.reference.points
        if self.config.gate == "normal":
            if camera is None:
                raise ValueError("CoverageTracker.update: the visibility gate needs the camera "
                                 "position (3,) or T_world_scanner (4, 4)")
            cam = np.asarray(camera, dtype=np.float64)
            cam = cam[:3, 3] if cam.shape == (4, 4) else cam.reshape(3)
            v = cam - ref[cand]
            dot = np.einsum("ij,ij->i", self.reference.normals[cand], v)
            cand = cand[dot > self.config.gate_min_cos * np.linalg.norm(v, axis=1)]
        if len(cand) == 0:
            return cand
        # (2) fine cells: a point in the sample's own cell is within tau
        fine = np.sort(self._fine(P))
        fk = self._fine_key[cand]
        pos = np.minimum(np.searchsorted(fine, fk), len(fine) - 1)
        sure = fine[pos] == fk
        hits = [cand[sure]]
        rest = cand[~sure]
        if len(rest):
            q = np.floor((P - self._origin) / self._h).astype(np.int64)
            hits.append(rest[self._exact(rest, P, self._lin(q))])
        return np.sort(np.concatenate(hits))

    def _exact(self, rest: np.ndarray, P: np.ndarray, kq: np.ndarray) -> np.ndarray:
        """(len(rest),) bool: some point of the samples' coarse-cell blocks lies within tau."""
        order = np.argsort(kq)
        ks, Ps = kq[order], P[order]
        edge = np.flatnonzero(np.diff(ks)) + 1
        starts = np.concatenate([[0], edge])
        ukeys = ks[starts]
        self._start[ukeys] = starts
        self._count[ukeys] = np.diff(np.concatenate([starts, [len(ks)]]))
        block = self._block[rest].ravel()
        start, count = self._start[block], self._count[block]
        self._count[ukeys] = 0
        total = int(count.sum())
        if total == 0:
            return np.zeros(len(rest), dtype=bool)
        owner = np.repeat(np.arange(block.size) // _BLOCK.shape[0], count)
        first = np.repeat(start - (np.cumsum(count) - count), count)
        d = Ps[first + np.arange(total)] - self.reference.points[rest[owner]]
        inside = np.einsum("ij,ij->i", d, d) <= self._tau2
        return np.bincount(owner[inside], minlength=len(rest)) > 0

    # -- outputs --------------------------------------------------------------------------
    @property
    def covered(self) -> np.ndarray:
        """(S,) bool, read-only view."""
        v = self._covered.view()
        v.setflags(write=False)
        return v

    @staticmethod
    def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(den > 0, num / np.maximum(den, 1), np.nan)

    @property
    def c_teeth(self) -> float:
        """Coverage of S^teeth."""
        tot = self._tot_teeth[:-1].sum()
        return float(self._cnt_teeth[:-1].sum() / tot) if tot else float("nan")

    @property
    def c_adj_gum(self) -> float:
        """Coverage of S^adj-gum."""
        tot = self._tot_teeth[-1]
        return float(self._cnt_teeth[-1] / tot) if tot else float("nan")

    @property
    def c_bar(self) -> float:
        """½(c_teeth + c_adj_gum)."""
        return 0.5 * (self.c_teeth + self.c_adj_gum)

    @property
    def tooth_coverage(self) -> np.ndarray:
        """(K,) c_k: coverage of each tooth's surface samples."""
        return self._ratio(self._cnt_teeth[:-1], self._tot_teeth[:-1])

    @property
    def tooth_gum_coverage(self) -> np.ndarray:
        """(K,) coverage of each tooth together with its adjacent gum."""
        return self._ratio(self._cnt_owner, self._tot_owner)

    @property
    def region_coverage(self) -> np.ndarray:
        """(K, len(REGIONS)) local-region coverage, NaN below min_region_samples."""
        K, J = self._tot_region.shape
        cnt = self._cnt_region[:K * J].reshape(K, J)
        tot = np.where(self._tot_region >= self.config.min_region_samples, self._tot_region, 0)
        return self._ratio(cnt, tot)

    def _side(self, col: int) -> np.ndarray:
        K = self._tot_side.shape[0]
        cnt = self._cnt_side[:3 * K].reshape(K, 3)[:, col]
        tot = self._tot_side[:, col]
        return self._ratio(cnt, np.where(tot >= self.config.min_region_samples, tot, 0))

    @property
    def buccal_coverage(self) -> np.ndarray:
        """(K,) coverage of each tooth's buccal side, NaN below min_region_samples."""
        return self._side(0)

    @property
    def lingual_coverage(self) -> np.ndarray:
        """(K,) coverage of each tooth's lingual side, NaN below min_region_samples."""
        return self._side(1)

    def frontier_mask(self, tooth: int | None = None) -> np.ndarray:
        """(S,) bool: uncovered samples with a covered neighbour of the same owner tooth
        (``reference.neighbours``), optionally only those owned by FDI ``tooth`` (then only that
        tooth's samples are examined: the reward asks for it every decision)."""
        if tooth is not None:
            return self._tooth_frontier(int(tooth))
        indptr, indices = self.reference.neighbours
        cov = self._covered[indices].astype(np.int8)
        has = np.zeros(self.reference.size, dtype=bool)
        nonempty = np.diff(indptr) > 0
        if len(indices):
            red = np.maximum.reduceat(cov, indptr[:-1][nonempty])
            has[nonempty] = red > 0
        return has & ~self._covered

    def _tooth_frontier(self, tooth: int) -> np.ndarray:
        """:meth:`frontier_mask` of FDI ``tooth`` from that tooth's rows of the neighbour CSR."""
        if tooth not in self._tooth_rows:
            indptr, indices = self.reference.neighbours
            rows = np.flatnonzero(self.reference.tooth == tooth)
            counts = indptr[rows + 1] - indptr[rows]
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
            flat = np.repeat(indptr[rows] - starts, counts) + np.arange(int(counts.sum()))
            self._tooth_rows[tooth] = (rows, starts[counts > 0], counts > 0, indices[flat])
        rows, starts, nonempty, nbr = self._tooth_rows[tooth]
        mask = np.zeros(self.reference.size, dtype=bool)
        if len(nbr):
            has = np.zeros(len(rows), dtype=bool)
            has[nonempty] = np.maximum.reduceat(self._covered[nbr].astype(np.int8), starts) > 0
            mask[rows] = has & ~self._covered[rows]
        return mask
