"""Returns of scripted behaviours in the training env: scanning beats holding, holding beats leaving.

The paper's terms alone made leaving pay (a "far" exit after a few decisions returned more than
staying for the whole horizon); the early-exit charge (sim_twin/reward.py) fixes that. This runs
real lockstep episodes on training jaws with the paper's reward and curriculum stage 0."""

from __future__ import annotations

import numpy as np
import pytest

from oralscan.policy_models.baselines import DenseSweepPolicy
from oralscan.runtime.session import SessionConfig
from oralscan.sim_twin.coverage import CoverageConfig
from oralscan.sim_twin.env import EnvConfig, ScanEnv
from oralscan.sim_twin.reward import RewardConfig, RewardFunction
from oralscan.sim_twin.rollout import RolloutConfig

HORIZON = 40


def _episode(env: ScanEnv, seed: int, behaviour: str) -> tuple[float, str]:
    """(return, termination) of one episode of ``behaviour`` on training jaw ``seed``."""
    memory, proprio = env.reset(jaw_seed=seed, noise_seed=0)
    ro = env.ro
    teacher = DenseSweepPolicy(ro.jaw, ro.T_world_jaw, ro.cfg.workspace, ro.kinematics, q_plan=ro.q_start) \
        if behaviour == "scan" else None
    back = np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])      # sideways off the arch, out of the box side
    while True:
        if behaviour == "scan":
            action = teacher.act(memory, proprio)
        elif behaviour == "leave":
            action = back
        else:
            action = np.zeros(6)
        res = env.step(action)
        memory, proprio = res.memory, res.proprio
        if res.done:
            return env.ep_return, res.info["termination"]


@pytest.mark.parametrize("seed", [0, 7])
def test_scanning_beats_holding_beats_leaving(seed):
    env = ScanEnv(EnvConfig(rollout=RolloutConfig(session=SessionConfig(horizon=HORIZON),
                                                  coverage=CoverageConfig(gate="normal")),
                            jaw_seeds=(seed,)))
    scan, _ = _episode(env, seed, "scan")
    hold, _ = _episode(env, seed, "hold")
    leave, ended = _episode(env, seed, "leave")
    assert ended == "far", f"driving off the arch should end the scan on 'far', got {ended!r}"
    assert scan > hold > leave, f"returns scan {scan:.1f}, hold {hold:.1f}, leave {leave:.1f}"


def test_exit_charge_is_the_most_staying_could_lose():
    r = RewardFunction(RewardConfig())
    cfg = r.cfg
    per_step = cfg.lambda_cov * cfg.beta_stag + cfg.lambda_near * cfg.beta_near
    expected = sum(per_step + cfg.lambda_step * m / 150 for m in range(11, 151))
    assert r.exit_charge(10, 150) == pytest.approx(expected)
    assert r.exit_charge(150, 150) == 0.0
    assert RewardFunction(RewardConfig(exit_charge=False)).exit_charge(10, 150) == 0.0
