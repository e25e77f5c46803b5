"""The training environment (sim_twin/env.py) on real lockstep episodes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from oralscan.drivers.config import ConfigError
from oralscan.runtime.policy import Policy
from oralscan.runtime.session import SessionConfig
from oralscan.sim_twin.coverage import CoverageConfig
from oralscan.sim_twin.curriculum import Curriculum, CurriculumStage
from oralscan.sim_twin.env import EnvConfig, ScanEnv, VecScanEnv
from oralscan.sim_twin.jaws import HELD_OUT_SEEDS, generate_jaw
from oralscan.sim_twin.reward import TERMS
from oralscan.sim_twin.rollout import LockstepRollout, RolloutConfig

ACTION = np.array([0.6, -0.4, 0.2, 0.3, -0.2, 0.5])


def env_cfg(horizon: int = 6, gate: str = "normal", seeds: tuple[int, ...] = (0, 1), **kw) -> EnvConfig:
    return EnvConfig(rollout=RolloutConfig(session=SessionConfig(horizon=horizon), coverage=CoverageConfig(gate=gate)),
                     jaw_seeds=seeds, **kw)


class Constant(Policy):
    def reset(self) -> None:
        pass

    def act(self, memory, proprio):
        return ACTION.copy()


def test_held_out_jaws_are_refused():
    with pytest.raises(ConfigError, match="held-out"):
        EnvConfig(jaw_seeds=(3, HELD_OUT_SEEDS[0]))
    env = ScanEnv(env_cfg(seeds=(0,)))
    with pytest.raises(ConfigError, match="training jaws"):
        env.reset(jaw_seed=5)


def test_episode_matches_the_lockstep_rollout():
    """Same jaw, actions and noise seed: the env's coverage equals LockstepRollout.run's."""
    cfg = env_cfg(horizon=6, gate="none")
    ref = LockstepRollout(generate_jaw(0, "lower"), cfg.rollout).run(Constant(), seed=7)
    env = ScanEnv(cfg)
    memory, proprio = env.reset(jaw_seed=0, noise_seed=7)
    assert memory.shape == (3, 51, 55, 30) and memory.dtype == np.float32 and proprio.shape == (21,)
    c_bar = [env.ro.tracker.c_bar]
    tcp = [env.record.T_world_tcp[:3, 3].copy()]
    done = False
    while not done:
        res = env.step(ACTION)
        done = res.done
        c_bar.append(env.ro.tracker.c_bar)
        tcp.append(env.record.T_world_tcp[:3, 3].copy())
    assert res.time_out and res.info["termination"] == "horizon"
    np.testing.assert_allclose(c_bar, ref.c_bar, atol=1e-12)
    np.testing.assert_allclose(tcp, ref.tcp_positions, atol=1e-9)
    assert np.linalg.norm(tcp[-1] - tcp[0]) > 0.01          # the actions moved the scanner


def test_action_composition_is_the_sessions():
    env = ScanEnv(env_cfg(seeds=(0,)))
    env.reset(jaw_seed=0)
    T = env.record.T_world_tcp
    hold = env.target_for(np.zeros(6))
    np.testing.assert_allclose(hold, T, atol=1e-12)
    fwd = env.target_for(np.array([5.0, 0, 0, 0, 0, 0]))       # clipped to 1 → 0.01 m along TCP x
    np.testing.assert_allclose(fwd[:3, 3], T[:3, 3] + 0.01 * T[:3, 0], atol=1e-12)
    np.testing.assert_allclose(env.target_for(np.full(6, np.nan)), T, atol=1e-12)   # invalid: hold


def test_terms_logged_and_success_latch_with_refinement():
    easy = Curriculum(stages=(CurriculumStage(0.0, 0.0, 0.0, 0.5, 2, 2),))
    env = ScanEnv(env_cfg(horizon=20), curriculum=easy)
    env.reset(jaw_seed=0)
    r1 = env.step(ACTION)
    assert set(TERMS) <= set(r1.terms) and r1.reward == pytest.approx(sum(r1.terms[t] for t in TERMS))
    assert env.latched_at == 2 and not r1.done          # latched at decision 2, two refinement steps left
    r2 = env.step(ACTION)
    assert not r2.done
    r3 = env.step(ACTION)
    assert r3.done and not r3.time_out and r3.info["termination"] == "success"
    ep = r3.info["episode"]
    assert ep["success"] == 1.0 and ep["steps"] == 4 and set(ep["terms"]) == set(TERMS)
    assert ep["return"] == pytest.approx(r1.reward + r2.reward + r3.reward)
    assert ep["terms"]["step"] == pytest.approx(-0.4 * (2 + 3 + 4) / 20)
    assert easy.episodes == 1 and easy.success_rate == 1.0


def test_vec_env_batches_resets_and_logs():
    vec = VecScanEnv(2, env_cfg(horizon=3, seeds=(0,), memory_encoding="binary"), seed=3)
    obs = vec.get_observations()
    assert obs["memory"].shape == (2, 1, 51, 55, 30) and obs["proprio"].shape == (2, 21)
    acts = torch.tensor(np.stack([ACTION, -ACTION]), dtype=torch.float32)
    vec.step(acts)
    obs, rew, dones, extras = vec.step(acts)             # decisions 3 of 3: both end at the horizon
    assert dones.tolist() == [1, 1] and extras["time_outs"].tolist() == [1.0, 1.0]
    assert rew.shape == (2,) and torch.isfinite(rew).all()
    log = extras["log"]
    assert log["Curriculum/stage"] == 0.0 and 0.0 <= log["Episode/c_bar"] <= 1.0
    assert all(f"Reward/{t}" in log for t in TERMS)
    assert len(vec.finished) == 2 and vec.env_steps == 4
    assert all(e.session.steps == 1 for e in vec.envs)   # reset: the new episode's first decision
    assert float(obs["memory"].sum()) > 0                 # its first frame is in the memory


def test_pose_error_randomisation_perturbs_the_memory_not_the_motion():
    """With ``pose_errors.enabled`` each episode draws errors, and frames are integrated at the
    pose a real runtime would believe: same jaw, noise and actions, a different memory, the
    same TCP path (control stays on the true model). Off by default."""
    from oralscan.sim_twin.pose_errors import PoseErrorRandomization

    assert ScanEnv(env_cfg()).cfg.pose_errors.enabled is False
    runs = {}
    for enabled in (False, True):
        env = ScanEnv(env_cfg(horizon=4, pose_errors=PoseErrorRandomization(enabled=enabled)), seed=3)
        memory, _ = env.reset(jaw_seed=0, noise_seed=7)
        tcp = [env.record.T_world_tcp[:3, 3].copy()]
        for _ in range(3):
            memory = env.step(ACTION).memory
            tcp.append(env.record.T_world_tcp[:3, 3].copy())
        runs[enabled] = (env.pose_errors, memory, np.array(tcp))
    assert runs[False][0] is None
    errors = runs[True][0]
    assert errors is not None and not errors.is_zero and errors.stamp_offset <= 0.0
    np.testing.assert_allclose(runs[True][2], runs[False][2], atol=1e-12)  # the same motion
    assert not np.array_equal(runs[True][1], runs[False][1])               # a different memory
