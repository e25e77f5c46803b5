"""The runtime judges ages on the monotonic clock: a backward wall-clock step leaves the
staleness rules on.

A real :class:`RuntimeService` over real Zenoh loopback (its own port, scouting off) with a small
stand-in for the drivers in the test: liveliness tokens for ``fr3_driver`` and ``scanner_driver``
and a 250 Hz ``joint_states`` publisher stamped with the host wall clock, as the FR3 driver
stamps. Once the runtime commands the arm, the test steps this process's wall clock back by one
hour (``time.time_ns`` patched, so every reader in the process sees the step, the bus's receive
stamps included) and stops the joint states at the same moment. The supervisor must see the
joint state age on the monotonic clock: ``joint_state_stale`` (HOLD), then ``joint_state_lost``
(FAULT, latched). Before, ages were wall-clock differences clamped at 0, so after a backward
step the last state looked fresh for an hour and neither rule fired.
"""

from __future__ import annotations

import asyncio
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from oralscan.drivers import bus, protocol
from oralscan.drivers.protocol import Keys
from oralscan.runtime.cli import free_port
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.observation import OBS_SPEC
from oralscan.runtime.policy import Policy
from oralscan.runtime.runtime_config import load_runtime_config
from oralscan.runtime.safety import Rule
from oralscan.runtime.service import RuntimeService
from oralscan.runtime.session import DecisionGate, GateConfig, GateState

KEYS = Keys()
Q0 = np.array([0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398])
STEP_BACK_NS = 3600 * 10**9


class _ZeroPolicy(Policy):
    """Never asked in this test (the runtime stays idle): zero action."""

    def reset(self) -> None:
        """Nothing to forget."""

    def act(self, memory: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        return np.zeros(OBS_SPEC.action_dim)


def _wait(pred, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def test_a_backward_wall_clock_step_does_not_switch_the_staleness_rules_off(monkeypatch):
    port = free_port()
    base = load_runtime_config()
    cfg = replace(base, bus=replace(base.bus, listen=(bus.endpoint(port),), connect=()),
                  reach=replace(base.reach, enabled=False),
                  control=replace(base.control, realtime_priority=0))
    step = [0]  # ns subtracted from the wall clock (the step)
    real_time_ns = time.time_ns
    monkeypatch.setattr(time, "time_ns", lambda: real_time_ns() - step[0])
    publishing = threading.Event()
    publishing.set()
    stop = threading.Event()
    server = client = thread = publisher = None
    tokens: list = []
    events: list[tuple[str, int]] = []   # (rule, monotonic ns at receipt) of onsets
    service = None
    try:
        server = bus.open_session(listen=[bus.endpoint(port)])
        client = bus.open_session(connect=[bus.endpoint(port)])
        tokens = [bus.declare_alive(client, KEYS, n) for n in ("fr3_driver", "scanner_driver")]
        pub = bus.Publisher(client, KEYS.joint_states, protocol.JOINT_STATE)

        def publish_states() -> None:
            while not stop.wait(0.004):
                if publishing.is_set():
                    pub.put(protocol.joint_state(time.time_ns(), Q0, np.zeros(7)))

        publisher = threading.Thread(target=publish_states, name="joint-states", daemon=True)
        publisher.start()

        def on_event(r: bus.Received) -> None:
            m = r.decode()
            if m.reaction:  # onsets only
                events.append((m.rule_name, r.recv_mono_ns))
        sub = bus.subscribe(client, KEYS.safety_event, protocol.SAFETY_EVENT, on_event)
        service = RuntimeService(cfg, server, _ZeroPolicy(), Kinematics())
        thread = threading.Thread(target=lambda: asyncio.run(service.run()), name="runtime", daemon=True)
        thread.start()
        _wait(lambda: service.supervisor.last_command is not None, 15.0, "the runtime's first command")
        _wait(lambda: service.supervisor.status().latched is None and not events, 5.0, "a quiet start")

        publishing.clear()                # the arm's states stop ...
        step[0] = STEP_BACK_NS            # ... as the wall clock steps back one hour
        t_step = time.monotonic_ns()
        assert service.supervisor.status().latched is None
        _wait(lambda: service.supervisor.status().latched is not None, 10.0,
              f"a latched fault after the step (events {events})")
        latched = service.supervisor.status().latched
        assert latched.rule is Rule.JOINT_STATE_LOST, latched
        _wait(lambda: "joint_state_lost" in {r for r, _ in events}, 5.0,
              f"the staleness fault on the bus (events {events})")
        onsets = {r: t for r, t in reversed(events)}
        # the hold comes first when the host ticks in time (a tick delayed past
        # joint_state_fault_s sees the fault at once, so the hold is not required)
        if "joint_state_stale" in onsets:
            assert onsets["joint_state_stale"] <= onsets["joint_state_lost"]
        assert all(t >= t_step for r, t in events if r.startswith("joint_state")), events
        sub.undeclare()
    finally:
        stop.set()
        if service is not None and thread is not None:
            service.request_stop()
            thread.join(timeout=15.0)
        if publisher is not None:
            publisher.join(timeout=5.0)
        for t in tokens:
            t.undeclare()
        for z in (client, server):
            if z is not None:
                z.close()
    assert thread is None or not thread.is_alive(), "the runtime did not stop"


def test_the_decision_gate_opens_when_its_clock_steps_back():
    """The worker's decision time is a wall time (the recording's log time, which replay
    reuses): a decision time before the last one opens the gate instead of closing it for as
    long as the clock was stepped back."""
    gate = DecisionGate(GateConfig(min_period=0.05, max_wait=0.5))
    T_now, T_far = np.eye(4), np.eye(4)
    T_far[0, 3] = 0.01                       # target not reached
    gate.mark(10 * STEP_BACK_NS)
    assert gate.check(10 * STEP_BACK_NS + 10**7, T_now, T_far) is GateState.WAIT_PERIOD
    assert gate.check(10 * STEP_BACK_NS + 10**8, T_now, T_far) is GateState.WAIT_MOTION
    assert gate.check(9 * STEP_BACK_NS, T_now, T_far) is GateState.TIMEOUT
    assert gate.ready(9 * STEP_BACK_NS, T_now, T_far)


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
