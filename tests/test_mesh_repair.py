"""Jaw files that could be silently misread: inward, mixed or degenerate faces and mirrored
quadrants are written from a clean jaw; loading gives the clean jaw back (or a clear refusal)."""

import logging

import numpy as np
import pytest

from oralscan.sim_twin.jaws import Teeth3DSError, export_teeth3ds, generate_jaw, load_teeth3ds
from oralscan.sim_twin.jaws.mesh_repair import degenerate_faces, orient_outward, side_agreement


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """(procedural jaw, its exported file loaded in the jaw frame, folder for the variants)."""
    jaw = generate_jaw(7, "lower")
    folder = tmp_path_factory.mktemp("clean")
    obj, _ = export_teeth3ds(jaw, folder)
    return jaw, load_teeth3ds(obj, repair=False), tmp_path_factory.mktemp("variants")


def _write(jaw, folder, name, vertices=None, faces=None, labels=None):
    variant = type(jaw)(id=f"{name}_lower", arch="lower",
                        vertices=jaw.vertices if vertices is None else vertices,
                        faces=jaw.faces if faces is None else faces,
                        labels=jaw.labels if labels is None else labels)
    return export_teeth3ds(variant, folder)[0]


def _same(a, b, n_vertices=None):
    n = n_vertices or len(b.vertices)
    assert np.abs(a.vertices[:n] - b.vertices).max() < 1e-9
    assert np.array_equal(a.faces, b.faces)
    assert np.array_equal(a.labels[:n], b.labels)
    assert set(a.tooth_frames) == set(b.tooth_frames)


def test_generated_jaws_need_no_repair():
    for seed, arch in ((3, "lower"), (12, "upper")):
        jaw = generate_jaw(seed, arch)
        assert not degenerate_faces(jaw.vertices, jaw.faces).any()
        o = orient_outward(jaw.vertices, jaw.faces, np.array([0.0, 0.0, 1.0]))
        assert not o.flipped.any() and o.inward_components == 0 and o.mixed_components == 0
        assert all(side_agreement(jaw.vertices, jaw.labels, np.eye(4)).values())


@pytest.mark.parametrize("form", ["inward", "mixed"])
def test_inward_and_mixed_winding_is_turned_outward(clean, form, caplog):
    jaw, ref, folder = clean
    faces = jaw.faces.copy()
    flip = np.ones(len(faces), bool) if form == "inward" else np.random.default_rng(1).random(len(faces)) < 0.4
    faces[flip] = faces[flip][:, ::-1]
    obj = _write(jaw, folder / form, "gen00007", faces=faces)
    with caplog.at_level(logging.WARNING, logger="oralscan.sim_twin.jaws.teeth3ds"):
        back = load_teeth3ds(obj)
    _same(back, ref)
    assert str(obj) in caplog.text and f"{int(flip.sum())} of {len(faces)} faces wound inward" in caplog.text
    with pytest.raises(Teeth3DSError, match="faces wound inward") as err:
        load_teeth3ds(obj, repair=False)
    assert str(obj) in str(err.value)


def test_degenerate_faces_are_dropped_and_counted(clean, caplog):
    jaw, ref, folder = clean
    n = len(jaw.vertices)
    gum = int(np.flatnonzero(jaw.labels == 0)[0])
    # three collinear vertices on the gum, a face on them, and faces with a repeated vertex
    extra = jaw.vertices[gum] + np.array([[0.0, 0.0, 0.0], [1e-4, 0.0, 0.0], [2e-4, 0.0, 0.0]])
    bad = np.array([[n, n + 1, n + 2], [gum, gum, 5], [5, 9, 5], [n, gum, 7]])   # n sits on gum
    faces = np.concatenate([jaw.faces[:100], bad, jaw.faces[100:]])
    obj = _write(jaw, folder / "degenerate", "gen00007", vertices=np.concatenate([jaw.vertices, extra]),
                 faces=faces, labels=np.concatenate([jaw.labels, np.zeros(3, np.int32)]))
    with caplog.at_level(logging.WARNING, logger="oralscan.sim_twin.jaws.teeth3ds"):
        back = load_teeth3ds(obj)
    _same(back, ref, n)
    assert f"4 of {len(faces)} faces are degenerate" in caplog.text and str(obj) in caplog.text
    with pytest.raises(Teeth3DSError, match="4 of .* faces are degenerate"):
        load_teeth3ds(obj, repair=False)


@pytest.mark.parametrize("reverse", [True, False], ids=["mirror", "mirror-and-inward"])
def test_mirrored_quadrants_are_reflected_back(clean, reverse, caplog):
    jaw, ref, folder = clean
    mirrored = jaw.vertices * np.array([-1.0, 1.0, 1.0])
    faces = jaw.faces[:, ::-1] if reverse else jaw.faces        # a mirror keeps or loses the winding
    obj = _write(jaw, folder / f"mirror{reverse}", "gen00007", vertices=mirrored, faces=faces)
    with caplog.at_level(logging.WARNING, logger="oralscan.sim_twin.jaws.teeth3ds"):
        back = load_teeth3ds(obj)
    _same(back, ref)
    assert "quadrants mirrored" in caplog.text
    with pytest.raises(Teeth3DSError, match="quadrants mirrored" if reverse else "faces wound inward"):
        load_teeth3ds(obj, repair=False)


def test_labels_that_contradict_the_geometry_are_refused(clean):
    jaw, _, folder = clean
    labels = jaw.labels.copy()
    for p in (1, 2, 3, 4):                     # swap 3p <-> 4p on four of the tooth pairs
        a, b = jaw.labels == 30 + p, jaw.labels == 40 + p
        labels[a], labels[b] = 40 + p, 30 + p
    obj = _write(jaw, folder / "swapped", "gen00007", labels=labels)
    with pytest.raises(Teeth3DSError, match="opposite to their FDI quadrant") as err:
        load_teeth3ds(obj)
    assert str(obj) in str(err.value) and "contradict" in str(err.value)
