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


def test_a_ramped_line_keeps_every_joint_within_its_acceleration_and_ends_at_the_goal(kin):
    from oralscan.drivers.fr3 import limits as fr3
    from oralscan.sim_twin.rollout import KinematicArm
    q0 = np.array([0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398])
    short = np.array([0.05, -0.03, 0.02, 0.04, -0.05, 0.03, 0.1])
    long = np.array([0.6, -0.3, 0.2, 0.4, -0.5, 0.3, 0.8])     # long enough to cruise at the peak rate
    dt = 0.001
    for fraction, dq_goal in ((0.5, short), (0.5, long), (0.0, short)):
        arm = KinematicArm(kin, ArmConfig(accel_fraction=fraction))
        arm.reset(q0)
        goal = kin.fk(q0 + dq_goal, "tcp")
        assert arm.command(goal)
        dqs = []
        for _ in range(5000):
            arm.advance(dt)
            dqs.append(arm.dq)
            if not np.any(arm.dq) and len(dqs) > 1:
                break
        dqs = np.array([np.zeros(7), *dqs])
        acc = np.abs(np.diff(dqs, axis=0)) / dt                  # (ticks, 7) rad/s²
        np.testing.assert_allclose(kin.fk(arm.q, "tcp")[:3, 3], goal[:3, 3], atol=2e-4)
        assert (np.abs(dqs) <= 0.5 * fr3.DQ_MAX + 1e-9).all()      # speed_fraction 0.5
        if fraction:
            assert (acc <= fraction * fr3.DDQ_MAX * (1 + 1e-6) + 1e-6).all(), acc.max(axis=0)
            if dq_goal is long:
                assert np.isclose(np.abs(dqs).max(axis=0) / (0.5 * fr3.DQ_MAX), 1.0).any()   # it cruised
        else:
            assert acc.max() > 100.0                                 # the historical line: a velocity step


def test_the_mujoco_evaluation_ramps_its_lines_and_tracks_them_closely(jaw, kin):
    from dataclasses import replace
    from oralscan.policy_models.eval import EvalSettings
    from oralscan.sim_twin.rollout import MUJOCO_ACCEL_FRACTION, MujocoArm
    s = EvalSettings(horizon=6, tau_cov=0.0003, jaws="held-out", arch="lower", episodes=1, seed=0, mujoco=True,
                     reference_spacing=0.0005)
    cfg = s.rollout_config(0)
    assert cfg.arm.accel_fraction == MUJOCO_ACCEL_FRACTION
    assert replace(s, mujoco=False).rollout_config(0).arm.accel_fraction == 0.0
    lag = {}
    for fraction in (0.0, MUJOCO_ACCEL_FRACTION):
        ro = LockstepRollout(jaw, replace(cfg, arm=replace(cfg.arm, accel_fraction=fraction)), kinematics=kin)
        arm, errs = ro.arm, []
        step = arm.advance

        def advance(dt, _step=step, _arm=arm):
            _step(dt)
            errs.append(np.abs(_arm.world.q - _arm._q_cmd).max())
        arm.advance = advance
        assert isinstance(arm, MujocoArm)
        ro.run(Constant([1.0, -1.0, 0.0, 1.0, 1.0, -1.0]))
        lag[fraction] = max(errs)
    assert lag[MUJOCO_ACCEL_FRACTION] < 0.5 * lag[0.0], lag
