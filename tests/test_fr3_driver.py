"""The FR3 driver against the injected FakeRobot, over real Zenoh loopback sessions (ports 7462–7469, 7641–7642).

The fake paces its reads to the wall clock like the arm (1 kHz), checks every command against
libfranka's limits (a violation would latch a reflex fault) and records every ``writeOnce``.
"""

from __future__ import annotations

import contextlib
import time
from types import SimpleNamespace

import numpy as np
import pytest

from oralscan.drivers import bus
from oralscan.drivers import protocol as p
from oralscan.drivers.config import ConfigError, from_dict
from oralscan.drivers.fr3 import driver as driver_mod
from oralscan.drivers.fr3 import limits as L
from oralscan.drivers.fr3.driver import BusClock, FR3Driver
from oralscan.drivers.fr3.driver_config import DriverConfig, load_driver_config
from oralscan.drivers.fr3.robot_interface import (
    CommandMonitor, FakeRobot, PylibfrankaRobot, RobotControlError, RobotMode, RobotNetworkError,
    parse_errors,
)
from oralscan.drivers.fr3.streamer import StreamerMode

KEYS = p.Keys("fr3_test")
Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])


def _wait(predicate, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


@contextlib.contextmanager
def _rig(port, robot, config=None):
    """A started driver on a listening session, and a client session connected to it."""
    a = bus.open_session(listen=[bus.endpoint(port)])
    try:
        b = bus.open_session(connect=[bus.endpoint(port)])
        try:
            assert bus.wait_for_peers(b) and bus.wait_for_peers(a)
            driver = FR3Driver(a, robot, config, KEYS)
            driver.start()
            try:
                assert driver.wait_ready()
                yield driver, b
            finally:
                driver.stop()
        finally:
            b.close()
    finally:
        a.close()


def _stream(pub, target, duration_s, velocity=None):
    """Publish ``target(t)`` (t s since the start) at 100 Hz for ``duration_s``."""
    t0 = time.monotonic()
    while (t := time.monotonic() - t0) < duration_s:
        pub.put(p.joint_state(time.time_ns(), target(t), np.zeros(7) if velocity is None else velocity(t)))
        time.sleep(0.01)


def _assert_within_rate_limits(writes, q_start):
    """Finite differences of the commanded positions (from rest at ``q_start``) obey libfranka."""
    q = np.vstack([q_start, q_start, q_start, writes])
    v = np.diff(q, axis=0) / 1e-3
    a = np.diff(v, axis=0) / 1e-3
    j = np.diff(a, axis=0) / 1e-3
    assert np.all(q >= L.Q_MIN) and np.all(q <= L.Q_MAX)
    lo, hi = L.velocity_limits(q[1:])
    assert np.all(v >= lo - 1e-9) and np.all(v <= hi + 1e-9)
    assert np.abs(a).max() <= L.DDQ_MAX[0] * (1 + 1e-6)
    assert np.abs(j).max() <= L.DDDQ_MAX[0] * (1 + 1e-6)


def test_states_status_liveliness_and_robot_setup():
    robot = FakeRobot(Q0, realtime=True)
    states, statuses = bus.RingBuffer(1000), bus.RingBuffer(100)
    with _rig(7463, robot) as (driver, b):
        watcher = bus.LivelinessWatcher(b, KEYS)
        bus.subscribe(b, KEYS.joint_states, p.JOINT_STATE, states.put)
        bus.subscribe(b, KEYS.arm_status, p.ARM_STATUS, statuses.put)
        assert watcher.wait("fr3_driver")
        assert _wait(lambda: len(states) >= 30 and len(statuses) >= 2)
        cfg = DriverConfig()
        assert robot.collision_behavior == (cfg.collision.lower_torque_thresholds,
                                            cfg.collision.upper_torque_thresholds,
                                            cfg.collision.lower_force_thresholds,
                                            cfg.collision.upper_force_thresholds)
        assert robot.load == (cfg.load.mass, cfg.load.center_of_mass, cfg.load.inertia)
        driver.stop()
        assert watcher.wait("fr3_driver", alive=False)
        assert not robot.moving  # the motion was ended on stop
    received = states.drain()
    msgs = [r.decode() for r in received]
    stamps = [p.stamp_ns(m) for m in msgs]
    assert all(s1 > s0 for s0, s1 in zip(stamps, stamps[1:]))
    assert all(s <= r.recv_ns for s, r in zip(stamps, received))  # never later than receipt
    for m in msgs:
        stamp, q, dq = p.joint_state_arrays(m)
        np.testing.assert_allclose(q, Q0, atol=1e-12)
        assert len(m.effort) == 7
    status = statuses.drain()[-1].decode()
    assert status.robot_mode == RobotMode.MOVE and not status.fault_latched
    assert status.control_command_success_rate == pytest.approx(1.0)


def test_command_stream_is_followed_smoothly_within_rate_limits():
    robot = FakeRobot(Q0, realtime=True)
    goal = Q0 + np.array([0.4, -0.2, 0.3, 0.3, -0.5, 0.2, 0.6])
    ramp = lambda t: Q0 + (goal - Q0) * min(t / 0.6, 1.0)  # noqa: E731
    speed = lambda t: (goal - Q0) / 0.6 * (t < 0.6)  # noqa: E731
    with _rig(7464, robot) as (driver, b):
        pub = bus.Publisher(b, KEYS.joint_command, p.JOINT_STATE)
        assert _wait(lambda: (pub.put(p.joint_state(time.time_ns(), Q0, np.zeros(7))),
                              driver.stats.commands_applied > 0)[1])
        _stream(pub, ramp, 1.5, speed)
        # a loaded host may have paused the stream past the setpoint timeout (the streamer then
        # brakes and resumes): keep the goal coming until the arm has settled on it
        assert _wait(lambda: (pub.put(p.joint_state(time.time_ns(), goal, np.zeros(7))),
                              np.abs(robot.writes[-1] - goal).max() < 1e-9)[1], 5.0)
        stats, writes = driver.stats, robot.writes
        assert not driver.fault_latched, driver.fault_text
    assert stats.commands_applied >= 50 and stats.commands_rejected == 0
    np.testing.assert_allclose(writes[-1], goal, atol=1e-9)
    _assert_within_rate_limits(writes, Q0)


def test_watchdog_brakes_to_a_standstill_when_commands_stop():
    robot = FakeRobot(Q0, realtime=True)
    with _rig(7465, robot) as (driver, b):
        pub = bus.Publisher(b, KEYS.joint_command, p.JOINT_STATE)
        v = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.5])
        assert _wait(lambda: (pub.put(p.joint_state(time.time_ns(), Q0, np.zeros(7))),
                              driver.stats.commands_applied > 0)[1])
        _stream(pub, lambda t: Q0 + v * t, 0.4, lambda t: v)
        n_moving = len(robot.writes)
        assert _wait(lambda: driver.streamer.mode is StreamerMode.STOPPED, 2.0)
        time.sleep(0.1)
        assert driver.streamer.timeouts >= 1 and not driver.fault_latched
    writes = robot.writes
    speeds = np.abs(np.diff(writes[:, 6])) / 1e-3
    assert speeds[:n_moving - 1].max() > 1.0          # it was moving with the stream
    assert speeds[-50:].max() < 1e-9                  # and stands still after the brake
    assert writes[-1, 6] < Q0[6] + v[6] * 0.4 + 0.2   # stopped, did not run on
    _assert_within_rate_limits(writes, Q0)


def test_reflex_latches_fault_stops_commands_and_recovery_clears_it():
    robot = FakeRobot(Q0, realtime=True)
    statuses = bus.RingBuffer(100)
    with _rig(7466, robot) as (driver, b):
        bus.subscribe(b, KEYS.arm_status, p.ARM_STATUS, statuses.put)
        pub = bus.Publisher(b, KEYS.joint_command, p.JOINT_STATE)
        assert _wait(lambda: (pub.put(p.joint_state(time.time_ns(), Q0, np.zeros(7))),
                              driver.stats.commands_applied > 0)[1])
        robot.inject_reflex(("joint_reflex", "cartesian_reflex"))
        assert _wait(lambda: driver.fault_latched)
        assert "reflex" in driver.fault_text and not driver.moving
        assert _wait(lambda: any(r.decode().fault_latched for r in list(statuses.drain())), 2.0)
        n_writes, received = len(robot.writes), driver.stats.commands_received
        target = Q0 + 0.2
        _stream(pub, lambda t: target, 0.2)
        assert len(robot.writes) == n_writes                    # nothing applied while latched
        assert driver.stats.commands_received > received         # though commands kept coming
        status = driver.status_message()
        assert status.fault_latched and status.robot_mode == RobotMode.REFLEX
        assert {"joint_reflex", "cartesian_reflex"} <= set(status.active_errors)

        [reply] = bus.request(b, KEYS.arm_recover, p.ARM_STATUS, timeout_s=5.0)
        assert not reply.fault_latched and reply.robot_mode == RobotMode.MOVE and not reply.active_errors
        assert robot.recoveries == 1 and driver.stats.recoveries == 1
        _stream(pub, lambda t: target, 0.6)                     # commands apply again
        assert not driver.fault_latched, driver.fault_text
    writes = robot.writes
    np.testing.assert_allclose(writes[-1], target, atol=1e-9)
    _assert_within_rate_limits(writes[n_writes:], writes[n_writes - 1])  # restarted from q_d at rest


def test_network_error_latches_and_recovery_restarts_the_motion():
    robot = FakeRobot(Q0, realtime=True)
    with _rig(7467, robot) as (driver, b):
        assert _wait(lambda: driver.stats.cycles > 10)
        robot.inject_network_error()
        assert _wait(lambda: driver.fault_latched)
        assert "communication_constraints_violation" in driver.status_message().active_errors
        [reply] = bus.request(b, KEYS.arm_recover, p.ARM_STATUS, timeout_s=5.0)
        assert not reply.fault_latched and driver.moving
        # a recovery request without a fault changes nothing
        [again] = bus.request(b, KEYS.arm_recover, p.ARM_STATUS, timeout_s=5.0)
        assert not again.fault_latched and robot.recoveries == 1


def _raw_joint_state(q, names=p.JOINT_NAMES):
    """CDR of a JointState built without the protocol's validation (to send malformed ones)."""
    cls = p.msg_class(p.JOINT_STATE)
    msg = cls(header=p.header(time.time_ns(), ""), name=list(names), position=np.asarray(q, float),
              velocity=np.zeros(7), effort=np.zeros(0))
    return bytes(p.typestore().serialize_cdr(msg, p.JOINT_STATE))


def test_malformed_and_out_of_order_commands_are_rejected_and_never_applied():
    robot = FakeRobot(Q0, realtime=True)
    cdr = bus.encoding_for(p.JOINT_STATE)
    moved = Q0 + 0.1
    bad = [
        (b"\x00\x01\x00\x00not a joint state", cdr),
        (p.encode(p.JOINT_STATE, p.joint_state(time.time_ns(), moved, np.zeros(7))), bus.encoding_for(p.IMAGE)),
        (_raw_joint_state(np.where(np.arange(7) == 2, np.nan, moved)), cdr),
        (_raw_joint_state(moved, names=[f"j{i}" for i in range(7)]), cdr),
        (_raw_joint_state(moved[:6]), cdr),
        (p.encode(p.JOINT_STATE, p.joint_state(time.time_ns(), L.Q_MAX + 0.1, np.zeros(7))), cdr),
    ]
    with _rig(7468, robot) as (driver, b):
        for payload, encoding in bad:
            before = driver.stats.commands_rejected
            assert _wait(lambda: (b.put(KEYS.joint_command, payload, encoding=encoding),
                                  driver.stats.commands_rejected > before)[1])
        pub = bus.Publisher(b, KEYS.joint_command, p.JOINT_STATE)
        stamp = time.time_ns()
        assert _wait(lambda: (pub.put(p.joint_state(stamp, Q0, np.zeros(7))), driver.stats.commands_applied > 0)[1])
        before = driver.stats.commands_rejected
        assert _wait(lambda: (pub.put(p.joint_state(stamp - 1_000_000, moved, np.zeros(7))),
                              driver.stats.commands_rejected > before)[1])
        time.sleep(0.05)
        stats, status = driver.stats, driver.status_message()
    assert stats.commands_rejected >= len(bad) + 1 and stats.commands_applied >= 1
    assert status.commands_rejected == stats.commands_rejected and not status.fault_latched
    np.testing.assert_allclose(robot.writes, np.broadcast_to(Q0, robot.writes.shape), atol=1e-12)


def test_refused_start_latches_and_recovery_starts():
    robot = FakeRobot(Q0, realtime=True)
    robot.inject_reflex()
    with pytest.raises(RobotControlError):  # the arm comes up in reflex: the motion fails
        control = robot.start_joint_position_control()
        control.readOnce()
    with _rig(7469, robot) as (driver, b):
        assert driver.fault_latched and not driver.moving and "start" in driver.fault_text
        assert _wait(lambda: driver.stats.idle_reads > 20)  # the state keeps coming while latched
        [reply] = bus.request(b, KEYS.arm_recover, p.ARM_STATUS, timeout_s=5.0)
        assert not reply.fault_latched and driver.moving


def test_bus_clock_takes_the_least_delayed_sample_and_follows_drift():
    clock = BusClock(drift=1e-3)
    rng = np.random.default_rng(1)
    base = 1_700_000_000_000_000_000
    stamps = []
    for k in range(2000):
        robot_ns = k * 1_000_000
        delay = 200_000 + int(rng.integers(0, 300_000))   # 0.2–0.5 ms transport + scheduling
        stamps.append(clock.stamp(robot_ns, base + robot_ns + delay))
    steps = np.diff(stamps[200:])
    assert np.all(steps > 0)
    assert abs(np.median(steps) - 1_000_000) <= 1_000     # robot spacing, not host jitter
    assert clock.offset_ns - base <= 220_000              # within 20 µs of the smallest delay
    # the host clock runs 0.05 % fast: the offset follows within the allowance
    for k in range(2000, 4000):
        robot_ns = k * 1_000_000
        clock.stamp(robot_ns, base + int(robot_ns * 1.0005) + 200_000)
    assert abs(clock.offset_ns - (base + int(3_999_000_000 * 0.0005) + 200_000)) < 1_000_000


def test_command_monitor_flags_each_libfranka_limit():
    m = CommandMonitor()
    m.reset(Q0)
    assert m.check(Q0 + 1e-7) == ()
    m.reset(Q0)
    assert "joint_motion_generator_velocity_limits_violation" in m.check(Q0 + 0.01)  # 10 rad/s
    m.reset(Q0)
    assert m.check(Q0 + 2e-5) == ("joint_motion_generator_velocity_discontinuity",
                                  "joint_motion_generator_acceleration_discontinuity")
    m.reset(Q0)
    assert m.check(Q0 + 5e-9) == ()  # 5 rad/s^3 jerk, fine
    over = Q0.copy()
    over[3] = L.Q_MAX[3] + 1e-6
    m.reset(Q0)
    assert "joint_motion_generator_position_limits_violation" in m.check(over)


def test_fake_robot_reflex_recovery_cycle():
    robot = FakeRobot(Q0)
    control = robot.start_joint_position_control()
    state, period = control.readOnce()
    assert period == 1e-3 and state.robot_mode == RobotMode.MOVE
    np.testing.assert_allclose(state.q_d, Q0)
    control.writeOnce(Q0 + 0.01)
    with pytest.raises(RobotControlError) as exc:
        control.readOnce()
    assert "joint_motion_generator_velocity_limits_violation" in exc.value.errors
    assert robot.read_once().robot_mode == RobotMode.REFLEX
    with pytest.raises(RobotControlError):
        robot.start_joint_position_control()
    robot.automatic_error_recovery()
    state = robot.read_once()
    assert state.robot_mode == RobotMode.IDLE and state.current_errors == ()
    np.testing.assert_allclose(state.q, Q0)  # the jump was never applied
    control = robot.start_joint_position_control()
    control.readOnce()
    control.writeOnce(Q0, motion_finished=True)
    assert not robot.moving


def test_parse_errors_reads_libfranka_formats():
    assert parse_errors('["joint_reflex", "cartesian_reflex"]') == ("joint_reflex", "cartesian_reflex")
    assert parse_errors("{joint_velocity_violation, }") == ("joint_velocity_violation",)
    assert parse_errors("[]") == ()


def test_pylibfranka_adapter_imports_lazily():
    try:
        import pylibfranka  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="pylibfranka is not installed"):
            PylibfrankaRobot("172.16.0.2")
        assert driver_mod.main(["--robot-ip", "172.16.0.2"]) == 2
    else:
        pytest.skip("pylibfranka is installed: this checks the import error path")


def _pylibfranka_like_module(written):
    """A module with the pylibfranka names the adapter uses, shaped as its documented bindings
    (the real one needs an arm): a commanded joint 1 above 1 rad answers with a reflex."""

    class ControlException(RuntimeError):
        pass

    class NetworkException(RuntimeError):
        pass

    class Duration:
        def __init__(self, seconds):
            self._s = seconds

        def to_sec(self):
            return self._s

    class Errors:
        def __init__(self, names):
            self._names = names

        def __str__(self):
            return "[" + ", ".join(f'"{n}"' for n in self._names) + "]"

    def state(t, mode, errors=()):
        return SimpleNamespace(q=list(Q0), q_d=list(Q0), dq=[0.0] * 7, tau_J=[1.5] * 7, time=Duration(t),
                               robot_mode=SimpleNamespace(name=mode), current_errors=Errors(errors),
                               control_command_success_rate=0.97, tau_ext_hat_filtered=[0.25] * 7,
                               O_F_ext_hat_K=[0.0, 0.0, 2.0, 0.0, 0.0, 0.1], K_F_ext_hat_K=[2.0, 0.0, 0.0, 0.1, 0.0, 0.0])

    class JointPositions:
        def __init__(self, q):
            self.q, self.motion_finished = list(q), False

    class Control:
        def readOnce(self):  # noqa: N802
            if written and written[-1].q[0] > 1.0:
                raise ControlException('Motion aborted by reflex! ["joint_velocity_violation"]')
            return state(12.345, "Move"), Duration(0.001)

        def writeOnce(self, command):  # noqa: N802
            written.append(command)

    class Robot:
        def __init__(self, ip, realtime_config):
            self.args = (ip, realtime_config)

        def start_joint_position_control(self, mode):
            assert mode == "joint-impedance-mode"
            return Control()

        def read_once(self):
            return state(1.0, "Reflex", ("joint_reflex", "cartesian_reflex"))

        def automatic_error_recovery(self):
            raise NetworkException("libfranka: UDP receive: Timeout")

    return SimpleNamespace(
        Robot=Robot, JointPositions=JointPositions, ControlException=ControlException,
        NetworkException=NetworkException, RealtimeConfig=SimpleNamespace(kEnforce="enforce", kIgnore="ignore"),
        ControllerMode=SimpleNamespace(JointImpedance="joint-impedance-mode", CartesianImpedance="cartesian"))


def test_pylibfranka_adapter_converts_states_commands_and_exceptions():
    written = []
    robot = PylibfrankaRobot("172.16.0.2", realtime=False, module=_pylibfranka_like_module(written))
    assert robot._robot.args == ("172.16.0.2", "ignore")
    idle = robot.read_once()
    assert idle.robot_mode == RobotMode.REFLEX and idle.current_errors == ("joint_reflex", "cartesian_reflex")
    assert idle.time_ns == 1_000_000_000 and idle.tau_J.shape == (7,)
    control = robot.start_joint_position_control()
    state, period = control.readOnce()
    assert state.robot_mode == RobotMode.MOVE and state.time_ns == 12_345_000_000 and period == 1e-3
    assert state.control_command_success_rate == pytest.approx(0.97)
    assert state.O_F_ext_hat_K.shape == (6,) and state.O_F_ext_hat_K[2] == 2.0     # contact sensing
    assert state.K_F_ext_hat_K[0] == 2.0 and np.all(state.tau_ext_hat_filtered == 0.25)
    control.writeOnce(np.full(7, 1.5), motion_finished=True)
    assert written[-1].q == [1.5] * 7 and written[-1].motion_finished
    with pytest.raises(RobotControlError) as exc:
        control.readOnce()
    assert exc.value.errors == ("joint_velocity_violation",)
    with pytest.raises(RobotNetworkError, match="automatic_error_recovery"):
        robot.automatic_error_recovery()


def test_shipped_config_is_the_default_and_bad_values_name_the_key():
    assert load_driver_config() == DriverConfig()
    with pytest.raises(ConfigError, match="state_decimation"):
        from_dict(DriverConfig, {"state_decimation": 20})
    with pytest.raises(ConfigError, match="streamer.dt"):
        from_dict(DriverConfig, {"streamer": {"dt": 0.002}})
    with pytest.raises(ConfigError, match="lower_torque_thresholds"):
        from_dict(DriverConfig, {"collision": {"lower_torque_thresholds": [30.0] * 7}})


def test_one_commander_at_a_time_foreign_commands_are_refused_and_reported():
    """The driver follows the first publisher it applies; a second one on the key is refused and
    counted (its future-stamped command never poisons the stamp order), the status names the
    commander, and only after the commander is silent for commander_timeout may another take over."""
    robot = FakeRobot(Q0, realtime=True)
    cfg = from_dict(DriverConfig, {"commander_timeout": 0.2})
    away = Q0 + np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1])
    with _rig(7462, robot, cfg) as (driver, b):
        ours = bus.Publisher(b, KEYS.joint_command, p.JOINT_STATE)
        stranger = bus.Publisher(b, KEYS.joint_command, p.JOINT_STATE)
        assert ours.source_id != stranger.source_id
        assert _wait(lambda: (ours.put(p.joint_state(time.time_ns(), Q0, np.zeros(7))),
                              driver.stats.commands_applied > 0)[1])
        assert driver.status_message().commander == ours.source_id
        applied = driver.stats.commands_applied
        for i in range(30):  # both stream, interleaved: only ours is applied
            ours.put(p.joint_state(time.time_ns(), Q0, np.zeros(7)))
            time.sleep(0.005)
            stamp = time.time_ns() + (3600 * 10**9 if i == 29 else 0)
            stranger.put(p.joint_state(stamp, away, np.zeros(7)))
            time.sleep(0.005)
        assert _wait(lambda: driver.stats.commands_foreign >= 25)
        stats, status = driver.stats, driver.status_message()
        assert stats.commands_applied > applied and status.commander == ours.source_id
        assert status.commands_foreign == stats.commands_foreign >= 25
        np.testing.assert_allclose(robot.writes, np.broadcast_to(Q0, robot.writes.shape), atol=1e-12)
        # ours still commands after the stranger's future stamp: nothing is poisoned
        before = driver.stats.commands_applied
        assert _wait(lambda: (ours.put(p.joint_state(time.time_ns(), Q0, np.zeros(7))),
                              driver.stats.commands_applied > before)[1])
        # ours falls silent: after commander_timeout the stranger may take over (and is named)
        time.sleep(0.3)
        assert _wait(lambda: (stranger.put(p.joint_state(time.time_ns(), Q0, np.zeros(7))),
                              driver.status_message().commander == stranger.source_id)[1])
        assert not driver.fault_latched


def test_estop_brakes_the_arm_on_its_own_while_a_stranger_commands():
    """The driver subscribes to runtime/estop itself: an e-stop while a stranger streams commands
    (open bus, no runtime at all) brakes the arm to rest, and nothing the stranger sends
    afterwards moves it (0 further motion); garbage on the e-stop key changes nothing; a
    release lets commands apply again. (Bounds are in driver cycles, not seconds: a loaded host
    slows the paced fake robot.)"""
    robot = FakeRobot(Q0, realtime=True)
    far = Q0 + np.array([0.4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])

    def command_far():
        stranger.put(p.joint_state(time.time_ns(), far, np.zeros(7)))
        time.sleep(0.01)
        return True

    with _rig(7641, robot) as (driver, b):
        stranger = bus.Publisher(b, KEYS.joint_command, p.JOINT_STATE)
        estop = bus.Publisher(b, KEYS.estop, p.ESTOP)
        # garbage until the driver has seen one (a put before the routes between the two sessions
        # are up is dropped, which a loaded host makes likely)
        assert _wait(lambda: (b.put(KEYS.estop, b"\x00\x01garbage", encoding=bus.encoding_for(p.ESTOP)),
                              time.sleep(0.01), driver.stats.estops_rejected > 0)[2], 30.0)
        assert not driver.estopped
        # the stranger has the arm moving
        assert _wait(lambda: command_far() and np.abs(robot.writes[-1] - Q0).max() > 1e-3, 30.0)
        estop.put(p.make(p.ESTOP, header=p.header(time.time_ns(), ""), engaged=True,
                         source="test", reason="stranger"))
        assert _wait(lambda: driver.estopped)
        applied = driver.stats.commands_applied

        def at_rest():  # the last 200 commanded positions are one and the same
            w = robot.writes
            return len(w) > 200 and np.array_equal(w[-200:], np.broadcast_to(w[-1], (200, 7)))

        assert _wait(lambda: command_far() and at_rest(), 60.0)   # braked while it keeps commanding
        n, rest = len(robot.writes), robot.writes[-1].copy()
        assert _wait(lambda: command_far() and len(robot.writes) >= n + 500, 60.0)
        np.testing.assert_array_equal(robot.writes[n:], np.broadcast_to(rest, robot.writes[n:].shape))
        stats = driver.stats
        assert stats.commands_applied == applied and stats.commands_estopped > 10
        assert stats.estops == 1 and "estop" in driver.status_message().active_errors
        assert np.abs(rest - far).max() > 0.05      # it stopped short of the stranger's target
        estop.put(p.make(p.ESTOP, header=p.header(time.time_ns(), ""), engaged=False,
                         source="test", reason="released"))
        assert _wait(lambda: not driver.estopped)
        assert _wait(lambda: (stranger.put(p.joint_state(time.time_ns(), rest, np.zeros(7))),
                              driver.stats.commands_applied > applied)[1])
        assert not driver.fault_latched


def test_commands_stamped_beyond_the_tolerance_of_the_host_clock_are_rejected():
    """A future stamp (which would win the stamp order) and a replayed old one are counted as
    stale and never applied; commands stamped now still apply afterwards."""
    robot = FakeRobot(Q0, realtime=True)
    cfg = from_dict(DriverConfig, {"command_stamp_tolerance": 0.5})
    moved = Q0 + 0.1
    with _rig(7642, robot, cfg) as (driver, b):
        pub = bus.Publisher(b, KEYS.joint_command, p.JOINT_STATE)
        assert _wait(lambda: (pub.put(p.joint_state(time.time_ns(), Q0, np.zeros(7))),
                              driver.stats.commands_applied > 0)[1])

        def settled() -> bool:  # the loop's last puts may still be in flight on a loaded host
            before = driver.stats.commands_applied
            time.sleep(0.3)
            return driver.stats.commands_applied == before
        assert _wait(settled)
        applied = driver.stats.commands_applied
        for n, skew in enumerate((3600 * 10**9, 2 * 10**9, -2 * 10**9, -3600 * 10**9), 1):
            pub.put(p.joint_state(time.time_ns() + skew, moved, np.zeros(7)))
            assert _wait(lambda: driver.stats.commands_stale >= n)
        assert driver.stats.commands_applied == applied
        np.testing.assert_allclose(robot.writes[-1], Q0, atol=1e-9)
        assert _wait(lambda: (pub.put(p.joint_state(time.time_ns(), Q0, np.zeros(7))),
                              driver.stats.commands_applied > applied)[1])
    with pytest.raises(ConfigError, match="command_stamp_tolerance"):
        from_dict(DriverConfig, {"command_stamp_tolerance": 0.0})
