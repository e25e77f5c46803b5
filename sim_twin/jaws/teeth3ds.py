"""Teeth3DS / 3DTeethSeg22 files: ``<ID>_<jaw>.obj`` (millimetres) with ``<ID>_<jaw>.json``
beside it (``id_patient``, ``jaw``, per-vertex ``labels`` (FDI, 0 = gingiva) and ``instances``).

``load_teeth3ds`` keeps the OBJ's vertex order (labels are per vertex) and converts to metres.
The dataset's coordinate frame is undocumented, so by default (``frame="auto"``) the mesh is
moved into the jaw frame: +z the occlusal normal of the crowns (teeth stand out of the gum),
+y toward the incisors, x = y × z, origin at the crowns' bounding-box centre. ``frame="as-is"``
keeps the file's coordinates (only mm → m). Every file problem raises ``Teeth3DSError`` naming
the file and the problem. Mesh problems a file can carry without looking wrong (degenerate
faces, faces wound inward or mixed, quadrants mirrored against the FDI labels) are repaired
with a warning, or refused with ``repair=False`` (``mesh_repair``). A loaded file is
``scanned``: its whole surface counts as reference.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from . import anatomy, mesh_repair
from .model import JawModel

__all__ = ["Teeth3DSError", "load_teeth3ds", "export_teeth3ds", "estimate_jaw_axes",
           "estimate_tooth_frames"]

_MM = 1e-3
_MIRROR_FRACTION = 0.25   # more teeth than this fraction on the wrong side: mirrored or contradictory
_LOG = logging.getLogger(__name__)


class Teeth3DSError(ValueError):
    """A Teeth3DS file is missing or invalid; the message names the file and the problem."""


def _parse_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3) float64 as written, faces (M, 3) int32 zero-based, polygons fanned)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise Teeth3DSError(f"{path}: OBJ file does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise Teeth3DSError(f"{path}: cannot read OBJ file: {exc}") from exc
    verts: list[list[str]] = []
    faces: list[list[int]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if line.startswith("v "):
            tok = line.split()
            if len(tok) not in (4, 5, 7):
                raise Teeth3DSError(f"{path}: line {lineno}: vertex needs 3 coordinates "
                                    f"(optionally w or r g b), got {line.strip()!r}")
            verts.append(tok[1:4])
        elif line.startswith("f "):
            tok = line.split()[1:]
            if len(tok) < 3:
                raise Teeth3DSError(f"{path}: line {lineno}: face needs at least 3 vertices, "
                                    f"got {line.strip()!r}")
            try:
                idx = [int(t.split("/")[0]) for t in tok]
            except ValueError:
                raise Teeth3DSError(f"{path}: line {lineno}: malformed face {line.strip()!r}") from None
            n = len(verts)
            idx = [i - 1 if i > 0 else n + i for i in idx]   # OBJ: 1-based, negative = relative
            faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    if not verts:
        raise Teeth3DSError(f"{path}: empty mesh (no vertices)")
    if not faces:
        raise Teeth3DSError(f"{path}: empty mesh (no faces)")
    try:
        v = np.array(verts, dtype=np.float64)
    except ValueError as exc:
        raise Teeth3DSError(f"{path}: malformed vertex coordinate: {exc}") from None
    if not np.all(np.isfinite(v)):
        raise Teeth3DSError(f"{path}: non-finite vertex coordinate")
    f = np.array(faces, dtype=np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise Teeth3DSError(f"{path}: face index out of range 1..{len(v)}")
    return v, f.astype(np.int32)


def _read_json(path: Path, n_vertices: int) -> tuple[str, str, np.ndarray]:
    if not path.exists():
        raise Teeth3DSError(f"{path}: missing JSON label file beside the OBJ")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise Teeth3DSError(f"{path}: malformed JSON: {exc}") from None
    if not isinstance(data, dict):
        raise Teeth3DSError(f"{path}: malformed JSON: top level must be an object")
    missing = [k for k in ("id_patient", "jaw", "labels") if k not in data]
    if missing:
        raise Teeth3DSError(f"{path}: missing key(s) {missing}")
    jaw = data["jaw"]
    if jaw not in ("upper", "lower"):
        raise Teeth3DSError(f"{path}: jaw must be 'upper' or 'lower', got {jaw!r}")
    raw = data["labels"]
    if not isinstance(raw, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in raw):
        raise Teeth3DSError(f"{path}: labels must be a list of integers")
    if len(raw) != n_vertices:
        raise Teeth3DSError(f"{path}: {len(raw)} labels for {n_vertices} vertices "
                            "(label count must equal the OBJ's vertex count)")
    labels = np.array(raw, dtype=np.int64)
    unknown = np.setdiff1d(np.unique(labels), anatomy.valid_labels(jaw))
    if len(unknown):
        raise Teeth3DSError(f"{path}: unknown labels {unknown.tolist()} for a {jaw} jaw "
                            "(allowed: 0 and the FDI numbers of that arch)")
    if "instances" in data and (not isinstance(data["instances"], list) or len(data["instances"]) != n_vertices):
        raise Teeth3DSError(f"{path}: instances must be a list with one entry per vertex")
    if not np.any(labels != 0):
        raise Teeth3DSError(f"{path}: no tooth labels (every vertex is gingiva)")
    return str(data["id_patient"]), jaw, labels.astype(np.int32)


def estimate_jaw_axes(vertices: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(4, 4) T_file_jaw: the jaw frame estimated from the labelled crowns.

    z: normal of the plane through the crown centroids, signed so crowns stand out of the gum;
    y: from the crowns' mean toward the incisors (lowest FDI positions), in that plane;
    x = y × z; origin: centre of the crowns' bounding box in the new axes.
    """
    ids = np.unique(labels[labels != 0])
    cents = np.array([vertices[labels == t].mean(axis=0) for t in ids])
    mean = cents.mean(axis=0)
    if len(ids) >= 3:
        z = np.linalg.svd(cents - mean)[2][2]
    else:
        z = np.array([0.0, 0.0, 1.0])
    gum = vertices[labels == 0]
    ref = gum.mean(axis=0) if len(gum) else mean - z
    teeth_mean = vertices[labels != 0].mean(axis=0)
    if np.dot(teeth_mean - ref, z) < 0.0:
        z = -z
    pos = np.array([anatomy.position_of(t) for t in ids])
    front = cents[pos == pos.min()].mean(axis=0)
    y = front - mean
    y -= np.dot(y, z) * z
    if np.linalg.norm(y) < 1e-9:
        y = np.cross(z, [1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    R = np.stack([x, y, z], axis=1)
    local = (vertices[labels != 0]) @ R
    centre = R @ (0.5 * (local.min(axis=0) + local.max(axis=0)))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, centre
    return T


def estimate_tooth_frames(vertices: np.ndarray, labels: np.ndarray, T_frame_jaw: np.ndarray) -> dict[int, np.ndarray]:
    """FDI → (4, 4) T_frame_tooth estimated from the crowns (frames as in ``JawModel``).

    z: the jaw's occlusal axis; y: horizontal outward normal of the arch at the tooth (from its
    neighbours' centroids); origin: the crown centroid's footprint at the crown's lowest vertex.
    """
    R = T_frame_jaw[:3, :3]
    z = R[:, 2]
    ids = np.unique(labels[labels != 0])
    cents = np.array([vertices[labels == t].mean(axis=0) for t in ids])
    order = np.argsort([anatomy.side_sign(t) * anatomy.position_of(t) for t in ids])
    ids, cents = ids[order], cents[order]
    mean = cents.mean(axis=0)
    frames = {}
    for k, t in enumerate(ids):
        a, b = cents[max(k - 1, 0)], cents[min(k + 1, len(ids) - 1)]
        tangent = b - a if len(ids) > 1 else R[:, 0]
        tangent -= np.dot(tangent, z) * z
        y = np.cross(z, tangent)
        if np.linalg.norm(y) < 1e-12:
            y = R[:, 1].copy()
        y /= np.linalg.norm(y)
        if np.dot(y, cents[k] - mean) < 0.0:
            y = -y
        x = np.cross(y, z)
        pts = vertices[labels == t]
        origin = cents[k] + (np.min((pts - cents[k]) @ z)) * z
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = np.stack([x, y, z], axis=1), origin
        frames[int(t)] = T
    return frames


def _repair(path: Path, vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray,
            repair: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """(vertices, faces, T_file_jaw, notes): degenerate faces dropped, winding made outward,
    a mirrored quadrant layout reflected (``mesh_repair``); with ``repair=False`` any of these
    raises instead. Vertices keep their order (labels are per vertex)."""
    notes = []

    def problem(text: str) -> None:
        if not repair:
            raise Teeth3DSError(f"{path}: {text} (load with repair=True to fix it)")
        notes.append(text)

    bad = mesh_repair.degenerate_faces(vertices, faces)
    if np.any(bad):
        if np.all(bad):
            raise Teeth3DSError(f"{path}: every face is degenerate (zero area or a repeated vertex)")
        problem(f"{int(bad.sum())} of {len(faces)} faces are degenerate (zero area or a repeated "
                "vertex); dropped")
        faces = faces[~bad]
    T_file_jaw = estimate_jaw_axes(vertices, labels)
    o = mesh_repair.orient_outward(vertices, faces, T_file_jaw[:3, 2])
    if o.inward_components or o.mixed_components:
        problem(f"{int(o.flipped.sum())} of {len(faces)} faces wound inward ({o.inward_components} "
                f"of {o.components} connected pieces wound inward, {o.mixed_components} with mixed "
                "winding); reversed to face outward")
        faces = o.faces
    agree = mesh_repair.side_agreement(vertices, labels, T_file_jaw)
    wrong = sorted(t for t, ok in agree.items() if not ok)
    if len(wrong) > _MIRROR_FRACTION * len(agree):
        if len(wrong) < (1.0 - _MIRROR_FRACTION) * len(agree):
            raise Teeth3DSError(f"{path}: teeth {wrong} lie on the side opposite to their FDI "
                                f"quadrant and {sorted(set(agree) - set(wrong))} do not: the labels "
                                "contradict the geometry")
        problem(f"quadrants mirrored: all {len(wrong)} teeth lie on the side opposite to their FDI "
                "quadrant (anatomy.side_sign); reflected about the sagittal plane")
        vertices, faces = mesh_repair.reflect_x(vertices, faces, T_file_jaw)
        T_file_jaw = estimate_jaw_axes(vertices, labels)
    return vertices, faces, T_file_jaw, notes


def load_teeth3ds(obj_path: str | Path, frame: str = "auto", repair: bool = True) -> JawModel:
    """A Teeth3DS scan as a JawModel (metres, vertex order kept, ``scanned=True``).

    Args:
        obj_path: ``.../<ID>_<jaw>.obj``; its ``.json`` must sit beside it.
        frame: "auto" (move into the jaw frame) or "as-is" (keep the file's axes).
        repair: drop degenerate faces, reverse faces wound inward and reflect a mirrored
            quadrant layout, logging a warning that names the file and what changed; False:
            raise on any of them.

    Raises:
        Teeth3DSError: missing/malformed OBJ or JSON, empty mesh, label count ≠ vertex count,
            unknown labels, labels that contradict the geometry (some teeth of a side on the
            wrong side), and with ``repair=False`` any problem that repair would fix.
    """
    if frame not in ("auto", "as-is"):
        raise ValueError(f"frame must be 'auto' or 'as-is', got {frame!r}")
    obj_path = Path(obj_path)
    verts_mm, faces = _parse_obj(obj_path)
    id_patient, jaw, labels = _read_json(obj_path.with_suffix(".json"), len(verts_mm))
    vertices, faces, T_file_jaw, notes = _repair(obj_path, verts_mm * _MM, faces, labels, repair)
    for note in notes:
        _LOG.warning("%s: %s", obj_path, note)
    if frame == "auto":
        T_jaw_file = np.linalg.inv(T_file_jaw)
        vertices = vertices @ T_jaw_file[:3, :3].T + T_jaw_file[:3, 3]
        T_out_jaw = np.eye(4)
    else:
        T_out_jaw = T_file_jaw
    frames = estimate_tooth_frames(vertices, labels, T_out_jaw)
    return JawModel(id=f"{id_patient}_{jaw}", arch=jaw, vertices=vertices, faces=faces,
                    labels=labels, tooth_frames=frames, scanned=True)


def export_teeth3ds(jaw: JawModel, folder: str | Path) -> tuple[Path, Path]:
    """Write ``jaw`` as ``<folder>/<arch>/<ID>/<ID>_<arch>.obj`` (mm) and its ``.json``.

    ``ID`` is ``jaw.id`` without a trailing ``_<arch>``. Vertices are written with 6 decimals
    of a millimetre (1 nm), so a reload reproduces them to < 1e-9 m.

    Returns:
        (obj_path, json_path).
    """
    suffix = f"_{jaw.arch}"
    ident = jaw.id[: -len(suffix)] if jaw.id.endswith(suffix) else jaw.id
    out = Path(folder) / jaw.arch / ident
    out.mkdir(parents=True, exist_ok=True)
    obj_path = out / f"{ident}_{jaw.arch}.obj"
    json_path = obj_path.with_suffix(".json")
    mm = jaw.vertices / _MM
    lines = [f"# {jaw.id}: {len(mm)} vertices, {len(jaw.faces)} faces, millimetres"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mm]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in jaw.faces]
    obj_path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    ids = {t: k + 1 for k, t in enumerate(jaw.tooth_ids)}
    instances = [ids.get(int(t), 0) for t in jaw.labels]
    json_path.write_text(json.dumps({"id_patient": ident, "jaw": jaw.arch,
                                     "labels": jaw.labels.tolist(), "instances": instances}),
                         encoding="utf-8")
    return obj_path, json_path
