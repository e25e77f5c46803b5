"""Coverage tracker: equals a brute-force evaluation of the definition, incrementally."""

import numpy as np
import pytest

from oralscan.drivers.config import ConfigError, from_dict
from oralscan.sim_twin.coverage import CoverageConfig, CoverageTracker
from oralscan.sim_twin.jaws import REGIONS, ReferenceSurfaces, generate_jaw
from oralscan.sim_twin.metrics import coverage
from oralscan.sim_twin.scanner import SimScanner, SimScannerConfig, depth_to_points

TAU = 3e-4


def _random_reference(rng, n=400, teeth=(31, 32, 41)) -> ReferenceSurfaces:
    pts = rng.uniform(0.0, 0.004, (n, 3))
    nrm = rng.standard_normal((n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    ids = np.array(teeth)
    ti = rng.integers(0, len(ids), n).astype(np.int32)
    gum = rng.random(n) < 0.3
    region = np.where(gum, -1, rng.integers(0, len(REGIONS), n)).astype(np.int8)
    side = np.where(np.isin(region, (2, 3)), 1, np.where(np.isin(region, (4, 5)), -1, 0)).astype(np.int8)
    centres = np.array([pts[ti == k].mean(axis=0) for k in range(len(ids))])
    return ReferenceSurfaces("random", 5e-4, pts, nrm, ids[ti].astype(np.int32), ti, gum, region,
                             side, tuple(int(t) for t in ids), centres)


def _brute(ref, frames, gate):
    covered = np.zeros(ref.size, dtype=bool)
    history = []
    for P, cam in frames:
        d = np.sqrt(((ref.points[:, None, :] - P[None, :, :]) ** 2).sum(-1)).min(axis=1)
        hit = d <= TAU
        if gate:
            hit &= np.einsum("ij,ij->i", ref.normals, cam - ref.points) > 0.0
        new = np.flatnonzero(hit & ~covered)
        covered |= hit
        history.append((new, covered.copy()))
    return history


def _frac(mask, sel):
    return mask[sel].mean() if sel.any() else np.nan


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("gate", ["normal", "none"])
def test_tracker_equals_brute_force_on_random_sets(seed, gate):
    rng = np.random.default_rng(seed)
    ref = _random_reference(rng)
    frames = []
    for _ in range(5):
        near = ref.points[rng.choice(ref.size, 60)] + rng.normal(0.0, 2e-4, (60, 3))
        far = rng.uniform(-0.002, 0.006, (40, 3))
        frames.append((np.concatenate([near, far]), rng.uniform(-0.02, 0.02, 3)))
    tracker = CoverageTracker(ref, CoverageConfig(tau_cov=TAU, gate=gate, min_region_samples=1))
    for (P, cam), (new, cov) in zip(frames, _brute(ref, frames, gate == "normal")):
        T = np.eye(4)
        T[:3, 3] = cam
        upd = tracker.update(P, T)
        assert np.array_equal(upd.new, new)
        assert np.array_equal(tracker.covered, cov)
        teeth = ~ref.is_gum
        assert upd.c_teeth == pytest.approx(cov[teeth].mean())
        assert upd.c_adj_gum == pytest.approx(cov[ref.is_gum].mean())
        assert upd.c_bar == pytest.approx(0.5 * (cov[teeth].mean() + cov[ref.is_gum].mean()))
        for k, t in enumerate(ref.tooth_ids):
            mine = ref.tooth == t
            assert tracker.tooth_coverage[k] == pytest.approx(_frac(cov, mine & teeth))
            assert tracker.tooth_gum_coverage[k] == pytest.approx(_frac(cov, mine))
            assert tracker.buccal_coverage[k] == pytest.approx(_frac(cov, mine & (ref.side == 1)), nan_ok=True)
            assert tracker.lingual_coverage[k] == pytest.approx(_frac(cov, mine & (ref.side == -1)), nan_ok=True)
            for j in range(len(REGIONS)):
                want = _frac(cov, mine & (ref.region == j))
                assert tracker.region_coverage[k, j] == pytest.approx(want, nan_ok=True)


def test_points_far_outside_and_nan_rows_are_ignored():
    ref = _random_reference(np.random.default_rng(9))
    tracker = CoverageTracker(ref, CoverageConfig(tau_cov=TAU, gate="none"))
    P = np.concatenate([ref.points[:5], np.full((3, 3), np.nan), [[1.0, 1.0, 1.0], [-5.0, 0.0, 0.0]]])
    upd = tracker.update(P)
    assert set(range(5)) <= set(upd.new.tolist())
    assert tracker.update(np.zeros((0, 3))).new.size == 0
    tracker.reset()
    assert not tracker.covered.any() and tracker.c_bar == 0.0
    with pytest.raises(ValueError, match="camera"):
        CoverageTracker(ref).update(P)


def test_region_below_minimum_samples_is_nan():
    ref = _random_reference(np.random.default_rng(3), n=40)
    tracker = CoverageTracker(ref, CoverageConfig(min_region_samples=1000))
    assert np.all(np.isnan(tracker.region_coverage))
    assert np.all(np.isnan(tracker.buccal_coverage))


@pytest.fixture(scope="module")
def scanned():
    jaw = generate_jaw(2, "lower")
    ref = ReferenceSurfaces.from_jaw(jaw)
    scanner = SimScanner(SimScannerConfig())
    T_world_jaw = np.eye(4)
    T_world_jaw[:3, 3] = [0.4, -0.1, 0.05]
    scanner.set_mesh(jaw.vertices + T_world_jaw[:3, 3], jaw.faces)
    rng = np.random.default_rng(0)
    frames = []
    for tooth in (36, 35, 34, 33):
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])             # looking down −z onto the crowns
        T[:3, 3] = jaw.tooth_frames[tooth][:3, 3] + T_world_jaw[:3, 3] + [0.0, 0.0, 0.018]
        pts = depth_to_points(scanner.render(T, rng), scanner.K) @ T[:3, :3].T + T[:3, 3]
        frames.append((pts, T))
    return ref, T_world_jaw, frames


def test_tracker_on_scanner_frames_matches_appendix_coverage(scanned):
    ref, T_world_jaw, frames = scanned
    tracker = CoverageTracker(ref, CoverageConfig(gate="none"), T_world_ref=T_world_jaw)
    gated = CoverageTracker(ref, CoverageConfig(), T_world_ref=T_world_jaw)
    for P, T in frames:
        tracker.update(P, T)
        gated.update(P, T)
    world = tracker.reference
    acc = np.concatenate([P for P, _ in frames])
    assert tracker.c_teeth == pytest.approx(coverage(acc, world.points[~world.is_gum], 3e-4))
    assert tracker.c_adj_gum == pytest.approx(coverage(acc, world.points[world.is_gum], 3e-4))
    assert 0.0 < gated.c_bar <= tracker.c_bar
    k = ref.tooth_ids.index(36)
    assert tracker.tooth_coverage[k] > 0.3                      # the first molar was seen
    assert tracker.tooth_coverage[ref.tooth_ids.index(46)] == 0.0


def test_frontier_is_uncovered_next_to_covered(scanned):
    ref, T_world_jaw, frames = scanned
    tracker = CoverageTracker(ref, T_world_ref=T_world_jaw)
    tracker.update(*frames[0])
    front = tracker.frontier_mask(36)
    indptr, indices = ref.neighbours
    for i in np.flatnonzero(front)[:50]:
        nb = indices[indptr[i]:indptr[i + 1]]
        assert not tracker.covered[i] and tracker.covered[nb].any() and ref.tooth[i] == 36
    assert front.sum() > 0 and not (front & tracker.covered).any()


def test_config_validation():
    with pytest.raises(ConfigError, match="gate"):
        from_dict(CoverageConfig, {"gate": "sometimes"})
    with pytest.raises(ConfigError, match="tau_cov"):
        from_dict(CoverageConfig, {"tau_cov": 0.5})
