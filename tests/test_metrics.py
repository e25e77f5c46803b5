"""Metrics equal the appendix formulas evaluated by brute force."""

import numpy as np
import pytest

from oralscan.sim_twin.jaws import REGIONS, ReferenceSurfaces
from oralscan.sim_twin.metrics import (chamfer_distance, coverage, episode_metrics, is_success,
                                       lower_tail_quantile, normalized_auc)


def _dists(A, B):
    return np.sqrt(((A[:, None, :] - B[None, :, :]) ** 2).sum(-1))


@pytest.mark.parametrize("seed", range(5))
def test_chamfer_and_coverage_equal_brute_force(seed):
    rng = np.random.default_rng(seed)
    P, S = rng.uniform(0, 0.01, (70, 3)), rng.uniform(0, 0.01, (90, 3))
    D = _dists(P, S)
    assert chamfer_distance(P, S) == pytest.approx(D.min(1).mean() + D.min(0).mean(), rel=1e-6)
    for tau in (5e-4, 1e-3, 2e-3):
        assert coverage(P, S, tau) == pytest.approx(np.mean(D.min(0) <= tau))


def test_chamfer_edge_cases():
    S = np.zeros((1, 3))
    assert chamfer_distance(S, S) == 0.0
    assert chamfer_distance(np.array([[0.0, 0.0, 0.003]]), S) == pytest.approx(0.006)  # both directions summed
    assert chamfer_distance(np.zeros((0, 3)), S) == np.inf
    with pytest.raises(ValueError, match="empty"):
        chamfer_distance(S, np.zeros((0, 3)))


def test_normalized_auc_holds_the_final_value():
    assert normalized_auc([0.2, 0.5], horizon=4) == pytest.approx((0.2 + 0.5 + 0.5 + 0.5) / 4)
    assert normalized_auc([0.1, 0.3, 0.6], horizon=3) == pytest.approx(1.0 / 3.0)
    assert normalized_auc([], horizon=10) == 0.0
    with pytest.raises(ValueError, match="exceed"):
        normalized_auc([0.1] * 5, horizon=4)


def test_lower_tail_quantile_is_numpy_linear():
    c = [0.9, 0.2, 1.0, 0.95, 0.8, 0.85, 0.99, 0.7, 0.88, 0.93, 0.97, 0.6]
    s = np.sort(c)
    pos = 0.1 * (len(c) - 1)                           # type 7: h = (n − 1) q
    lo = int(np.floor(pos))
    assert lower_tail_quantile(c) == pytest.approx(s[lo] + (pos - lo) * (s[lo + 1] - s[lo]))
    assert lower_tail_quantile([0.5]) == 0.5
    assert is_success(0.85) and not is_success(0.8499)
    with pytest.raises(ValueError):
        lower_tail_quantile([])


def test_episode_metrics_on_a_small_reference():
    rng = np.random.default_rng(4)
    n = 60
    pts = rng.uniform(0, 0.005, (n, 3))
    teeth = np.array([31, 32, 33])
    ti = np.arange(n) % 3
    gum = np.arange(n) >= 45
    region = np.where(gum, -1, np.arange(n) % len(REGIONS)).astype(np.int8)
    ref = ReferenceSurfaces("r", 5e-4, pts, np.tile([0.0, 0.0, 1.0], (n, 1)), teeth[ti].astype(np.int32),
                            ti.astype(np.int32), gum, region, np.zeros(n, np.int8), (31, 32, 33),
                            np.zeros((3, 3)))
    P = pts[rng.random(n) < 0.6] + rng.normal(0, 1e-4, (1, 3))
    m = episode_metrics(P, ref, [0.1, 0.4, 0.5], horizon=5, tau_cov=3e-4, termination="far")
    D = _dists(P, pts)
    hit = D.min(0) <= 3e-4
    c_t, c_g = hit[~gum].mean(), hit[gum].mean()
    assert m.c_teeth == pytest.approx(c_t) and m.c_adj_gum == pytest.approx(c_g)
    assert m.avg_coverage == pytest.approx(0.5 * (c_t + c_g))
    per = [hit[~gum & (ti == k)].mean() for k in range(3)]
    assert m.per_tooth == pytest.approx(per)
    assert m.q10 == pytest.approx(np.quantile(per, 0.1))
    assert m.success == (m.q10 >= 0.85)
    assert m.chamfer == pytest.approx(D.min(1).mean() + D.min(0).mean(), rel=1e-6)
    assert m.auc == pytest.approx((0.1 + 0.4 + 0.5 * 3) / 5)
    assert (m.executed_steps, m.horizon, m.termination) == (3, 5, "far")
