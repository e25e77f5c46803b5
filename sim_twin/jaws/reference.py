"""Reference surfaces of a jaw: what coverage, rewards and metrics are measured against.

``ReferenceSurfaces.from_jaw`` samples the mesh surface uniformly (area-weighted random points,
then one point per ``spacing``-sized voxel and label). The candidates are the tooth samples and
the gum within ``gum_band`` of one. A procedural jaw keeps only the candidates some scanner pose
could see (``visibility.visible_views``: a free line of sight at the working distance within the
incidence limit and room for the wand head, whatever the arm), which drops closed interproximal
contacts, crown surface below the gum line and gum under the crowns' bulge; a scanned jaw
(``jaw.scanned``, a Teeth3DS file) keeps every candidate, since a scanner saw all of its surface.
Results are cached per jaw content and arguments (``_CACHE_SIZE`` jaws per process), and the
visibility masks also on disk when ``$ORALSCAN_REFERENCE_CACHE`` names a folder. The
reference then annotates each sample with:

- ``tooth``: FDI of the tooth it belongs to (tooth samples) or is adjacent to (gum samples);
- ``is_gum``: tooth-adjacent gingiva, i.e. gum within ``gum_band`` of a tooth sample (farther
  gum is not part of the reference surface S);
- ``region``: local region of a tooth sample (``REGIONS``; −1 for gum), from the tooth frame:
  occlusal where the normal is within 45° of the crown axis, otherwise buccal / lingual / mesial /
  distal by the normal's dominant horizontal direction; occlusal, buccal and lingual are split
  into mesial and distal halves;
- ``side``: +1 buccal, −1 lingual, 0 otherwise (tooth samples of the buccal / lingual regions).

S^teeth = tooth samples, S^adj-gum = gum samples, S_k^tooth = tooth samples of tooth k, and the
paper's S = S^teeth ∪ S^adj-gum.
"""

from __future__ import annotations

import hashlib
import os
from collections import OrderedDict
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import open3d as o3d

from oralscan.drivers.fr3.description import ScannerMountConfig
from oralscan.sim_twin.scanner import SimScannerConfig

from . import anatomy
from .model import JawModel
from .visibility import VisibilityConfig, visible_views

__all__ = ["ReferenceSurfaces", "REGIONS", "BUCCAL", "LINGUAL"]

REGIONS = ("occlusal_mesial", "occlusal_distal", "buccal_mesial", "buccal_distal",
           "lingual_mesial", "lingual_distal", "mesial", "distal")
BUCCAL, LINGUAL = 1, -1


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])     # area-weighted
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


_CACHE: "OrderedDict[tuple, ReferenceSurfaces]" = OrderedDict()
_CACHE_SIZE = 32      # jaws whose reference stays built in this process (≈ 1 MB each)


def _jaw_digest(jaw: JawModel) -> str:
    """SHA-1 of everything ``from_jaw`` reads from the jaw (mesh, labels, frames, id, scanned)."""
    h = hashlib.sha1(f"{jaw.id}|{jaw.arch}|{jaw.scanned}".encode())
    for a in (jaw.vertices, jaw.faces, jaw.labels):
        h.update(a.tobytes())
    for k in sorted(jaw.tooth_frames):
        h.update(np.int64(k).tobytes() + jaw.tooth_frames[k].tobytes())
    return h.hexdigest()


_DISK_CACHE_ENV = "ORALSCAN_REFERENCE_CACHE"   # folder for visibility masks across processes (opt-in)
_VISIBILITY_VERSION = 1                       # bump when the visibility test changes


def _cached_visibility(jaw: JawModel, pts: np.ndarray, nrm: np.ndarray, vis: VisibilityConfig,
                       scanner: SimScannerConfig, mount: ScannerMountConfig) -> np.ndarray:
    """(S,) bool ``visible_views(...).visible`` of the candidate samples, read from / written to
    ``$ORALSCAN_REFERENCE_CACHE/<digest>.npy`` when that variable names a folder."""
    folder = os.environ.get(_DISK_CACHE_ENV)
    if not folder:
        return visible_views(jaw.vertices, jaw.faces, pts, nrm, vis, scanner, mount).visible
    h = hashlib.sha1(f"{_VISIBILITY_VERSION}|{_jaw_digest(jaw)}|{vis}|{scanner.max_incidence_deg!r}|"
                     f"{mount}".encode())
    h.update(np.ascontiguousarray(pts).tobytes())
    path = Path(folder) / f"{h.hexdigest()}.npy"
    if path.exists():
        seen = np.load(path)
        if seen.shape == (len(pts),) and seen.dtype == bool:
            return seen
    seen = visible_views(jaw.vertices, jaw.faces, pts, nrm, vis, scanner, mount).visible
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npy")
    np.save(tmp, seen)
    os.replace(tmp, path)                    # atomic: concurrent processes never read half a file
    return seen


def _nearest(base: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index (Q,), distance (Q,)) of each query point's nearest base point."""
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(base))
    nns.knn_index()
    idx, d2 = nns.knn_search(o3d.core.Tensor(query), 1)
    return idx.numpy()[:, 0].astype(np.int64), np.sqrt(d2.numpy()[:, 0])


@dataclass(frozen=True, eq=False)
class ReferenceSurfaces:
    """Labelled surface samples of one jaw (frame as the jaw's unless ``transformed``).

    Attributes:
        jaw_id: the jaw's id; spacing: sampling voxel size (m).
        points: (S, 3) m; normals: (S, 3) unit outward normals.
        tooth: (S,) int32 FDI owner; tooth_index: (S,) int32 index into ``tooth_ids``.
        is_gum: (S,) bool; region: (S,) int8 index into REGIONS (−1 gum); side: (S,) int8.
        tooth_ids: (K,) FDI numbers with at least one tooth sample, ascending.
        tooth_centres: (K, 3) m centroid of each tooth's samples.
        n_hidden: candidate samples (tooth surface and gum within ``gum_band`` of it) that are
            not reference because no scanner pose sees them, or (gum) every tooth sample near
            them is hidden; 0 for scanned jaws.
    """

    jaw_id: str
    spacing: float
    points: np.ndarray
    normals: np.ndarray
    tooth: np.ndarray
    tooth_index: np.ndarray
    is_gum: np.ndarray
    region: np.ndarray
    side: np.ndarray
    tooth_ids: tuple[int, ...]
    tooth_centres: np.ndarray
    n_hidden: int = 0

    @classmethod
    def from_jaw(cls, jaw: JawModel, spacing: float = 0.0005, gum_band: float = 0.002, seed: int = 0,
                 visibility: VisibilityConfig | None = None, scanner: SimScannerConfig | None = None,
                 mount: ScannerMountConfig | None = None) -> "ReferenceSurfaces":
        """Sample ``jaw`` (deterministic for the same arguments; cached per jaw content).

        Args:
            spacing: voxel size of the sample grid (m); about one sample per spacing² of area.
            gum_band: gum farther than this from every tooth sample is not reference (m).
            seed: seed of the area-weighted sampling.
            visibility: resolution of the visibility test for procedural jaws (default
                ``VisibilityConfig()``); ``jaw.scanned`` jaws keep all their surface.
            scanner: its incidence limit bounds the views (default ``SimScannerConfig()``).
            mount: wand geometry and working distance (default ``ScannerMountConfig()``).
        """
        if not spacing > 0.0:
            raise ValueError(f"spacing must be > 0, got {spacing!r}")
        vis = visibility or VisibilityConfig()
        scn = scanner or SimScannerConfig()
        mnt = mount or ScannerMountConfig()
        key = (_jaw_digest(jaw), float(spacing), float(gum_band), int(seed), vis,
               float(scn.max_incidence_deg), mnt)          # the scanner matters by its limit only
        hit = _CACHE.get(key)
        if hit is not None:
            _CACHE.move_to_end(key)
            return hit
        ref = cls._build(jaw, spacing, gum_band, seed, vis, scn, mnt)
        _CACHE[key] = ref
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
        return ref

    @classmethod
    def _build(cls, jaw: JawModel, spacing: float, gum_band: float, seed: int, vis: VisibilityConfig,
               scanner: SimScannerConfig, mount: ScannerMountConfig) -> "ReferenceSurfaces":
        v, f = jaw.vertices, jaw.faces.astype(np.int64)
        vn = _vertex_normals(v, f)
        e1, e2 = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
        area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
        n_dense = int(np.ceil(6.0 * area.sum() / spacing ** 2))
        rng = np.random.default_rng(seed)
        fi = rng.choice(len(f), size=n_dense, p=area / area.sum())
        r1, r2 = np.sqrt(rng.random(n_dense)), rng.random(n_dense)
        bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
        tri = f[fi]
        pts = np.einsum("nk,nkd->nd", bary, v[tri])
        nrm = np.einsum("nk,nkd->nd", bary, vn[tri])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
        lab = jaw.labels[tri[np.arange(n_dense), np.argmax(bary, axis=1)]]
        # one sample per (voxel, label)
        key = np.floor(pts / spacing).astype(np.int64)
        key = np.concatenate([key, lab[:, None].astype(np.int64)], axis=1)
        _, first = np.unique(key, axis=0, return_index=True)
        first.sort()
        pts, nrm, lab = pts[first], nrm[first], lab[first]
        if not np.any(lab != 0):
            raise ValueError(f"jaw {jaw.id}: no tooth surface to sample")
        # candidates: tooth samples and gum within gum_band of one
        keep = cls._near_teeth(pts, lab, gum_band)
        pts, nrm, lab = pts[keep], nrm[keep], lab[keep]
        n_candidates = len(pts)
        if not jaw.scanned:
            seen = _cached_visibility(jaw, pts, nrm, vis, scanner, mount)
            pts, nrm, lab = pts[seen], nrm[seen], lab[seen]
            if not np.any(lab != 0):
                raise ValueError(f"jaw {jaw.id}: no visible tooth surface to sample")
            keep = cls._near_teeth(pts, lab, gum_band)     # gum near visible teeth only
            pts, nrm, lab = pts[keep], nrm[keep], lab[keep]
        teeth = lab != 0
        owner = lab.copy()
        gum_idx = np.nonzero(~teeth)[0]
        if len(gum_idx):
            owner[gum_idx] = lab[teeth][_nearest(pts[teeth], pts[gum_idx])[0]]
        tooth_ids = tuple(int(t) for t in np.unique(lab[teeth]))
        index = np.searchsorted(np.array(tooth_ids), owner).astype(np.int32)
        region, side = cls._regions(jaw, pts, nrm, owner, teeth)
        centres = np.array([pts[teeth & (owner == t)].mean(axis=0) for t in tooth_ids])
        return cls(jaw.id, float(spacing), _ro(pts), _ro(nrm), _ro(owner.astype(np.int32)),
                   _ro(index), _ro(~teeth), _ro(region), _ro(side), tooth_ids, _ro(centres),
                   n_candidates - len(pts))

    @staticmethod
    def _near_teeth(pts: np.ndarray, lab: np.ndarray, gum_band: float) -> np.ndarray:
        """(S,) bool: tooth samples and gum samples within ``gum_band`` of a tooth sample."""
        keep = lab != 0
        gum_idx = np.nonzero(~keep)[0]
        if len(gum_idx):
            keep[gum_idx] = _nearest(pts[keep], pts[gum_idx])[1] <= gum_band
        return keep

    @staticmethod
    def _regions(jaw: JawModel, pts, nrm, owner, teeth) -> tuple[np.ndarray, np.ndarray]:
        region = np.full(len(pts), -1, dtype=np.int8)
        side = np.zeros(len(pts), dtype=np.int8)
        frames = jaw.tooth_frames
        for t in np.unique(owner[teeth]):
            sel = np.nonzero(teeth & (owner == t))[0]
            T = frames.get(int(t))
            if T is None:
                raise ValueError(f"jaw {jaw.id}: no tooth frame for tooth {int(t)}")
            R = T[:3, :3]
            n_l = nrm[sel] @ R
            p_l = (pts[sel] - T[:3, 3]) @ R
            m = anatomy.mesial_sign(int(t))
            mesial_half = m * p_l[:, 0] > 0.0
            occlusal = n_l[:, 2] > np.sqrt(0.5)
            bucc = ~occlusal & (n_l[:, 1] >= np.abs(n_l[:, 0]))
            ling = ~occlusal & (-n_l[:, 1] >= np.abs(n_l[:, 0]))
            r = np.where(occlusal, np.where(mesial_half, 0, 1),
                np.where(bucc, np.where(mesial_half, 2, 3),
                np.where(ling, np.where(mesial_half, 4, 5),
                np.where(m * n_l[:, 0] > 0.0, 6, 7))))
            region[sel] = r
            side[sel] = np.where(bucc, BUCCAL, np.where(ling, LINGUAL, 0))
        return region, side

    @property
    def hidden_fraction(self) -> float:
        """Fraction of the candidate samples dropped as never visible (n_hidden / candidates)."""
        return self.n_hidden / (self.n_hidden + self.size)

    @property
    def size(self) -> int:
        """S: number of samples."""
        return len(self.points)

    @property
    def num_teeth(self) -> int:
        """K: number of teeth."""
        return len(self.tooth_ids)

    def transformed(self, T_new_ref: np.ndarray) -> "ReferenceSurfaces":
        """The same samples with points and normals mapped by ``T_new_ref`` (4, 4), e.g. into world."""
        T = np.asarray(T_new_ref, dtype=np.float64)
        R, t = T[:3, :3], T[:3, 3]
        return ReferenceSurfaces(self.jaw_id, self.spacing, _ro(self.points @ R.T + t),
                                 _ro(self.normals @ R.T), self.tooth, self.tooth_index,
                                 self.is_gum, self.region, self.side, self.tooth_ids,
                                 _ro(self.tooth_centres @ R.T + t), self.n_hidden)

    @cached_property
    def neighbours(self) -> tuple[np.ndarray, np.ndarray]:
        """CSR (indptr (S+1,), indices) of samples within 1.6·spacing with the same owner tooth."""
        nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(self.points))
        radius = 1.6 * self.spacing
        nns.fixed_radius_index(radius)
        idx, _, splits = nns.fixed_radius_search(o3d.core.Tensor(self.points), radius, sort=False)
        idx, splits = idx.numpy().astype(np.int64), splits.numpy().astype(np.int64)
        row = np.repeat(np.arange(self.size), np.diff(splits))
        ok = (self.tooth[row] == self.tooth[idx]) & (row != idx)
        counts = np.bincount(row[ok], minlength=self.size)
        indptr = np.concatenate([[0], np.cumsum(counts)])
        return _ro(indptr), _ro(idx[ok].astype(np.int32))
