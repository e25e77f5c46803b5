"""The geometric reference surface: what no scanner pose could see is not reference."""

import dataclasses

import numpy as np
import pytest

from oralscan.sim_twin.jaws import REGIONS, ReferenceSurfaces, export_teeth3ds, generate_jaw, load_teeth3ds
from oralscan.sim_twin.jaws.visibility import VisibilityConfig, visible_views, witness_pose
from oralscan.sim_twin.scanner import SimScanner, SimScannerConfig, depth_to_points


def _box(lo, hi):
    """Closed axis-aligned box (vertices (8, 3), outward faces (12, 3))."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = [[a, b, c] for a, b, c, _ in quads] + [[a, c, d] for a, _, c, d in quads]
    return v, np.array(f)


def _mesh(*boxes):
    vs, fs, n = [], [], 0
    for v, f in boxes:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def test_open_surface_is_visible_and_slots_and_contacts_are_not():
    # two 20 mm tall blocks 0.3 mm apart (a closed contact) and 4 mm from a third (a deep slot)
    v, f = _mesh(_box([-0.03, -0.04, 0.0], [0.0, 0.04, 0.02]), _box([0.0003, -0.04, 0.0], [0.01, 0.04, 0.02]),
                 _box([0.014, -0.04, 0.0], [0.03, 0.04, 0.02]))
    pts = np.array([[-0.02, 0.0, 0.02],       # top face: open
                    [0.0, 0.0, 0.01],         # wall facing the 0.3 mm contact
                    [0.012, 0.0, 0.0],        # floor of the 4 mm slot, 20 mm deep (outside the mesh: z = 0)
                    [0.01, 0.0, 0.019]])      # slot wall 1 mm below the rim
    nrm = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 0, 1.0], [1.0, 0, 0]])
    res = visible_views(v, f, pts, nrm)
    assert res.visible.tolist() == [True, False, False, True]
    assert res.excluded_fraction == pytest.approx(0.5)
    assert np.all(np.isnan(res.direction[~res.visible]))


def test_witness_poses_see_their_samples_in_the_simulated_scanner():
    jaw = generate_jaw(3, "lower")
    ref = ReferenceSurfaces.from_jaw(jaw)
    pick = np.random.default_rng(0).choice(ref.size, 40, replace=False)
    res = visible_views(jaw.vertices, jaw.faces, ref.points[pick], ref.normals[pick])
    assert res.visible.all()                               # the reference holds visible samples only
    scanner = SimScanner(SimScannerConfig(noise=False))
    scanner.set_mesh(jaw.vertices, jaw.faces)
    H, W = scanner.config.height, scanner.config.width
    for k, i in enumerate(pick):
        T = witness_pose(ref.points[i], res.direction[k], res.roll[k], res.distance)
        assert np.dot(ref.normals[i], res.direction[k]) > np.cos(np.radians(85.0))
        pts, pix = depth_to_points(scanner.render(T), scanner.K, return_pixels=True)
        world = pts @ T[:3, :3].T + T[:3, 3]
        near = np.abs(pix - [(H - 1) / 2, (W - 1) / 2]).max(axis=1) <= 1.0
        assert near.any() and np.linalg.norm(world[near] - ref.points[i], axis=1).min() < 3e-4


def test_procedural_reference_drops_contacts_and_subgingival_surface_only():
    jaw = generate_jaw(3, "lower")
    ref = ReferenceSurfaces.from_jaw(jaw)
    assert 0.15 < ref.hidden_fraction < 0.40
    coarse = ReferenceSurfaces.from_jaw(jaw, visibility=VisibilityConfig(n_rings=1, n_roll=2))
    assert coarse.n_hidden > ref.n_hidden                 # fewer views see less
    occlusal = [REGIONS.index("occlusal_mesial"), REGIONS.index("occlusal_distal")]
    proximal = [REGIONS.index("mesial"), REGIONS.index("distal")]
    scanned = ReferenceSurfaces.from_jaw(dataclasses.replace(jaw, scanned=True))
    assert scanned.n_hidden == 0 and scanned.size == ref.size + ref.n_hidden
    kept = {name: np.isin(ref.region, idx).sum() / np.isin(scanned.region, idx).sum()
            for name, idx in (("occlusal", occlusal), ("proximal", proximal))}
    assert kept["occlusal"] > 0.99 and kept["proximal"] < 0.8
    again = ReferenceSurfaces.from_jaw(jaw)
    assert again is ref                                      # cached per jaw content


def test_teeth3ds_files_keep_their_whole_surface(tmp_path):
    obj, _ = export_teeth3ds(generate_jaw(3, "lower"), tmp_path)
    jaw = load_teeth3ds(obj)
    assert jaw.scanned
    assert ReferenceSurfaces.from_jaw(jaw).n_hidden == 0


def test_visibility_masks_are_cached_on_disk_when_asked(tmp_path, monkeypatch):
    from oralscan.sim_twin.jaws import reference
    jaw = generate_jaw(3, "lower")
    first = ReferenceSurfaces.from_jaw(jaw)
    monkeypatch.setenv("ORALSCAN_REFERENCE_CACHE", str(tmp_path))
    monkeypatch.setattr(reference, "_CACHE", type(reference._CACHE)())
    written = ReferenceSurfaces.from_jaw(jaw)
    assert len(list(tmp_path.glob("*.npy"))) == 1
    monkeypatch.setattr(reference, "_CACHE", type(reference._CACHE)())
    read = ReferenceSurfaces.from_jaw(jaw)
    for ref in (written, read):
        assert np.array_equal(ref.points, first.points) and ref.n_hidden == first.n_hidden
