"""Teeth3DS files: export → load round trip, frame estimation, every bad-file case."""

import json

import numpy as np
import pytest

from oralscan.sim_twin.jaws import Teeth3DSError, export_teeth3ds, generate_jaw, load_teeth3ds


@pytest.fixture(scope="module")
def jaw():
    return generate_jaw(11, "upper")


def test_round_trip_preserves_vertices_faces_and_labels(jaw, tmp_path):
    obj, js = export_teeth3ds(jaw, tmp_path)
    assert obj == tmp_path / "upper" / "gen00011" / "gen00011_upper.obj"
    data = json.loads(js.read_text())
    assert set(data) == {"id_patient", "jaw", "labels", "instances"}
    assert data["jaw"] == "upper" and len(data["labels"]) == len(jaw.vertices)
    back = load_teeth3ds(obj, frame="as-is")
    assert back.id == jaw.id and back.arch == "upper"
    assert np.abs(back.vertices - jaw.vertices).max() < 1e-9          # mm with 6 decimals
    assert np.array_equal(back.faces, jaw.faces)
    assert np.array_equal(back.labels, jaw.labels)
    assert set(back.tooth_frames) == set(jaw.tooth_ids)


def test_auto_frame_recovers_a_moved_jaw(jaw, tmp_path):
    c, s = np.cos(0.7), np.sin(0.7)
    T = np.array([[c, -s, 0, 0.1], [0, 0, -1, 0.02], [s, c, 0, -0.3], [0, 0, 0, 1.0]])
    obj, _ = export_teeth3ds(jaw.transformed(T), tmp_path)
    auto = load_teeth3ds(obj)
    assert np.allclose(auto.dental_centre, 0.0, atol=1e-9)
    err = np.linalg.norm(auto.vertices - jaw.vertices, axis=1)
    assert np.median(err) < 3e-3                      # axes estimated from the crowns
    molar = auto.tooth_vertices(26).mean(axis=0)
    incisor = auto.tooth_vertices(21).mean(axis=0)
    assert incisor[1] > molar[1] and molar[0] > 0.0    # +y anterior; 2x on +x (patient's left)


def _write(tmp_path, obj_text, payload, name="P1_lower"):
    obj = tmp_path / f"{name}.obj"
    obj.write_text(obj_text)
    if payload is not None:
        text = payload if isinstance(payload, str) else json.dumps(payload)
        (tmp_path / f"{name}.json").write_text(text)
    return obj


TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def _labels(labels):
    return {"id_patient": "P1", "jaw": "lower", "labels": labels, "instances": [0] * len(labels)}


@pytest.mark.parametrize("obj_text, payload, message", [
    (TRI, _labels([0, 31]), "2 labels for 3 vertices"),
    (TRI, _labels([0, 31, 99]), r"unknown labels \[99\]"),
    (TRI, _labels([0, 31, 11]), r"unknown labels \[11\] for a lower jaw"),
    ("# nothing\n", _labels([]), "empty mesh"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", _labels([0, 31, 31]), "no faces"),
    (TRI, None, "missing JSON"),
    (TRI, "{not json", "malformed JSON"),
    (TRI, {"jaw": "lower", "labels": [0, 31, 31]}, "missing key"),
    ("v 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", _labels([0, 31, 31]), "line 1: vertex needs 3"),
    ("v 0 0 x\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", _labels([0, 31, 31]), "malformed vertex"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 a\n", _labels([0, 31, 31]), "line 4: malformed face"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n", _labels([0, 31, 31]), "face index out of range"),
    (TRI, _labels([0, 0, 0]), "no tooth labels"),
])
def test_bad_files_name_the_file_and_the_problem(tmp_path, obj_text, payload, message):
    obj = _write(tmp_path, obj_text, payload)
    with pytest.raises(Teeth3DSError, match=message) as err:
        load_teeth3ds(obj)
    assert str(tmp_path) in str(err.value)
    assert isinstance(err.value, ValueError)


def test_missing_obj_and_polygon_faces(tmp_path):
    with pytest.raises(Teeth3DSError, match="does not exist"):
        load_teeth3ds(tmp_path / "nope_lower.obj")
    quad = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 1\nf 1/1 2/2 3/3 4/4\n"
    obj = _write(tmp_path, quad, _labels([0, 31, 32, 41]))
    jaw = load_teeth3ds(obj, frame="as-is")
    assert jaw.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    assert np.allclose(jaw.vertices[2], [1e-3, 1e-3, 0.0])            # mm → m
