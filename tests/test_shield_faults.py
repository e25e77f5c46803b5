"""Fault policies against the jaw in the MuJoCo twin (lockstep): with the clearance shield the
wand never touches the jaw, without it the same policy does. A policy that drives straight into
the jaw, one that grazes along it, one that leads with the wand's tip into space the scanner
has not seen, and random actions; every tick's joint state is checked against the FR3 limits
(the lockstep arm keeps libfranka's position-dependent velocity limits: ``arm.velocity_curve``)."""

from __future__ import annotations

import numpy as np
import pytest

from oralscan.drivers.fr3 import limits as fr3
from oralscan.runtime.clearance import ClearanceConfig
from oralscan.runtime.policy import Policy
from oralscan.runtime.session import SessionConfig
from oralscan.sim_twin.jaws import HELD_OUT_SEEDS, generate_jaw
from oralscan.sim_twin.rollout import ArmConfig, LockstepRollout, RolloutConfig


class ConstantPolicy(Policy):
    """The same raw action (6,) every step (TCP frame: +z is the view direction, +y the wand's tip)."""

    def __init__(self, action) -> None:
        self.action = np.asarray(action, dtype=np.float64)

    def reset(self) -> None:
        pass

    def act(self, memory, proprio) -> np.ndarray:
        return self.action.copy()


class RandomPolicy(Policy):
    """Uniform raw actions in [-1, 1]⁶ from a seeded generator."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def act(self, memory, proprio) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, 6)


class LimitChecker:
    """Rollout observer: counts joint states outside the FR3 position or velocity limits."""

    def __init__(self) -> None:
        self.ticks = 0
        self.violations = 0

    def on_tick(self, stamp_ns, q, dq) -> None:
        self.ticks += 1
        lo, hi = fr3.velocity_limits(np.clip(q, fr3.Q_MIN, fr3.Q_MAX))
        bad = (q < fr3.Q_MIN) | (q > fr3.Q_MAX) | (dq < lo - 1e-3) | (dq > hi + 1e-3)
        self.violations += int(bad.any())

    def on_step(self, frame, T_world_scanner, record, c_bar) -> None:
        pass


def _rollout(seed: int, horizon: int, shield: bool) -> LockstepRollout:
    cfg = RolloutConfig(session=SessionConfig(horizon=horizon), mujoco=True, arm=ArmConfig(velocity_curve=True),
                        shield=ClearanceConfig(enabled=shield))
    return LockstepRollout(generate_jaw(seed, "lower"), cfg)


STRAIGHT = (0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
GRAZE = (1.0, 0.0, 0.4, 0.0, 0.0, 0.0)
UNSEEN = (0.0, 1.0, 0.4, 0.0, 0.0, 0.0)


def test_driving_straight_into_the_jaw_is_held_before_contact_and_touches_without_the_shield():
    ro = _rollout(HELD_OUT_SEEDS[0], 12, shield=True)
    checker = LimitChecker()
    res = ro.run(ConstantPolicy(STRAIGHT), "straight", observer=checker)
    assert res.contacts == 0 and checker.violations == 0
    assert res.shield_events >= 1 and res.shield_min_clearance < ro.cfg.shield.clearance
    ablation = _rollout(HELD_OUT_SEEDS[0], 12, shield=False).run(ConstantPolicy(STRAIGHT), "straight")
    assert ablation.contacts > 0 and ablation.shield_events == 0


@pytest.mark.parametrize("action", [GRAZE, UNSEEN], ids=["graze", "unseen_surface"])
def test_grazing_and_leading_into_unseen_space_never_touch(action):
    ro = _rollout(HELD_OUT_SEEDS[1], 12, shield=True)
    checker = LimitChecker()
    res = ro.run(ConstantPolicy(action), "fault", observer=checker)
    assert res.contacts == 0 and checker.violations == 0


def test_random_actions_never_touch():
    ro = _rollout(HELD_OUT_SEEDS[2], 15, shield=True)
    checker = LimitChecker()
    for episode in range(2):
        res = ro.run(RandomPolicy(episode), "random", observer=checker, seed=episode)
        assert res.contacts == 0, episode
    assert checker.violations == 0


@pytest.mark.slow
def test_random_actions_for_ten_thousand_ticks_against_the_jaw():
    """≥ 10⁴ control ticks of random actions on held-out jaws: 0 contacts, 0 limit violations."""
    checker = LimitChecker()
    contacts, episode = 0, 0
    while checker.ticks < 10_000:
        ro = _rollout(HELD_OUT_SEEDS[episode % len(HELD_OUT_SEEDS)], 60, shield=True)
        contacts += ro.run(RandomPolicy(100 + episode), "random", observer=checker, seed=episode).contacts
        episode += 1
    print(f"random actions: {episode} episodes, {checker.ticks} ticks, {contacts} contacts, "
          f"{checker.violations} limit violations")
    assert contacts == 0 and checker.violations == 0
