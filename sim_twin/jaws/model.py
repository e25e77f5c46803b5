"""The labelled jaw model every part of the twin scans.

Frame ``jaw`` (see docs/simulation.md): origin at the dental centre (centre of the crowns'
bounding box), +z from the gingiva toward the occlusal surfaces, +y anterior (incisors), and
+x = y × z (right-handed). For an upper jaw +z is inferior, so +x is the patient's left; for a
lower jaw +z is superior, so +x is the patient's right.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

__all__ = ["JawModel"]


def _frozen(a: np.ndarray, dtype) -> np.ndarray:
    out = np.ascontiguousarray(a, dtype=dtype)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class JawModel:
    """A triangle mesh of one dental arch with per-vertex FDI labels.

    Attributes:
        id: identifier, e.g. ``"gen00007_lower"`` or a Teeth3DS ``"<ID>_<jaw>"``.
        arch: ``"upper"`` or ``"lower"``.
        vertices: (N, 3) float64 m, in the jaw frame.
        faces: (M, 3) int32 vertex indices, counter-clockwise seen from outside (outward normals).
        labels: (N,) int32 FDI tooth number per vertex, 0 = gingiva.
        tooth_frames: FDI → (4, 4) ``T_jaw_tooth``: origin at the crown's cervical centre, y
            buccal/labial, z along the crown axis toward the occlusal surface, x = y × z (mesial
            for quadrants 1 and 3, distal for 2 and 4; see ``anatomy.mesial_sign``).
        landmarks: named (3,) m points (e.g. ``"canine_tip_13"``); empty when unknown.
        scanned: the mesh is an intraoral scan (a Teeth3DS file), so a scanner saw all of its
            surface and the reference keeps all of it; False for procedural jaws, whose hidden
            surface (contacts, below the gum line) the reference drops (``visibility.py``).
    """

    id: str
    arch: str
    vertices: np.ndarray
    faces: np.ndarray
    labels: np.ndarray
    tooth_frames: Mapping[int, np.ndarray] = field(default_factory=dict)
    landmarks: Mapping[str, np.ndarray] = field(default_factory=dict)
    scanned: bool = False

    def __post_init__(self) -> None:
        if self.arch not in ("upper", "lower"):
            raise ValueError(f"JawModel {self.id}: arch must be 'upper' or 'lower', got {self.arch!r}")
        v = _frozen(self.vertices, np.float64)
        f = _frozen(self.faces, np.int32)
        lab = _frozen(self.labels, np.int32)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise ValueError(f"JawModel {self.id}: vertices must be (N, 3) with N > 0, got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"JawModel {self.id}: faces must be (M, 3) with M > 0, got {f.shape}")
        if lab.shape != (len(v),):
            raise ValueError(f"JawModel {self.id}: {lab.shape[0]} labels for {len(v)} vertices")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"JawModel {self.id}: face index out of range 0..{len(v) - 1}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "labels", lab)
        object.__setattr__(self, "tooth_frames",
                           {int(k): _frozen(t, np.float64) for k, t in self.tooth_frames.items()})
        object.__setattr__(self, "landmarks",
                           {str(k): _frozen(p, np.float64) for k, p in self.landmarks.items()})

    @property
    def tooth_ids(self) -> tuple[int, ...]:
        """FDI numbers present in the mesh, ascending."""
        ids = np.unique(self.labels)
        return tuple(int(i) for i in ids if i != 0)

    def crown_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo (3,), hi (3,)) m: bounding box of all tooth-labelled vertices."""
        teeth = self.vertices[self.labels != 0]
        if len(teeth) == 0:
            raise ValueError(f"JawModel {self.id}: no tooth vertices")
        return teeth.min(axis=0), teeth.max(axis=0)

    @property
    def dental_centre(self) -> np.ndarray:
        """(3,) m: centre of the crowns' bounding box (zero for jaws in the canonical frame)."""
        lo, hi = self.crown_bounds()
        return 0.5 * (lo + hi)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo (3,), hi (3,)) m: bounding box of the whole mesh."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def tooth_vertices(self, tooth: int) -> np.ndarray:
        """(n, 3) m: the vertices labelled ``tooth``."""
        return self.vertices[self.labels == tooth]

    def transformed(self, T_new_jaw: np.ndarray, new_id: str | None = None) -> "JawModel":
        """The same jaw with vertices, frames and landmarks mapped by ``T_new_jaw`` (4, 4)."""
        T = np.asarray(T_new_jaw, dtype=np.float64)
        R, t = T[:3, :3], T[:3, 3]
        return JawModel(
            id=new_id or self.id, arch=self.arch, vertices=self.vertices @ R.T + t,
            faces=self.faces, labels=self.labels,
            tooth_frames={k: T @ f for k, f in self.tooth_frames.items()},
            landmarks={k: R @ p + t for k, p in self.landmarks.items()}, scanned=self.scanned)
