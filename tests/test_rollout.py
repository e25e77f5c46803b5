"""Lockstep rollouts: start pose, the session's step rule, arm semantics, terminations, results."""

import numpy as np
import pytest

from oralscan.policy_models.baselines import HoldPolicy, relative_action
from oralscan.policy_models.baselines.view_filter import tcp_pose_from_proprio
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.policy import Policy
from oralscan.runtime.session import GateConfig, SessionConfig
from oralscan.sim_twin.jaws import generate_jaw
from oralscan.sim_twin.metrics import episode_metrics
from oralscan.sim_twin.rollout import ArmConfig, LockstepRollout, RolloutConfig


class Constant(Policy):
    """The same raw action every step."""

    def __init__(self, action):
        self.action = np.asarray(action, dtype=np.float64)

    def reset(self):
        pass

    def act(self, memory, proprio):
        return self.action.copy()


class GoTo(Policy):
    """Moves the TCP toward a fixed world position, keeping its orientation."""

    def __init__(self, ws, p_world):
        self.ws, self.p = ws, np.asarray(p_world, dtype=np.float64)

    def reset(self):
        pass

    def act(self, memory, proprio):
        T = tcp_pose_from_proprio(proprio, self.ws)
        goal = T.copy()
        goal[:3, 3] = self.p
        return relative_action(T, goal)


class Recorder:
    """A RolloutObserver that keeps what it sees."""

    def __init__(self):
        self.ticks, self.steps = [], []

    def on_tick(self, stamp_ns, q, dq):
        self.ticks.append((stamp_ns, q.copy(), dq.copy()))

    def on_step(self, frame, T_world_scanner, record, c_bar):
        self.steps.append((frame.stamp_ns, record, c_bar))


@pytest.fixture(scope="module")
def jaw():
    return generate_jaw(10_001, "lower")


@pytest.fixture(scope="module")
def kin():
    return Kinematics()


@pytest.fixture(scope="module")
def rollout(jaw, kin):
    return LockstepRollout(jaw, RolloutConfig(session=SessionConfig(horizon=10)), kinematics=kin)


def test_start_pose_looks_down_onto_the_anterior_teeth(rollout, jaw, kin):
    T = rollout.T_world_tcp_start
    np.testing.assert_allclose(kin.fk(rollout.q_start, "tcp"), T, atol=1e-9)
    assert T[2, 2] == pytest.approx(-1.0, abs=1e-3)                    # optical axis down
    p_jaw = np.linalg.inv(rollout.T_world_jaw) @ np.append(T[:3, 3], 1.0)
    lo, hi = jaw.crown_bounds()
    assert p_jaw[1] > 0.5 * hi[1]                                      # anterior
    assert p_jaw[2] == pytest.approx(hi[2], abs=0.003)                 # at the crowns' top
    np.testing.assert_allclose(rollout.T_world_jaw[:3, 3], rollout.cfg.workspace.centre_array - jaw.dental_centre)
    assert np.all(kin.q_min <= rollout.q_start) and np.all(rollout.q_start <= kin.q_max)


def test_hold_runs_the_horizon_and_coverage_equals_the_metrics(rollout):
    obs = Recorder()
    r = rollout.run(HoldPolicy(), "hold", observer=obs)
    assert r.termination == "horizon" and r.executed_steps == 10 and len(obs.steps) == 10
    assert np.all(np.diff(r.c_bar) >= 0.0) and r.c_bar[0] > 0.05                 # it sees teeth at once
    # the tracker's c̄ history is the appendix coverage of the accumulated reconstruction
    m = episode_metrics(r.reconstruction, rollout.reference, r.c_bar, 10, rollout.cfg.coverage.tau_cov, "horizon")
    assert m.avg_coverage == pytest.approx(r.c_bar[-1], abs=1e-12)
    assert m.c_teeth == pytest.approx(r.c_teeth[-1], abs=1e-12)
    assert m == r.metrics
    assert r.reconstruction.dtype == np.float32 and r.reconstruction.shape[1] == 3


def test_decisions_follow_the_gate_and_joint_states_every_tick(rollout):
    obs = Recorder()
    rollout.run(Constant([0.5, 0.0, 0.0, 0.0, 0.0, 0.0]), observer=obs)
    gate = rollout.cfg.gate
    stamps = np.array([s for s, _, _ in obs.steps])
    tick = rollout.cfg.tick_ns
    dt = np.diff(stamps) * 1e-9
    # small reachable moves: the arm arrives within a tick, the gate opens at min_period
    np.testing.assert_allclose(dt, gate.min_period, atol=1e-12)
    ticks = np.array([t for t, _, _ in obs.ticks])
    assert np.all(np.diff(ticks) == tick) and set(stamps) <= set(ticks)       # frames at ticks, after the push
    # every decision's state is the arm at rest at the target of the previous one
    recs = [rec for _, rec, _ in obs.steps]
    for prev, cur in zip(recs, recs[1:]):
        np.testing.assert_allclose(cur.T_world_tcp[:3, 3], prev.T_target[:3, 3], atol=2e-4)
        np.testing.assert_allclose(cur.dq, 0.0)
        # 0.5 of the 0.01 m scale along TCP x each step
        step = np.linalg.inv(prev.T_world_tcp) @ cur.T_world_tcp
        np.testing.assert_allclose(step[:3, 3], [0.005, 0.0, 0.0], atol=2e-4)


def test_unconverged_ik_moves_as_far_as_it_gets_and_the_gate_times_out(jaw, kin):
    cfg = RolloutConfig(session=SessionConfig(horizon=4), arm=ArmConfig(ik_max_iters=1),
                        gate=GateConfig(max_wait=0.3, pos_tol=1e-6, rot_tol=1e-6))
    ro = LockstepRollout(jaw, cfg, kinematics=kin)
    obs = Recorder()
    r = ro.run(Constant([1.0, 0.0, 0.0, 0.0, 0.0, 1.0]), observer=obs)
    assert r.ik_failures == 3                      # one DLS step cannot reach 1 cm + 0.04 rad to 0.1 mm / 1 mrad
    stamps = np.array([s for s, _, _ in obs.steps])
    np.testing.assert_allclose(np.diff(stamps) * 1e-9, 0.3, atol=1e-9)    # max_wait, never "reached"
    recs = [rec for _, rec, _ in obs.steps]
    for prev, cur in zip(recs, recs[1:]):                            # but it got closer to each target
        before = np.linalg.norm(prev.T_target[:3, 3] - prev.T_world_tcp[:3, 3])
        after = np.linalg.norm(prev.T_target[:3, 3] - cur.T_world_tcp[:3, 3])
        assert after < before


def test_leaving_the_teeth_ends_the_scan_as_far(jaw, kin):
    ro = LockstepRollout(jaw, RolloutConfig(session=SessionConfig(horizon=60)), kinematics=kin)
    ws = ro.cfg.workspace
    corner = ws.centre_array + np.array([ws.box_hi[0], ws.box_hi[1], ws.box_hi[2]]) * 0.999
    r = ro.run(GoTo(ws, corner))
    assert r.termination == "far" and r.executed_steps < 60
    assert r.metrics.termination == "far"
    assert np.linalg.norm(r.tcp_positions[-1] - corner) < 0.01


def test_episodes_are_deterministic_per_seed_and_noise_differs(rollout):
    a = rollout.run(Constant([0.3, 0.2, 0.0, 0.0, 0.0, 0.2]))
    b = rollout.run(Constant([0.3, 0.2, 0.0, 0.0, 0.0, 0.2]))
    c = rollout.run(Constant([0.3, 0.2, 0.0, 0.0, 0.0, 0.2]), seed=7)
    np.testing.assert_array_equal(a.reconstruction, b.reconstruction)
    np.testing.assert_array_equal(a.c_bar, b.c_bar)
    assert not np.array_equal(a.reconstruction, c.reconstruction)


def test_result_saves_what_the_metrics_need(rollout, tmp_path):
    r = rollout.run(HoldPolicy(), "hold")
    path = r.save_npz(tmp_path / "ep.npz")
    with np.load(path) as z:
        np.testing.assert_array_equal(z["reconstruction"], r.reconstruction)
        np.testing.assert_array_equal(z["c_bar"], r.c_bar)
        assert int(z["horizon"]) == 10 and str(z["termination"]) == "horizon" and str(z["policy"]) == "hold"
        np.testing.assert_array_equal(z["T_world_jaw"], rollout.T_world_jaw)


def test_mujoco_arm_tracks_the_same_targets(jaw, kin):
    ro = LockstepRollout(jaw, RolloutConfig(session=SessionConfig(horizon=4), mujoco=True), kinematics=kin)
    obs = Recorder()
    r = ro.run(Constant([0.5, 0.0, 0.0, 0.0, 0.0, 0.0]), observer=obs)
    assert r.executed_steps == 4 and r.contacts >= 0
    recs = [rec for _, rec, _ in obs.steps]
    moved = np.linalg.norm(recs[-1].T_world_tcp[:3, 3] - recs[0].T_world_tcp[:3, 3])
    assert 0.01 < moved < 0.02                                       # ~3 steps of 5 mm, PD-tracked
    assert r.c_bar[-1] > r.c_bar[0]
