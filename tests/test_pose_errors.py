"""Pose-error injection (oralscan.sim_twin.pose_errors): each error acts exactly as documented,
and the lockstep session integrates with the believed (or corrected) pose."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from oralscan.drivers.config import ConfigError, from_dict
from oralscan.drivers.transforms import make_pose, so3_exp
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.pose_history import DropCounter, JointStateHistory
from oralscan.runtime.registration import PoseCorrector, RegistrationConfig
from oralscan.sim_twin.pose_errors import (PerturbedScanSession, PoseErrorConfig, PoseErrorModel,
                                           PoseErrorRandomization, sample_pose_errors)

Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])
DQ = np.array([0.2, -0.1, 0.15, 0.1, -0.2, 0.1, 0.3])   # rad/s


@pytest.fixture(scope="module")
def kin() -> Kinematics:
    return Kinematics()


def _history() -> JointStateHistory:
    """1 s of joint states at 100 Hz, moving at DQ."""
    h = JointStateHistory()
    for k in range(101):
        h.push(k * 10_000_000, Q0 + DQ * k * 0.01, DQ)
    return h


def test_zero_errors_believe_the_truth(kin):
    m = PoseErrorModel(kin, PoseErrorConfig())
    h = _history()
    T, q = m.believed_pose(h, 500_000_000)
    np.testing.assert_array_equal(T, m.true_pose(h, 500_000_000))
    assert PoseErrorConfig().is_zero


def test_handeye_error_is_scanner_side(kin):
    e = PoseErrorConfig(handeye_translation=(0.0005, -0.0003, 0.0004), handeye_rotation=(0.005, -0.0035, 0.007))
    m = PoseErrorModel(kin, e)
    h = _history()
    E = make_pose(so3_exp(np.array(e.handeye_rotation)), np.array(e.handeye_translation))
    for t in (0, 300_000_000, 1_000_000_000):
        T, _ = m.believed_pose(h, t)
        np.testing.assert_allclose(T, m.true_pose(h, t) @ E, atol=1e-12)


def test_joint_bias_is_added_to_the_readings(kin):
    bias = (0.001, -0.001, 0.002, 0.0, 0.0, -0.002, 0.001)
    m = PoseErrorModel(kin, PoseErrorConfig(joint_bias=bias))
    h = _history()
    T, q = m.believed_pose(h, 250_000_000)
    np.testing.assert_allclose(q, h.at(250_000_000).q + np.array(bias))
    np.testing.assert_allclose(T, kin.fk(q, "scanner"), atol=1e-12)


def test_session_reads_biased_joints_and_fits_with_the_believed_mount(kin):
    bias = (0.0, -0.001, 0.002, 0.0, 0.0, -0.002, 0.001)
    E = make_pose(so3_exp(np.array([0.005, 0.0, -0.003])), np.array([0.0005, 0.0, 0.0]))
    errors = PoseErrorConfig(joint_bias=bias, handeye_rotation=(0.005, 0.0, -0.003), handeye_translation=(0.0005, 0.0, 0.0),
                             stamp_offset=-0.02)
    session = PerturbedScanSession(None, kin, errors=errors)      # the policy is not used here
    h = _history()
    captured = session._resolver.resolve(h, 500_000_000, DropCounter())
    expect = h.at(480_000_000).q + np.array(bias)                 # what the runtime reads
    np.testing.assert_allclose(captured.joints.q, expect)
    np.testing.assert_allclose(session._path_joints(h, 500_000_000).q, expect)
    # the seed path past the newest joint state takes the newest reading, bias included, placed
    # with the runtime's FK (the believed mount, as the capture pose)
    path = session._seed_path(h, 1_000_000_000, captured.joints)(np.array([0, 50_000_000]))
    np.testing.assert_allclose(path[1], kin.fk(h.latest().q + np.array(bias), "scanner") @ E, atol=1e-12)
    # the corrector's pairs get these joints; the joint-bias anchor fits with the runtime's FK
    np.testing.assert_allclose(session.scanner_fk(expect), captured.T_world_scanner, atol=1e-12)
    np.testing.assert_allclose(session.scanner_fk(expect), kin.fk(expect, "scanner") @ E, atol=1e-12)


def test_stamp_offset_pairs_an_older_joint_state(kin):
    m = PoseErrorModel(kin, PoseErrorConfig(stamp_offset=-0.02))
    h = _history()
    T, q = m.believed_pose(h, 500_000_000)
    np.testing.assert_allclose(q, h.at(480_000_000).q)
    assert np.linalg.norm(T[:3, 3] - m.true_pose(h, 500_000_000)[:3, 3]) > 1e-4


def test_drift_grows_linearly_from_the_scan_start(kin):
    v, w = (1e-4, -5e-5, 2e-5), (5e-4, 0.0, -3e-4)
    m = PoseErrorModel(kin, PoseErrorConfig(drift_translation_rate=v, drift_rotation_rate=w))
    h = _history()
    m.reset(start_ns=200_000_000)
    t = 700_000_000                                     # 0.5 s into the scan
    T, _ = m.believed_pose(h, t)
    T0 = m.true_pose(h, t)
    np.testing.assert_allclose(T[:3, 3] - T0[:3, 3], 0.5 * np.array(v), atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], so3_exp(0.5 * np.array(w)) @ T0[:3, :3], atol=1e-12)


def test_jitter_has_the_configured_spread_and_is_reproducible(kin):
    m = PoseErrorModel(kin, PoseErrorConfig(jitter_translation_sd=1e-4, jitter_rotation_sd=1e-3), seed=3)
    h = _history()
    T0 = m.true_pose(h, 500_000_000)

    def draws(n):
        m.reset()
        return np.array([(np.linalg.inv(T0) @ m.believed_pose(h, 500_000_000)[0])[:3, 3] for _ in range(n)])

    d = draws(400)
    assert 0.85e-4 < d.std() < 1.15e-4 and abs(d.mean()) < 2e-5
    np.testing.assert_array_equal(draws(5), d[:5])


def test_training_randomisation_is_off_by_default_and_bounded():
    rng = np.random.default_rng(0)
    assert sample_pose_errors(PoseErrorRandomization(), rng).is_zero
    cfg = PoseErrorRandomization(enabled=True)
    for _ in range(20):
        e = sample_pose_errors(cfg, rng)
        assert np.linalg.norm(e.handeye_translation) <= cfg.handeye_translation_max + 1e-15
        assert np.linalg.norm(e.handeye_rotation) <= cfg.handeye_rotation_max + 1e-15
        assert max(abs(b) for b in e.joint_bias) <= cfg.joint_bias_max
        assert -cfg.stamp_offset_max <= e.stamp_offset <= 0.0
        from_dict(PoseErrorConfig, dataclasses.asdict(e))   # every draw is a valid config
    a = sample_pose_errors(cfg, np.random.default_rng(7))
    assert a == sample_pose_errors(cfg, np.random.default_rng(7))


def test_config_rejects_a_positive_stamp_offset():
    with pytest.raises(ConfigError, match="stamp_offset"):
        from_dict(PoseErrorConfig, {"stamp_offset": 0.01})
    with pytest.raises(ConfigError, match="joint_bias"):
        from_dict(PoseErrorConfig, {"joint_bias": [0.0] * 6})


@pytest.fixture(scope="module")
def rollout():
    from oralscan.sim_twin.jaws import HELD_OUT_SEEDS, generate_jaw
    from oralscan.sim_twin.pose_errors import PerturbedRollout
    from oralscan.sim_twin.rollout import RolloutConfig
    from oralscan.runtime.session import SessionConfig
    return PerturbedRollout(generate_jaw(HELD_OUT_SEEDS[0], "lower"), RolloutConfig(session=SessionConfig(horizon=10)))


def _sweep(ro):
    from oralscan.policy_models.baselines import DenseSweepPolicy
    return DenseSweepPolicy(ro.jaw, ro.T_world_jaw, ro.cfg.workspace, ro.kinematics)


def test_lockstep_session_integrates_the_believed_pose(rollout):
    e = PoseErrorConfig(handeye_translation=(0.0005, 0.0, 0.0))
    ep = rollout.run_perturbed(_sweep(rollout), e)
    assert len(ep.log.T_used) == ep.result.executed_steps
    for T_used, T_kin in zip(ep.log.T_used, ep.log.T_kin):
        np.testing.assert_array_equal(T_used, T_kin)
    np.testing.assert_allclose(ep.log.surface_errors("used"), 0.0005, atol=1e-9)


@pytest.mark.slow
def test_lockstep_correction_removes_drift(rollout):
    e = PoseErrorConfig(drift_translation_rate=(6e-4, -4e-4, 0.0))
    corrector = PoseCorrector(RegistrationConfig(enabled=True))
    ep = rollout.run_perturbed(_sweep(rollout), e, corrector)
    kin_err, used_err = ep.log.surface_errors("kin"), ep.log.surface_errors("used")
    assert corrector.accepted >= ep.result.executed_steps // 2
    # the last third: drift has grown and the model exists (the motion guard keeps the first
    # frames out until registration can check them, so the offset starts converging later)
    late = slice(2 * len(kin_err) // 3, None)
    assert np.mean(used_err[late]) < 0.3 * np.mean(kin_err[late])
