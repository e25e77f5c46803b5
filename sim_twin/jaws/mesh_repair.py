"""Mesh checks and repairs for jaw files: degenerate faces, face winding, mirrored quadrants.

Pure functions on arrays (metres, faces (M, 3) int); ``teeth3ds.load_teeth3ds`` applies them and
names the file in its messages.

- **Degenerate faces**: a face with a repeated vertex (also after welding vertices that sit at
  the same position) or whose height over its longest edge is at most ``min_height`` (1 nm, the
  resolution of a Teeth3DS OBJ written in millimetres with 6 decimals) has no area and no normal;
  it is dropped.
- **Winding**: faces are grouped into connected components over shared edges (vertices welded
  by position). Within a component every face is turned to agree with its neighbours across
  each manifold edge (the two faces traverse it in opposite directions). Then the component as a
  whole is turned outward: a closed component by the sign of its enclosed volume, an open one
  (a crown cup open at the cervical line, a gum band, a whole intraoral scan) by the sign of its
  vector area Σ a·n along the occlusal axis: the open side of a jaw surface faces the root, so
  outward normals add up toward the occlusal side.
- **Mirrored quadrants**: in the jaw frame every tooth's centroid lies on the side
  ``anatomy.side_sign`` names (+x for quadrants 2 and 4). A file whose teeth all sit on the
  other side is a mirror image; it is reflected about the jaw's sagittal plane (and every face
  reversed, since a reflection turns the winding inside out).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from . import anatomy

__all__ = ["degenerate_faces", "orient_outward", "Orientation", "side_agreement", "reflect_x"]


def _weld(vertices: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """(N,) int64 id per vertex, equal for vertices within one ``tol`` grid cell."""
    key = np.round(np.asarray(vertices, dtype=np.float64) / tol).astype(np.int64)
    return np.unique(key, axis=0, return_inverse=True)[1].reshape(-1)


def degenerate_faces(vertices: np.ndarray, faces: np.ndarray, min_height: float = 1e-9) -> np.ndarray:
    """(M,) bool: faces with a repeated (welded) vertex or height ≤ ``min_height`` (m) over
    their longest edge."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    w = _weld(v)[f]
    repeated = (w[:, 0] == w[:, 1]) | (w[:, 1] == w[:, 2]) | (w[:, 0] == w[:, 2])
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    twice_area = np.linalg.norm(np.cross(p1 - p0, p2 - p0), axis=1)
    longest = np.max(np.stack([np.linalg.norm(p1 - p0, axis=1), np.linalg.norm(p2 - p1, axis=1),
                               np.linalg.norm(p0 - p2, axis=1)]), axis=0)
    height = twice_area / np.maximum(longest, 1e-300)
    return repeated | (height <= min_height)


@dataclass(frozen=True)
class Orientation:
    """Result of ``orient_outward``.

    Attributes:
        faces: (M, 3) int32 faces with consistent outward winding (rows reversed where needed,
            order kept).
        flipped: (M,) bool, faces that were reversed.
        components: number of edge-connected components.
        inward_components: components whose faces were all reversed (wound inward);
        mixed_components: components of which only some faces were reversed (mixed winding).
    """

    faces: np.ndarray
    flipped: np.ndarray
    components: int
    inward_components: int
    mixed_components: int


def _edge_pairs(wf: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Manifold edges of welded faces wf (M, 3): (face a, face b, same_direction, closed (M,))."""
    M = len(wf)
    src = np.concatenate([wf[:, 0], wf[:, 1], wf[:, 2]])
    dst = np.concatenate([wf[:, 1], wf[:, 2], wf[:, 0]])
    face = np.tile(np.arange(M), 3)
    key = np.stack([np.minimum(src, dst), np.maximum(src, dst)], axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, src, face = key[order], src[order], face[order]
    new = np.concatenate([[True], np.any(key[1:] != key[:-1], axis=1)])
    group = np.cumsum(new) - 1
    counts = np.bincount(group)
    starts = np.flatnonzero(new)
    two = np.flatnonzero(counts == 2)
    i, j = starts[two], starts[two] + 1
    # edge counts per face: a face is on a closed piece when all three of its edges are shared
    boundary_face = face[np.repeat(counts == 1, counts)]
    closed = np.ones(M, dtype=bool)
    closed[boundary_face] = False
    return face[i], face[j], src[i] == src[j], closed


def orient_outward(vertices: np.ndarray, faces: np.ndarray, up: np.ndarray) -> Orientation:
    """Consistent outward winding per connected component (module docstring).

    Args:
        vertices: (N, 3) m; faces: (M, 3) int (no degenerate faces);
        up: (3,) the occlusal direction (the side the teeth stand out toward).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    up = np.asarray(up, dtype=np.float64).reshape(3)
    M = len(f)
    wf = _weld(v)[f]
    fa, fb, same, closed_face = _edge_pairs(wf)
    # adjacency (CSR) with the parity of each link: 1 = the neighbour must be flipped relative
    a = np.concatenate([fa, fb])
    b = np.concatenate([fb, fa])
    par = np.concatenate([same, same]).astype(np.int8)
    order = np.argsort(a, kind="stable")
    a, b, par = a[order], b[order], par[order]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(a, minlength=M))])
    flip = np.zeros(M, dtype=np.int8)
    comp = np.full(M, -1, dtype=np.int64)
    n_comp = 0
    for seed in range(M):
        if comp[seed] >= 0:
            continue
        comp[seed] = n_comp
        queue = deque([seed])
        while queue:
            k = queue.popleft()
            for e in range(indptr[k], indptr[k + 1]):
                n = b[e]
                want = flip[k] ^ par[e]
                if comp[n] < 0:
                    comp[n] = n_comp
                    flip[n] = want
                    queue.append(n)
        n_comp += 1                   # (a non-orientable piece keeps the first assignment)
    oriented = np.where(flip[:, None] == 1, f[:, ::-1], f)
    # outward per component: closed -> enclosed volume, open -> vector area along up
    p0, p1, p2 = v[oriented[:, 0]], v[oriented[:, 1]], v[oriented[:, 2]]
    cross = np.cross(p1 - p0, p2 - p0)
    centre = v.mean(axis=0)
    vol = np.einsum("ij,ij->i", p0 - centre, cross) / 6.0
    closed = np.bincount(comp, weights=(~closed_face).astype(float), minlength=n_comp) == 0
    score = np.where(closed, np.bincount(comp, weights=vol, minlength=n_comp),
                     np.bincount(comp, weights=cross @ up, minlength=n_comp))
    inward = score < 0.0
    flip ^= inward[comp].astype(np.int8)
    # all faces of a component reversed: it was wound inward; some: its winding was mixed
    n_flip = np.bincount(comp, weights=flip, minlength=n_comp)
    size = np.bincount(comp, minlength=n_comp)
    out = np.where(flip[:, None] == 1, f[:, ::-1], f).astype(np.int32)
    return Orientation(out, flip.astype(bool), n_comp, int(np.sum(n_flip == size)),
                       int(np.sum((n_flip > 0) & (n_flip < size))))


def side_agreement(vertices: np.ndarray, labels: np.ndarray, T_frame_jaw: np.ndarray) -> dict[int, bool]:
    """FDI → whether the tooth's centroid lies on the jaw-frame side ``anatomy.side_sign`` names
    (``T_frame_jaw`` (4, 4): the jaw frame in the vertices' frame)."""
    R, o = T_frame_jaw[:3, :3], T_frame_jaw[:3, 3]
    out = {}
    for t in np.unique(labels[labels != 0]):
        x = float((np.asarray(vertices)[labels == t].mean(axis=0) - o) @ R[:, 0])
        out[int(t)] = (x > 0.0) == (anatomy.side_sign(int(t)) > 0)
    return out


def reflect_x(vertices: np.ndarray, faces: np.ndarray, T_frame_jaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3), faces (M, 3)): the mesh reflected about the jaw frame's y–z (sagittal)
    plane, faces reversed so the winding stays outward."""
    R, o = T_frame_jaw[:3, :3], T_frame_jaw[:3, 3]
    x = R[:, 0]
    v = np.asarray(vertices, dtype=np.float64)
    v = v - 2.0 * ((v - o) @ x)[:, None] * x[None, :]
    return v, np.ascontiguousarray(np.asarray(faces)[:, ::-1])
