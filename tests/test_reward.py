"""The paper's reward terms, each on a hand-built case (sim_twin/reward.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oralscan.drivers.config import ConfigError
from oralscan.sim_twin.reward import TERM_GROUPS, TERMS, CoverageSnapshot, RewardConfig, RewardFunction

K, J = 4, 8
CENTRE = np.zeros(3)
X = np.array([0.01, 0.0, 0.0])


def snap(c_bar=0.0, cov=None, region=None, buccal=None, lingual=None, dist=None, f_prev=math.nan,
         f_now=math.nan) -> CoverageSnapshot:
    return CoverageSnapshot(
        c_bar=c_bar, tooth_cov=np.zeros(K) if cov is None else np.asarray(cov, float),
        region_cov=np.zeros((K, J)) if region is None else np.asarray(region, float),
        buccal=np.zeros(K) if buccal is None else np.asarray(buccal, float),
        lingual=np.zeros(K) if lingual is None else np.asarray(lingual, float),
        tooth_dist=np.array([0.01, 0.03, 0.04, 0.05]) if dist is None else np.asarray(dist, float),
        frontier_prev=f_prev, frontier_now=f_now)


def fresh(**cfg) -> RewardFunction:
    rf = RewardFunction(RewardConfig(**cfg))
    rf.reset(K)
    return rf


def step(rf, s, x_prev=X, x_now=X, n=1, horizon=150, tau=0.75):
    return rf.step(s, x_prev, x_now, CENTRE, n, horizon, tau)


def test_defaults_are_the_papers_table():
    c = RewardConfig()
    assert (c.lambda_cov, c.beta_stag, c.lambda_tooth, c.beta_hit, c.beta_mile, c.lambda_global) == (40, 0.05, 1, 0.05, 0.25, 10)
    assert c.milestones == (0.2, 0.4, 0.6, 0.8, 0.9, 0.95, 0.98, 1.0)
    assert (c.lambda_focus, c.tail_fraction, c.focus_w_tail, c.focus_w_mean) == (12, 0.10, 0.65, 0.35)
    assert (c.lambda_frontier, c.frontier_scale, c.frontier_cap) == (0.5, 0.01, 1.0)
    assert (c.lambda_region, c.region_percentile, c.region_w_low, c.region_w_mean) == (2, 0.20, 0.75, 0.25)
    assert (c.lambda_depart, c.beta_depart, c.tau_depart, c.d_approach, c.d_leave) == (1, 0.25, 0.70, 0.022, 0.035)
    assert (c.lambda_buccal, c.lambda_lingual) == (8, 8)
    assert (c.lambda_near, c.beta_near, c.d_near_start, c.d_near_full) == (1.5, 2, 0.022, 0.050)
    assert (c.lambda_out, c.beta_out, c.d_out) == (1, 50, 0.08)
    assert (c.lambda_motion, c.lambda_step) == (0.1, 0.4)


def test_coverage_progress_and_stagnation():
    rf = fresh()
    r = step(rf, snap(c_bar=0.10))
    assert r["coverage_progress"] == pytest.approx(40 * 0.10) and r["stagnation"] == 0.0
    r = step(rf, snap(c_bar=0.10))
    assert r["coverage_progress"] == 0.0 and r["stagnation"] == pytest.approx(-40 * 0.05)


def test_first_hit_and_milestones_once_each():
    rf = fresh()
    r = step(rf, snap(cov=[0.0, 0.1, 0.45, 0.0]))
    assert r["tooth_hit"] == pytest.approx(2 * 0.05)                 # teeth 1 and 2 hit
    assert r["tooth_milestone"] == pytest.approx(2 * 0.25)           # tooth 2 passed 0.2 and 0.4
    r = step(rf, snap(cov=[0.0, 0.1, 0.45, 0.0]))
    assert r["tooth_hit"] == 0.0 and r["tooth_milestone"] == 0.0     # nothing new
    r = step(rf, snap(cov=[0.0, 1.0, 0.45, 0.0]))
    assert r["tooth_milestone"] == pytest.approx(8 * 0.25)           # tooth 1: all eight milestones


def test_global_completion_once_at_the_stage_threshold():
    rf = fresh()
    assert step(rf, snap(c_bar=0.70), tau=0.75)["global_completion"] == 0.0
    assert step(rf, snap(c_bar=0.76), tau=0.75)["global_completion"] == 10.0
    assert step(rf, snap(c_bar=0.80), tau=0.75)["global_completion"] == 0.0


def test_focus_lower_tail_mean():
    rf = fresh()
    cov = [0.2, 0.4, 0.6, 0.8]                 # K_tail = ceil(0.1 * 4) = 1 → L = 0.2, mean 0.5
    S = 0.65 * 0.2 + 0.35 * 0.5
    assert rf.focus_score(np.array(cov)) == pytest.approx(S)
    assert step(rf, snap(cov=cov))["focus"] == pytest.approx(12 * S)
    assert step(rf, snap(cov=cov))["focus"] == 0.0                   # no improvement, never negative
    rf2 = fresh()
    many = np.linspace(0.0, 1.0, 20)            # K = 20 → K_tail = 2 → L = mean of the two lowest
    assert rf2.focus_score(many) == pytest.approx(0.65 * many[:2].mean() + 0.35 * many.mean())


def test_frontier_progress_is_scaled_and_capped():
    rf = fresh()
    assert step(rf, snap(f_prev=0.020, f_now=0.016))["frontier"] == pytest.approx(0.5 * 0.4)
    assert step(rf, snap(f_prev=0.050, f_now=0.010))["frontier"] == pytest.approx(0.5 * 1.0)   # capped
    assert step(rf, snap(f_prev=0.010, f_now=0.020))["frontier"] == 0.0                         # moved away
    assert step(rf, snap())["frontier"] == 0.0                                                  # no frontier


def test_region_completion_on_the_active_tooth():
    rf = fresh()
    region = np.zeros((K, J))
    region[1] = 1.0                              # a far tooth completes: not active, no reward after step 1
    step(rf, snap(region=np.zeros((K, J))))
    assert step(rf, snap(region=region))["region"] == 0.0
    region2 = region.copy()
    region2[0] = [0.5, 0.5, 0.5, 0.5, 1.0, 1.0, 1.0, np.nan]      # the active tooth (nearest: index 0)
    u = np.array([0.5, 0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
    U = 0.75 * np.quantile(u, 0.2) + 0.25 * u.mean()
    assert step(rf, snap(region=region2))["region"] == pytest.approx(2.0 * U)


def test_departure_penalty_once_per_undercovered_tooth():
    rf = fresh()
    near0 = [0.01, 0.03, 0.04, 0.05]             # tooth 0 approached
    assert step(rf, snap(dist=near0, cov=[0.5, 0, 0, 0]))["departure"] == 0.0
    left = [0.04, 0.01, 0.04, 0.05]              # tooth 0 left at 0.04 ≥ 0.035 with c = 0.5 < 0.7
    assert step(rf, snap(dist=left, cov=[0.5, 0, 0, 0]))["departure"] == pytest.approx(-0.25)
    assert step(rf, snap(dist=left, cov=[0.5, 0, 0, 0]))["departure"] == 0.0      # at most once
    rf2 = fresh()
    step(rf2, snap(dist=near0, cov=[0.9, 0, 0, 0]))
    assert step(rf2, snap(dist=left, cov=[0.9, 0, 0, 0]))["departure"] == 0.0     # well covered: may leave


def test_side_progress_on_the_worst_tooth():
    rf = fresh()
    r = step(rf, snap(buccal=[0.2, 0.5, np.nan, 0.4], lingual=[0.1, 0.1, 0.3, np.nan]))
    assert r["side_buccal"] == pytest.approx(8 * 0.2) and r["side_lingual"] == pytest.approx(8 * 0.1)
    r = step(rf, snap(buccal=[0.9, 0.5, np.nan, 0.4], lingual=[0.1, 0.1, 0.3, np.nan]))
    assert r["side_buccal"] == pytest.approx(8 * 0.2)      # min rose 0.2 → 0.4
    assert r["side_lingual"] == 0.0


def test_working_distance_penalty_ramp():
    rf = fresh()
    assert step(rf, snap(dist=[0.02, 0.1, 0.1, 0.1]))["near"] == 0.0
    assert step(rf, snap(dist=[0.036, 0.1, 0.1, 0.1]))["near"] == pytest.approx(-1.5 * 2.0 * 0.5)
    assert step(rf, snap(dist=[0.2, 0.1, 0.1, 0.1]))["near"] == pytest.approx(-3.0)


def test_workspace_boundary_penalty():
    rf = fresh()
    assert step(rf, snap(), x_now=np.array([0.079, 0, 0]))["out"] == 0.0
    assert step(rf, snap(), x_now=np.array([0.0, 0.081, 0]))["out"] == pytest.approx(-50.0)


def test_motion_and_step_penalties():
    rf = fresh()
    r = step(rf, snap(), x_prev=np.zeros(3), x_now=np.array([0.003, 0.004, 0.0]), n=30, horizon=150)
    assert r["motion"] == pytest.approx(-0.1 * 0.005)
    assert r["step"] == pytest.approx(-0.4 * 30 / 150)


@pytest.mark.parametrize("group", list(TERM_GROUPS))
def test_group_switch_zeroes_exactly_its_terms(group):
    s = snap(c_bar=0.2, cov=[0.5, 0.3, 0.2, 0.1], dist=[0.04, 0.1, 0.1, 0.1], f_prev=0.02, f_now=0.01,
             buccal=[0.3] * 4, lingual=[0.3] * 4, region=np.full((K, J), 0.5))
    on = step(fresh(), s, x_now=np.array([0.09, 0, 0]), n=10)
    off = step(fresh(**{group: False}), s, x_now=np.array([0.09, 0, 0]), n=10)
    for t in TERMS:
        assert off[t] == (0.0 if t in TERM_GROUPS[group] else on[t])
    assert any(on[t] != 0.0 for t in TERM_GROUPS[group])
    assert on["total"] == pytest.approx(sum(on[t] for t in TERMS))


def test_bad_configs_and_teeth_mismatch():
    with pytest.raises(ConfigError):
        RewardConfig(d_near_start=0.05, d_near_full=0.02)
    with pytest.raises(ConfigError):
        RewardConfig(milestones=(0.5, 0.2))
    rf = RewardFunction()
    rf.reset(3)
    with pytest.raises(ValueError, match="teeth"):
        step(rf, snap())
