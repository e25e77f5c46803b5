"""The scan session: one depth frame + the joint history → the next TCP target.

:class:`ScanSession` is synchronous and does no I/O; the service, lockstep rollouts and replay
all drive the same object. One :meth:`ScanSession.step`:

1. validates the frame (120 × 144 float32 depth, intrinsics) — a bad frame raises
   :class:`~oralscan.runtime.observation.DepthError` and changes nothing;
2. looks up the scanner pose at the frame's capture stamp (joint states interpolated, FK with
   the hand-eye); a stamp the history cannot bracket is **dropped**: counted in
   :attr:`ScanSession.drops` by reason (stale, future, gap, empty; ``out_of_order`` for a frame
   not newer than the last one used), ``None`` returned, nothing changed;
3. with a :class:`~oralscan.runtime.registration.PoseCorrector` (optional), looks the
   kinematic seed up at the stamp plus the corrector's stamp-offset estimate
   (:attr:`~oralscan.runtime.registration.PoseCorrector.stamp_shift_ns`; at the stamp itself when
   the history cannot bracket that) and registers the frame to the accumulated model: the corrected pose replaces the kinematic one for the memory update
   and the recorded capture pose; a frame the corrector says not to integrate is dropped (reason
   ``registration``; the corrector's state still advanced). Proprioception, the TCP and the
   targets stay kinematic;
4. integrates the frame into the tri-state memory, and refreshes the clearance shield's
   distance field from it (:mod:`oralscan.runtime.clearance`; optional, :attr:`ScanSession.shield`),
   so every loop that drives the session checks its motions against what the memory has seen;
5. builds the proprioception from the *newest* joint state (the robot's state at decision time;
   in lockstep it equals the capture state);
6. runs the policy; the raw action is clipped to ±``action_clip``, scaled by (0.01 m ×3,
   0.04 rad ×3) and composed in the TCP frame onto the current TCP pose:
   ``T_world_target = T_world_tcp · [Exp(ω) | v]`` (rotation about the scanpoint);
   a non-finite or wrongly shaped action holds the current pose (counted, recorded);
7. clamps the target position to the workspace box, then to ``d_out`` from the dental centre;
8. decides termination, in this order: ``success`` (a success callback, e.g. the twin's
   coverage tracker, returned True), ``far``, ``horizon`` (``horizon`` decisions taken).

"Far" without ground truth: the distance from the current TCP (scanpoint) to the nearest
*occupied* memory voxel — the nearest surface the scanner has actually measured — exceeded
``far_distance`` (default 0.05 m, the paper's full working-distance-penalty distance) on
``far_patience`` consecutive decisions. Before anything is measured the distance is infinite,
so a scanner that never sees a surface ends as far too.

Step rule (:class:`DecisionGate`): the next decision is taken once the arm has reached the
previous target within (``pos_tol``, ``rot_tol``) or ``max_wait`` has passed since the last
decision, and never sooner than ``min_period`` (0.05 s: at most 20 Hz); a decision time before
the last one (the live worker's wall clock stepped back) opens it, rather than closing it until
the clock catches up. Every loop asks the same gate before calling :meth:`ScanSession.step`.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from oralscan.drivers.config import ConfigError, param
from oralscan.drivers.transforms import so3_exp
from oralscan.runtime.clearance import ClearanceShield
from oralscan.runtime.memory import MemoryConfig, TriStateMemory, UpdateStats
from oralscan.runtime.observation import (OBS_SPEC, DepthFrame, build_proprio, check_depth,
                                          check_intrinsics)
from oralscan.runtime.policy import Policy
from oralscan.runtime.pose_history import (CapturePoseResolver, DropCounter, ForwardKinematics, JointSample,
                                           JointStateHistory, StampError)
from oralscan.runtime.registration import AnchorEstimate, PoseCorrector, RegistrationReport, SeedPath, depth_points
from oralscan.runtime.workspace import WorkspaceConfig, clamp_to_workspace

__all__ = ["GateConfig", "GateState", "DecisionGate", "SessionConfig", "SessionError", "StepRecord",
           "ScanSession", "pose_distance"]


# ------------------------------------------------------------------------------------ gate
@dataclass(frozen=True)
class GateConfig:
    """When the next decision may be taken."""

    min_period: float = param(0.05, lo=0.0, hi=10.0, unit="s", doc="shortest time between decisions (0.05 s = 20 Hz)")
    max_wait: float = param(0.5, lo=0.0, hi=60.0, unit="s",
                            doc="decide anyway this long after the last decision, target reached or not")
    pos_tol: float = param(0.0005, lo=0.0, hi=0.05, unit="m", doc="TCP position error that counts as reached")
    rot_tol: float = param(0.01, lo=0.0, hi=1.0, unit="rad", doc="TCP rotation error that counts as reached")

    def __post_init__(self) -> None:
        if self.max_wait < self.min_period:
            raise ConfigError(f"max_wait = {self.max_wait} must be >= min_period = {self.min_period}")


class GateState(enum.Enum):
    """Why the gate is open or closed."""

    FIRST = "first"              # no decision yet: open
    WAIT_PERIOD = "wait_period"  # closed: min_period not over
    WAIT_MOTION = "wait_motion"  # closed: target not reached, max_wait not over
    REACHED = "reached"          # open: target reached (or no target pending)
    TIMEOUT = "timeout"          # open: max_wait over


def pose_distance(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(position distance m, rotation angle rad) between two (4, 4) poses."""
    dp = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    c = (np.trace(T_a[:3, :3].T @ T_b[:3, :3]) - 1.0) / 2.0
    return dp, float(np.arccos(np.clip(c, -1.0, 1.0)))


class DecisionGate:
    """The step rule shared by every loop that drives a :class:`ScanSession`.

    Usage::

        if gate.ready(now_ns, T_world_tcp_now, session.target):
            record = session.step(frame, history)
            if record is not None:
                gate.mark(now_ns)
    """

    def __init__(self, cfg: GateConfig = GateConfig()) -> None:
        self.cfg = cfg
        self._last_ns: int | None = None

    def reset(self) -> None:
        """Forget the last decision (a new scan)."""
        self._last_ns = None

    def check(self, now_ns: int, T_current: np.ndarray, T_target: np.ndarray | None) -> GateState:
        """The gate's state at ``now_ns`` (int ns) for the current and target TCP poses (4, 4)."""
        if self._last_ns is None:
            return GateState.FIRST
        elapsed = (int(now_ns) - self._last_ns) * 1e-9
        if elapsed < 0.0:  # the clock stepped back (the live worker's wall clock): do not wait for it
            return GateState.TIMEOUT
        if elapsed < self.cfg.min_period:
            return GateState.WAIT_PERIOD
        if T_target is None:
            return GateState.REACHED
        dp, dr = pose_distance(np.asarray(T_current), np.asarray(T_target))
        if dp <= self.cfg.pos_tol and dr <= self.cfg.rot_tol:
            return GateState.REACHED
        return GateState.TIMEOUT if elapsed >= self.cfg.max_wait else GateState.WAIT_MOTION

    def ready(self, now_ns: int, T_current: np.ndarray, T_target: np.ndarray | None) -> bool:
        """True when a decision may be taken now (see :meth:`check`)."""
        return self.check(now_ns, T_current, T_target) in (GateState.FIRST, GateState.REACHED, GateState.TIMEOUT)

    def mark(self, now_ns: int) -> None:
        """Record that a decision was taken at ``now_ns``."""
        self._last_ns = int(now_ns)


# ------------------------------------------------------------------------------------ session
@dataclass(frozen=True)
class SessionConfig:
    """Scan-session settings."""

    horizon: int = param(150, lo=1, hi=100_000, doc="decisions per scan before the 'horizon' termination")
    action_clip: float = param(1.0, lo=0.01, hi=100.0,
                               doc="raw actions clipped to ±this before scaling (1: ≤ 1 cm, ≤ 0.04 rad a step)")
    far_distance: float = param(0.05, lo=0.001, hi=1.0, unit="m",
                                doc="TCP farther than this from every occupied voxel counts toward 'far'")
    far_patience: int = param(3, lo=1, hi=10_000, doc="consecutive far decisions that end the scan")
    memory: MemoryConfig = param(default_factory=MemoryConfig, doc="tri-state memory")


class SessionError(RuntimeError):
    """The session is used out of order (step before reset, step after termination)."""


SuccessFn = Callable[[TriStateMemory], bool]
"""Called after each memory update; True ends the scan with 'success' (e.g. a coverage tracker)."""


@dataclass(frozen=True)
class StepRecord:
    """Everything one decision saw and decided (poses (4, 4) in world, m).

    ``T_world_scanner_capture`` is the pose the frame was integrated with (the corrected one when
    a corrector ran), ``T_world_scanner_kinematic`` the joint-history FK pose, ``registration``
    the corrector's report (None without a corrector)."""

    step: int
    frame_stamp_ns: int
    state_stamp_ns: int
    q: np.ndarray
    dq: np.ndarray
    T_world_scanner_capture: np.ndarray
    T_world_tcp: np.ndarray
    proprio: np.ndarray
    action_raw: np.ndarray
    action_valid: bool
    action_scaled: np.ndarray
    T_target_unclamped: np.ndarray
    T_target: np.ndarray
    clamped_by_box: bool
    clamped_by_ball: bool
    memory: UpdateStats
    n_occupied: int
    n_free: int
    nearest_occupied: float
    far_count: int
    success: bool | None
    termination: str | None
    perception_s: float
    policy_s: float
    T_world_scanner_kinematic: np.ndarray
    registration: RegistrationReport | None


class ScanSession:
    """The synchronous perception → policy → target core.

    Args:
        policy: the policy (ONNX or scripted).
        kinematics: FK with the hand-eye (frames "scanner" and "tcp"); the IK of the control
            loop must use the same model, so a target means the same pose to both.
        cfg: session settings.
        T_world_base: (4, 4) robot base in world.
        corrector: online pose correction (registration to the accumulated model), or None to
            integrate the kinematic pose; it is reset with the session.
        shield: the clearance shield whose field follows the memory (refreshed after each
            memory update, reset with the session), or None.
    """

    def __init__(self, policy: Policy, kinematics: ForwardKinematics, cfg: SessionConfig = SessionConfig(),
                 T_world_base: np.ndarray = np.eye(4), corrector: PoseCorrector | None = None,
                 shield: ClearanceShield | None = None) -> None:
        self.policy = policy
        self.corrector = corrector
        self.shield = shield
        """The clearance shield fed from the memory (None: no shield)."""
        self.kinematics = kinematics
        self.cfg = cfg
        self._resolver = CapturePoseResolver(kinematics, T_world_base)
        self.T_world_base = self._resolver.T_world_base
        self._scale = np.asarray(OBS_SPEC.action_scale, dtype=np.float64)
        self.drops = DropCounter()
        """Frames dropped, by reason (stale, future, gap, empty, out_of_order)."""
        self.invalid_actions = 0
        self.workspace: WorkspaceConfig | None = None
        self.memory: TriStateMemory | None = None
        self._success_fn: SuccessFn | None = None
        self._reset_counters()

    def _reset_counters(self) -> None:
        self._steps = 0
        self._far_count = 0
        self.target: np.ndarray | None = None
        """(4, 4) the latest TCP target in world, None before the first decision."""
        self.termination: str | None = None
        self.last_record: StepRecord | None = None

    def reset(self, workspace: WorkspaceConfig, success_fn: SuccessFn | None = None) -> None:
        """Start a new scan of ``workspace``: empty memory, counters zeroed, policy reset."""
        if self.memory is not None and self.workspace is not None and (
                self.workspace.grid_shape == workspace.grid_shape
                and self.workspace.voxel_size == workspace.voxel_size
                and self.workspace.centre == workspace.centre):
            self.memory.reset()
        else:
            self.memory = TriStateMemory(workspace, self.cfg.memory)
        self.workspace = workspace
        self._success_fn = success_fn
        self.drops.clear()
        self.invalid_actions = 0
        self.policy.reset()
        if self.corrector is not None:
            self.corrector.reset()
        if self.shield is not None:
            self.shield.reset(workspace)
        self._reset_counters()

    @property
    def steps(self) -> int:
        """Decisions taken in this scan."""
        return self._steps

    @property
    def done(self) -> bool:
        """True once a termination was decided."""
        return self.termination is not None

    def reconstruction(self) -> tuple[np.ndarray, AnchorEstimate | None]:
        """The scan's cloud in world, for the end of a scan.

        Returns:
            ((N, 3) float32 m, the anchor applied): the memory's accumulated cloud mapped by the
            corrector's :meth:`~oralscan.runtime.registration.PoseCorrector.anchor` estimate
            (given :meth:`scanner_fk` and the frames' joints, so it can fit a joint-encoder bias;
            removes the rigid offset constant pose errors leave in a registered scan), or the
            cloud as is (anchor None) without a corrector or when the accepted frames cannot
            tell where the model sits. The memory itself is not changed.
        """
        if self.memory is None:
            raise SessionError("ScanSession.reconstruction before reset(workspace)")
        cloud = self.memory.cloud()
        est = (None if self.corrector is None or not self.corrector.cfg.enabled
               else self.corrector.anchor(self.scanner_fk))
        if est is None:
            return np.array(cloud, dtype=np.float32), None
        P = est.T_world_model
        return (np.asarray(cloud, dtype=np.float64) @ P[:3, :3].T + P[:3, 3]).astype(np.float32), est

    def _seed_path(self, history: JointStateHistory, stamp_ns: int, fallback: JointSample) -> SeedPath:
        """The kinematic path around a frame stamped ``stamp_ns`` (the corrector's stamp-offset
        evidence): offsets (k,) int ns → T_world_scanner (k, 4, 4) from :meth:`_path_joints`;
        a stamp after the newest joint state takes the newest, any other unbracketed one
        ``fallback`` (the seed's joints)."""
        def path(offsets_ns: np.ndarray) -> np.ndarray:
            out = np.empty((len(offsets_ns), 4, 4))
            for i, d in enumerate(offsets_ns):
                try:
                    joints = self._path_joints(history, int(stamp_ns) + int(d))
                except StampError as exc:
                    joints = self._reading(history.latest()) if exc.reason == "future" else fallback
                out[i] = self.scanner_fk(joints.q)
            return out
        return path

    def scanner_fk(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) T_world_scanner at measured joints ``q`` (7,) rad: the FK the kinematic capture
        pose comes from (the scan-end joint-bias anchor fits against it)."""
        return self.T_world_base @ self.kinematics.fk(q, "scanner")

    def _reading(self, sample: JointSample) -> JointSample:
        """The joint state as the runtime reads it (the twin adds its injected encoder bias)."""
        return sample

    def _path_joints(self, history: JointStateHistory, stamp_ns: int) -> JointSample:
        """The joint state the capture-pose lookup pairs with ``stamp_ns`` (raises StampError)."""
        return history.at(stamp_ns)

    def tcp_pose(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) T_world_tcp at joints ``q`` (7,) rad."""
        return self.T_world_base @ self.kinematics.fk(q, "tcp")

    def step(self, frame: DepthFrame, history: JointStateHistory) -> StepRecord | None:
        """One decision (see the module docstring).

        Returns:
            the :class:`StepRecord`, or None when the frame was dropped (see :attr:`drops`).

        Raises:
            SessionError: before :meth:`reset` or after termination.
            DepthError: malformed depth or intrinsics (nothing changed).
        """
        if self.memory is None or self.workspace is None:
            raise SessionError("ScanSession.step before reset(workspace)")
        if self.termination is not None:
            raise SessionError(f"the scan has ended ({self.termination}); reset() to start another")
        depth = check_depth(frame.depth)
        K = check_intrinsics(frame.K)
        t0 = time.perf_counter()
        correcting = self.corrector is not None and self.corrector.cfg.enabled
        shift = self.corrector.stamp_shift_ns if correcting else 0
        captured = None
        if shift:   # the seed at stamp + δ̂ (the estimated stamp offset); unshifted if not bracketed
            captured = self._resolver.resolve(history, int(frame.stamp_ns) + shift, DropCounter())
            shift = shift if captured is not None else 0
        if captured is None:
            captured = self._resolver.resolve(history, frame.stamp_ns, self.drops)
        if captured is None:
            return None
        if self.last_record is not None and int(frame.stamp_ns) <= self.last_record.frame_stamp_ns:
            self.drops.count("out_of_order")
            return None
        T_kin = captured.T_world_scanner
        T_cam, reg = T_kin, None
        if correcting:
            c = self.corrector.cfg
            T_cam, reg = self.corrector.correct(depth_points(depth, K, c.depth_min, c.depth_max), T_kin,
                                                self.memory.cloud(),
                                                self._seed_path(history, frame.stamp_ns, captured.joints), shift,
                                                captured.joints.q, int(frame.stamp_ns))
            if not reg.integrate:
                self.drops.count("registration")
                return None
        now = history.latest()  # exists: the capture stamp was bracketed
        ws = self.workspace
        T_tcp = self.tcp_pose(now.q)
        proprio = build_proprio(now.q, now.dq, T_tcp, ws.centre_array)
        stats = self.memory.update(depth, K, T_cam)
        if self.shield is not None:
            self.shield.refresh(self.memory.states())
        t1 = time.perf_counter()
        raw = np.asarray(self.policy.act(self.memory.onehot(), proprio), dtype=np.float64)
        t2 = time.perf_counter()

        valid = raw.shape == (OBS_SPEC.action_dim,) and bool(np.all(np.isfinite(raw)))
        if valid:
            scaled = np.clip(raw, -self.cfg.action_clip, self.cfg.action_clip) * self._scale
        else:
            self.invalid_actions += 1
            scaled = np.zeros(OBS_SPEC.action_dim)
        delta = np.eye(4)
        delta[:3, :3] = so3_exp(scaled[3:])
        delta[:3, 3] = scaled[:3]
        T_unclamped = T_tcp @ delta
        T_target = T_unclamped.copy()
        T_target[:3, 3], by_box, by_ball = clamp_to_workspace(T_unclamped[:3, 3], ws)

        nearest = self.memory.nearest_occupied_distance(T_tcp[:3, 3])
        self._far_count = self._far_count + 1 if nearest > self.cfg.far_distance else 0
        success = None if self._success_fn is None else bool(self._success_fn(self.memory))
        self._steps += 1
        if success:
            self.termination = "success"
        elif self._far_count >= self.cfg.far_patience:
            self.termination = "far"
        elif self._steps >= self.cfg.horizon:
            self.termination = "horizon"
        self.target = T_target
        record = StepRecord(
            step=self._steps - 1, frame_stamp_ns=int(frame.stamp_ns), state_stamp_ns=now.stamp_ns,
            q=now.q, dq=now.dq, T_world_scanner_capture=T_cam, T_world_tcp=T_tcp,
            proprio=proprio, action_raw=raw, action_valid=valid, action_scaled=scaled,
            T_target_unclamped=T_unclamped, T_target=T_target, clamped_by_box=by_box,
            clamped_by_ball=by_ball, memory=stats, n_occupied=self.memory.n_occupied,
            n_free=self.memory.n_free, nearest_occupied=nearest, far_count=self._far_count,
            success=success, termination=self.termination, perception_s=t1 - t0, policy_s=t2 - t1,
            T_world_scanner_kinematic=T_kin, registration=reg)
        self.last_record = record
        return record
