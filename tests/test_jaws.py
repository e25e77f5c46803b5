"""Procedural jaws: anatomy within published ranges, labels, determinism, crown and gum shape."""

import numpy as np
import pytest

from oralscan.drivers.config import ConfigError, from_dict
from oralscan.sim_twin.jaws import (HELD_OUT_SEEDS, REGIONS, TRAIN_SEEDS, JawGenConfig,
                                    ReferenceSurfaces, arch_measurements, export_teeth3ds,
                                    generate_jaw, jaws_from_spec, spec_ids)
from oralscan.sim_twin.jaws import anatomy

# Per-jaw limits (mm): cohort mean ± ~2.5 sd (REFERENCE.md), and limits on the 50-jaw means.
LIMITS = {
    "upper": {"intercanine": (31.0, 40.0), "intermolar": (46.0, 61.5), "depth": (26.0, 40.5)},
    "lower": {"intercanine": (22.5, 31.0), "intermolar": (45.0, 58.5), "depth": (21.0, 35.0)},
}
MEANS = {
    "upper": {"intercanine": (34.4, 36.4), "intermolar": (52.0, 55.6), "depth": (29.6, 34.5)},
    "lower": {"intercanine": (25.5, 27.9), "intermolar": (49.5, 53.9), "depth": (25.5, 30.7)},
}


@pytest.fixture(scope="module")
def hundred_jaws():
    return [generate_jaw(seed, arch) for seed in range(50) for arch in ("upper", "lower")]


def test_arch_dimensions_of_100_jaws(hundred_jaws):
    values = {"upper": [], "lower": []}
    for jaw in hundred_jaws:
        m = arch_measurements(jaw.landmarks, jaw.arch)
        for key, (lo, hi) in LIMITS[jaw.arch].items():
            assert lo <= m[key] * 1e3 <= hi, (jaw.id, key, m[key] * 1e3)
        values[jaw.arch].append(m)
    for arch, ms in values.items():
        for key, (lo, hi) in MEANS[arch].items():
            mean = np.mean([m[key] for m in ms]) * 1e3
            assert lo <= mean <= hi, (arch, key, mean)


def test_landmarks_lie_on_their_crowns(hundred_jaws):
    for jaw in hundred_jaws[:20]:
        for name, p in jaw.landmarks.items():
            tooth = int(name.rsplit("_", 1)[1])
            d = np.linalg.norm(jaw.tooth_vertices(tooth) - p, axis=1).min()
            assert d < 0.6e-3, (jaw.id, name, d)


def test_crown_sizes_match_the_anatomy_table(hundred_jaws):
    for jaw in hundred_jaws:
        for tooth in jaw.tooth_ids:
            T = jaw.tooth_frames[tooth]
            local = (jaw.tooth_vertices(tooth) - T[:3, 3]) @ T[:3, :3]
            md, bl = np.ptp(local[:, 0]) * 1e3, np.ptp(local[:, 1]) * 1e3
            height = local[:, 2].max() * 1e3
            row = anatomy.CROWN_TABLE_MM[jaw.arch][anatomy.position_of(tooth)]
            assert 0.8 <= md / row.width_md <= 1.2, (jaw.id, tooth, md)
            assert 0.8 <= bl / row.width_bl <= 1.2, (jaw.id, tooth, bl)
            assert 0.7 <= height / row.crown_height <= 1.3, (jaw.id, tooth, height)


def test_labels_cover_every_vertex_and_frame_is_centred(hundred_jaws):
    for jaw in hundred_jaws:
        assert jaw.labels.shape == (len(jaw.vertices),)
        assert set(np.unique(jaw.labels)) <= set(anatomy.valid_labels(jaw.arch).tolist())
        used = np.zeros(len(jaw.vertices), dtype=bool)
        used[jaw.faces.ravel()] = True
        assert used.all(), jaw.id                  # no stray vertex without a face
        assert np.allclose(jaw.dental_centre, 0.0, atol=1e-12)
        present = {anatomy.position_of(t) for t in jaw.tooth_ids}
        assert {1, 3, 6} <= present                 # centrals, canines, first molars never missing
        assert len(jaw.tooth_ids) >= 12


def test_quadrants_follow_the_jaw_frame(hundred_jaws):
    for jaw in hundred_jaws[:10]:
        for tooth in jaw.tooth_ids:
            x = jaw.tooth_vertices(tooth)[:, 0].mean()
            assert np.sign(x) == anatomy.side_sign(tooth), (jaw.id, tooth)
        incisors = [t for t in jaw.tooth_ids if anatomy.position_of(t) == 1]
        molars = [t for t in jaw.tooth_ids if anatomy.position_of(t) == 6]
        assert min(jaw.tooth_vertices(t)[:, 1].mean() for t in incisors) > \
            max(jaw.tooth_vertices(t)[:, 1].mean() for t in molars)          # +y anterior
        teeth_z = jaw.vertices[jaw.labels != 0][:, 2].mean()
        assert teeth_z > jaw.vertices[jaw.labels == 0][:, 2].mean()         # +z occlusal


def test_generation_is_deterministic_per_seed():
    a, b = generate_jaw(7, "lower"), generate_jaw(7, "lower")
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert np.array_equal(a.labels, b.labels)
    c = generate_jaw(8, "lower")
    assert a.vertices.shape != c.vertices.shape or not np.allclose(a.vertices, c.vertices)
    assert generate_jaw(7, "upper").arch == "upper"


def test_neighbouring_crowns_touch():
    import open3d as o3d
    for seed in (1, 2, 3):
        jaw = generate_jaw(seed, "lower")
        ids = set(jaw.tooth_ids)
        pairs = [(q * 10 + p, q * 10 + p + 1) for q in (3, 4) for p in range(1, 8)] + [(31, 41)]
        for a, b in pairs:
            if a not in ids or b not in ids:
                continue
            nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(jaw.tooth_vertices(a)))
            nns.knn_index()
            _, d2 = nns.knn_search(o3d.core.Tensor(jaw.tooth_vertices(b)), 1)
            assert np.sqrt(d2.numpy().min()) < 0.6e-3, (jaw.id, a, b)


def test_crowns_have_cusps_and_all_surfaces():
    jaw = generate_jaw(4, "upper")
    ref = ReferenceSurfaces.from_jaw(jaw)
    for tooth in jaw.tooth_ids:
        T = jaw.tooth_frames[tooth]
        local = (jaw.tooth_vertices(tooth) - T[:3, 3]) @ T[:3, :3]
        if anatomy.type_of(tooth) in ("molar", "premolar"):
            top = local[local[:, 2] > local[:, 2].max() - 3e-3]
            fossa = top[np.argmin(np.linalg.norm(top[:, :2], axis=1)), 2]
            assert local[:, 2].max() - fossa > 1.0e-3, tooth        # cusps above the fossa
        regions = ref.region[(ref.tooth == tooth) & ~ref.is_gum]
        for name in ("occlusal", "buccal", "lingual"):
            idx = [REGIONS.index(f"{name}_mesial"), REGIONS.index(f"{name}_distal")]
            assert np.isin(regions, idx).sum() >= 8, (tooth, name)


def test_gingival_margin_is_scalloped():
    jaw = generate_jaw(5, "lower")
    gum = jaw.vertices[jaw.labels == 0]
    mid, papilla = [], []
    for q in (3, 4):
        for p in range(1, 7):
            a, b = q * 10 + p, q * 10 + p + 1
            if a not in jaw.tooth_frames or b not in jaw.tooth_frames:
                continue
            for t in (a, b):
                T = jaw.tooth_frames[t]
                bl = anatomy.CROWN_TABLE_MM["lower"][p].width_bl * 1e-3
                probe = T[:3, 3] + T[:3, 1] * (0.5 * bl + 0.6e-3)
                near = np.linalg.norm(gum[:, :2] - probe[:2], axis=1) < 0.6e-3
                mid.append(gum[near, 2].max())
            Ta, Tb = jaw.tooth_frames[a], jaw.tooth_frames[b]
            probe = 0.5 * (Ta[:3, 3] + Tb[:3, 3]) + 0.5 * (Ta[:3, 1] + Tb[:3, 1]) * 2.5e-3
            near = np.linalg.norm(gum[:, :2] - probe[:2], axis=1) < 0.6e-3
            papilla.append(gum[near, 2].max())
    assert np.mean(papilla) - np.mean(mid) > 1.0e-3


def test_config_is_validated():
    with pytest.raises(ConfigError, match="missing_prob"):
        from_dict(JawGenConfig, {"missing_prob": 2.0})
    with pytest.raises(ValueError, match="arch"):
        generate_jaw(1, "middle")


def test_splits_are_disjoint_and_folders_work(tmp_path):
    assert len(TRAIN_SEEDS) == 80 and len(HELD_OUT_SEEDS) == 10
    assert not set(TRAIN_SEEDS) & set(HELD_OUT_SEEDS)
    assert spec_ids("held-out")[0] == "gen10000_lower"
    jaws = list(jaws_from_spec([3, 4], arch="both"))
    assert [j.id for j in jaws] == ["gen00003_upper", "gen00003_lower", "gen00004_upper", "gen00004_lower"]
    for j in jaws[:2]:
        export_teeth3ds(j, tmp_path)
    loaded = list(jaws_from_spec(tmp_path, arch="both"))
    assert sorted(j.id for j in loaded) == ["gen00003_lower", "gen00003_upper"]
    assert [j.id for j in jaws_from_spec(str(tmp_path), arch="lower")] == ["gen00003_lower"]
    with pytest.raises(ValueError, match="neither"):
        list(jaws_from_spec(tmp_path / "nowhere"))
