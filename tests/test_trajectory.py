"""FR3 joint follower (drivers.fr3.otg) and the runtime's trajectory generation: limit properties."""

from __future__ import annotations

import numpy as np
import pytest

from oralscan.drivers.config import ConfigError, from_dict
from oralscan.drivers.fr3 import limits as L
from oralscan.drivers.fr3.otg import JointFollower, safe_acceleration
from oralscan.runtime.trajectory import TrajectoryConfig, TrajectoryGenerator

RTOL = 1e-6


class LimitChecker:
    """Checks a stream of follower outputs against the FR3 limits, within RTOL relative:
    position limits; the position-dependent velocity limit for sample velocities and for
    finite-difference velocities (at the step's start; at 1 kHz also at its end);
    acceleration and jerk for the samples and for first/second/third finite differences."""

    def __init__(self, follower: JointFollower) -> None:
        self.f, self.dt = follower, follower.dt
        self.hist: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.samples = 0

    def _v_bounds(self, q):
        lo, up = L.velocity_limits(q)
        tol = RTOL * L.DQ_MAX
        return np.maximum(lo, -self.f.dq_max) - tol, np.minimum(up, self.f.dq_max) + tol

    def __call__(self, q, dq, ddq) -> None:
        f, dt = self.f, self.dt
        a_tol, j_tol = f.ddq_max * (1 + RTOL), f.dddq_max * (1 + RTOL)
        errors = []
        if np.any(q < L.Q_MIN - RTOL * np.abs(L.Q_MIN)) or np.any(q > L.Q_MAX + RTOL * np.abs(L.Q_MAX)):
            errors.append("position")
        lo, up = self._v_bounds(q)
        if np.any(dq < lo) or np.any(dq > up):
            errors.append("velocity")
        if np.any(np.abs(ddq) > a_tol):
            errors.append("acceleration")
        if self.hist:
            pq, pdq, pddq = self.hist[-1]
            v = (q - pq) / dt
            lo0, up0 = self._v_bounds(pq)
            if np.any(v < lo0) or np.any(v > up0) or (dt <= 1e-3 and (np.any(v < lo) or np.any(v > up))):
                errors.append("finite-difference velocity")
            if np.any(np.abs(dq - pdq) / dt > a_tol) or np.any(np.abs(ddq - pddq) / dt > j_tol):
                errors.append("finite-difference acceleration/jerk of dq, ddq")
            qs = [h[0] for h in self.hist[-3:]] + [q]
            if len(qs) >= 3 and np.any(np.abs(qs[-1] - 2 * qs[-2] + qs[-3]) / dt**2 > a_tol):
                errors.append("second difference of q")
            if len(qs) == 4:
                d3 = np.abs(qs[3] - 3 * qs[2] + 3 * qs[1] - qs[0]) / dt**3
                if np.any(d3 > j_tol + 1e-12 / dt**3):
                    errors.append("third difference of q")
        assert not errors, f"limit violation after {self.samples} samples: {errors}"
        self.hist = (self.hist + [(q, dq, ddq)])[-3:]
        self.samples += 1


def random_targets(rng, n):
    """Targets over and beyond the joint range, 40 % pinned just outside a limit (the hardest
    approach), half the arms with random target velocities up to 1.5 × the cap."""
    q = rng.uniform(L.Q_MIN - 0.3, L.Q_MAX + 0.3, (n, 7))
    at_limit = rng.random((n, 7)) < 0.4
    q[at_limit] = np.where(rng.random((n, 7)) < 0.5, L.Q_MIN - 0.1, L.Q_MAX + 0.1)[at_limit]
    dq = rng.uniform(-1.5, 1.5, (n, 7)) * L.DQ_MAX * (rng.random((n, 1)) < 0.5)
    return q, dq


def run_sequences(n_arms, cycles, dt, factor, seed, max_hold_s=0.6):
    """n_arms random target sequences (each target held 1 cycle … max_hold_s), checked every cycle.
    Returns the follower and the number of targets issued."""
    rng = np.random.default_rng(seed)
    f = JointFollower(dt, L.ScaledLimits(dynamics_factor=factor), batch=n_arms)
    f.reset(rng.uniform(L.Q_MIN, L.Q_MAX, (n_arms, 7)))  # includes starts inside the margin
    check = LimitChecker(f)
    q_t, dq_t = random_targets(rng, n_arms)
    max_hold = max(2, int(max_hold_s / dt))
    hold = rng.integers(1, max_hold, n_arms)
    issued = n_arms
    for _ in range(cycles):
        s = f.step(q_t, dq_t)
        check(s.q, s.dq, s.ddq)
        hold -= 1
        due = hold <= 0
        if due.any():
            q_t[due], dq_t[due] = random_targets(rng, int(due.sum()))
            hold[due] = rng.integers(1, max_hold, int(due.sum()))
            issued += int(due.sum())
    return f, issued


@pytest.mark.parametrize("factor,n_arms,seed", [(1.0, 4000, 1), (1.0, 2000, 2), (0.5, 2000, 3), (0.2, 2000, 4)])
def test_100hz_random_sequences_respect_limits(factor, n_arms, seed):
    # 10,000 sequences in all (4000 + 2000 + 2000 + 2000), 1.2 s each, several targets per sequence.
    _, issued = run_sequences(n_arms, cycles=120, dt=0.01, factor=factor, seed=seed)
    assert issued > 3 * n_arms


@pytest.mark.parametrize("factor,seed", [(1.0, 5), (0.5, 6)])
def test_1khz_random_sequences_respect_limits(factor, seed):
    run_sequences(200, cycles=1500, dt=0.001, factor=factor, seed=seed, max_hold_s=0.4)


def test_full_speed_approach_to_every_limit_stays_under_velocity_curve():
    f = JointFollower(0.001, L.ScaledLimits(1.0))
    check = LimitChecker(f)
    for start, goal in ((L.Q_MIN + 0.06, L.Q_MAX + 1.0), (L.Q_MAX - 0.06, L.Q_MIN - 1.0)):
        f.reset(start)
        check.hist = []
        for _ in range(4000):
            s = f.step(goal, np.where(goal > 0, 1.0, -1.0) * L.DQ_MAX)
            check(s.q, s.dq, s.ddq)
        # it arrives at the clamp and stays there, at rest
        assert np.allclose(s.q, np.clip(goal, f.q_lo, f.q_hi), atol=1e-9)
        assert f.at_rest(1e-9)


def test_brake_reaches_standstill_within_limits():
    f = JointFollower(0.001, L.ScaledLimits(1.0))
    check = LimitChecker(f)
    f.reset(np.zeros(7) + (L.Q_MIN + L.Q_MAX) / 2)
    for _ in range(300):
        s = f.step(L.Q_MAX, L.DQ_MAX)
        check(s.q, s.dq, s.ddq)
    assert np.abs(s.dq).max() > 1.0
    for _ in range(2000):
        s = f.brake()
        check(s.q, s.dq, s.ddq)
        if f.at_rest():
            break
    assert f.at_rest()
    held = f.brake()
    assert np.array_equal(held.q, s.q)


def test_non_finite_and_misshaped_targets_raise_and_keep_state():
    f = JointFollower(0.01)
    f.reset(np.array([0, -0.3, 0, -2.2, 0, 2.0, 0.8]))
    before = f.state
    for bad in (np.full(7, np.nan), np.array([0, 0, 0, np.inf, 0, 0, 0.0]), np.zeros(6)):
        with pytest.raises(ValueError, match="q_target"):
            f.step(bad)
    with pytest.raises(ValueError, match="dq_target"):
        f.step(before.q, np.full(7, np.nan))
    assert np.array_equal(f.state.q, before.q)


def test_reset_validates_state():
    f = JointFollower(0.001)
    with pytest.raises(ValueError, match="position limits"):
        f.reset(L.Q_MAX + 0.01)
    with pytest.raises(ValueError, match="dq"):
        f.reset(np.zeros(7) + (L.Q_MIN + L.Q_MAX) / 2, dq=np.full(7, 10.0))
    with pytest.raises(RuntimeError, match="reset"):
        JointFollower(0.001).step(np.zeros(7))


def test_safe_acceleration_lowers_small_k_joints_and_rejects_tiny_margin():
    a = safe_acceleration(L.ScaledLimits(1.0, 0.05), 0.001)
    assert np.all(a > 0) and np.all(a <= 10.0)
    assert a[4] == 10.0 and a[6] == 10.0  # k = 34: the full rate limit fits under the curve
    assert a[1] < 3.0  # joint 2 (k = 5.17) must brake gently
    assert np.all(safe_acceleration(L.ScaledLimits(1.0, 0.2), 0.001) >= a)  # more margin, more acceleration
    with pytest.raises(ConfigError, match="position_margin"):
        safe_acceleration(L.ScaledLimits(1.0, 0.0), 0.001)


def test_trajectory_generator_from_config():
    cfg = from_dict(TrajectoryConfig, {"dynamics_factor": 0.3, "position_margin": 0.1})
    gen = TrajectoryGenerator(cfg)
    assert np.allclose(gen.follower.dq_max, 0.3 * L.DQ_MAX)
    assert np.allclose(gen.follower.q_hi, L.Q_MAX - 0.1)
    q0 = np.array([0, -0.3, 0, -2.2, 0, 2.0, 0.8])
    gen.reset(q0)
    target = q0 + 0.2
    check = LimitChecker(gen.follower)
    for _ in range(300):
        s = gen.step(target)
        check(s.q, s.dq, s.ddq)
    assert np.allclose(gen.state.q, target, atol=1e-9)
    with pytest.raises(ConfigError, match="dynamics_factor"):
        from_dict(TrajectoryConfig, {"dynamics_factor": 0.0})
    with pytest.raises(ConfigError, match="unknown"):
        from_dict(TrajectoryConfig, {"dt_s": 0.01})
