"""The FR3 driver's 1 kHz joint streamer: random setpoint streams stay inside the limits."""

from __future__ import annotations

import numpy as np
import pytest

from oralscan.drivers.config import ConfigError, from_dict
from oralscan.drivers.fr3 import limits as L
from oralscan.drivers.fr3.streamer import JointStreamer, StreamerConfig, StreamerMode
from oralscan.runtime.trajectory import TrajectoryGenerator
from test_trajectory import LimitChecker

Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])
MS = 1_000_000


def _random_stream(rng, duration_ms):
    """(arrival ms, q, dq, kind) events: ~100 Hz with jitter; jumps, reversals, NaNs, gaps."""
    t, q, dq = 0, Q0.copy(), np.zeros(7)
    events = []
    while t < duration_ms:
        t += int(rng.integers(5, 16))
        r = rng.random()
        if r < 0.05:                                    # gap longer than the timeout
            t += int(rng.integers(60, 300))
            kind = "gap"
        elif r < 0.12:
            events.append((t, np.full(7, np.nan) if rng.random() < 0.5 else q + np.inf, dq, "nan"))
            continue
        elif r < 0.25:                                  # jump anywhere (also beyond the limits)
            q = rng.uniform(L.Q_MIN - 0.2, L.Q_MAX + 0.2)
            dq = rng.uniform(-1.5, 1.5, 7) * L.DQ_MAX
            kind = "jump"
        elif r < 0.35:                                  # reversal
            dq = -dq
            kind = "reversal"
        else:                                           # smooth motion
            dq = np.clip(dq + rng.normal(0, 0.3, 7), -L.DQ_MAX, L.DQ_MAX)
            q = q + dq * 0.01
            kind = "move"
        events.append((t, q.copy(), dq.copy(), kind))
    return events


@pytest.mark.parametrize("seed", range(10))
def test_random_setpoint_streams_respect_limits(seed):
    rng = np.random.default_rng(seed)
    streamer = JointStreamer()
    streamer.reset(Q0)
    check = LimitChecker(streamer.follower)
    events = _random_stream(rng, 1500)
    nan_sent = sum(kind == "nan" for *_, kind in events)
    i, last_accept_ms = 0, None
    stopped_after_gap = 0
    for now_ms in range(events[-1][0] + 1500):  # a full-speed stop of joint 2 takes ~1.2 s
        while i < len(events) and events[i][0] <= now_ms:
            t, q, dq, kind = events[i]
            if streamer.set_setpoint(q, dq, t * MS):
                last_accept_ms = t
            i += 1
        s = streamer.cycle(now_ms * MS)
        check(s.q, s.dq, s.ddq)
        if last_accept_ms is not None and now_ms - last_accept_ms > 50:
            assert streamer.mode in (StreamerMode.BRAKING, StreamerMode.STOPPED)
            if streamer.mode is StreamerMode.STOPPED:
                assert np.abs(s.dq).max() <= 1e-9
                stopped_after_gap += 1
    assert streamer.rejected_nonfinite == nan_sent
    assert streamer.accepted == len(events) - nan_sent
    assert streamer.timeouts >= 1
    assert streamer.mode is StreamerMode.STOPPED and streamer.follower.at_rest()  # 1.5 s after the end
    assert stopped_after_gap > 0


def test_gap_brakes_to_zero_velocity_within_limits():
    streamer = JointStreamer()
    streamer.reset(Q0)
    check = LimitChecker(streamer.follower)
    v = np.array([1.0, -0.8, 1.2, 0.9, -2.0, 1.5, 2.5])
    for k in range(300):  # a fast-moving stream, then silence
        if k % 10 == 0:
            streamer.set_setpoint(Q0 + v * k * 1e-3, v, k * MS)
        s = streamer.cycle(k * MS)
        check(s.q, s.dq, s.ddq)
    assert np.abs(s.dq).max() > 0.5
    speeds = []
    for k in range(300, 2300):
        s = streamer.cycle(k * MS)
        check(s.q, s.dq, s.ddq)
        speeds.append(np.abs(s.dq).max())
        if streamer.mode is StreamerMode.STOPPED:
            break
    assert streamer.mode is StreamerMode.STOPPED and np.abs(s.dq).max() <= 1e-9
    assert streamer.timeouts == 1
    # tracking went on for the timeout (last setpoint at 290 ms), then speed only falls
    brake_start = 290 + 50 - 300 + 1
    assert np.all(np.diff(speeds[brake_start + 50:]) <= 1e-12)
    held = streamer.cycle(5000 * MS)
    np.testing.assert_array_equal(held.q, s.q)


def test_follows_the_runtime_setpoint_stream():
    gen = TrajectoryGenerator()  # the runtime's 100 Hz generator
    gen.reset(Q0)
    streamer = JointStreamer()
    streamer.reset(Q0)
    check = LimitChecker(streamer.follower)
    goal = Q0 + np.array([0.3, -0.2, 0.25, 0.3, -0.4, 0.3, 0.5])
    worst = 0.0
    for k in range(3000):
        if k % 10 == 0:
            sp = gen.step(goal)
            assert streamer.set_setpoint(sp.q, sp.dq, k * MS)
        s = streamer.cycle(k * MS)
        check(s.q, s.dq, s.ddq)
        worst = max(worst, np.abs(s.q - sp.q).max())
        assert streamer.mode is StreamerMode.TRACKING
    assert worst < 0.05  # within a few setpoint periods of the runtime's plan
    np.testing.assert_allclose(s.q, goal, atol=1e-6)


def test_rejections_and_config():
    streamer = JointStreamer()
    streamer.reset(Q0)
    assert streamer.cycle(0).q.shape == (7,) and streamer.mode is StreamerMode.IDLE
    assert streamer.set_setpoint(Q0, None, 10 * MS)
    assert not streamer.set_setpoint(Q0, None, 5 * MS)
    assert not streamer.set_setpoint(Q0, np.full(7, np.nan), 20 * MS)
    assert (streamer.accepted, streamer.rejected_out_of_order, streamer.rejected_nonfinite) == (1, 1, 1)
    with pytest.raises(ValueError, match="shape"):
        streamer.set_setpoint(np.zeros(6), None, 30 * MS)
    cfg = from_dict(StreamerConfig, {"setpoint_timeout": 0.1})
    assert JointStreamer(cfg).config.setpoint_timeout == 0.1
    with pytest.raises(ConfigError, match="setpoint_timeout"):
        from_dict(StreamerConfig, {"setpoint_timeout": 0.0})
    with pytest.raises(ConfigError, match="extrapolation"):
        from_dict(StreamerConfig, {"setpoint_timeout": 0.01, "extrapolation": 0.02})
