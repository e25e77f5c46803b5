"""Execute a calibration plan through the runtime's safe motion path and record the views.

The motion path is the runtime's own, piece for piece (:mod:`oralscan.runtime.service`): every
100 Hz tick a Cartesian TCP setpoint moved toward the current waypoint at no more than
``speed_fraction`` × the supervisor's TCP speed caps → one DLS IK step
(:meth:`Kinematics.ik_step`, the runtime's damping and step bound) → the ruckig follower
(:class:`~oralscan.runtime.trajectory.TrajectoryGenerator`) → the safety supervisor
(:meth:`Supervisor.on_tick` with the newest measured joint state: FR3 limits, TCP caps,
staleness, liveliness, contact, e-stop) → ``joint_command``. The supervisor's scan state machine
frames the run: APPROACH (a joint-space move to the plan's approach pose above the first view;
its joint setpoint also advances no faster than the TCP caps allow), SCANNING while the views
are visited (so every proposal is also held to the workspace box and the depth stream must stay
fresh), then RETRACT (straight up) and IDLE.

One difference from the runtime's scan loop: the IK step starts from the *commanded* joints (the
follower's last setpoint), not the measured ones, so the commanded TCP path is the Cartesian line
itself however far the arm lags behind (the realtime twin on a loaded machine lags by tens of
ms, and stepping from the lagging state let the TCP stray out of the workspace box). Arrival
and stillness are judged on the measured joints.

At each view the sequencer waits until the waypoint is reached (the runtime's reach tolerances),
the follower is at rest and the measured joint speed has stayed below ``settle_speed`` for
``settle_time``; then it opens a capture window until ``frames_per_view`` new depth frames have
arrived, and closes it. Everything received in the window (joint states, camera info, depth) goes
to the :class:`~oralscan.calibration.recording.CollectRecording` as received.

:class:`CollectSequencer` is synchronous and does no I/O (the caller passes the clock and the
measurements), so the same object runs on the bus (:func:`run_collect`) and in lockstep tests.
A supervisor fault, a waypoint not reached within ``move_timeout_s`` or a stop request ends the
run: the arm brakes and :class:`CollectError` says why (views recorded so far are kept).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np

from oralscan.drivers import bus, protocol
from oralscan.drivers.config import param
from oralscan.drivers.protocol import Keys, ProtocolError
from oralscan.drivers.transforms import so3_exp, so3_log
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.runtime_config import RuntimeConfig
from oralscan.runtime.safety import (ProposedCommand, Reaction, SafetyEvent, Supervisor,
                                     TickDecision, TickInputs, WorkspaceFrame)
from oralscan.runtime.state_machine import ScanState
from oralscan.runtime.trajectory import TrajectoryGenerator

from .plan import CalibrationPlan
from .recording import CollectRecording

__all__ = ["CollectConfig", "CollectError", "Measurement", "Progress", "CollectSequencer",
           "TickResult", "run_collect", "wait_camera_info"]


@dataclass(frozen=True)
class CollectConfig:
    """When a view counts as settled and captured (config section ``collect``)."""

    settle_speed: float = param(0.002, lo=1e-5, hi=0.1, unit="rad/s",
                                doc="the arm counts as still while every measured |dq| is below this")
    settle_time: float = param(0.3, lo=0.0, hi=10.0, unit="s",
                               doc="the arm must stay still this long before a capture starts")
    frames_per_view: int = param(3, lo=1, hi=100, doc="depth frames recorded at each view")
    move_timeout_s: float = param(30.0, lo=1.0, hi=600.0, unit="s",
                                  doc="a waypoint not reached in this time ends the run")
    ready_timeout_s: float = param(30.0, lo=1.0, hi=600.0, unit="s",
                                   doc="the drivers must be alive and streaming within this time")
    speed_fraction: float = param(0.5, lo=0.05, hi=0.9,
                                  doc="the TCP setpoint moves at this fraction of the supervisor's "
                                      "TCP speed caps (the followed motion overshoots the setpoint's "
                                      "speed a little; the runtime's scan uses 0.9)")
    leash_ticks: float = param(5.0, lo=1.0, hi=100.0,
                               doc="the setpoint waits while the commanded TCP trails it by more "
                                   "than this many ticks of setpoint motion (after a HOLD, the "
                                   "commanded path rejoins the line instead of cutting across)")


class CollectError(RuntimeError):
    """The collect run ended early (fault, timeout, stop); the message says why."""


@dataclass(frozen=True, eq=False)
class Measurement:
    """What the sequencer knows at one tick (stamps: receive times on the caller's clock, ns).

    q, dq: (7,) rad, rad/s, newest measured joint state (None before the first).
    joint_stamp_ns, depth_stamp_ns: when the newest joint state / depth frame arrived.
    depth_count: depth frames received so far (monotonic). alive: liveliness per driver.
    contact, estop: reported this tick.
    """

    q: np.ndarray | None
    dq: np.ndarray | None
    joint_stamp_ns: int | None
    depth_stamp_ns: int | None
    depth_count: int
    alive: Mapping[str, bool] = field(default_factory=dict)
    contact: bool = False
    estop: bool = False


@dataclass(frozen=True)
class Progress:
    """A phase change: ``phase`` of view ``view`` (0-based) of ``n_views``; ``captured`` views so far."""

    phase: str
    view: int
    n_views: int
    captured: int
    detail: str = ""


@dataclass(frozen=True, eq=False)
class TickResult:
    """One tick's outcome: the supervisor's decision (publish ``decision.command`` when set), whether
    received messages belong to an open capture window now, and a window that just closed
    (``(view, start_ns, end_ns)``) to mark in the recording."""

    decision: TickDecision
    capturing: bool
    closed_window: tuple[int, int, int] | None


@dataclass
class _Goal:
    kind: str                       # "joint" or "cart"
    q: np.ndarray | None = None
    T: np.ndarray | None = None


class CollectSequencer:
    """The collect run as a per-tick state machine (see the module docstring).

    Args:
        plan: the views to visit.
        kinematics: the nominal kinematics the plan was made with.
        runtime: the runtime config (control, trajectory, safety, robot base, workspace).
        config: settle and capture rules.
        workspace: the dental workspace in base.
        on_progress: called with a :class:`Progress` at every phase change (must be quick).
    """

    def __init__(self, plan: CalibrationPlan, kinematics: Kinematics, runtime: RuntimeConfig,
                 config: CollectConfig, workspace: WorkspaceFrame,
                 on_progress: Callable[[Progress], None] | None = None) -> None:
        self.plan, self.kin, self.rt, self.cfg = plan, kinematics, runtime, config
        self.dt = 1.0 / runtime.control.rate_hz
        self.trajectory = TrajectoryGenerator(runtime.trajectory)
        self.supervisor = Supervisor(runtime.safety, self.dt,
                                     follower_acceleration=self.trajectory.follower.ddq_max)
        self.supervisor.set_workspace(workspace)
        self._on_progress = on_progress
        self.phase = "wait"
        self.view = 0
        self.captured = 0
        self.events: list[SafetyEvent] = []
        self.error: str | None = None
        self._seeded = False
        self._goals: list[_Goal] = []
        self._goal_since = 0
        self._T_sp: np.ndarray | None = None
        self._q_sp: np.ndarray | None = None
        self._still_since: int | None = None
        self._window: tuple[int, int] | None = None     # (start_ns, depth_count at start)
        self._last_hold: SafetyEvent | None = None

    # -- state ---------------------------------------------------------------------------
    @property
    def finished(self) -> bool:
        """True once the run is over (done, or ended by an error and the arm is at rest)."""
        if self.phase == "done":
            return True
        last = self.supervisor.last_command
        return self.phase == "fault" and (last is None or not (np.any(last.dq) or np.any(last.ddq)))

    def _progress(self, phase: str, detail: str = "") -> None:
        self.phase = phase
        if self._on_progress is not None:
            self._on_progress(Progress(phase, self.view, len(self.plan.poses), self.captured, detail))

    def _set_goals(self, goals: list[_Goal], now: int) -> None:
        self._goals = goals
        self._goal_since = now
        self._T_sp = None
        self._q_sp = None

    def stop(self, reason: str, now_ns: int) -> None:
        """End the run (operator stop or a caller's error): brake, then :attr:`finished`."""
        if self.phase not in ("done", "fault"):
            self.events.append(self.supervisor.fault("collect_stopped", reason, now_ns))
            self.error = reason
            self._window = None
            self._progress("fault", reason)

    # -- motion --------------------------------------------------------------------------
    def _cart_setpoint(self, q_cmd: np.ndarray, T_goal: np.ndarray) -> np.ndarray:
        """The runtime's Cartesian setpoint step toward ``T_goal`` (base), capped speeds × dt.

        Leashed: while the commanded TCP (FK of ``q_cmd``) is more than ``leash_ticks`` steps from
        the setpoint (a HOLD stopped the follower, or IK lags), the setpoint waits, so the commanded
        path never cuts across to a setpoint far ahead on the line.
        """
        T_cmd = self.kin.fk(q_cmd, "tcp")
        if self._T_sp is None:
            self._T_sp = T_cmd
        tcp, f = self.rt.safety.tcp, self.cfg.speed_fraction * self.dt
        step, rstep = f * tcp.speed_max, f * tcp.angular_speed_max
        leash = self.cfg.leash_ticks
        if (float(np.linalg.norm(T_cmd[:3, 3] - self._T_sp[:3, 3])) > leash * step
                or float(np.linalg.norm(so3_log(T_cmd[:3, :3].T @ self._T_sp[:3, :3]))) > leash * rstep):
            return self._T_sp
        dp = T_goal[:3, 3] - self._T_sp[:3, 3]
        n = float(np.linalg.norm(dp))
        T = self._T_sp.copy()
        T[:3, 3] += dp if n <= step else dp * (step / n)
        w = so3_log(self._T_sp[:3, :3].T @ T_goal[:3, :3])
        th = float(np.linalg.norm(w))
        T[:3, :3] = self._T_sp[:3, :3] @ so3_exp(w if th <= rstep else w * (rstep / th))
        self._T_sp = T
        return T

    def _joint_setpoint(self, q_cmd: np.ndarray, q_goal: np.ndarray) -> np.ndarray:
        """A joint setpoint moved toward ``q_goal`` so that the TCP moves no faster than
        ``speed_fraction`` × the caps (first order: |J_v Δq|, |J_ω Δq| per tick); leashed to the
        commanded joints ``q_cmd`` like the Cartesian setpoint."""
        if self._q_sp is None:
            self._q_sp = q_cmd.copy()
        J = self.kin.jacobian(self._q_sp, "tcp")
        tcp, f = self.rt.safety.tcp, self.cfg.speed_fraction * self.dt
        lag = J @ (self._q_sp - q_cmd)
        leash = self.cfg.leash_ticks * f
        if (float(np.linalg.norm(lag[:3])) > leash * tcp.speed_max
                or float(np.linalg.norm(lag[3:])) > leash * tcp.angular_speed_max):
            return self._q_sp
        delta = q_goal - self._q_sp
        v, w = float(np.linalg.norm(J[:3] @ delta)), float(np.linalg.norm(J[3:] @ delta))
        s = min(1.0, f * tcp.speed_max / max(v, 1e-12), f * tcp.angular_speed_max / max(w, 1e-12))
        self._q_sp = self._q_sp + s * delta
        return self._q_sp

    def _reached(self, goal: _Goal, q: np.ndarray) -> bool:
        if not self.trajectory.follower.at_rest(1e-4):
            return False
        if goal.kind == "joint":
            return float(np.max(np.abs(q - goal.q))) < 2e-3
        T = self.kin.fk(q, "tcp")
        dp = float(np.linalg.norm(T[:3, 3] - goal.T[:3, 3]))
        dr = float(np.linalg.norm(so3_log(T[:3, :3].T @ goal.T[:3, :3])))
        return dp < self.rt.control.reach_pos_tol and dr < self.rt.control.reach_rot_tol

    def _joint_target(self, now: int, m: Measurement) -> np.ndarray | None:
        """Advance the sequence; the follower's joint target this tick (None: stand still)."""
        if self.phase in ("approach", "move", "retract"):
            if self._reached(self._goals[0], m.q):
                self._goals.pop(0)
                self._goal_since = now
                self._T_sp = self._q_sp = None
                if not self._goals:
                    self._arrived(now)
                    return None
            if (now - self._goal_since) * 1e-9 > self.cfg.move_timeout_s:
                self.stop(f"{self.phase} waypoint not reached in {self.cfg.move_timeout_s} s", now)
                return None
            g = self._goals[0]
            q_cmd = self.trajectory.follower.state.q
            if g.kind == "joint":
                return self._joint_setpoint(q_cmd, g.q)
            return self.kin.ik_step(q_cmd, self._cart_setpoint(q_cmd, g.T),
                                    damping=self.rt.control.ik_damping,
                                    max_step=self.rt.control.ik_max_step)
        if self.phase == "settle":
            still = m.dq is not None and float(np.max(np.abs(m.dq))) < self.cfg.settle_speed
            self._still_since = (self._still_since or now) if still else None
            if self._still_since is not None and (now - self._still_since) * 1e-9 >= self.cfg.settle_time:
                self._window = (now, m.depth_count)
                self._progress("capture")
        return None

    def _arrived(self, now: int) -> None:
        sm = self.supervisor.scan
        if self.phase == "approach":
            sm.approached()
            self._go_to_view(now)
        elif self.phase == "move":
            self._still_since = None
            self._progress("settle")
        else:  # retract
            sm.retracted()
            self._progress("done")

    def _go_to_view(self, now: int) -> None:
        pose = self.plan.poses[self.view]
        self._set_goals([_Goal("cart", T=T) for T in pose.via] + [_Goal("cart", T=pose.T_base_tcp)], now)
        self._progress("move")

    # -- the tick ------------------------------------------------------------------------
    def tick(self, now_ns: int, m: Measurement) -> TickResult:
        """One control tick at ``now_ns`` (int ns): advance, follow, check, decide."""
        now = int(now_ns)
        sv = self.supervisor
        if sv.last_command is None:
            self._seeded = False
        if (self.phase == "wait" and self._seeded and m.q is not None
                and all(m.alive.get(n, False) for n in self.rt.safety.staleness.required_drivers)):
            sv.scan.start()
            self._set_goals([_Goal("joint", q=self.plan.q_approach)], now)
            self._progress("approach")
        proposed = None
        follower = self.trajectory.follower
        if self._seeded and m.q is not None and sv.status().reaction < Reaction.BRAKE \
                and self.phase not in ("wait", "fault", "done"):
            try:
                q_target = self._joint_target(now, m)
                sample = self.trajectory.step(follower.state.q if q_target is None else q_target)
                proposed = ProposedCommand(sample.q, sample.dq, sample.ddq,
                                           self.kin.fk(sample.q, "tcp")[:3, 3],
                                           self.kin.jacobian(sample.q, "tcp") @ sample.dq)
            except ValueError as exc:
                self.stop(f"control: {exc}", now)
        closed = None
        if self.phase == "capture" and self._window is not None \
                and m.depth_count - self._window[1] >= self.cfg.frames_per_view:
            closed = (self.view, self._window[0], now)
            self._window = None
            self.captured += 1
            self.view += 1
            if self.view < len(self.plan.poses):
                self._go_to_view(now)
            else:
                sv.scan.finished("success")
                sv.scan.retract()
                self._set_goals([_Goal("cart", T=self.plan.T_base_retract)], now)
                self._progress("retract")
        decision = sv.on_tick(TickInputs(
            now_ns=now, joint_state_stamp_ns=m.joint_stamp_ns, q_meas=m.q, dq_meas=m.dq,
            depth_stamp_ns=m.depth_stamp_ns, alive=dict(m.alive), contact=m.contact,
            estop=m.estop, proposed=proposed))
        self.events.extend(decision.events)
        if decision.command is not None and (decision.resync_follower or not self._seeded):
            c = decision.command
            follower.reset(c.q, c.dq, c.ddq)
            self._seeded = True
        held = [e for e in decision.events if e.active and e.reaction is Reaction.HOLD]
        if held:
            self._last_hold = held[-1]
        if sv.scan.state is ScanState.FAULT and self.phase != "fault":
            latched = sv.status().latched
            self.error = f"{latched.rule.value}: {latched.detail}" if latched else "supervisor fault"
            if self._last_hold is not None:
                self.error += f" (last hold: {self._last_hold.rule.value}: {self._last_hold.detail})"
            self._window = None
            self._progress("fault", self.error)
        return TickResult(decision, self._window is not None, closed)


# --------------------------------------------------------------------------------------------
# On the bus
# --------------------------------------------------------------------------------------------

def wait_camera_info(session, keys: Keys, timeout_s: float) -> tuple[np.ndarray, int, int]:
    """The scanner's intrinsics from its ``camera_info`` stream: (K (3, 3) px, width, height).

    Raises:
        CollectError: no valid camera_info within ``timeout_s``.
    """
    slot: bus.LatestSlot[bus.Received] = bus.LatestSlot()
    sub = bus.subscribe(session, keys.camera_info, protocol.CAMERA_INFO, slot.put)
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            _, rec = slot.get()
            if rec is not None:
                try:
                    _, K, width, height = protocol.camera_info_arrays(rec.decode())
                    return K, width, height
                except ProtocolError:
                    pass
            time.sleep(0.05)
    finally:
        sub.undeclare()
    raise CollectError(f"no camera_info on {keys.camera_info} within {timeout_s} s: is the "
                       f"scanner driver running?")


def run_collect(session, sequencer: CollectSequencer, recording: CollectRecording, keys: Keys,
                stop: threading.Event | None = None) -> int:
    """Run ``sequencer`` against the drivers on ``session`` at the control rate until it finishes.

    Subscribes to joint states, depth, camera info, e-stop and contact; publishes
    ``joint_command``; a recorder thread writes what the capture windows hold to ``recording``.
    Zenoh callbacks only hand samples to rings and latest-value slots.

    Args:
        session: an open Zenoh session (closed by the caller).
        stop: set it to end the run early (the arm brakes first).

    Returns:
        The number of views captured.

    Raises:
        CollectError: the drivers did not come up, or the run ended early (the reason).
    """
    cfg = sequencer.cfg
    joint_latest: bus.LatestSlot[bus.Received] = bus.LatestSlot()
    joint_ring: bus.RingBuffer[bus.Received] = bus.RingBuffer(4096)
    depth_ring: bus.RingBuffer[bus.Received] = bus.RingBuffer(64)
    depth_latest: bus.LatestSlot[bus.Received] = bus.LatestSlot()
    info_latest: bus.LatestSlot[bus.Received] = bus.LatestSlot()
    estop_latest: bus.LatestSlot[bus.Received] = bus.LatestSlot()
    contact_latest: bus.LatestSlot[bus.Received] = bus.LatestSlot()
    to_record: bus.RingBuffer[bus.Received | tuple[int, int, int]] = bus.RingBuffer(16384)

    def both(*sinks):
        return lambda r: [s.put(r) for s in sinks]

    subs = [bus.subscribe(session, keys.joint_states, protocol.JOINT_STATE, both(joint_latest, joint_ring)),
            bus.subscribe(session, keys.depth, protocol.IMAGE, both(depth_latest, depth_ring)),
            bus.subscribe(session, keys.camera_info, protocol.CAMERA_INFO, info_latest.put),
            bus.subscribe(session, keys.estop, protocol.ESTOP, estop_latest.put),
            bus.subscribe(session, keys.contact, protocol.CONTACT_EVENT, contact_latest.put)]
    command_pub = bus.Publisher(session, keys.joint_command, protocol.JOINT_STATE)
    watcher = bus.LivelinessWatcher(session, keys)
    done = threading.Event()

    def record_loop() -> None:  # messages and view markers, in the order queued
        while not done.wait(0.02) or len(to_record):
            for item in to_record.drain():
                if isinstance(item, bus.Received):
                    recording.record(item.key, item.typename, item.payload, item.recv_ns)
                else:
                    recording.mark_view(*item)

    recorder = threading.Thread(target=record_loop, name="calibration-recorder", daemon=True)
    recorder.start()
    drivers = sequencer.rt.safety.staleness.required_drivers
    try:
        deadline = time.monotonic() + cfg.ready_timeout_s
        while not (all(watcher.alive(n) for n in drivers) and joint_latest.seq > 0):
            if time.monotonic() > deadline:
                raise CollectError(f"drivers {list(drivers)} not alive and streaming within "
                                   f"{cfg.ready_timeout_s} s (alive: {sorted(watcher.nodes())}, "
                                   f"joint states received: {joint_latest.seq})")
            time.sleep(0.05)
        seen = {"joint": 0, "estop": 0, "contact": 0}
        q = dq = None
        joint_stamp = None
        estop = False
        period = int(round(sequencer.dt * 1e9))
        next_tick = time.monotonic_ns()
        info_sent = -1
        while not sequencer.finished:
            next_tick += period
            delay = (next_tick - time.monotonic_ns()) * 1e-9
            if delay > 0:
                time.sleep(delay)
            now = time.time_ns()
            if stop is not None and stop.is_set():
                sequencer.stop("stop requested", now)
            got = joint_latest.get_newer(seen["joint"])
            if got is not None:
                seen["joint"], rec = got
                try:
                    _, q, dq = protocol.joint_state_arrays(rec.decode())
                    joint_stamp = rec.recv_ns
                except ProtocolError:
                    pass
            got = estop_latest.get_newer(seen["estop"])
            if got is not None:
                seen["estop"], rec = got
                try:
                    estop = estop or bool(rec.decode().engaged)
                except ProtocolError:
                    pass
            contact = contact_latest.get_newer(seen["contact"]) is not None
            if contact:
                seen["contact"] = contact_latest.seq
            _, depth_rec = depth_latest.get()
            result = sequencer.tick(now, Measurement(
                q, dq, joint_stamp, None if depth_rec is None else depth_rec.recv_ns,
                depth_latest.seq, {n: watcher.alive(n) for n in drivers}, contact, estop))
            cmd = result.decision.command
            if cmd is not None:
                command_pub.put(protocol.joint_state(now, cmd.q, cmd.dq))
            joints, depths = joint_ring.drain(), depth_ring.drain()
            if result.capturing or result.closed_window is not None:
                if info_sent != sequencer.view:
                    _, info = info_latest.get()
                    if info is not None:
                        to_record.put(info)
                        info_sent = sequencer.view
                for r in joints + depths:
                    to_record.put(r)
            if result.closed_window is not None:
                to_record.put(result.closed_window)
    finally:
        done.set()
        recorder.join(timeout=5.0)
        for s in subs:
            s.undeclare()
        command_pub.close()
        watcher.close()
    if sequencer.error is not None:
        raise CollectError(f"collect ended after {sequencer.captured} of "
                           f"{len(sequencer.plan.poses)} views: {sequencer.error}")
    return sequencer.captured
