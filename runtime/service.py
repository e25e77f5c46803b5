"""The runtime service: a 100 Hz control loop and a 20 Hz perception-policy worker over Zenoh.

Threads and who owns what:

* **Event loop (asyncio)** — the 100 Hz control tick, released by a timer thread
  (:class:`~oralscan.runtime.ticker.Ticker`), runs here: newest measured joint state → Cartesian
  setpoint moved toward the current TCP target at ``safety.tcp.setpoint_speed_fraction`` × the
  TCP caps, leashed to the commanded TCP → one DLS IK step (Pinocchio) from the commanded joints
  (see :class:`_LeashedSetpoint` for why) → ruckig follower (FR3 limits × dynamics factor) →
  safety supervisor → ``joint_command``. APPROACH's joint-space move advances a joint setpoint
  the same way, so it keeps the TCP caps too. The scan state machine (idle → approach →
  scanning → done → retract → idle, or fault) advances only here.
* **Perception worker (thread)** — waits for a new depth frame, asks the decision gate, runs
  :meth:`ScanSession.step` (memory, observation, policy), validates the action and target with the
  supervisor's pure checks and hands the accepted target to the control loop through a latest-value
  slot. numpy and onnxruntime release the GIL; the control tick is never waiting on it.
* **Reconstruction thread** — one per finished scan: publishes :meth:`ScanSession.reconstruction`
  (the scan-end re-anchoring solve) as the scan's last cloud, off the control loop.
* **Recorder thread** — drains one bounded ring of everything to record (every bus message as
  received, and every message the runtime published) into the MCAP file, so no tick ever waits
  on the disk.
* **Zenoh callbacks** — only hand raw samples to latest-value slots and rings. (Decoding them
  there once, for the tick, the worker and the recorder, was tried for issue 20: it cut the
  tick's CPU time but not its wall time — the callbacks then hold the GIL while the tick waits
  for it — and twin scans on the loaded host lost joint states more often; so it was not kept.)

Clocks — two, each for one job:

* **Monotonic** (``time.monotonic_ns()``): every age, timeout and staleness rule. The supervisor's
  ``now_ns`` and the receive times it judges (``Received.recv_mono_ns``), the waypoint timeout, the
  perception-stall timeout, the foreign-commander hold and the frame-to-command latency. Ticks are
  scheduled on it too. A wall-clock step (NTP, or by hand) moves none of them, so a step back can
  no longer make every input look fresh (before, ages were wall-clock differences clamped at 0,
  and a backward step switched the staleness rules off until the wall clock caught up).
* **Wall** (``time.time_ns()``): every stamp on the bus and in the recording (one host clock; the
  drivers stamp in it too, and other processes associate by it). Safety events carry monotonic
  stamps inside the runtime and are published at their wall time (:meth:`RuntimeService._event`).
  The perception worker's decision time is a wall time as well: it is the step's log time in the
  recording, and ``oralscan-replay`` rebuilds the joint history and the decision gate from those
  log times (a backward wall step opens the gate at once, :class:`DecisionGate`).

A joint state or depth frame stamped more than ``safety.staleness.stamp_future_s`` after its
(wall) receipt time (or ``stamp_past_s`` before it) is malformed input: rejected, counted
(``messages_rejected``, ``stamps_rejected_*`` in the summary's counters), never used, so one sample
stamped ahead cannot outrank every truthful one after it. How far the arm's stamps trailed their
receipt is kept too (``joint_stamp_lag_max_s`` in the counters): about 0 for the FR3, and the lag of
a twin that runs slower than real time (it stamps in simulation time, ``sim_twin/node.py``).
"""

from __future__ import annotations

import asyncio
import gc
import heapq
import json
import os
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from oralscan.drivers import bus, protocol
from oralscan.drivers.protocol import Keys, ProtocolError
from oralscan.drivers.transforms import so3_exp, so3_log
from oralscan.runtime.clearance import MotionShield
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.observation import DepthFrame
from oralscan.runtime.policy import Policy
from oralscan.runtime.pose_history import JointStateHistory, StampError
from oralscan.runtime.reach import PlacementReach, check_placement
from oralscan.runtime.recorder import Recorder, RecordingError
from oralscan.runtime.runtime_config import RuntimeConfig, build_scan_session, pose_matrix_from_config
from oralscan.runtime.safety import (ProposedCommand, Reaction, ResetRefused, Rule, SafetyEvent,
                                     Supervisor, TcpSafetyConfig, TickInputs, WorkspaceFrame,
                                     stamp_violation)
from oralscan.runtime.session import DecisionGate
from oralscan.runtime.state_machine import IllegalTransition, ScanState
from oralscan.runtime.ticker import SampleWindow, Ticker, percentile_summary, set_realtime_priority
from oralscan.runtime.trajectory import TrajectoryGenerator
from oralscan.runtime.view_scene import memory_voxel_indices
from oralscan.runtime.workspace import WorkspaceConfig

__all__ = ["RuntimeService", "RunSummary", "JOINT_RING_CAPACITY"]

JOINT_RING_CAPACITY = 512
"""Joint states the worker's hand-over ring keeps (2 s at 250 Hz); oralscan-replay mimics it."""

_STATE_CODES = {ScanState.IDLE: 0, ScanState.APPROACH: 1, ScanState.SCANNING: 2, ScanState.DONE: 3,
                ScanState.FAULT: 4, ScanState.RETRACT: 5}
_TERMINATION_CODES = {None: 0, "success": 1, "horizon": 2, "far": 3, "stopped": 4, "fault": 5}
_REACTION_CODES = {Reaction.PASS: 0, Reaction.HOLD: 1, Reaction.BRAKE: 2, Reaction.FAULT: 3}
# SafetyEvent.msg RULE_* numbers for the supervisor's rules (the rule's own name travels too).
_RULE_CODES = {
    Rule.COMMAND_POSITION: 1, Rule.COMMAND_VELOCITY: 2, Rule.COMMAND_ACCELERATION: 2,
    Rule.COMMAND_JERK: 2, Rule.COMMAND_DISCONTINUITY: 2, Rule.TCP_SPEED: 3,
    Rule.TCP_ANGULAR_SPEED: 3, Rule.TARGET_WORKSPACE_BOX: 4, Rule.TCP_WORKSPACE: 4,
    Rule.TARGET_D_OUT: 5, Rule.JOINT_STATE_STALE: 6, Rule.JOINT_STATE_LOST: 6,
    Rule.JOINT_STATE_INVALID: 6, Rule.DEPTH_STALE: 7, Rule.LIVELINESS_LOST: 8,
    Rule.ACTION_NONFINITE: 9, Rule.ACTION_RANGE: 9, Rule.TARGET_INVALID: 9, Rule.CONTACT: 10,
    Rule.ESTOP: 11, Rule.EXTERNAL_FAULT: 12, Rule.FOREIGN_COMMAND: 14, Rule.CLEARANCE: 15,
}
RETRACT_ROTATION_WEIGHT = 0.01
"""m per rad: a retract's IK weighs 1 rad of orientation error like 1 cm of position error."""
_COMMANDER_SETTLE_NS = 200_000_000
"""An ArmStatus stamped this long after the runtime's first command must name it as commander."""
_FOREIGN_HOLD_NS = 1_000_000_000
"""A report of another joint_command publisher stays present this long (reset is refused)."""


class _EventSetter:
    """A sink that only sets an event (wakes the perception worker); never blocks."""

    def __init__(self, event: threading.Event) -> None:
        self._event = event

    def put(self, _item: Any) -> None:
        self._event.set()


FAULTS_KEPT = 100  # fault texts kept in RunSummary.faults (the count is kept whole)


@dataclass
class RunSummary:
    """What one scan did, for the one-screen summary and ``runtime_summary.json``."""

    termination: str | None = None
    steps: int = 0
    faults: list[str] = field(default_factory=list)   # "rule: detail", the last FAULTS_KEPT
    faults_total: int = 0                             # faults latched in this service run
    control: dict[str, Any] = field(default_factory=dict)
    perception: dict[str, Any] = field(default_factory=dict)
    latency: dict[str, Any] = field(default_factory=dict)
    counters: dict[str, Any] = field(default_factory=dict)
    recording: str = ""                               # the newest scan's MCAP
    anchored: bool = False                            # the last reconstruction was re-anchored
    priority_error: str | None = None
    reach: str = ""                                   # the last scan/start's reachability check

    def as_dict(self) -> dict[str, Any]:
        return dict(termination=self.termination, steps=self.steps, faults=self.faults,
                    faults_total=self.faults_total,
                    control=self.control, perception=self.perception, latency=self.latency,
                    counters=self.counters, recording=self.recording, anchored=self.anchored,
                    priority_error=self.priority_error, reach=self.reach)


class _LeashedSetpoint:
    """The control loop's setpoints: where the commanded motion should be one tick from now.

    * :meth:`cartesian` — a TCP setpoint moved toward a goal pose along the straight line at
      ``setpoint_speed_fraction`` × the TCP caps, then one DLS IK step (:meth:`Kinematics.ik_step`)
      toward it **from the commanded joints** ``q_cmd`` (the follower's last setpoint).
    * :meth:`joint` — a joint setpoint moved straight toward a joint goal so that the TCP moves
      at no more than the same fraction of the caps (first order: ‖J_v Δq‖, ‖J_ω Δq‖ per tick),
      for APPROACH's joint-space move, which the supervisor holds to the TCP caps too.

    Both are leashed: while the commanded TCP trails the setpoint by more than
    ``setpoint_leash_ticks`` ticks of setpoint motion (a HOLD stopped the command, the follower
    lags), the setpoint waits; so the follower's target is never far ahead of the command, and
    after a HOLD the path rejoins the line instead of cutting across to a setpoint far ahead.

    Why IK from the commanded and not the measured joints: the supervisor checks — and the
    driver executes — the *commanded* TCP (FK of the proposal), so that is what the step must
    steer. A steady delay of the measurement is harmless to first order (the step still aims at
    the setpoint), but the twin's measurements are not steady: on a loaded host they pause for
    over 100 ms and then jump, and the arm trails the command by its tracking error. Stepping
    from them makes the joint target jump with every pause; the follower chases it (the speed
    overshoot and TCP-speed holds seen in twin scans) and the commanded TCP leaves the line (it
    strayed out of the workspace box). From ``q_cmd`` the commanded TCP path is the leashed line
    itself and each IK step is bounded by the leash (and ``ik_max_step``). The measured state
    still does what it must: it seeds the command stream (the supervisor's first command and
    every re-seed), it decides when a waypoint is reached, and its staleness holds and faults.

    Args:
        kin: FK / Jacobian / IK. tcp: the supervisor's TCP caps (with the fraction and leash).
        dt: s, the control period. damping, max_step: the DLS step's λ and bound (rad).
        margin: rad, the follower's joint margin: a retract's IK step keeps joints inside it.
    """

    def __init__(self, kin: Kinematics, tcp: TcpSafetyConfig, dt: float, damping: float,
                 max_step: float, margin: float) -> None:
        self.kin = kin
        self._bounds = (kin.q_min + margin, kin.q_max - margin)
        self._step = tcp.setpoint_speed_fraction * tcp.speed_max * dt            # m per tick
        self._rstep = tcp.setpoint_speed_fraction * tcp.angular_speed_max * dt   # rad per tick
        self._leash = tcp.setpoint_leash_ticks
        self._damping, self._max_step = damping, max_step
        self._T_sp: np.ndarray | None = None     # (4, 4) Cartesian setpoint in base
        self._q_sp: np.ndarray | None = None     # (7,) rad joint setpoint

    def reset(self) -> None:
        """Forget the setpoints: the next call starts them at the commanded state."""
        self._T_sp = self._q_sp = None

    def _trails(self, dp: float, dr: float) -> bool:
        """Does the command trail the setpoint by more than the leash (dp m, dr rad)?"""
        return dp > self._leash * self._step or dr > self._leash * self._rstep

    def cartesian(self, q_cmd: np.ndarray, T_goal: np.ndarray, retract: bool = False) -> np.ndarray:
        """The follower's joint target (7,) rad toward ``T_goal`` (4, 4) in base, from the
        commanded joints ``q_cmd`` (7,) rad.

        ``retract``: getting the scanner away is what counts, so the IK step fixes joints that
        meet the follower's margin and re-solves with the others, position first
        (:data:`RETRACT_ROTATION_WEIGHT`); otherwise the arm stopped short of the goal whenever
        the scan had left two wrist joints at their margins (seen in the soak)."""
        T_cmd = self.kin.fk(q_cmd, "tcp")
        if self._T_sp is None:
            self._T_sp = T_cmd
        sp = self._T_sp
        if not self._trails(float(np.linalg.norm(T_cmd[:3, 3] - sp[:3, 3])),
                            float(np.linalg.norm(so3_log(T_cmd[:3, :3].T @ sp[:3, :3])))):
            T = sp.copy()
            dp = T_goal[:3, 3] - sp[:3, 3]
            n = float(np.linalg.norm(dp))
            T[:3, 3] += dp if n <= self._step else dp * (self._step / n)
            w = so3_log(sp[:3, :3].T @ T_goal[:3, :3])
            th = float(np.linalg.norm(w))
            T[:3, :3] = sp[:3, :3] @ so3_exp(w if th <= self._rstep else w * (self._rstep / th))
            self._T_sp = T
        if retract:
            return self.kin.ik_step(q_cmd, self._T_sp, damping=self._damping, max_step=self._max_step,
                                    bounds=self._bounds, rotation_weight=RETRACT_ROTATION_WEIGHT)
        return self.kin.ik_step(q_cmd, self._T_sp, damping=self._damping, max_step=self._max_step)

    def joint(self, q_cmd: np.ndarray, q_goal: np.ndarray) -> np.ndarray:
        """The follower's joint target (7,) rad toward the joint goal ``q_goal`` (7,) rad."""
        if self._q_sp is None:
            self._q_sp = np.array(q_cmd, dtype=np.float64)
        J = self.kin.jacobian(self._q_sp, "tcp")
        lag = J @ (self._q_sp - q_cmd)
        if not self._trails(float(np.linalg.norm(lag[:3])), float(np.linalg.norm(lag[3:]))):
            delta = np.asarray(q_goal, dtype=np.float64) - self._q_sp
            v, w = float(np.linalg.norm(J[:3] @ delta)), float(np.linalg.norm(J[3:] @ delta))
            s = min(1.0, self._step / max(v, 1e-12), self._rstep / max(w, 1e-12))
            self._q_sp = self._q_sp + s * delta
        return self._q_sp.copy()


@dataclass
class _Waypoint:
    """An approach/retract goal: a joint target ("joint") or a TCP pose in base ("cart")."""

    kind: str
    q: np.ndarray | None = None
    T_base_tcp: np.ndarray | None = None


class RuntimeService:
    """The runtime on one Zenoh session. See the module docstring.

    Args:
        cfg: the runtime configuration.
        session: an open Zenoh session (closed by the caller).
        policy: the policy the scan session runs.
        kinematics: FK/IK with the hand-eye transform in use (calibrated or nominal).
        run_dir: folder for this run's recording; None records nothing.
        policy_path: the policy's file, recorded with each scan so ``oralscan-replay`` can rerun it.
    """

    def __init__(self, cfg: RuntimeConfig, session: zenoh.Session, policy: Policy,
                 kinematics: Kinematics, run_dir: Path | None = None,
                 policy_path: Path | None = None) -> None:
        self.cfg = cfg
        self.policy_path = policy_path
        self.keys = Keys(cfg.bus.namespace)
        self._z = session
        self.kin = kinematics
        self.T_world_base = pose_matrix_from_config(cfg.robot.base_position, cfg.robot.base_quaternion)
        self.T_base_world = np.linalg.inv(self.T_world_base)
        self.dt = 1.0 / cfg.control.rate_hz
        self.trajectory = TrajectoryGenerator(cfg.trajectory)
        # the clearance shield: its field follows the session's memory (worker thread), the
        # supervisor checks every proposal against it (control loop)
        self.session = build_scan_session(cfg, policy, kinematics)  # the one replay rebuilds too
        self.shield = self.session.shield
        self.supervisor = Supervisor(cfg.safety, self.dt,
                                     follower_acceleration=self.trajectory.follower.ddq_max,
                                     tcp_position=lambda q: kinematics.fk(q, "tcp")[:3, 3],
                                     shield=None if self.shield is None else MotionShield(
                                         self.shield, lambda q: self.T_world_base @ kinematics.fk(q, "scanner")))
        self.setpoint = _LeashedSetpoint(kinematics, cfg.safety.tcp, self.dt,
                                         cfg.control.ik_damping, cfg.control.ik_max_step,
                                         cfg.trajectory.position_margin)
        self.gate = DecisionGate(cfg.gate)
        self.history = JointStateHistory(cfg.history)
        self.workspace: WorkspaceConfig = cfg.workspace
        self.reach: PlacementReach | None = None      # the last scan/start's reachability check
        self._reach_centre: tuple[float, ...] | None = None  # the workspace centre it was checked at
        if cfg.reach.enabled:                         # seconds of IK: here, before the loop runs
            try:
                self.reach = self._check_reach()
            except ValueError:                        # no start pose: scan/start says so
                self.reach = None
        self.run_dir = run_dir
        self.summary = RunSummary()
        self.finished = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None

        # hand-over from Zenoh threads
        self._joint_latest: bus.LatestSlot[bus.Received] = bus.LatestSlot()
        self._joint_tick_ring: bus.RingBuffer[bus.Received] = bus.RingBuffer(64)  # the tick's view
        self._joint_ring: bus.RingBuffer[bus.Received] = bus.RingBuffer(JOINT_RING_CAPACITY)
        self._joint_pending: deque[bus.Received] = deque()  # drained but received after the decision time
        self._depth_latest: bus.LatestSlot[bus.Received] = bus.LatestSlot()
        self._depth_arrived = threading.Event()       # set by the depth callback, wakes the worker
        self._info_latest: bus.LatestSlot[bus.Received] = bus.LatestSlot()
        self._estop_latest: bus.LatestSlot[bus.Received] = bus.LatestSlot()
        self._contact_latest: bus.LatestSlot[bus.Received] = bus.LatestSlot()
        self._arm_latest: bus.LatestSlot[bus.Received] = bus.LatestSlot()
        self._stranger_latest: bus.LatestSlot[bus.Received] = bus.LatestSlot()  # joint_command not ours
        self._record_ring: bus.RingBuffer[tuple] = bus.RingBuffer(16384)
        # worker → control loop
        self._target_slot: bus.LatestSlot[np.ndarray] = bus.LatestSlot()

        # control-loop state
        self._seen = {"depth": 0, "estop": 0, "contact": 0, "arm": 0, "stranger": 0}
        self._joint_stamp: int | None = None          # stamp of the state in _q_meas (ns)
        self._depth_valid_recv_mono_ns: int | None = None  # monotonic receipt of the newest valid frame
        self._q_meas: np.ndarray | None = None
        self._dq_meas: np.ndarray | None = None
        self._joint_recv_mono_ns: int | None = None   # monotonic receipt of the state in _q_meas
        self._joint_stamp_lag_max_ns = 0              # largest wall receipt − stamp of a used state
        self._estop = False
        self._contact = False
        self._contact_force: float | None = None   # N, |force| of the arm's latest external wrench
        self._foreign: str | None = None       # the last report of another joint_command publisher
        self._foreign_until_ns = 0             # ... which stays an input until then (monotonic ns)
        self._arm_foreign_seen: int | None = None  # the driver's commands_foreign when first seen
        self._first_command_ns: int | None = None
        self._T_goal: np.ndarray | None = None        # where the setpoint is heading, base
        self._waypoints: deque[_Waypoint] = deque()
        self._retract_goal: np.ndarray | None = None  # (4, 4) T_base_tcp the retract heads for
        self._waypoint_since: int = 0                 # monotonic ns the current waypoint began
        self._ticks = 0
        self._status_every = max(1, int(round(cfg.control.rate_hz / cfg.recording.status_rate_hz)))
        self._commands_sent = 0
        self._rejected = 0
        # joint states / depth frames refused for a stamp outside safety.staleness.stamp_*_s of
        # their receipt (also in _rejected); counted by the control loop, skipped by the worker
        self._stamps_rejected = {"joint_states": 0, "depth": 0}
        self._pending_latency: dict[int, int] = {}    # target seq -> depth frame receipt (monotonic ns)
        self._latency_s = SampleWindow(100_000)       # frame-to-command, s; allocated up front
        self._target_seq = 0
        self._last_depth_recv: int | None = None
        self._termination: str | None = None
        self._scan_requested = False
        self.scanned = False                          # a scan reached SCANNING (the twin then scores it)
        self._status_snapshot: dict[str, Any] = {"state": ScanState.IDLE}
        self._stopping = False
        self._seeded = False                          # follower reset from a supervisor command

        # worker state
        self._worker_stop = threading.Event()
        self._worker_busy_since: int | None = None    # monotonic ns the running step began
        self._worker_log_ns: int | None = None        # wall decision time of the running step: the
                                                      # log time of what it will publish (recorder)
        self._perception_s = SampleWindow(100_000)    # perception step cost, s (wall)
        self._perception_cpu_s = SampleWindow(100_000)  # ... its CPU time on the worker thread, s
        self._depth_seen = 0
        self._worker_enabled = threading.Event()
        self._next_voxels_ns = 0                      # earliest monotonic ns of the next MemoryVoxels

        self._final_cloud: threading.Thread | None = None  # publishes the last scan's reconstruction
        self._recorder: Recorder | None = None
        self._tf_static_pub: bus.LatchedPublisher | None = None
        self._tf_static_payload: bytes | None = None  # the latched /tf_static, again at each new file
        self._scans_started = 0                       # scan/start accepted in this service run
        self._rotations: deque[tuple[int, Path]] = deque()  # (stamp ns, next file): recorder thread
        self._late_records = 0
        self._record_stop = threading.Event()
        self._alive_token = None
        self._watcher: bus.LivelinessWatcher | None = None
        self._pubs: dict[str, bus.Publisher] = {}
        self._subs: list[Any] = []
        self._queryables: list[Any] = []
        self.ticker: Ticker | None = None
        self._threads: list[threading.Thread] = []
        self._switch_interval = sys.getswitchinterval()
        self._sched: tuple[int, Any] | None = None
        self.priority_error: str | None = None

    # ------------------------------------------------------------------ bus setup / teardown
    def _sink(self, *targets):
        ring = self._record_ring

        def put(r: bus.Received) -> None:
            for t in targets:
                t.put(r)
            ring.put(("rx", r.key, r.typename, r.payload, r.recv_ns))  # checked before it is written
        return put

    def _open_bus(self) -> None:
        k, z = self.keys, self._z
        self._subs = [
            bus.subscribe(z, k.joint_states, protocol.JOINT_STATE, self._sink(self._joint_latest, self._joint_ring, self._joint_tick_ring)),
            bus.subscribe(z, k.depth, protocol.IMAGE, self._sink(self._depth_latest, _EventSetter(self._depth_arrived))),
            bus.subscribe(z, k.camera_info, protocol.CAMERA_INFO, self._sink(self._info_latest)),
            bus.subscribe(z, k.estop, protocol.ESTOP, self._sink(self._estop_latest)),
            bus.subscribe(z, k.contact, protocol.CONTACT_EVENT, self._sink(self._contact_latest)),
            bus.subscribe(z, k.arm_status, protocol.ARM_STATUS, self._sink(self._arm_latest)),
            bus.subscribe(z, k.tooth_coverage, protocol.TOOTH_COVERAGE, self._sink()),  # twin: recorded only
        ]
        for name, key, typename in (
                ("command", k.joint_command, protocol.JOINT_STATE), ("status", k.status, protocol.RUNTIME_STATUS),
                ("target", k.tcp_target, protocol.POSE_STAMPED), ("step", k.policy_step, protocol.POLICY_STEP),
                ("safety", k.safety_event, protocol.SAFETY_EVENT), ("cloud", k.cloud, protocol.POINT_CLOUD2),
                ("tf", k.tf, protocol.TF_MESSAGE), ("voxels", k.memory_voxels, protocol.MEMORY_VOXELS)):
            self._pubs[name] = bus.Publisher(z, key, typename, priority=zenoh.Priority.REAL_TIME
                                             if name == "command" else zenoh.Priority.DATA)
        self._tf_static_pub = bus.LatchedPublisher(z, k.tf_static, protocol.TF_MESSAGE)
        self._publish_tf_static(time.time_ns())
        own = self._pubs["command"].source_id

        def on_command(r: bus.Received) -> None:  # every sample on our own output key
            if r.source != own:
                self._stranger_latest.put(r)
        self._subs.append(bus.subscribe(z, k.joint_command, protocol.JOINT_STATE, on_command))
        self._watcher = bus.LivelinessWatcher(z, k)
        self._alive_token = bus.declare_alive(z, k, "runtime")
        for key, handler in ((k.scan_start, self._q_start), (k.scan_stop, self._q_stop),
                             (k.status_query, self._q_status), (k.reset, self._q_reset)):
            self._queryables.append(z.declare_queryable(key, handler))

    def _close_bus(self) -> None:
        for q in self._queryables:
            q.undeclare()
        for s in self._subs:
            s.undeclare()
        for p in self._pubs.values():
            p.close()
        if self._tf_static_pub is not None:
            self._tf_static_pub.close()
            self._tf_static_pub = None
        if self._watcher is not None:
            self._watcher.close()
        if self._alive_token is not None:
            self._alive_token.undeclare()
        self._queryables, self._subs, self._pubs = [], [], {}

    def _publish(self, name: str, msg: Any, now_ns: int) -> None:
        """Publish and queue the exact bytes for the recording."""
        pub = self._pubs.get(name)
        if pub is None:
            return
        payload = pub.put(msg)
        self._record_ring.put(("raw", pub.key, pub.typename, payload, now_ns))

    # ------------------------------------------------------------------ control queries
    def _request_params(self, query: zenoh.Query) -> dict[str, Any]:
        payload = query.payload
        if payload is None:
            return {}
        msg = protocol.decode(protocol.STRING, payload.to_bytes())
        text = msg.data.strip()
        if not text:
            return {}
        params = json.loads(text)
        if not isinstance(params, dict):
            raise ValueError("scan parameters must be a JSON object")
        return params

    def _reply_status(self, query: zenoh.Query, key: str) -> None:
        bus.reply(query, key, protocol.RUNTIME_STATUS, self._status_msg(time.time_ns()))

    def _q_start(self, query: zenoh.Query) -> None:
        try:
            params = self._request_params(query)
        except (ProtocolError, ValueError) as exc:
            query.reply_err(f"scan/start: bad request: {exc}".encode())
            return
        self._loop.call_soon_threadsafe(self._start_from_query, params)
        self._reply_status(query, self.keys.scan_start)

    def _q_stop(self, query: zenoh.Query) -> None:
        self._loop.call_soon_threadsafe(self.stop_scan)
        self._reply_status(query, self.keys.scan_stop)

    def _q_status(self, query: zenoh.Query) -> None:
        self._reply_status(query, self.keys.status_query)

    def _q_reset(self, query: zenoh.Query) -> None:
        self._loop.call_soon_threadsafe(self.reset)
        self._reply_status(query, self.keys.reset)

    def _start_from_query(self, params: dict[str, Any]) -> None:
        try:
            self.start_scan(params)
        except (ValueError, IllegalTransition) as exc:
            self._event(SafetyEvent(Rule.EXTERNAL_FAULT, Reaction.PASS, f"scan/start refused: {exc}",
                                    time.monotonic_ns(), active=False))

    # ------------------------------------------------------------------ scan control (loop thread)
    def start_scan(self, params: dict[str, Any] | None = None) -> None:
        """Begin a scan: idle → approach. ``params`` may override ``workspace`` keys.

        With ``[reach] enabled`` the placement is checked first (:func:`check_placement`: the
        standard-arch phantom at the workspace centre); its line goes to the summary and a
        safety event, and a tooth region below ``[reach] min_fraction`` refuses the scan.

        Raises:
            IllegalTransition: not idle, or the last scan's reconstruction is still being published.
            ValueError: bad workspace parameters, an unreachable start pose, or a placement out
                of reach (the message names the unreachable teeth).
        """
        params = dict(params or {})
        if "workspace" in params:
            from oralscan.drivers.config import from_dict, to_dict
            merged = {**to_dict(self.cfg.workspace), **params.pop("workspace")}
            self.workspace = from_dict(WorkspaceConfig, merged, prefix="workspace")
        if params:
            raise ValueError(f"unknown scan parameter(s) {sorted(params)}; allowed: workspace")
        if self._final_cloud is not None and self._final_cloud.is_alive():  # never block the loop on it
            raise IllegalTransition("the last scan's reconstruction is still being published; start again")
        if self.cfg.reach.enabled:
            if self.reach is None or self._reach_centre != tuple(self.workspace.centre):
                self.reach = self._check_reach()      # a new placement (workspace override)
            self.summary.reach = self.reach.message()
            self._event(SafetyEvent(Rule.EXTERNAL_FAULT, Reaction.PASS, self.reach.message(),
                                    time.monotonic_ns(), active=False))
            if not self.reach.ok:
                raise ValueError(f"the placement is out of the arm's reach: {self.reach.message()}")
        self.supervisor.scan.start()
        self.supervisor.set_workspace(WorkspaceFrame(
            p_base_centre=(self.T_base_world @ np.r_[self.workspace.centre_array, 1.0])[:3],
            R_base_world=self.T_base_world[:3, :3]))
        self.session.reset(self.workspace)
        self.gate.reset()
        self._termination = None
        self._retract_goal = None
        self._scan_requested = True
        T_start = self._start_pose()
        T_pre = T_start.copy()
        T_pre[:3, 3] += self.T_base_world[:3, :3] @ np.array([0.0, 0.0, self.cfg.control.approach_height])
        q_pre = self._solve_ik(T_pre, "approach pose")
        self._waypoints = deque([_Waypoint("joint", q=q_pre), _Waypoint("cart", T_base_tcp=T_start)])
        self._waypoint_since = time.monotonic_ns()
        self._record_scan_start(time.time_ns())

    def _record_scan_start(self, now: int) -> None:
        """Record what ``oralscan-replay`` needs to rerun this scan (on the scan/start topic).

        One MCAP per scan: the service's first scan goes into ``scan.mcap`` (opened at start),
        each later one starts a new file ``scan-NNNN.mcap`` (N = the scan's number in this
        service run) holding everything from its ``scan/start`` until the next. A service that
        scans all day so never grows one file (and mcap's in-memory index of it) without bound.
        """
        from oralscan.drivers.config import to_dict
        self._scans_started += 1
        if self.run_dir is not None and self._scans_started > 1:
            path = self.run_dir / f"scan-{self._scans_started:04d}.mcap"
            self._rotations.append((now, path))
            self.summary.recording = str(path)
        params = {"config": to_dict(replace(self.cfg, workspace=self.workspace)),
                  "policy": str(self.policy_path) if self.policy_path is not None else "",
                  "T_flange_scanner": self.kin.T_flange_scanner.tolist(),
                  "T_scanner_tcp": self.kin.T_scanner_tcp.tolist(),
                  "joint_offsets": self.kin.joint_offsets.tolist()}
        msg = protocol.make(protocol.STRING, data=json.dumps(params))
        self._record_ring.put(("raw", self.keys.scan_start, protocol.STRING,
                               protocol.encode(protocol.STRING, msg), now))

    def stop_scan(self) -> None:
        """Stop scanning (operator): the scan ends as 'stopped' and the arm retracts."""
        if self.supervisor.scan.state in (ScanState.SCANNING, ScanState.APPROACH):
            self._finish("stopped")

    def reset(self) -> None:
        """Clear a latched fault (operator acknowledgement); refused while the cause persists."""
        try:
            event = self.supervisor.reset(time.monotonic_ns())
        except ResetRefused as exc:
            self._event(SafetyEvent(Rule.RESET, Reaction.PASS, f"reset refused: {exc}", time.monotonic_ns(),
                                    active=False))
            return
        self._event(event)
        if self.supervisor.scan.state is ScanState.RETRACT:
            self._plan_retract()

    def _check_reach(self) -> PlacementReach:
        """The reachability check (``[reach]``) of the placement in use: the standard-arch phantom
        at the workspace centre (world axes), from the start pose's joints; cached per placement."""
        self._reach_centre = tuple(self.workspace.centre)
        q_start = self._solve_ik(self._start_pose(), "start pose")
        return check_placement(self.kin, self.T_world_base, self.workspace.centre_array, q_start, self.cfg.reach)

    def _start_pose(self) -> np.ndarray:
        """T_base_tcp at the scan start: above ``start_offset``, scanner looking down world −z."""
        T_world = np.eye(4)
        T_world[:3, :3] = np.diag([1.0, -1.0, -1.0])  # scanner x = world x, z = −world z
        T_world[:3, 3] = self.workspace.centre_array + np.asarray(self.cfg.control.start_offset)
        return self.T_base_world @ T_world

    def _solve_ik(self, T_base: np.ndarray, what: str) -> np.ndarray:
        res = self.kin.solve_ik(np.asarray(self.cfg.control.seed_q), T_base, max_iters=500)
        if not res.ok:
            raise ValueError(f"{what} {np.round(T_base[:3, 3], 4).tolist()} m (base) is not reachable: "
                             f"IK error {res.err[0] * 1e3:.2f} mm / {res.err[1]:.4f} rad")
        return res.q

    def _finish(self, termination: str) -> None:
        self._termination = termination
        self._worker_enabled.clear()
        self.supervisor.scan.finished(termination)
        self.summary.termination = termination
        self.summary.steps = self.session.steps
        self._final_cloud = threading.Thread(target=self._publish_reconstruction, name="reconstruction",
                                             daemon=True)
        self._final_cloud.start()
        self.supervisor.scan.retract()
        self._plan_retract()

    def _publish_reconstruction(self) -> None:
        """Thread: the scan's last ``cloud`` is :meth:`ScanSession.reconstruction` — the memory's
        cloud re-anchored by the pose corrector's scan-end solve when it can tell where the model
        sits, else the cloud as is. Off the control loop (the solve takes milliseconds or more);
        it waits for a perception step still running, and a scan start is refused until it is done."""
        deadline = time.monotonic() + self.cfg.perception.step_timeout_s
        while self._worker_busy_since is not None and time.monotonic() < deadline:
            time.sleep(0.005)
        if self.session.memory is None:
            return
        cloud, anchor = self.session.reconstruction()
        now = time.time_ns()
        self._publish("cloud", protocol.pointcloud2(now, cloud, "world"), now)
        self.summary.anchored = anchor is not None

    def _plan_retract(self) -> None:
        """Head for the retract goal: ``retract_height`` straight up (world) from where the
        retract first began. A retract interrupted by a fault and reset resumes toward the same
        goal; replanning from the current pose each time ratcheted the arm up by 4 cm per fault
        until its wrist joints sat at their margins (seen in the soak). An arm that is already
        higher than the goal (moved away by hand while faulted) stays where it is: a retract
        never moves back down toward the jaw."""
        q = self._q_meas if self._q_meas is not None else np.asarray(self.cfg.control.seed_q)
        T_now = self.kin.fk(q, "tcp")
        up = self.T_base_world[:3, :3] @ np.array([0.0, 0.0, 1.0])  # world up, in base axes
        if self._retract_goal is None:
            self._retract_goal = T_now.copy()
            self._retract_goal[:3, 3] += self.cfg.control.retract_height * up
        elif float(up @ T_now[:3, 3]) >= float(up @ self._retract_goal[:3, 3]) - self.cfg.control.reach_pos_tol:
            self._retract_goal = T_now
        self._waypoints = deque([_Waypoint("cart", T_base_tcp=self._retract_goal)])
        self.setpoint.reset()
        self._waypoint_since = time.monotonic_ns()

    # ------------------------------------------------------------------ control tick (loop thread)
    def _drain_inputs(self) -> None:
        # Newest joint state that decodes, is stamped near its receipt and moves time forward:
        # a malformed sample never masks the valid ones around it, a re-sent (frozen) state is
        # not fresh news, and one stamped ahead of the clock cannot outrank every later state.
        # Every sample of the tick (2-3 at 250 Hz) is decoded, so each refused one is counted.
        staleness = self.cfg.safety.staleness
        newest = None
        for rec in reversed(self._joint_tick_ring.drain()):
            try:
                stamp, q, dq = protocol.joint_state_arrays(rec.decode())
            except ProtocolError:
                self._rejected += 1
                continue
            if stamp_violation(stamp, rec.recv_ns, staleness) is not None:
                self._rejected += 1
                self._stamps_rejected["joint_states"] += 1
            elif newest is None:
                newest = stamp, q, dq, rec.recv_mono_ns
                # how far the arm's stamps trail the host clock: ~0 for the FR3, and growing for
                # a twin that runs slower than real time (it stamps in its own time, sim_twin/node.py)
                self._joint_stamp_lag_max_ns = max(self._joint_stamp_lag_max_ns, rec.recv_ns - stamp)
        if newest is not None and (self._joint_stamp is None or newest[0] > self._joint_stamp):
            self._joint_stamp, self._q_meas, self._dq_meas, self._joint_recv_mono_ns = newest
        got = self._depth_latest.get_newer(self._seen["depth"])
        if got is not None:
            self._seen["depth"], rec = got
            try:
                # only a decodable frame stamped near its receipt counts as fresh depth
                if stamp_violation(protocol.stamp_ns(rec.decode()), rec.recv_ns, staleness) is None:
                    self._depth_valid_recv_mono_ns = rec.recv_mono_ns
                else:
                    self._rejected += 1
                    self._stamps_rejected["depth"] += 1
            except ProtocolError:
                self._rejected += 1
        got = self._estop_latest.get_newer(self._seen["estop"])
        if got is not None:
            self._seen["estop"], rec = got
            try:
                # the newest e-stop message is the input: engaged until a release arrives
                self._estop = bool(rec.decode().engaged)
            except ProtocolError:
                self._rejected += 1
        got = self._contact_latest.get_newer(self._seen["contact"])
        if got is not None:
            self._seen["contact"], rec = got
            try:
                rec.decode()
                self._contact = True
            except ProtocolError:
                self._rejected += 1
        got = self._stranger_latest.get_newer(self._seen["stranger"])
        if got is not None:
            self._seen["stranger"], rec = got
            self._foreign = (f"joint_command from {rec.source or 'a publisher without source info'} "
                             "on this runtime's key: another publisher commands the arm")
            self._foreign_until_ns = rec.recv_mono_ns + _FOREIGN_HOLD_NS
        got = self._arm_latest.get_newer(self._seen["arm"])
        if got is not None:
            self._seen["arm"], rec = got
            try:
                status = rec.decode()
                foreign = self._foreign_command(status)
            except ProtocolError:
                self._rejected += 1
            else:
                self._contact_force = float(np.linalg.norm(np.asarray(status.o_f_ext_hat_k, dtype=np.float64)[:3]))
                if foreign is not None:
                    self._foreign, self._foreign_until_ns = foreign, rec.recv_mono_ns + _FOREIGN_HOLD_NS

    def _foreign_command(self, status: Any) -> str | None:
        """What an ``ArmStatus`` says about another ``joint_command`` publisher: the driver
        refused commands from one since this runtime first heard from it, or (once this
        runtime's commands have had time to arrive) it follows someone else. None if neither."""
        foreign = int(status.commands_foreign)
        if self._arm_foreign_seen is None:
            self._arm_foreign_seen = foreign  # refusals from before this runtime are not news
        if foreign > self._arm_foreign_seen:
            n, self._arm_foreign_seen = foreign - self._arm_foreign_seen, foreign
            return (f"the arm driver refused {n} joint_command sample(s) from another publisher "
                    f"(it follows {status.commander or 'nobody'})")
        own = self._pubs["command"].source_id
        settled = self._first_command_ns is not None and \
            protocol.stamp_ns(status.header) > self._first_command_ns + _COMMANDER_SETTLE_NS
        if settled and status.commander and status.commander != own:
            return f"the arm driver follows joint_command from {status.commander}, not this runtime ({own})"
        return None

    def _reached(self, wp: _Waypoint) -> bool:
        at_rest = self.trajectory.follower.at_rest(1e-4)
        if wp.kind == "joint":
            return at_rest and float(np.max(np.abs(self._q_meas - wp.q))) < 2e-3
        T = self.kin.fk(self._q_meas, "tcp")
        dp = float(np.linalg.norm(T[:3, 3] - wp.T_base_tcp[:3, 3]))
        dr = float(np.linalg.norm(so3_log(T[:3, :3].T @ wp.T_base_tcp[:3, :3])))
        if self.supervisor.scan.state is ScanState.RETRACT:  # away from the jaw is what counts
            return dp < self.cfg.control.reach_pos_tol
        return dp < self.cfg.control.reach_pos_tol and dr < self.cfg.control.reach_rot_tol

    def _joint_target(self, now_ns: int) -> np.ndarray | None:
        """The follower's joint target this tick (``now_ns``: monotonic), from the scan state
        (None: stand still)."""
        state = self.supervisor.scan.state
        if state in (ScanState.APPROACH, ScanState.RETRACT):
            if not self._waypoints:
                return None
            wp = self._waypoints[0]
            if self._reached(wp):
                self._waypoints.popleft()
                self._waypoint_since = now_ns
                self.setpoint.reset()
                if not self._waypoints:
                    if state is ScanState.APPROACH:
                        self.supervisor.scan.approached()
                        self.scanned = True
                        self._T_goal = self.kin.fk(self._q_meas, "tcp")
                        self._worker_enabled.set()
                    else:
                        self.supervisor.scan.retracted()
                        self._retract_goal = None
                        self.finished.set()
                    return None
                wp = self._waypoints[0]
            if (now_ns - self._waypoint_since) * 1e-9 > self.cfg.control.waypoint_timeout_s:
                self._event(self.supervisor.fault(
                    "waypoint_timeout", f"{state.value} waypoint not reached in "
                    f"{self.cfg.control.waypoint_timeout_s} s", now_ns))
                return None
            q_cmd = self.trajectory.follower.state.q
            if wp.kind == "joint":
                return self.setpoint.joint(q_cmd, wp.q)
            return self.setpoint.cartesian(q_cmd, wp.T_base_tcp, retract=state is ScanState.RETRACT)
        if state is ScanState.SCANNING:
            got = self._target_slot.get()
            if got[1] is not None:
                self._T_goal = got[1]
                seq = got[0]
                if seq in self._pending_latency:
                    self._latency_s.append((now_ns - self._pending_latency.pop(seq)) * 1e-9)
            if self._T_goal is None:
                return None
            return self.setpoint.cartesian(self.trajectory.follower.state.q, self._T_goal)
        return None

    def _tick(self, deadline_ns: int) -> None:
        now = time.time_ns()         # wall: the stamps of what this tick publishes
        mono = time.monotonic_ns()   # monotonic: every age and timeout this tick judges
        self._ticks += 1
        self._drain_inputs()
        proposed = None
        follower = self.trajectory.follower
        if self.supervisor.last_command is None:
            self._seeded = False
        if self._seeded and self._q_meas is not None \
                and self.supervisor.status().reaction < Reaction.BRAKE:
            try:
                q_target = self._joint_target(mono)
                state = follower.state
                sample = self.trajectory.step(state.q if q_target is None else q_target)
                J = self.kin.jacobian(sample.q, "tcp")
                proposed = ProposedCommand(sample.q, sample.dq, sample.ddq,
                                           self.kin.fk(sample.q, "tcp")[:3, 3], J @ sample.dq)
            except (ValueError, IllegalTransition) as exc:
                self._event(self.supervisor.fault("control", str(exc), mono))
        self._check_worker(mono)
        alive = {n: self._watcher.alive(n) for n in self.cfg.safety.staleness.required_drivers}
        decision = self.supervisor.on_tick(TickInputs(
            now_ns=mono, joint_state_stamp_ns=self._joint_recv_mono_ns, q_meas=self._q_meas,
            dq_meas=self._dq_meas,
            depth_stamp_ns=self._last_depth_recv_ns(),
            alive=alive, contact=self._contact, contact_force=self._contact_force, estop=self._estop,
            foreign_command=self._foreign if mono < self._foreign_until_ns else None, proposed=proposed))
        self._contact = False
        cmd = decision.command
        if cmd is not None:
            if decision.resync_follower or not self._seeded:
                follower.reset(cmd.q, cmd.dq, cmd.ddq)
                self._seeded = True
                # a held or re-seeded command did not follow the setpoints: restart them there
                self.setpoint.reset()
            self._publish("command", protocol.joint_state(now, cmd.q, cmd.dq), now)
            self._commands_sent += 1
            if self._first_command_ns is None:
                self._first_command_ns = now
        for ev in decision.events:
            self._event(ev)
        if self.supervisor.scan.state is ScanState.FAULT:
            self._worker_enabled.clear()
            if self._termination is None and self._scan_requested:
                self._termination = "fault"
                self.summary.termination = "fault"
                self.summary.steps = self.session.steps
        if self._ticks % self.cfg.recording.tf_every_ticks == 0:
            self._record_tf(now)
        if self._ticks % self._status_every == 0:
            self._publish("status", self._status_msg(now), now)

    def _last_depth_recv_ns(self) -> int | None:
        """Monotonic receipt (ns) of the newest valid depth frame, None if none yet."""
        return self._depth_valid_recv_mono_ns

    def _check_worker(self, now: int) -> None:
        """Fault a perception step that has run longer than ``perception.step_timeout_s`` (``now``:
        monotonic ns)."""
        since = self._worker_busy_since
        if since is not None and (now - since) * 1e-9 > self.cfg.perception.step_timeout_s:
            self._worker_busy_since = None
            self._event(self.supervisor.fault(
                "perception_stalled", f"a perception-policy step has run for more than "
                f"{self.cfg.perception.step_timeout_s} s", now))

    def _event(self, ev: SafetyEvent | None) -> None:
        """Count, publish and record a safety event. Its ``stamp_ns`` is monotonic (the
        supervisor's clock); the bus message and the recording get the wall time it happened at."""
        if ev is None:
            return
        wall_ns = ev.stamp_ns + (time.time_ns() - time.monotonic_ns())
        if ev.reaction >= Reaction.FAULT and ev.active:
            self.summary.faults_total += 1
            self.summary.faults.append(f"{ev.rule.value}: {ev.detail}")
            del self.summary.faults[:-FAULTS_KEPT]  # a service that runs for days: bounded
        msg = protocol.make(protocol.SAFETY_EVENT, header=protocol.header(wall_ns, "world"),
                            rule=_RULE_CODES.get(ev.rule, 0), rule_name=ev.rule.value,
                            reaction=_REACTION_CODES[ev.reaction] if ev.active else 0,
                            detail=ev.detail[:1000], value=ev.value, limit=ev.limit)
        self._publish("safety", msg, wall_ns)

    def _publish_tf_static(self, now: int) -> None:
        """The fixed transforms once, latched on ``/tf_static``: world → base (mount), flange →
        scanner (hand-eye) and scanner → tcp (they do not depend on the joint angles)."""
        q = np.zeros(7)
        T_bf, T_bs, T_bt = self.kin.fk(q, "flange"), self.kin.fk(q, "scanner"), self.kin.fk(q, "tcp")
        msg = protocol.tf_message([(now, "world", "base", self.T_world_base),
                                   (now, "flange", "scanner", np.linalg.inv(T_bf) @ T_bs),
                                   (now, "scanner", "tcp", np.linalg.inv(T_bs) @ T_bt)])
        self._tf_static_payload = self._tf_static_pub.put(msg)
        self._record_ring.put(("raw", self.keys.tf_static, protocol.TF_MESSAGE, self._tf_static_payload, now))

    def _record_tf(self, now: int) -> None:
        """The moving transforms on ``/tf``: base → flange (measured joint angles), base →
        tcp_target (nothing before the first joint state)."""
        q, T_goal = self._q_meas, self._T_goal
        if q is None:
            return
        items = [(now, "base", "flange", self.kin.fk(q, "flange"))]
        if T_goal is not None:
            items.append((now, "base", "tcp_target", T_goal))
        self._publish("tf", protocol.tf_message(items), now)

    def _status_msg(self, now: int) -> Any:
        status = self.supervisor.status()
        latched = status.latched
        ring = self._record_ring
        return protocol.make(
            protocol.RUNTIME_STATUS, header=protocol.header(now, "world"),
            state=_STATE_CODES[status.scan_state], fault_latched=latched is not None,
            fault_code=_RULE_CODES.get(latched.rule, 0) if latched else 0,
            fault_text=(f"{latched.rule.value}: {latched.detail}"[:1000] if latched else ""),
            step_index=self.session.steps, termination=_TERMINATION_CODES.get(self._termination, 0),
            coverage=0.0, control_ticks=self._ticks,
            control_overruns=self.ticker.stats.overruns if self.ticker else 0,
            commands_sent=self._commands_sent, joint_states_received=self._joint_latest.seq,
            depth_frames_received=self._depth_latest.seq,
            depth_frames_dropped=self.session.drops.total + ring.dropped,
            messages_rejected=self._rejected)

    # ------------------------------------------------------------------ perception worker
    def _background_priority(self) -> None:
        """Worker and recorder: one step below the control loop when it runs real-time.

        They hold the GIL while in Python; at normal priority a busy host could preempt them
        mid-hold and so stall the real-time control tick behind them (priority inversion).
        """
        priority = self.cfg.control.realtime_priority
        if priority:
            set_realtime_priority(max(1, priority - 1))

    def _drain_joint_ring(self, until_ns: int) -> None:
        """Push the joint states received up to ``until_ns`` (int ns) into the history (worker).

        Later ones wait for the next call, so the history at a decision taken at ``until_ns``
        holds exactly the states received by then: the rule ``oralscan-replay`` repeats.
        """
        pending = self._joint_pending
        pending.extend(self._joint_ring.drain())
        staleness = self.cfg.safety.staleness
        while pending and pending[0].recv_ns <= until_ns:
            rec = pending.popleft()
            try:
                stamp, q, dq = protocol.joint_state_arrays(rec.decode())
                if stamp_violation(stamp, rec.recv_ns, staleness) is not None:
                    continue  # counted by the control loop; it would poison the stamp order
                self.history.push(stamp, q, dq)
            except (ProtocolError, ValueError):
                self._rejected += 1

    def _worker(self) -> None:
        """Perception worker: sleeps until a depth frame arrives, then perceives and decides."""
        self._background_priority()
        poll = self.cfg.perception.poll_s
        while not self._worker_stop.is_set():
            if not self._worker_enabled.wait(timeout=poll):
                continue  # not scanning: the bounded joint ring keeps the last seconds
            self._depth_arrived.wait(timeout=poll)
            self._depth_arrived.clear()
            self._drain_joint_ring(time.time_ns())
            got = self._depth_latest.get_newer(self._depth_seen)
            if got is None:
                continue
            self._depth_seen, rec = got
            try:
                self._perceive(rec)
            except Exception as exc:  # noqa: BLE001 — thread boundary: any perception or policy
                # failure (onnxruntime raises its own types) must latch a fault, never end the thread
                self._loop.call_soon_threadsafe(self._worker_fault, f"{type(exc).__name__}: {exc}")
            finally:
                self._worker_busy_since = None
                self._worker_log_ns = None

    def _worker_fault(self, text: str) -> None:
        self._event(self.supervisor.fault("perception", text, time.monotonic_ns()))

    def _perceive(self, rec: bus.Received) -> None:
        try:
            stamp, depth = protocol.depth_array(rec.decode())
            _, info = self._info_latest.get()
            if info is None:
                return
            K = protocol.camera_info_arrays(info.decode())[1]
        except ProtocolError:
            self._rejected += 1
            return
        if stamp_violation(stamp, rec.recv_ns, self.cfg.safety.staleness) is not None:
            return  # counted by the control loop (_drain_inputs)
        # wait briefly for the joint state that brackets the frame's capture stamp — plus the
        # pose corrector's stamp-offset estimate when frames are stamped early (δ̂ > 0): the
        # session looks the seed up at stamp + δ̂, and falls back to the stamp if that is not in
        c = self.session.corrector
        lead = max(0, c.stamp_shift_ns) if c is not None else 0
        deadline = time.monotonic() + self.cfg.perception.joint_wait_s + lead * 1e-9
        while True:
            now = time.time_ns()  # the decision time: the history holds what arrived by now
            self._drain_joint_ring(now)
            try:
                newest = self.history.latest()
            except StampError:
                newest = None
            if (newest is not None and newest.stamp_ns >= stamp + lead) or time.monotonic() > deadline:
                break
            time.sleep(0.002)
        if newest is None:
            return
        T_now = self.session.tcp_pose(newest.q)
        if not self.gate.ready(now, T_now, self.session.target):
            return
        if self.session.done or self.supervisor.scan.state is not ScanState.SCANNING:
            return
        self._worker_log_ns = now                     # before the step: the recorder holds back
        self._worker_busy_since = time.monotonic_ns()
        t0, c0 = time.perf_counter(), time.thread_time()
        drops_before = self.session.drops.as_dict()
        record = self.session.step(DepthFrame(stamp, depth, K), self.history)
        self._perception_s.append(time.perf_counter() - t0)
        self._perception_cpu_s.append(time.thread_time() - c0)
        if record is None:
            self._record_dropped_step(stamp, drops_before, now)
            return
        self.gate.mark(now)
        T_base_target = self.T_base_world @ record.T_target
        mono = time.monotonic_ns()  # the verdicts' event stamps (the supervisor's clock)
        action_ok = self.supervisor.check_action(record.action_raw, mono)
        workspace = WorkspaceFrame((self.T_base_world @ np.r_[self.workspace.centre_array, 1.0])[:3],
                                   self.T_base_world[:3, :3])
        target_ok = self.supervisor.check_target(T_base_target, workspace, mono)
        rejected = not (action_ok.ok and target_ok.ok and record.action_valid)
        if not rejected:
            self._target_seq = self._target_slot.seq + 1
            self._pending_latency[self._target_seq] = rec.recv_mono_ns
            self._target_slot.put(T_base_target)
        for verdict in (action_ok, target_ok):
            if verdict.event is not None:
                self._loop.call_soon_threadsafe(self._event, verdict.event)
        self._publish_step(record, rejected, now)
        if record.step % self.cfg.recording.cloud_every_steps == 0:
            self._publish_cloud(now)
        self._publish_voxels(record, now)
        if record.termination is not None:
            self._loop.call_soon_threadsafe(self._on_terminated, record.termination)

    def _record_dropped_step(self, frame_stamp_ns: int, drops_before: dict[str, int], now: int) -> None:
        """Worker: record (recording only, ``step_dropped``: std_msgs/String JSON
        ``{"frame_stamp_ns", "reason"}``, logged at the decision time ``now``) a session step that
        dropped its frame. It still advanced the session (the pose corrector's state), so
        ``oralscan-replay`` must rerun it too to reproduce the decisions after it."""
        after = self.session.drops.as_dict()
        reason = next((k for k, n in after.items() if n > drops_before.get(k, 0)), "unknown")
        note = json.dumps({"frame_stamp_ns": int(frame_stamp_ns), "reason": reason})
        self._record_ring.put(("raw", self.keys.step_dropped, protocol.STRING,
                               protocol.encode(protocol.STRING, protocol.make(protocol.STRING, data=note)), now))

    def _on_terminated(self, termination: str) -> None:
        if self.supervisor.scan.state is ScanState.SCANNING:
            self._finish(termination)

    def _publish_step(self, record: Any, rejected: bool, now: int) -> None:
        raw = np.full(6, np.nan, np.float32)
        a = np.asarray(record.action_raw, dtype=np.float64).reshape(-1)
        raw[:min(6, a.size)] = a[:6]
        msg = protocol.make(
            protocol.POLICY_STEP, header=protocol.header(record.frame_stamp_ns, "world"),
            step_index=record.step, raw_action=raw,
            scaled_action=np.asarray(record.action_scaled, np.float32),
            target_pose=protocol.pose_msg(record.T_target), action_rejected=rejected,
            termination=_TERMINATION_CODES.get(record.termination, 0), coverage=0.0)
        self._publish("step", msg, now)
        self._publish("target", protocol.pose_stamped(now, record.T_target, "world"), now)

    def _publish_cloud(self, now: int) -> None:
        memory = self.session.memory
        if memory is None:
            return
        cloud = np.asarray(memory.cloud(), dtype=np.float32)
        self._publish("cloud", protocol.pointcloud2(now, cloud, "world"), now)

    def _publish_voxels(self, record: Any, now: int) -> None:
        """Worker: the memory's occupied and frontier voxels (MemoryVoxels), at most
        ``recording.memory_voxels_rate_hz`` and at the scan's last step."""
        rate, memory = self.cfg.recording.memory_voxels_rate_hz, self.session.memory
        mono = time.monotonic_ns()  # the rate limit's clock
        if rate <= 0 or memory is None or (mono < self._next_voxels_ns and record.termination is None):
            return
        self._next_voxels_ns = mono + int(1e9 / rate)
        occupied, frontier = memory_voxel_indices(memory.states())
        ws = memory.workspace
        self._publish("voxels", protocol.memory_voxels(record.frame_stamp_ns, record.step, ws.grid_origin,
                                                       ws.voxel_size, memory.shape, occupied, frontier), now)

    # ------------------------------------------------------------------ recorder thread
    def _record_loop(self) -> None:
        """Recorder thread: write the ring into the MCAP in log-time order.

        Items are put by several threads, each stamped just before its put, so they can arrive a
        little out of order; they wait ``recording.reorder_window_s`` in a heap and leave it
        sorted. The perception worker's outputs are logged at their decision time (the time
        ``oralscan-replay`` replays them at), taken before a step that can run longer than the
        window (the pose corrector on a loaded host): while a step runs (at most
        ``perception.step_timeout_s``) nothing logged at or after its decision time is written.
        One that still arrives late is written (counted in ``late_records``).
        """
        self._background_priority()
        window_ns = int(self.cfg.recording.reorder_window_s * 1e9)
        step_timeout_ns = int(self.cfg.perception.step_timeout_s * 1e9)
        heap: list[tuple[int, int, tuple]] = []
        order = 0
        last_written = -1
        while True:
            stop = self._record_stop.wait(0.02)
            while self._rotations:  # a new scan's file: it opens at its stamp, in log-time order
                t, path = self._rotations.popleft()
                heapq.heappush(heap, (t, order, ("rotate", "", "", path, t)))
                order += 1
            for item in self._record_ring.drain():
                heapq.heappush(heap, (item[4], order, item))
                order += 1
            wall = time.time_ns()
            horizon = wall - window_ns
            held = self._worker_log_ns                # one read: the worker clears it
            if held is not None and wall - held < step_timeout_ns:
                horizon = min(horizon, held - 1)
            while heap and (stop or heap[0][0] <= horizon):
                t, _, (kind, key, typename, payload, _) = heapq.heappop(heap)
                if kind == "rotate":
                    self._rotate_recording(payload, t)
                    continue
                if t < last_written:
                    self._late_records += 1
                last_written = max(last_written, t)
                if self._recorder is None:
                    continue
                if kind == "rx":  # a received sample: only what decodes goes on its topic
                    key, typename, payload = self._checked_input(key, typename, payload)
                try:
                    self._recorder.record(key, typename, payload, t)
                except (OSError, RecordingError) as exc:  # disk full or gone: stop safely, say so
                    self._recording_failed(exc)
            if stop:
                return

    def _checked_input(self, key: str, typename: str, payload: bytes) -> tuple[str, str, bytes]:
        """Recorder thread: ``(key, typename, payload)`` of a received sample that decodes, else
        a note on ``rejected_input`` (std_msgs/String, JSON ``{"key", "bytes", "reason"}``) in
        its place. Garbage from a broken driver or a stranger would otherwise make the file
        undecodable for every reader (and an oversized sample would stop the recorder); the
        control loop refuses the same samples on its own (``messages_rejected``)."""
        try:
            protocol.decode(typename, payload)
        except ProtocolError as exc:
            note = json.dumps({"key": key, "bytes": len(payload), "reason": str(exc)[:200]})
            return (self.keys.rejected_input, protocol.STRING,
                    protocol.encode(protocol.STRING, protocol.make(protocol.STRING, data=note)))
        return key, typename, payload

    def _rotate_recording(self, path: Path, t: int) -> None:
        """Recorder thread: finalize the current MCAP and open ``path`` for the next scan (at
        log time ``t`` ns), which starts with the latched ``/tf_static``."""
        if self._recorder is None:  # recording already failed: the fault said so
            return
        try:
            self._recorder.close()
            self._recorder = Recorder(path, self.cfg.recording.mcap,
                                      metadata={"namespace": self.cfg.bus.namespace})
            if self._tf_static_payload is not None:
                self._recorder.record(self.keys.tf_static, protocol.TF_MESSAGE, self._tf_static_payload, t)
        except (OSError, RecordingError) as exc:  # disk full, or the name taken
            self._recording_failed(exc)

    def _recording_failed(self, exc: Exception) -> None:
        """Recorder thread: stop recording and fault the scan (the arm brakes), saying why."""
        self._recorder = None
        self._loop.call_soon_threadsafe(self._worker_fault, f"recording failed: {exc}")

    # ------------------------------------------------------------------ lifecycle
    async def run(self, once: bool = False, start: dict[str, Any] | None = None,
                  notifier: Any = None) -> RunSummary:
        """Serve until :meth:`shutdown` (or, with ``once``, until one scan has ended and retracted).

        Args:
            once: start a scan at once (with ``start`` parameters) and return when it is over.
            notifier: an :class:`~oralscan.drivers.sd_notify.Notifier` for readiness/watchdog.
        """
        self._loop = asyncio.get_running_loop()
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(self.cfg.perception.gil_switch_interval_s)
        self._sched = os.sched_getscheduler(0), os.sched_getparam(0)
        self.priority_error = set_realtime_priority(self.cfg.control.realtime_priority)
        if self.run_dir is not None:
            self._recorder = Recorder(self.run_dir / "scan.mcap", self.cfg.recording.mcap,
                                      metadata={"namespace": self.cfg.bus.namespace})
            self.summary.recording = str(self.run_dir / "scan.mcap")
        self._open_bus()
        self._threads = [threading.Thread(target=self._worker, name="perception", daemon=True),
                         threading.Thread(target=self._record_loop, name="recorder", daemon=True)]
        for t in self._threads:
            t.start()
        self.ticker = Ticker(self._loop, self.dt, self._tick, name="control-ticker",
                             priority=self.cfg.control.realtime_priority)
        self.ticker.start()
        # Everything allocated so far (modules, typestore, policy, kinematics) lives for the whole
        # run: move it out of the collector's sight, so a full collection — which holds the GIL
        # and so stalls the control tick — scans only what the run itself allocates.
        gc.freeze()
        if notifier is not None:
            notifier.ready("serving")
        try:
            if once:
                await self._wait_ready()
                self.start_scan(start)
            while not (once and self.finished.is_set()) and not self._stopping:
                await asyncio.sleep(0.1 if notifier is None or notifier.watchdog_s is None
                                    else min(0.1, notifier.watchdog_s / 3))
                if notifier is not None:
                    notifier.watchdog()
                if once and self.supervisor.scan.state is ScanState.FAULT and self._fault_settled():
                    break
        finally:
            await self._shutdown()
        return self.summary

    async def _wait_ready(self, timeout_s: float = 30.0) -> None:
        """Wait for the drivers' liveliness, a joint state and a first command."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            alive = all(self._watcher.alive(n) for n in self.cfg.safety.staleness.required_drivers)
            if alive and self._q_meas is not None and self.supervisor.last_command is not None:
                return
            latched = self.supervisor.status().latched
            if latched is not None:
                raise TimeoutError(f"the drivers did not come up: {latched.rule.value}: {latched.detail}")
            await asyncio.sleep(0.05)
        raise TimeoutError(f"drivers {list(self.cfg.safety.staleness.required_drivers)} did not come up "
                           f"within {timeout_s} s (alive: {sorted(self._watcher.nodes())}, "
                           f"joint state seen: {self._q_meas is not None})")

    def _fault_settled(self) -> bool:
        last = self.supervisor.last_command
        return last is None or (not np.any(last.dq) and not np.any(last.ddq))

    @property
    def stop_requested(self) -> bool:
        """True once :meth:`request_stop` was called (SIGTERM / SIGINT)."""
        return self._stopping

    def request_stop(self) -> None:
        """Ask :meth:`run` to return (SIGTERM): it brakes, finalizes the recording, closes."""
        self._stopping = True

    async def _shutdown(self) -> None:
        if self.supervisor.scan.state in (ScanState.SCANNING, ScanState.APPROACH, ScanState.RETRACT):
            self._event(self.supervisor.fault("shutdown", "service stopping", time.monotonic_ns()))
            deadline = time.monotonic() + 2.0
            while not self._fault_settled() and time.monotonic() < deadline:
                await asyncio.sleep(self.dt)
        if self.ticker is not None:
            self.ticker.stop()
        self._worker_stop.set()
        self._worker_enabled.set()
        if self._final_cloud is not None:
            self._final_cloud.join(timeout=self.cfg.perception.step_timeout_s + 5.0)
        self._publish("status", self._status_msg(time.time_ns()), time.time_ns())
        self._record_stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._close_bus()
        self._fill_summary()
        if self._recorder is not None:
            self._recorder.close()
        gc.unfreeze()
        sys.setswitchinterval(self._switch_interval)
        if self.cfg.control.realtime_priority:
            os.sched_setscheduler(0, *self._sched)

    def _fill_summary(self) -> None:
        s = self.summary
        if self.ticker is not None:
            s.control = self.ticker.stats.summary()
        s.perception = {"step": percentile_summary(self._perception_s),
                        "step_cpu": percentile_summary(self._perception_cpu_s),
                        "drops": self.session.drops.as_dict(),
                        "invalid_actions": self.session.invalid_actions}
        s.latency = {"frame_to_command": percentile_summary(self._latency_s)}
        s.counters = {"commands_sent": self._commands_sent, "messages_rejected": self._rejected,
                      **{f"stamps_rejected_{k}": n for k, n in self._stamps_rejected.items()},
                      "joint_states": self._joint_latest.seq, "depth_frames": self._depth_latest.seq,
                      "record_ring_dropped": self._record_ring.dropped,
                      "joint_stamp_lag_max_s": self._joint_stamp_lag_max_ns * 1e-9,
                      "late_records": self._late_records}
        if self.session.steps and not s.steps:
            s.steps = self.session.steps
