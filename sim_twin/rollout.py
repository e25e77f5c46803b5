"""Lockstep rollouts: the scan session, the simulated scanner and the arm stepped synchronously.

No bus, no threads, no wall-clock waits: simulated time advances in control ticks of ``tick``
(0.01 s = the service's 100 Hz control loop) and everything happens in a fixed order, so an
episode is deterministic for a given jaw, policy and ``seed`` and runs as fast as the CPU allows.

One episode (:meth:`LockstepRollout.run`):

1. the jaw is placed at ``T_world_jaw`` (its dental centre on the workspace centre, rotated by
   ``jaw_rpy``); the arm starts at ``q_start``: the TCP on the anterior teeth looking down the
   jaw's −z (``start_height`` above their crown tops), the first roll of ``start_yaws_deg``
   that IK reaches from ``q_seed`` (the twin's approach phase; not part of the policy);
2. every tick the arm advances and its joint state is pushed into the joint history;
3. when the session's :class:`~oralscan.runtime.session.DecisionGate` opens (the service's step
   rule: target reached within (pos_tol, rot_tol) or ``max_wait`` passed, never sooner than
   ``min_period`` after the last decision), the scanner renders a frame at the current pose,
   stamped with the current time, and :meth:`ScanSession.step` integrates it, runs the policy,
   clamps the target and decides termination (success / far / horizon); the new target goes to
   the arm;
4. the success callback feeds the coverage tracker with the points the memory *kept* in that
   step (``memory.cloud()`` since the last step) and reports success when the 10th percentile
   of the per-tooth coverages reaches 0.85 (the paper's q_T^0.1 criterion). With the default
   ``gate = "none"`` the tracker's c̄_t is therefore exactly the appendix coverage of the
   accumulated reconstruction P̄_t, and the final c̄ equals the metrics' Avg. Cov.

Horizon: ``session.horizon`` decisions (default 150, the ScanSession's, so the service and the
evaluation agree). The paper does not state its T; its executed-step averages (up to 87.7 with
1/10 episodes ending at the horizon) only require T > 88.

The arm (``mujoco = false``, the default) is **kinematic**: a new target is solved by DLS IK
(:meth:`Kinematics.solve_ik`, from the current joints, joint limits respected, ``ik_max_iters``
iterations) and the arm moves to the solution along a straight joint-space line at
``speed_fraction`` of the FR3 velocity limits (dq is that constant rate while moving and 0 after
arrival); with ``arm.velocity_curve`` it is slowed where libfranka's position-dependent limits
near a joint limit are lower (to ``VELOCITY_HEADROOM`` of them; off by default, the arm the
published evaluations used). When IK does not converge (an unreachable target, e.g. at a joint limit) the arm moves
as far as IK gets: to IK's last iterate if that is closer to the target than the current pose
(position over 0.01 m plus rotation over 0.04 rad), otherwise it stays. An unreachable target is
never "reached", so the gate opens after ``max_wait`` as on the robot. ``mujoco = true`` tracks the
same joint-space line with the MuJoCo world's joint PD (1 kHz physics, gravity compensated) and
records robot–jaw contacts; it is several times slower. A line that jumps to its full rate is more
than that PD can follow within the FR3's torques (on held-out jaw gen10004_lower it lagged its
setpoints by up to 20 mrad, and the wand touched a tooth 1.9 mm deep while its setpoint stood
5.2 mm clear), so with MuJoCo the line should ramp (``arm.accel_fraction``; ``oralscan-eval
--mujoco`` sets :data:`MUJOCO_ACCEL_FRACTION`): the shield then checks setpoints the arm follows.

The clearance shield (:mod:`oralscan.runtime.clearance`, ``shield``; on by default) checks each
tick's step along the line before the arm takes it: the wand from the last setpoint to the next
one extrapolated ``lookahead_s`` along its velocity (no further than the line's goal), against the distance field the session
refreshes from the memory at every decision. A held step leaves the arm at its last setpoint
(at rest); the target is then not reached and the gate opens after ``max_wait``, as on the
robot when the supervisor holds. Each hold onset is counted (``EpisodeResult.shield_events``)
with its distance (``shield_min_clearance``). ``shield.enabled = false`` is the ablation
(``oralscan-eval --no-shield``).

Differences from the service (runtime ↔ drivers over the bus):

- the frame is rendered at the decision instant: capture stamp = decision stamp, so the
  capture-time pose lookup hits a joint sample exactly and no frame is stale or dropped; the
  service decides on the newest frame, captured up to one scanner period (50 ms) earlier;
- the motion toward a target is IK + joint-space interpolation instead of the 100 Hz DLS-IK
  step → ruckig → 1 kHz streamer chain; the safety supervisor (speed caps, limits, stale-data
  reactions) is not in the loop — targets are clamped to the workspace by the session, joints by
  IK; the clearance shield is (the same object and rule the supervisor applies);
- the policy runs in the same thread as everything else (the service runs it in a worker).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from oralscan.drivers.config import ConfigError, param
from oralscan.drivers.fr3 import limits as fr3
from oralscan.runtime.clearance import ClearanceConfig, ClearanceShield, MotionShield
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.observation import OBS_SPEC, DepthFrame
from oralscan.runtime.policy import Policy
from oralscan.runtime.pose_history import JointHistoryConfig, JointStateHistory
from oralscan.runtime.registration import AnchorEstimate
from oralscan.runtime.session import DecisionGate, GateConfig, ScanSession, SessionConfig, StepRecord
from oralscan.runtime.workspace import WorkspaceConfig
from oralscan.sim_twin.coverage import CoverageConfig, CoverageTracker
from oralscan.sim_twin.jaws import JawModel, ReferenceSurfaces
from oralscan.sim_twin.metrics import EpisodeMetrics, episode_metrics, is_success, lower_tail_quantile
from oralscan.sim_twin.scanner import SimScanner, SimScannerConfig

__all__ = ["ArmConfig", "RolloutConfig", "RolloutError", "KinematicArm", "MujocoArm", "RolloutObserver",
           "EpisodeResult", "LockstepRollout", "HistoryPrefill", "T_world_jaw_for", "DEFAULT_Q_SEED",
           "VELOCITY_HEADROOM", "VELOCITY_LOOKAHEAD_S"]

DEFAULT_Q_SEED = (0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785)
"""rad, the twin world's rest configuration: the IK seed of the start pose."""


VELOCITY_HEADROOM = 0.8
"""The lockstep line slows to at most this fraction of libfranka's position-dependent velocity
limits at its setpoint and ``VELOCITY_LOOKAHEAD_S`` ahead of it (near a joint limit they fall
below ``speed_fraction`` × DQ_MAX; the MuJoCo arm's PD lags and overshoots the setpoint's speed)."""
VELOCITY_LOOKAHEAD_S = 0.05
"""s, how far ahead along the line those limits are also looked up."""
MUJOCO_ACCEL_FRACTION = 0.5
"""``arm.accel_fraction`` of a MuJoCo evaluation (``oralscan-eval --mujoco``): the joints ramp at
half the FR3 acceleration limits, which the world's PD tracks within 4 mrad (20 mrad without)."""


class RolloutError(RuntimeError):
    """An episode cannot be set up (e.g. no reachable start pose)."""


@dataclass(frozen=True)
class ArmConfig:
    """The lockstep arm."""

    speed_fraction: float = param(0.5, lo=0.01, hi=1.0, doc="joint-space speed as a fraction of the FR3 velocity limits")
    ik_max_iters: int = param(100, lo=1, hi=10_000, doc="DLS iterations per new target")
    ik_tol_pos: float = param(1e-4, lo=1e-6, hi=0.01, unit="m", doc="IK position tolerance")
    ik_tol_rot: float = param(1e-3, lo=1e-6, hi=0.1, unit="rad", doc="IK rotation tolerance")
    velocity_curve: bool = param(
        False, doc="slow the line to VELOCITY_HEADROOM of libfranka's position-dependent velocity limits "
                   "near joint limits (off: the evaluation's historical arm, which can exceed them there)")
    accel_fraction: float = param(
        0.0, lo=0.0, hi=1.0,
        doc="0: the line starts and ends at full rate (the kinematic evaluation's historical arm); > 0: "
            "it ramps up and down (rest to rest, trapezoidal along the line) with no joint above this "
            "fraction of the FR3 acceleration limits (the MuJoCo arm's PD cannot track a velocity step)")


def _coverage_none() -> CoverageConfig:
    return CoverageConfig(gate="none")


@dataclass(frozen=True)
class RolloutConfig:
    """One lockstep episode: session, step rule, workspace, scanner, coverage and arm."""

    session: SessionConfig = param(default_factory=SessionConfig, doc="scan session (horizon, far rule, memory)")
    gate: GateConfig = param(default_factory=GateConfig, doc="decision gate (the service's step rule)")
    workspace: WorkspaceConfig = param(default_factory=WorkspaceConfig, doc="workspace; its centre is the jaw's dental centre")
    scanner: SimScannerConfig = param(default_factory=SimScannerConfig, doc="simulated scanner")
    coverage: CoverageConfig = param(default_factory=_coverage_none,
                                     doc="coverage tracker; gate 'none' = the appendix coverage (evaluation)")
    arm: ArmConfig = param(default_factory=ArmConfig, doc="lockstep arm")
    tick: float = param(0.01, lo=0.001, hi=0.1, unit="s", doc="control tick (the service's 100 Hz loop)")
    jaw_rpy: tuple[float, float, float] = param((0.0, 0.0, 0.0), lo=-math.pi, hi=math.pi, unit="rad",
                                                doc="jaw rotation in world (roll, pitch, yaw: Rz Ry Rx)")
    q_seed: tuple[float, float, float, float, float, float, float] = param(
        DEFAULT_Q_SEED, lo=-5.0, hi=5.0, unit="rad", doc="IK seed of the start pose")
    start_height: float = param(0.0, lo=-0.01, hi=0.01, unit="m",
                                doc="start TCP height above the anterior crowns' top, along jaw +z")
    start_yaws_deg: tuple[float, ...] = param(
        (0.0, 30.0, -30.0, 60.0, -60.0, 90.0, -90.0, 120.0, -120.0, 150.0, -150.0, 180.0), lo=-360.0, hi=360.0,
        unit="deg", doc="start rolls tried in order (scanner x axis from world +x about the view axis)")
    mujoco: bool = param(False, doc="drive the MuJoCo world instead of the kinematic arm (slower)")
    shield: ClearanceConfig = param(default_factory=ClearanceConfig,
                                    doc="clearance shield on every step of the arm (enabled = false: ablation)")
    seed: int = param(0, lo=0, hi=2**31 - 1, doc="seed of the scanner noise")
    reference_spacing: float = param(0.0005, lo=0.0001, hi=0.005, unit="m", doc="reference-surface sample spacing")

    def __post_init__(self) -> None:
        if not self.start_yaws_deg:
            raise ConfigError("start_yaws_deg must list at least one roll")

    @property
    def tick_ns(self) -> int:
        """The control tick in int ns."""
        return int(round(self.tick * 1e9))


def _rpy(rpy) -> np.ndarray:
    r, p, y = rpy
    Rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    Rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _scaled_error(err: np.ndarray) -> float:
    """Pose error (position m, rotation rad) in units of one action step (0.01 m, 0.04 rad)."""
    return float(err[0] / OBS_SPEC.action_scale[0] + err[1] / OBS_SPEC.action_scale[3])


def T_world_jaw_for(jaw: JawModel, cfg: RolloutConfig) -> np.ndarray:
    """(4, 4) the jaw's placement: rotated by ``jaw_rpy``, dental centre on the workspace centre."""
    T = np.eye(4)
    T[:3, :3] = _rpy(cfg.jaw_rpy)
    T[:3, 3] = cfg.workspace.centre_array - T[:3, :3] @ jaw.dental_centre
    return T


class KinematicArm:
    """The kinematic arm (module docstring).

    Args:
        kinematics: the robot model (shared with the session: same TCP).
        cfg: speed and IK settings.
        T_world_base: (4, 4) robot base in world.
    """

    def __init__(self, kinematics: Kinematics, cfg: ArmConfig = ArmConfig(), T_world_base: np.ndarray = np.eye(4)) -> None:
        self.kinematics = kinematics
        self.cfg = cfg
        self.T_base_world = np.linalg.inv(np.asarray(T_world_base, dtype=np.float64))
        self._rate = cfg.speed_fraction * fr3.DQ_MAX
        self.ik_failures = 0
        """Targets IK did not reach within tolerance (the arm went as far as IK got)."""
        self.guard: MotionShield | None = None
        """The clearance shield every step is checked by (None: unguarded)."""
        self.reset(np.asarray(DEFAULT_Q_SEED))

    def reset(self, q: np.ndarray) -> None:
        """Place the arm at rest at ``q`` (7,) rad."""
        self._q = np.array(q, dtype=np.float64)
        self._dq = np.zeros(7)
        self._from = self._q.copy()
        self._goal = self._q.copy()
        self._elapsed = 0.0
        self._duration = 0.0
        self._ramp = (0.0, 0.0, 0.0)    # (s̈ 1/s², peak ṡ 1/s, ramp time s) of the line's path parameter
        self.ik_failures = 0
        self._q_cmd = self._q.copy()
        self._held = False
        self.shield_events = 0
        """Hold onsets (steps the shield refused after a step it let pass) since the reset."""
        self.shield_min_clearance = math.inf
        """m, the smallest clearance a held step would have had (inf: none held)."""

    @property
    def q(self) -> np.ndarray:
        """(7,) rad joint positions."""
        return self._q.copy()

    @property
    def dq(self) -> np.ndarray:
        """(7,) rad/s joint velocities."""
        return self._dq.copy()

    def command(self, T_world_target: np.ndarray) -> bool:
        """Solve IK for a TCP target (4, 4) in world and start moving; returns IK's ok flag."""
        a = self.cfg
        T_base_target = self.T_base_world @ T_world_target
        res = self.kinematics.solve_ik(self._q, T_base_target, tol_pos=a.ik_tol_pos,
                                       tol_rot=a.ik_tol_rot, max_iters=a.ik_max_iters)
        goal = np.asarray(res.q, dtype=np.float64)
        if not res.ok:
            self.ik_failures += 1
            if _scaled_error(res.err) >= _scaled_error(self.kinematics.pose_error(self._q, T_base_target)):
                goal = self._q.copy()       # IK got no closer than where the arm is: stay
        self._from = self._q_cmd.copy()
        self._goal = goal
        self._elapsed = 0.0
        self._plan_line()
        self._held = False
        return bool(res.ok)

    def _plan_line(self) -> None:
        """Time the line from ``_from`` to ``_goal``: its path parameter s (0 → 1) runs at the
        peak rate that keeps every joint within ``speed_fraction`` of its velocity limit and,
        with ``accel_fraction`` > 0, ramps up and down at the rate that keeps every joint within
        that fraction of its acceleration limit (a triangle when the line is too short to reach
        the peak)."""
        delta = np.abs(self._goal - self._from)
        duration = float(np.max(delta / self._rate))
        self._duration, self._ramp = duration, (0.0, 1.0 / duration if duration > 0.0 else 0.0, 0.0)
        if duration <= 0.0 or self.cfg.accel_fraction <= 0.0:
            return
        moving = delta > 1e-12
        if not moving.any():
            return
        sdd = float(np.min(self.cfg.accel_fraction * fr3.DDQ_MAX[moving] / delta[moving]))
        peak = 1.0 / duration
        t_ramp = peak / sdd
        if peak * t_ramp >= 1.0:                     # never reaches the peak: a triangle
            t_ramp = math.sqrt(1.0 / sdd)
            peak = sdd * t_ramp
            self._duration = 2.0 * t_ramp
        else:
            self._duration = t_ramp + 1.0 / peak
        self._ramp = (sdd, peak, t_ramp)

    def _path(self, tau: float) -> tuple[float, float]:
        """(s, ṡ 1/s) of the line's path parameter ``tau`` s into it (before its end)."""
        sdd, peak, t_ramp = self._ramp
        if t_ramp <= 0.0:
            return tau * peak, peak
        if tau < t_ramp:
            return 0.5 * sdd * tau * tau, sdd * tau
        left = self._duration - tau
        if left < t_ramp:
            return 1.0 - 0.5 * sdd * left * left, sdd * left
        return 0.5 * sdd * t_ramp * t_ramp + peak * (tau - t_ramp), peak

    def _slowdown(self, rate: np.ndarray) -> float:
        """The fraction (0..1] of the line's joint rate (7,) rad/s that stays within
        VELOCITY_HEADROOM of the position-dependent velocity limits at the setpoint and
        VELOCITY_LOOKAHEAD_S ahead of it."""
        moving = np.abs(rate) > 1e-12
        if not moving.any():
            return 1.0
        ahead = np.clip(np.stack([self._q_cmd, self._q_cmd + VELOCITY_LOOKAHEAD_S * rate]), fr3.Q_MIN, fr3.Q_MAX)
        lo, hi = fr3.velocity_limits(ahead)
        room = VELOCITY_HEADROOM * np.where(rate > 0.0, hi.min(axis=0), -lo.max(axis=0))
        return float(np.clip(np.min(room[moving] / np.abs(rate[moving])), 0.0, 1.0))

    def _setpoint(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance the joint-space line by ``dt`` s: (q (7,), dq (7,)) setpoint; the last setpoint
        at rest when the shield holds the step."""
        line = self._goal - self._from
        rate = line * self._ramp[1]                  # the joint rates at the line's peak
        slow = self._slowdown(rate) if self.cfg.velocity_curve else 1.0
        elapsed = self._elapsed + dt * slow
        if elapsed >= self._duration:
            q, dq = self._goal.copy(), np.zeros(7)
        else:
            w, w_dot = self._path(elapsed)
            q, dq = self._from + w * line, line * (w_dot * slow)
        if self.guard is not None and np.any(q != self._q_cmd):
            # the setpoint never passes the line's goal: extrapolate no further than that
            rate_now = np.abs(dq) > 1e-12
            left = (float(np.max(np.abs(self._goal - q)[rate_now] / np.abs(dq)[rate_now]))
                    if rate_now.any() else 0.0)
            verdict = self.guard.check(self._q_cmd, q, dq, lookahead_s=left)
            if not verdict.ok:
                if not self._held:
                    self.shield_events += 1
                self._held = True
                self.shield_min_clearance = min(self.shield_min_clearance, verdict.clearance)
                return self._q_cmd.copy(), np.zeros(7)
        self._held = False
        self._elapsed = elapsed
        self._q_cmd = q.copy()
        return q, dq

    def advance(self, dt: float) -> None:
        """Move for ``dt`` s."""
        self._q, self._dq = self._setpoint(dt)

    def contacts(self) -> int:
        """Robot–jaw contact events (none for the kinematic arm)."""
        return 0


class MujocoArm(KinematicArm):
    """The same joint-space line tracked by the MuJoCo world's joint PD (module docstring).

    Args:
        world: the twin world (holds the jaw for contacts).
        kinematics, cfg, T_world_base: as :class:`KinematicArm`.
    """

    def __init__(self, world, kinematics: Kinematics, cfg: ArmConfig = ArmConfig(),
                 T_world_base: np.ndarray = np.eye(4)) -> None:
        self.world = world
        self._contacts = 0
        super().__init__(kinematics, cfg, T_world_base)

    def reset(self, q: np.ndarray) -> None:
        super().reset(q)
        self.world.reset(np.asarray(q, dtype=np.float64))
        self.world.contacts()
        self._contacts = 0

    def advance(self, dt: float) -> None:
        q_set, dq_set = self._setpoint(dt)
        self.world.set_target(q_set, dq_set)
        self.world.step(max(1, int(round(dt / self.world.config.timestep))))
        self._contacts += len(self.world.contacts())
        self._q, self._dq = self.world.q, self.world.dq

    def contacts(self) -> int:
        """Robot–jaw contact events since the episode began."""
        return self._contacts


class RolloutObserver(Protocol):
    """Receives what a lockstep episode does (e.g. an MCAP writer)."""

    def on_tick(self, stamp_ns: int, q: np.ndarray, dq: np.ndarray) -> None:
        """A joint state (7,) rad, (7,) rad/s at ``stamp_ns``."""

    def on_step(self, frame: DepthFrame, T_world_scanner: np.ndarray, record: StepRecord, c_bar: float) -> None:
        """A decision: the frame it integrated, its capture pose, the session's record, c̄ after it."""


@dataclass
class EpisodeResult:
    """One lockstep episode.

    Attributes:
        jaw_id, policy: what was scanned and by whom.
        termination: "success" | "far" | "horizon".
        metrics: the appendix metrics (:func:`~oralscan.sim_twin.metrics.episode_metrics`) of
            ``reconstruction`` against the jaw's reference in world.
        c_bar, c_teeth, c_adj_gum: (T_exec,) coverage after each executed step.
        reconstruction: (N, 3) float32 m, the memory's accumulated cloud in world.
        tcp_positions: (T_exec, 3) m TCP in world at each decision.
        policy_time_s: (T_exec,) s per policy.act.
        sim_time_s: simulated duration; wall_time_s: real duration of the rollout.
        ik_failures: targets the arm could not reach exactly; clamped_steps: targets moved by
        the workspace clamp; invalid_actions: non-finite / misshaped actions; contacts:
        robot–jaw contact events (MuJoCo only); tau_cov: m; T_world_jaw: (4, 4).
        shield_events: clearance-shield hold onsets; shield_min_clearance: m, the smallest
        clearance a held step would have had (inf when none was held).
    """

    jaw_id: str
    policy: str
    termination: str
    metrics: EpisodeMetrics
    c_bar: np.ndarray
    c_teeth: np.ndarray
    c_adj_gum: np.ndarray
    reconstruction: np.ndarray
    tcp_positions: np.ndarray
    policy_time_s: np.ndarray
    sim_time_s: float
    wall_time_s: float
    ik_failures: int
    clamped_steps: int
    invalid_actions: int
    contacts: int
    tau_cov: float
    T_world_jaw: np.ndarray = field(default_factory=lambda: np.eye(4))
    shield_events: int = 0
    shield_min_clearance: float = math.inf

    @property
    def executed_steps(self) -> int:
        """T_exec."""
        return len(self.c_bar)

    def save_npz(self, path: str | Path) -> Path:
        """Write the reconstruction, the histories and the placement to ``path`` (.npz)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, reconstruction=self.reconstruction, c_bar=self.c_bar, c_teeth=self.c_teeth,
                            c_adj_gum=self.c_adj_gum, tcp_positions=self.tcp_positions,
                            policy_time_s=self.policy_time_s, T_world_jaw=self.T_world_jaw,
                            horizon=np.int64(self.metrics.horizon), tau_cov=np.float64(self.tau_cov),
                            termination=np.str_(self.termination), jaw_id=np.str_(self.jaw_id),
                            policy=np.str_(self.policy))
        return path


HistoryPrefill = Callable[[JointStateHistory, np.ndarray, np.ndarray], None]
"""Pushes the joint states before a lockstep episode's first frame: (history, q (7,) rad,
dq (7,) rad/s of the arm at rest at the start pose)."""


class LockstepRollout:
    """Lockstep episodes on one jaw (module docstring).

    Args:
        jaw: the jaw model (its own frame).
        cfg: the episode settings.
        kinematics: the robot model (default: the shipped URDF).
        reference: the jaw's reference surfaces in the jaw frame (default: sampled here).
    """

    def __init__(self, jaw: JawModel, cfg: RolloutConfig = RolloutConfig(), kinematics: Kinematics | None = None,
                 reference: ReferenceSurfaces | None = None) -> None:
        self.jaw = jaw
        self.cfg = cfg
        self.kinematics = kinematics or Kinematics()
        self.T_world_base = np.eye(4)
        self.T_world_jaw = T_world_jaw_for(jaw, cfg)
        ref = reference or ReferenceSurfaces.from_jaw(jaw, spacing=cfg.reference_spacing,
                                                      scanner=cfg.scanner)
        self.reference = ref.transformed(self.T_world_jaw)
        self.tracker = CoverageTracker(self.reference, cfg.coverage)
        self.scanner = SimScanner(cfg.scanner)
        R, t = self.T_world_jaw[:3, :3], self.T_world_jaw[:3, 3]
        self.scanner.set_mesh(jaw.vertices @ R.T + t, jaw.faces)
        if cfg.mujoco:
            from oralscan.sim_twin.world import World
            self.arm: KinematicArm = MujocoArm(World(jaw.vertices, jaw.faces, self.T_world_jaw), self.kinematics,
                                               cfg.arm, self.T_world_base)
        else:
            self.arm = KinematicArm(self.kinematics, cfg.arm, self.T_world_base)
        self.shield: ClearanceShield | None = None
        """The clearance shield on the arm's steps, fed by the session's memory (None: ablation)."""
        if cfg.shield.enabled:
            self.shield = ClearanceShield(cfg.workspace, cfg.shield)
            self.arm.guard = MotionShield(self.shield, lambda q: self.T_world_base @ self.kinematics.fk(q, "scanner"))
        self.q_start, self.T_world_tcp_start = self._start_pose()

    def _start_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(q (7,) rad, T_world_tcp (4, 4)) of the start pose (module docstring, step 1)."""
        jaw, cfg = self.jaw, self.cfg
        ids = list(jaw.tooth_ids)
        cents = np.array([jaw.tooth_vertices(t).mean(axis=0) for t in ids])
        front = np.argsort(-cents[:, 1], kind="stable")[:2]
        top = max(float(jaw.tooth_vertices(ids[k])[:, 2].max()) for k in front)
        p_jaw = np.array([*cents[front, :2].mean(axis=0), top + cfg.start_height])
        R_wj = self.T_world_jaw[:3, :3]
        p = self.T_world_jaw[:3, :3] @ p_jaw + self.T_world_jaw[:3, 3]
        z = -R_wj[:, 2]
        for yaw in cfg.start_yaws_deg:
            a = math.radians(yaw)
            h = np.array([math.cos(a), math.sin(a), 0.0])
            x = h - (h @ z) * z
            if np.linalg.norm(x) < 1e-6:
                continue
            x /= np.linalg.norm(x)
            T = np.eye(4)
            T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
            T[:3, 3] = p
            res = self.kinematics.solve_ik(np.asarray(cfg.q_seed), np.linalg.inv(self.T_world_base) @ T,
                                           max_iters=300)
            if res.ok:
                return np.asarray(res.q), self.T_world_base @ self.kinematics.fk(res.q, "tcp")
        raise RolloutError(f"jaw {jaw.id}: no start roll in {cfg.start_yaws_deg} deg is IK-reachable from q_seed "
                           f"{cfg.q_seed} at TCP {p.round(4).tolist()} m")

    def run(self, policy: Policy, policy_name: str | None = None, observer: RolloutObserver | None = None,
            seed: int | None = None) -> EpisodeResult:
        """One episode with ``policy`` from the start pose (module docstring); ``seed``
        overrides ``cfg.seed`` (the scanner noise)."""
        session = ScanSession(policy, self.kinematics, self.cfg.session, self.T_world_base, shield=self.shield)
        return self.run_session(session, policy_name, observer, seed)[0]

    def run_session(self, session: ScanSession, policy_name: str | None = None,
                    observer: RolloutObserver | None = None, seed: int | None = None,
                    prefill: HistoryPrefill | None = None) -> tuple[EpisodeResult, AnchorEstimate | None]:
        """One episode driven through ``session`` (a :class:`ScanSession` or a subclass, reset
        here), from the start pose; what :meth:`run` does with its own plain session.

        Args:
            session: the session (its policy decides; a corrector, if it has one, registers);
                one without a shield is given the rollout's (its memory feeds the arm's guard).
            policy_name: the name in the result (default: the policy's class name).
            observer: sees every tick and decision.
            seed: overrides ``cfg.seed`` (the scanner noise).
            prefill: pushes the joint states before the first frame into the history, given the
                start joints and velocities (7,) (default: one sample at t = 0).

        Returns:
            (the episode, the anchor :meth:`ScanSession.reconstruction` applied to the
            reconstruction, or None). A frame the session's registration drops is replaced by
            the next tick's; any other drop raises :class:`RolloutError`.
        """
        cfg = self.cfg
        wall0 = time.perf_counter()
        kin, arm = self.kinematics, self.arm
        if session.shield is None:
            session.shield = self.shield
        gate = DecisionGate(cfg.gate)
        history = JointStateHistory(JointHistoryConfig(max_gap=max(0.05, 2.0 * cfg.tick)))
        rng = np.random.default_rng(cfg.seed if seed is None else int(seed))
        self.tracker.reset()
        hist: list[tuple[float, float, float]] = []
        fed = [0]
        camera: list[np.ndarray] = [np.eye(4)]

        def success(memory) -> bool:
            cloud = memory.cloud()
            new = np.asarray(cloud[fed[0]:], dtype=np.float64)
            fed[0] = len(cloud)
            self.tracker.update(new, camera[0])
            tr = self.tracker
            hist.append((tr.c_bar, tr.c_teeth, tr.c_adj_gum))
            return is_success(lower_tail_quantile(tr.tooth_coverage))

        def tick(t_ns: int) -> int:
            arm.advance(cfg.tick)
            t_ns += tick_ns
            history.push(t_ns, arm.q, arm.dq)
            if observer is not None:
                observer.on_tick(t_ns, arm.q, arm.dq)
            return t_ns

        arm.reset(self.q_start)
        session.reset(cfg.workspace, success)
        gate.reset()
        t = 0
        tick_ns = cfg.tick_ns
        if prefill is None:
            history.push(t, arm.q, arm.dq)
        else:
            prefill(history, arm.q, arm.dq)
        if observer is not None:
            observer.on_tick(t, arm.q, arm.dq)
        tcp, policy_s, clamped = [], [], 0
        K = self.scanner.K
        while not session.done:
            T_tcp = self.T_world_base @ kin.fk(arm.q, "tcp")
            while not gate.ready(t, T_tcp, session.target):
                t = tick(t)
                T_tcp = self.T_world_base @ kin.fk(arm.q, "tcp")
            T_sc = self.T_world_base @ kin.fk(arm.q, "scanner")
            camera[0] = T_sc
            frame = DepthFrame(t, self.scanner.render(T_sc, rng), K)
            record = session.step(frame, history)
            if record is None:      # only the registration drops in lockstep (stamp = a pushed sample)
                if session.drops.total > session.drops["registration"]:
                    raise RolloutError(f"lockstep frame at {t} ns dropped: {session.drops.as_dict()}")
                t = tick(t)          # the next tick's frame is used
                continue
            gate.mark(t)
            tcp.append(record.T_world_tcp[:3, 3].copy())
            policy_s.append(record.policy_s)
            clamped += int(record.clamped_by_box or record.clamped_by_ball)
            if observer is not None:
                observer.on_step(frame, T_sc, record, hist[-1][0])
            if not session.done:
                arm.command(record.T_target)
        h = np.asarray(hist, dtype=np.float64).reshape(-1, 3)
        recon, anchor = session.reconstruction()
        metrics = episode_metrics(recon, self.reference, h[:, 0], cfg.session.horizon, cfg.coverage.tau_cov,
                                  session.termination)
        return EpisodeResult(
            jaw_id=self.jaw.id, policy=policy_name or type(session.policy).__name__, termination=session.termination,
            metrics=metrics, c_bar=h[:, 0], c_teeth=h[:, 1], c_adj_gum=h[:, 2], reconstruction=recon,
            tcp_positions=np.asarray(tcp).reshape(-1, 3), policy_time_s=np.asarray(policy_s),
            sim_time_s=t * 1e-9, wall_time_s=time.perf_counter() - wall0, ik_failures=arm.ik_failures,
            clamped_steps=clamped, invalid_actions=session.invalid_actions, contacts=arm.contacts(),
            tau_cov=cfg.coverage.tau_cov, T_world_jaw=self.T_world_jaw.copy(), shield_events=arm.shield_events,
            shield_min_clearance=arm.shield_min_clearance), anchor
