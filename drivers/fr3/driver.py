"""The FR3 driver: 100 Hz ``joint_command`` setpoints in, a 1 kHz joint position stream to the arm.

::

    oralscan-fr3-driver --robot-ip 172.16.0.2 --security /etc/oralscan/pki/arm_driver.toml
    oralscan-fr3-driver --robot-ip 172.16.0.2 --connect tcp/127.0.0.1:7447 --insecure-open-bus
    oralscan-fr3-driver --robot-ip 172.16.0.2 --config my_driver.toml --namespace lab1

:class:`FR3Driver` runs one control thread (:meth:`FR3Driver.run`, or :meth:`~FR3Driver.start` /
:meth:`~FR3Driver.stop` for a thread of its own) against an injected
:class:`~oralscan.drivers.fr3.robot_interface.RobotInterface` — the real arm
(:class:`~oralscan.drivers.fr3.robot_interface.PylibfrankaRobot`), the tests' ``FakeRobot`` or
the twin's ``MujocoRobot``; the loop itself never looks at the wall clock, so it runs as fast as
the robot's ``readOnce`` lets it (1 kHz on the arm, faster in a free-running simulation).

Every cycle: ``readOnce`` → take the newest ``joint_command`` (decoded here, never in the Zenoh
callback, which only drops the raw sample into a :class:`~oralscan.drivers.bus.LatestSlot`) →
:class:`~oralscan.drivers.fr3.streamer.JointStreamer` step (ruckig within the FR3 limits; it brakes
to a standstill when setpoints stop for ``streamer.setpoint_timeout``) → ``writeOnce``; then,
after the command has left, ``joint_states`` every ``state_decimation`` cycles (≥ 100 Hz) and the
``ArmStatus`` every ``status_decimation`` cycles (~10 Hz) and at once on every fault change.

Time: the streamer runs in robot time (libfranka's ``RobotState.time``, the control box's own
clock), so setpoint ages and the brake timeout are measured in the time the arm moves in. Bus
stamps are in the host clock (``time.time_ns``, the clock :class:`~oralscan.drivers.bus.Received`
stamps with), mapped by :class:`BusClock`: ``stamp = robot time + offset``, where the offset is
the smallest ``host time at readOnce − robot time`` seen (the least-delayed sample), allowed to
rise by ``clock_drift`` per second of robot time to follow the drift between the two clocks.
Successive stamps are therefore exactly the robot's 1 ms apart, free of scheduling jitter, and
never later than the host's receipt; they are late by the link's smallest transport delay
(a constant, about 0.1–0.3 ms on a direct FCI link).

Commands: a ``joint_command`` is a ``sensor_msgs/JointState`` (position rad, velocity rad/s; its
stamp orders the stream). Malformed payloads (wrong schema, names, lengths, non-finite values),
positions outside the FR3 hardware limits, speeds above the FR3 velocity limits and stamps older
than the last applied command are rejected and counted, never applied. Only the newest command
per cycle is decoded; ones it superseded are counted as received.

One commander at a time: the driver follows the publisher of the first command it applies (its
Zenoh source id, :attr:`~oralscan.drivers.bus.Received.source`; a sample without source info
counts as the publisher ``anonymous``) and rejects commands from any other publisher, counted in
``commands_foreign``, until the commander has been silent for ``commander_timeout`` (robot time;
the streamer has braked to rest long before) or a new motion starts. ``ArmStatus`` names the
commander, so the runtime faults when the driver follows anyone else or refuses foreign commands.
This catches a second runtime or a stray tool on the key; it is not security (source ids can be
forged): access control (drivers/security.py) keeps strangers off ``joint_command``: on a hardened
bus the router lets only the ``runtime`` certificate put on it, so the commander is bound to that
TLS identity and a forged Zenoh id of another identity is dropped before it reaches the driver.
A command stamped further than ``command_stamp_tolerance`` from the host clock at receipt (ahead,
which would win the stamp order, or behind: a replay) is rejected and counted in
``commands_stale``.

E-stop: the driver subscribes to ``<ns>/runtime/estop`` itself and brakes without the runtime.
An engaged e-stop drops the held setpoint, so the streamer brakes to rest on its jerk-limited
profile and holds; every command that arrives while it is engaged is discarded
(``commands_estopped``) whoever sent it, and ``ArmStatus.active_errors`` lists ``estop``. A
sample that does not decode is rejected and counted (``estops_rejected``), as the runtime does,
so garbage on the key changes nothing. A release (``engaged = false``, stamped within the
tolerance) ends the hold; the next command starts a new commander. Who may e-stop is the ACL's
business (operators only on a hardened bus).

Faults: a libfranka ``ControlException`` (reflex, aborted motion), ``NetworkException`` or a
refused start latches a fault. The motion is over (libfranka stops the arm itself on a reflex);
the driver holds — it sends no commands, discards those that arrive, keeps reading and
publishing the state (``read_once``) and reports ``fault_latched`` with the error flags. The
query ``<ns>/arm/recover`` (``std_msgs/String``, content ignored; reply ``ArmStatus``) runs
libfranka's automatic error recovery, re-applies collision behaviour and load, and restarts the
motion from the robot's desired position (``q_d``) holding still until a new command arrives;
the reply says whether the fault cleared (call it with a timeout of a few seconds: recovery
blocks the control thread while the arm is stopped). ``RealtimeException`` is a set-up error and
ends :meth:`FR3Driver.run`.

On :meth:`FR3Driver.stop` a running motion brakes to rest (at most ``brake_timeout``) and ends
with ``motion_finished``.

systemd (``oralscan-fr3-driver.service``, ``Type=notify``): ``oralscan-fr3-driver`` sends
``READY=1`` once the control loop runs and its liveliness token is declared, and ``WATCHDOG=1``
with every ``ArmStatus`` (~10 Hz, while streaming and while a fault is latched), so a control
loop that hangs is killed and restarted after ``WatchdogSec``; outside systemd nothing is sent.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import zenoh

from oralscan.drivers import bus, protocol
from oralscan.drivers.config import ConfigError
from oralscan.drivers.fr3 import limits as fr3
from oralscan.drivers.fr3.driver_config import DriverConfig, load_driver_config
from oralscan.drivers.fr3.robot_interface import (
    ActiveControl, PylibfrankaRobot, RobotError, RobotInterface, RobotRealtimeError, RobotState,
)
from oralscan.drivers.fr3.streamer import JointStreamer
from oralscan.drivers.protocol import Keys, ProtocolError
from oralscan.drivers.cli_common import finish_parser, robot_address
from oralscan.drivers.secure_bus import add_security_arguments, load_security_file, plan_bus
from oralscan.drivers.sd_notify import Notifier

__all__ = ["BusClock", "DriverStats", "FR3Driver", "main"]

_log = logging.getLogger("oralscan.fr3_driver")


class BusClock:
    """Maps robot time to the bus (host) clock; see the module docstring.

    Args:
        drift: how fast (fraction of elapsed robot time) the offset may rise.
    """

    def __init__(self, drift: float = 1e-4) -> None:
        self.drift = float(drift)
        self.offset_ns: int | None = None
        self._last_robot_ns: int | None = None

    def stamp(self, robot_ns: int, host_ns: int) -> int:
        """Bus stamp (int ns) of a state sampled at ``robot_ns`` and read at ``host_ns``."""
        sample = int(host_ns) - int(robot_ns)
        if self.offset_ns is None or self._last_robot_ns is None or robot_ns < self._last_robot_ns:
            self.offset_ns = sample  # first sample, or the robot clock restarted
        else:
            allowance = int(self.drift * (robot_ns - self._last_robot_ns))
            self.offset_ns = min(self.offset_ns + allowance, sample)
        self._last_robot_ns = int(robot_ns)
        return int(robot_ns) + self.offset_ns


@dataclass
class DriverStats:
    """Counters of one driver run (a snapshot: :attr:`FR3Driver.stats`)."""

    cycles: int = 0               #: control cycles (readOnce → writeOnce)
    idle_reads: int = 0           #: state reads while no motion ran (fault)
    states_published: int = 0     #: joint_states sent
    status_published: int = 0     #: ArmStatus sent
    commands_received: int = 0    #: joint_command samples that arrived
    commands_applied: int = 0     #: setpoints handed to the streamer
    commands_rejected: int = 0    #: malformed, out of range, out of order or foreign
    commands_foreign: int = 0     #: of those: sent by another publisher than the commander
    commands_stale: int = 0       #: of those: stamped beyond ``command_stamp_tolerance`` of the host clock
    commands_estopped: int = 0    #: commands discarded while the e-stop was engaged
    estops: int = 0               #: e-stop engagements received on ``runtime/estop``
    estops_rejected: int = 0      #: ``runtime/estop`` samples that did not decode
    faults: int = 0               #: faults latched
    recoveries: int = 0           #: successful recoveries
    recoveries_failed: int = 0    #: recovery queries that left the fault latched
    network_errors: int = 0       #: failed state reads while no motion ran (link down)
    late_cycles: int = 0          #: cycles whose compute exceeded ``cycle_budget``
    max_cycle_cost_ns: int = 0    #: longest readOnce→writeOnce compute time


def _check_command(q: np.ndarray, dq: np.ndarray) -> None:
    if np.any(q < fr3.Q_MIN) or np.any(q > fr3.Q_MAX):
        raise ProtocolError(f"joint_command position {np.round(q, 4).tolist()} rad is outside the "
                            "FR3 position limits")
    if np.any(np.abs(dq) > fr3.DQ_MAX):
        raise ProtocolError(f"joint_command velocity {np.round(dq, 4).tolist()} rad/s exceeds the "
                            f"FR3 velocity limits {fr3.DQ_MAX.tolist()}")


def _floats(state: Any, name: str, n: int) -> np.ndarray:
    """``state.name`` as (n,) finite float64 for ``ArmStatus`` (zeros before the first state). A
    non-finite estimate, which the codec would refuse, is sent as 1e9: the runtime's contact rule
    then fires instead of the status going missing (fail-safe)."""
    if state is None:
        return np.zeros(n)
    v = np.asarray(getattr(state, name), dtype=np.float64).reshape(n)
    return np.where(np.isfinite(v), v, 1e9)


class FR3Driver:
    """The FR3 driver on one Zenoh session (see the module docstring).

    Args:
        session: an open Zenoh session (the caller closes it, after :meth:`stop`).
        robot: the robot (real, fake or simulated).
        config: driver config.
        keys: key expressions of the namespace.
        clock: the bus clock, int ns (default ``time.time_ns``); a lockstep simulation may pass
            its own.
    """

    def __init__(self, session: zenoh.Session, robot: RobotInterface, config: DriverConfig | None = None,
                 keys: Keys = Keys(), *, clock: Callable[[], int] = time.time_ns) -> None:
        self.session = session
        self.robot = robot
        self.config = cfg = config or DriverConfig()
        self.keys = keys
        keys.alive(cfg.node)  # validates the node name early
        self.streamer = JointStreamer(cfg.streamer)
        self._stats = DriverStats()
        self._clock = clock
        self._bus_clock = BusClock(cfg.clock_drift)
        self._commands: bus.LatestSlot[bus.Received] = bus.LatestSlot()
        self._estop_slot: bus.LatestSlot[bus.Received] = bus.LatestSlot()
        self._estop_seq = 0
        self._estopped = False
        self._queries: bus.RingBuffer[zenoh.Query] = bus.RingBuffer(8)
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: Exception | None = None
        self._control: ActiveControl | None = None
        self._seed = False
        self._cmd_seq = 0
        self._last_cmd_stamp = -1
        self._commander: str | None = None
        self._commander_ns = 0
        self._fault = False
        self._fault_text = ""
        self._fault_errors: tuple[str, ...] = ()
        self._state: RobotState | None = None
        self._last_stamp: int | None = None
        self._ticks = 0
        self._state_pub: bus.Publisher | None = None
        self._status_pub: bus.Publisher | None = None
        self.notifier: Notifier | None = None  # systemd READY / WATCHDOG (set by main)

    # -- public ---------------------------------------------------------------------------
    @property
    def stats(self) -> DriverStats:
        """A copy of the counters."""
        return dataclasses.replace(self._stats)

    @property
    def fault_latched(self) -> bool:
        """Whether a fault is latched (commands are not applied)."""
        return self._fault

    @property
    def fault_text(self) -> str:
        """What latched the fault ("" when none)."""
        return self._fault_text

    @property
    def estopped(self) -> bool:
        """Whether the bus e-stop is engaged (the arm brakes and holds; commands are discarded)."""
        return self._estopped

    @property
    def moving(self) -> bool:
        """Whether a joint position control is running (commands are applied)."""
        return self._control is not None

    def status_message(self, stamp_ns: int | None = None) -> Any:
        """The ``ArmStatus`` now (stamped ``stamp_ns``, default the last state's bus stamp)."""
        st = self._state
        stamp = stamp_ns if stamp_ns is not None else (self._last_stamp or self._clock())
        errors = tuple(st.current_errors) if st is not None else ()
        if self._fault:
            errors += tuple(e for e in self._fault_errors if e not in errors)
        if self._estopped:
            errors += ("estop",)
        return protocol.make(
            protocol.ARM_STATUS, header=protocol.header(stamp, ""),
            robot_mode=int(st.robot_mode) if st is not None else 0, active_errors=list(errors),
            fault_latched=self._fault, fault_text=self._fault_text,
            control_command_success_rate=(min(max(float(st.control_command_success_rate), 0.0), 1.0)
                                          if st is not None else 0.0),
            commands_received=self._stats.commands_received,
            commands_rejected=self._stats.commands_rejected,
            commands_foreign=self._stats.commands_foreign, commander=self._commander or "",
            tau_j=_floats(st, "tau_J", 7), tau_ext_hat_filtered=_floats(st, "tau_ext_hat_filtered", 7),
            o_f_ext_hat_k=_floats(st, "O_F_ext_hat_K", 6), k_f_ext_hat_k=_floats(st, "K_F_ext_hat_K", 6))

    def start(self) -> None:
        """Run :meth:`run` in a thread of its own (``oralscan-fr3-control``)."""
        if self._thread is not None:
            raise RuntimeError("FR3Driver.start: already started")
        self._thread = threading.Thread(target=self._run_thread, name="oralscan-fr3-control", daemon=True)
        self._thread.start()

    def wait_ready(self, timeout_s: float = 5.0) -> bool:
        """Block until the control loop runs (liveliness declared); False on timeout or if
        :meth:`run` failed."""
        return self._ready.wait(timeout_s) and self._error is None

    def request_stop(self) -> None:
        """Ask :meth:`run` to brake, end the motion and return (any thread, signal handlers)."""
        self._stop.set()

    def stop(self, timeout_s: float = 10.0) -> DriverStats:
        """Stop the thread of :meth:`start` and return the counters.

        Raises:
            RuntimeError: the thread did not end within ``timeout_s``.
            RobotError / other: whatever ended :meth:`run` early (re-raised once).
        """
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RuntimeError(f"FR3 control thread did not stop within {timeout_s} s")
        error, self._error = self._error, None
        if error is not None:
            raise error
        return self.stats

    def run(self) -> DriverStats:
        """The control loop (blocking) until :meth:`request_stop` / :meth:`stop`.

        Raises:
            RobotRealtimeError: real-time scheduling required but not available.
        """
        self._apply_priority()
        cfg, keys, session = self.config, self.keys, self.session
        self._state_pub = bus.Publisher(session, keys.joint_states, protocol.JOINT_STATE)
        self._status_pub = bus.Publisher(session, keys.arm_status, protocol.ARM_STATUS)
        handles: list[Any] = [
            bus.subscribe(session, keys.joint_command, protocol.JOINT_STATE, self._commands.put),
            bus.subscribe(session, keys.estop, protocol.ESTOP, self._estop_slot.put),
            session.declare_queryable(keys.arm_recover, self._queries.put),
        ]
        try:
            self._begin_motion("start")
            handles.append(bus.declare_alive(session, keys, cfg.node))
            self._ready.set()
            if self.notifier is not None:
                self.notifier.ready("streaming" if self._control is not None else f"fault: {self._fault_text}")
            while not self._stop.is_set():
                if self._control is not None:
                    self._control_cycle()
                else:
                    self._idle_cycle()
                if len(self._queries):
                    self._serve_queries()
            self._finish_motion()
        finally:
            for handle in reversed(handles):
                handle.undeclare()
            for queued in self._queries.drain():
                queued.drop()
            self._state_pub.close()
            self._status_pub.close()
        return self.stats

    # -- the loop -------------------------------------------------------------------------
    def _run_thread(self) -> None:
        try:
            self.run()
        except Exception as exc:  # handed to stop(), which re-raises it in the caller's thread
            _log.error("FR3 control loop ended: %s", exc)
            self._error = exc
        finally:
            self._ready.set()

    def _apply_priority(self) -> None:
        priority = self.config.realtime_priority
        if priority == 0:
            return
        try:  # on Linux, pid 0 is the calling thread
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError) as exc:
            _log.warning("could not set SCHED_FIFO priority %d for the control thread: %s", priority, exc)

    def _begin_motion(self, what: str) -> bool:
        """Apply collision behaviour and load and start joint position control; latch a fault
        (returns False) if the robot refuses."""
        cfg = self.config
        try:
            self.robot.set_collision_behavior(
                cfg.collision.lower_torque_thresholds, cfg.collision.upper_torque_thresholds,
                cfg.collision.lower_force_thresholds, cfg.collision.upper_force_thresholds)
            self.robot.set_load(cfg.load.mass, cfg.load.center_of_mass, cfg.load.inertia)
            self._control = self.robot.start_joint_position_control()
        except RobotRealtimeError:
            raise
        except RobotError as exc:
            self._latch(f"{what}: {exc}", exc.errors)
            return False
        self._seed = True
        self._drain_commands()  # commands from before this motion are never applied
        self._last_cmd_stamp = -1
        self._commander = None
        return True

    def _control_cycle(self) -> None:
        control = self._control
        try:
            state, _ = control.readOnce()
        except RobotRealtimeError:
            raise
        except RobotError as exc:
            self._latch(f"readOnce: {exc}", exc.errors)
            return
        host_ns = self._clock()
        t0 = time.perf_counter_ns()
        try:
            if self._seed:
                self.streamer.reset(state.q_d)
                self._seed = False
            if self._poll_estop():
                self._discard_commands()
            else:
                self._take_command(state.time_ns)
            sample = self.streamer.cycle(state.time_ns)
        except (ValueError, RuntimeError) as exc:  # q_d outside the limits, or ruckig failed
            self._abandon_motion(f"streamer: {exc}")
            return
        try:
            control.writeOnce(sample.q)
        except RobotRealtimeError:
            raise
        except RobotError as exc:
            self._latch(f"writeOnce: {exc}", exc.errors)
            return
        cost = time.perf_counter_ns() - t0
        stats = self._stats
        stats.cycles += 1
        stats.max_cycle_cost_ns = max(stats.max_cycle_cost_ns, cost)
        if cost > self.config.cycle_budget * 1e9:
            stats.late_cycles += 1
        self._after_read(state, host_ns)

    def _idle_cycle(self) -> None:
        try:
            state = self.robot.read_once()
        except RobotRealtimeError:
            raise
        except RobotError as exc:
            self._stats.network_errors += 1
            if self._stats.network_errors == 1 or self._stats.network_errors % 100 == 0:
                _log.warning("robot state unavailable (%d reads failed): %s", self._stats.network_errors, exc)
            self._publish_status()
            self._stop.wait(self.config.reconnect_backoff)
            return
        self._stats.idle_reads += 1
        self._poll_estop()
        self._drain_commands()
        self._after_read(state, self._clock())

    def _after_read(self, state: RobotState, host_ns: int) -> None:
        self._state = state
        self._last_stamp = stamp = self._bus_clock.stamp(state.time_ns, host_ns)
        self._ticks += 1
        if self._ticks % self.config.state_decimation == 0:
            try:
                self._state_pub.put(protocol.joint_state(stamp, state.q, state.dq, state.tau_J))
                self._stats.states_published += 1
            except (ProtocolError, zenoh.ZError) as exc:
                _log.warning("joint state not published: %s", exc)
        if self._ticks % self.config.status_decimation == 0:
            self._publish_status()

    def _publish_status(self) -> None:
        # the loop is alive (streaming, or faulted and reporting): systemd's watchdog is fed at
        # the ArmStatus rate, ~10 Hz, so a hung control loop is restarted after WatchdogSec
        if self.notifier is not None:
            self.notifier.watchdog()
        try:
            self._status_pub.put(self.status_message())
            self._stats.status_published += 1
        except (ProtocolError, zenoh.ZError) as exc:
            _log.warning("arm status not published: %s", exc)

    # -- commands -------------------------------------------------------------------------
    def _drain_commands(self) -> None:
        seq = self._commands.seq
        self._stats.commands_received += seq - self._cmd_seq
        self._cmd_seq = seq

    def _poll_estop(self) -> bool:
        """Take the newest ``runtime/estop`` sample (if any) and return whether the e-stop is
        engaged. Engaging drops the streamer's setpoint (it brakes at once)."""
        got = self._estop_slot.get_newer(self._estop_seq)
        if got is None:
            return self._estopped
        self._estop_seq, received = got
        try:
            msg = received.decode()
        except ProtocolError as exc:  # malformed input: rejected and counted, as by the runtime
            self._stats.estops_rejected += 1
            _log.warning("e-stop sample rejected (%d so far): %s", self._stats.estops_rejected, exc)
            return self._estopped
        engaged, stamp = bool(msg.engaged), protocol.stamp_ns(msg)
        what = f"from {msg.source or received.source or 'anonymous'}: {msg.reason}"
        tolerance_ns = int(self.config.command_stamp_tolerance * 1e9)
        if engaged and not self._estopped:
            self._estopped = True
            self._stats.estops += 1
            self.streamer.clear_setpoint()
            self._commander = None
            _log.warning("e-stop engaged %s: braking, commands discarded", what)
            self._publish_status()
        elif not engaged and self._estopped:
            if abs(stamp - received.recv_ns) > tolerance_ns:
                _log.warning("e-stop release %s ignored: stamp %d ns is %.3f s from the host clock",
                             what, stamp, (stamp - received.recv_ns) * 1e-9)
            else:
                self._estopped = False
                self._commander = None
                self._last_cmd_stamp = -1
                _log.info("e-stop released %s", what)
                self._publish_status()
        return self._estopped

    def _discard_commands(self) -> None:
        seq = self._commands.seq
        if seq > self._cmd_seq:
            self._stats.commands_estopped += seq - self._cmd_seq
        self._drain_commands()

    def _reject(self, why: str) -> None:
        self._stats.commands_rejected += 1
        n = self._stats.commands_rejected
        if n == 1 or n % 100 == 0:
            _log.warning("joint_command rejected (%d so far): %s", n, why)

    def _take_command(self, now_ns: int) -> None:
        got = self._commands.get_newer(self._cmd_seq)
        if got is None:
            return
        seq, received = got
        self._stats.commands_received += seq - self._cmd_seq
        self._cmd_seq = seq
        try:
            stamp, q, dq = protocol.joint_state_arrays(received.decode())
            _check_command(q, dq)
        except ProtocolError as exc:
            self._reject(str(exc))
            return
        skew_ns = stamp - received.recv_ns
        if abs(skew_ns) > int(self.config.command_stamp_tolerance * 1e9):
            self._stats.commands_stale += 1
            self._reject(f"stamp {stamp} ns is {skew_ns * 1e-9:+.3f} s from the host clock at "
                         f"receipt (tolerance {self.config.command_stamp_tolerance} s)")
            return
        source = received.source or "anonymous"
        follows = self._commander is not None and (
            now_ns - self._commander_ns <= int(self.config.commander_timeout * 1e9))
        if follows and source != self._commander:
            self._stats.commands_foreign += 1
            self._reject(f"joint_command from {source}, but the driver follows {self._commander}")
            return
        if not follows:
            self._last_cmd_stamp = -1  # a new (or returning) commander starts its own stamp order
        if stamp < self._last_cmd_stamp:
            self._reject(f"stamp {stamp} ns is older than the last applied {self._last_cmd_stamp} ns")
            return
        if not self.streamer.set_setpoint(q, dq, now_ns):
            self._reject("refused by the streamer")
            return
        if source != self._commander:
            _log.info("joint_command commander: %s (was %s)", source, self._commander)
            self._commander = source
        self._commander_ns = now_ns
        self._last_cmd_stamp = stamp
        self._stats.commands_applied += 1

    # -- faults ---------------------------------------------------------------------------
    def _latch(self, text: str, errors: Sequence[str]) -> None:
        self._control = None
        self._fault = True
        self._fault_text = text
        self._fault_errors = tuple(errors)
        self._stats.faults += 1
        _log.error("fault latched: %s", text)
        self._publish_status()

    def _abandon_motion(self, text: str) -> None:
        """End a motion the driver itself cannot continue, then latch."""
        try:
            self.robot.stop()
        except RobotError as exc:
            _log.warning("stop after '%s' failed: %s", text, exc)
        self._latch(text, ())

    def _serve_queries(self) -> None:
        for query in self._queries.drain():
            try:
                if self._fault:
                    self._recover()
                bus.reply(query, self.keys.arm_recover, protocol.ARM_STATUS, self.status_message())
            except (ProtocolError, zenoh.ZError) as exc:
                _log.warning("arm/recover reply failed: %s", exc)
            finally:
                query.drop()

    def _recover(self) -> None:
        try:
            self.robot.automatic_error_recovery()
        except RobotRealtimeError:
            raise
        except RobotError as exc:
            self._stats.recoveries_failed += 1
            self._fault_text = f"recovery failed: {exc}"
            _log.error("%s", self._fault_text)
            return
        previous = self._fault_text
        self._fault, self._fault_text, self._fault_errors = False, "", ()
        if not self._begin_motion("restart after recovery"):
            self._stats.recoveries_failed += 1
            return
        self._control_cycle()  # the reply then reports the running motion's state
        if self._fault:
            self._stats.recoveries_failed += 1
            return
        self._stats.recoveries += 1
        _log.info("recovered from: %s", previous)
        self._publish_status()

    def _finish_motion(self) -> None:
        """Brake to rest (at most ``brake_timeout`` of robot time), then end the motion."""
        control = self._control
        if control is None:
            return
        follower = self.streamer.follower
        deadline: int | None = None
        try:
            while True:
                state, _ = control.readOnce()
                if self._seed:
                    self.streamer.reset(state.q_d)
                    self._seed = False
                if deadline is None:
                    deadline = state.time_ns + int(self.config.brake_timeout * 1e9)
                sample = follower.brake()
                done = follower.at_rest(1e-6) or state.time_ns >= deadline
                control.writeOnce(sample.q, motion_finished=done)
                self._after_read(state, self._clock())
                if done:
                    break
        except RobotError as exc:
            _log.warning("motion ended while braking for shutdown: %s", exc)
        except (ValueError, RuntimeError) as exc:
            self._abandon_motion(f"shutdown brake: {exc}")
        self._control = None


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------

def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="oralscan-fr3-driver",
                                 description="Drive a Franka Research 3 from the OralScan bus (pylibfranka, 1 kHz).")
    ap.add_argument("--robot-ip", required=True, type=robot_address,
                    help="FCI address of the FR3 control box: an IP address or a host name")
    ap.add_argument("--config", default=None, help="driver TOML (default: the shipped driver.toml)")
    ap.add_argument("--namespace", default="oralscan", help="bus namespace (default oralscan)")
    ap.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447; repeatable")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to connect to; repeatable")
    ap.add_argument("--mode", default="peer", choices=("peer", "client"), help="Zenoh mode")
    add_security_arguments(ap, real_arm=True)
    return finish_parser(ap)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``oralscan-fr3-driver``; returns the exit status (2: bad set-up)."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        config = load_driver_config(args.config)
        keys = Keys(args.namespace)
        plan = plan_bus("oralscan-fr3-driver",
                        load_security_file(args.security) if args.security else None,
                        ("arm_driver",), listen=args.listen, connect=args.connect, mode=args.mode,
                        real_arm=True, insecure=args.insecure_open_bus)
        robot = PylibfrankaRobot(args.robot_ip, realtime=config.realtime,
                                 controller_mode=config.controller_mode)
    except (ConfigError, ProtocolError, ImportError, RobotError, ValueError) as exc:
        print(f"oralscan-fr3-driver: error: {exc}", file=sys.stderr)
        return 2
    _log.info("bus: %s", plan.describe())
    notifier = Notifier()
    with plan.open() as session:
        driver = FR3Driver(session, robot, config, keys)
        driver.notifier = notifier
        previous = {sig: signal.signal(sig, lambda *_: driver.request_stop())
                    for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            stats = driver.run()
        except RobotError as exc:
            print(f"oralscan-fr3-driver: error: {exc}", file=sys.stderr)
            return 2
        finally:
            notifier.stopping()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    notifier.close()
    _log.info("stopped: %s", stats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
