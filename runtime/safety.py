"""The safety supervisor: every rule between the policy and the arm, as pure synchronous code.

Nothing here does I/O or reads a clock; the caller passes stamps (int ns, one monotonic clock:
``now_ns`` and the receive times of the inputs it judges, never bus header stamps — the service
uses ``time.monotonic_ns()`` and ``Received.recv_mono_ns``, so a wall-clock step cannot make a
stale input look fresh). Only :func:`stamp_violation` compares header stamps, with the wall-clock
receipt time.
Three entry points:

* :meth:`Supervisor.check_action` — the policy's raw action (6,) must be finite and within
  ``action.abs_max``; otherwise it is rejected and the control loop keeps its last safe target.
* :meth:`Supervisor.check_target` — a TCP target pose must be a proper rigid transform whose
  position lies in the workspace box and within ``d_out`` of the dental centre.
* :meth:`Supervisor.on_tick` — once per control tick (100 Hz): watches the inputs (stale joint
  state, stale depth, driver liveliness, contact, e-stop), verifies the follower's proposed joint
  command against the FR3 limits and the TCP caps, and returns the command to publish.

Reactions (:class:`Reaction`, ordered by severity):

* ``PASS``  — the proposed command is published unchanged.
* ``HOLD``  — the proposal is discarded; the supervisor's own stopper decelerates the command
  stream to a standstill with the gentle *hold* limits and keeps it there. The caller keeps its
  last safe target (adopts no new policy target). Clears by itself when the cause clears.
* ``BRAKE`` — like HOLD with the stronger *brake* limits, and latched until :meth:`reset`
  (the e-stop).
* ``FAULT`` — BRAKE, plus the scan state machine goes to FAULT; latched until :meth:`reset`.

Guarantee: every command :meth:`on_tick` returns lies inside the hard envelope — finite,
``Q_MIN <= q <= Q_MAX``, ``dq`` within libfranka's position-dependent velocity limits, ``|ddq| <=
DDQ_MAX``, and, relative to the previous returned command, a jerk ``<= DDDQ_MAX`` and velocity /
position steps consistent with those limits (each up to the configured tolerances). A proposal is
only accepted if, besides that, it respects the position margin and both stopping profiles from it
stay inside the envelope, so a later HOLD or BRAKE can always be executed. When no command inside
the envelope can be produced, ``command`` is None (publish nothing: the driver's streamer brakes
on its setpoint timeout) and the supervisor faults.

The stopper is the supervisor's own ruckig instance (velocity interface, target zero, no
synchronisation between joints so each stops as soon as it can), independent of the follower it
checks. When ``TickDecision.resync_follower`` is set (a seed, or a HOLD stop) the caller must
re-seed its follower from ``TickDecision.command`` before its next step; HOLD stops stay below
the follower's acceleration (``follower_acceleration``) so that this is always possible.

Threading: :meth:`check_action` and :meth:`check_target` are pure and may be called from the
perception worker; everything else belongs to the control loop's thread.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from ruckig import ControlInterface, InputParameter, Result, Ruckig, Synchronization, Trajectory

from oralscan.drivers.config import ConfigError, load_toml, param
from oralscan.drivers.fr3.limits import (DDDQ_MAX, DDQ_MAX, DQ_MAX, Q_MAX, Q_MIN, ScaledLimits,
                                         velocity_limits)
from oralscan.drivers.fr3.otg import safe_acceleration
from oralscan.runtime.clearance import ClearanceConfig, MotionShield
from oralscan.runtime.state_machine import ScanState, ScanStateMachine
from oralscan.runtime.workspace import WorkspaceConfig

__all__ = [
    "JointSafetyConfig", "TcpSafetyConfig", "WorkspaceSafetyConfig", "StalenessConfig",
    "ActionSafetyConfig", "BrakeConfig", "ContactSafetyConfig", "SafetyConfig", "DEFAULT_CONFIG_PATH",
    "load_safety_config", "check_consistency", "stamp_violation",
    "Reaction", "Rule", "SafetyEvent", "ActionVerdict", "TargetVerdict", "WorkspaceFrame",
    "JointCommand", "ProposedCommand", "TickInputs", "TickDecision", "SafetyStatus",
    "ResetRefused", "Supervisor", "envelope_violations",
]

DEFAULT_CONFIG_PATH = Path(__file__).with_name("configs") / "safety.toml"
"""The shipped, documented default safety configuration (section ``[safety]``)."""


# ----------------------------------------------------------------------------- configuration

@dataclass(frozen=True)
class JointSafetyConfig:
    """Joint-space checks of the proposed command (section ``safety.joint``)."""

    position_margin: float = param(
        0.05, lo=0.0, hi=0.5, unit="rad",
        doc="proposed positions stay this far inside the FR3 position limits (a joint already "
            "inside the margin band may only move back out of it)")
    velocity_tolerance: float = param(
        1e-3, lo=0.0, hi=0.1, unit="rad/s",
        doc="slack on velocity checks, for the follower's floating-point rounding")
    acceleration_tolerance: float = param(
        1e-2, lo=0.0, hi=1.0, unit="rad/s^2", doc="slack on acceleration checks")
    jerk_tolerance: float = param(
        1.0, lo=0.0, hi=100.0, unit="rad/s^3", doc="slack on jerk checks")
    reject_fault_ticks: int = param(
        50, lo=1, hi=10_000,
        doc="this many consecutive rejected proposals (limit violations) escalate to a fault")


@dataclass(frozen=True)
class TcpSafetyConfig:
    """Cartesian speed caps of the TCP (scanpoint) (section ``safety.tcp``)."""

    speed_max: float = param(
        0.05, lo=0.001, hi=0.25, unit="m/s",
        doc="TCP linear speed cap; the control loop moves its Cartesian setpoint no faster")
    speed_tolerance: float = param(
        0.01, lo=0.0, hi=0.05, unit="m/s",
        doc="how far the followed joint motion may exceed speed_max before it is rejected")
    angular_speed_max: float = param(
        0.5, lo=0.01, hi=2.5, unit="rad/s", doc="TCP angular speed cap")
    angular_speed_tolerance: float = param(
        0.1, lo=0.0, hi=0.5, unit="rad/s",
        doc="how far the followed motion may exceed angular_speed_max before it is rejected")
    setpoint_speed_fraction: float = param(
        0.8, lo=0.05, hi=1.0,
        doc="the control loop moves its Cartesian (and approach joint) setpoint at this fraction "
            "of speed_max / angular_speed_max; the followed joint motion overshoots the "
            "setpoint's speed a little (about 15 % in a joint-space move), the rest keeps it "
            "under the caps")
    setpoint_leash_ticks: float = param(
        15.0, lo=1.0, hi=100.0,
        doc="the control loop's setpoint waits while the commanded TCP trails it by more than "
            "this many ticks of setpoint motion (while the follower lags), so it never runs "
            "further ahead of the command")


@dataclass(frozen=True)
class WorkspaceSafetyConfig:
    """Where the TCP may be while scanning (section ``safety.workspace``).

    The box is centred on the dental centre with axes along ``world`` (the memory grid's axes).
    """

    half_extents: tuple[float, float, float] = param(
        (0.051, 0.055, 0.030), lo=0.001, hi=0.5, unit="m",
        doc="box half extents along world x, y, z around the dental centre (memory grid size)")
    d_out: float = param(
        0.08, lo=0.001, hi=0.5, unit="m",
        doc="largest TCP distance from the dental centre (the paper's scanpoint-out radius)")
    target_tolerance: float = param(
        1e-3, lo=0.0, hi=0.01, unit="m",
        doc="slack for targets clamped onto the boundary (rounding)")
    tcp_tolerance: float = param(
        0.005, lo=0.0, hi=0.05, unit="m",
        doc="slack for the followed TCP position between a target and the next (tracking error); "
            "a proposal beyond it is still accepted if it moves the TCP no further out")


@dataclass(frozen=True)
class StalenessConfig:
    """Input freshness (section ``safety.staleness``)."""

    joint_state_hold_s: float = param(
        0.030, lo=0.001, hi=1.0, unit="s", doc="joint state older than this → HOLD")
    joint_state_fault_s: float = param(
        0.100, lo=0.002, hi=5.0, unit="s", doc="joint state older than this → FAULT")
    depth_hold_s: float = param(
        0.150, lo=0.01, hi=5.0, unit="s",
        doc="while scanning, depth older than this → HOLD the pose (three 20 Hz frames)")
    liveliness_grace_s: float = param(
        5.0, lo=0.0, hi=120.0, unit="s",
        doc="a required driver never seen alive, or no joint state ever, faults after this "
            "long from the first tick (start-up)")
    required_drivers: tuple[str, ...] = param(
        ("fr3_driver", "scanner_driver"),
        doc="node names whose liveliness token <ns>/alive/<node> must be alive")
    stamp_future_s: float = param(
        0.5, lo=0.0, hi=60.0, unit="s",
        doc="a joint state or depth frame stamped more than this after it was received is "
            "malformed: rejected and counted (one stamp ahead of the host clock would otherwise "
            "rank above every truthful sample after it and starve the loop)")
    stamp_past_s: float = param(
        5.0, lo=0.01, hi=86400.0, unit="s",
        doc="a joint state or depth frame stamped more than this before it was received is "
            "malformed: rejected and counted (freshness itself is judged by receive time)")

    def __post_init__(self) -> None:
        if self.joint_state_fault_s <= self.joint_state_hold_s:
            raise ValueError(f"joint_state_fault_s = {self.joint_state_fault_s} must be greater "
                             f"than joint_state_hold_s = {self.joint_state_hold_s}")
        if not self.required_drivers or any(not n for n in self.required_drivers):
            raise ValueError(f"required_drivers = {list(self.required_drivers)} must name at "
                             "least one driver, with no empty names")


@dataclass(frozen=True)
class ActionSafetyConfig:
    """Validity of the policy's raw (unscaled) action (section ``safety.action``)."""

    abs_max: float = param(
        5.0, lo=1.0, hi=1000.0,
        doc="a raw action component beyond ±abs_max (5× the ±1 clip range) is a malfunction: "
            "rejected, the last safe target is kept")


@dataclass(frozen=True)
class BrakeConfig:
    """Deceleration of the stopper, as fractions of DDQ_MAX / DDDQ_MAX (section ``safety.brake``)."""

    hold_acceleration_fraction: float = param(
        0.5, lo=0.05, hi=1.0, doc="HOLD deceleration, fraction of the FR3 acceleration limit")
    hold_jerk_fraction: float = param(
        0.5, lo=0.05, hi=1.0, doc="HOLD jerk, fraction of the FR3 jerk limit")
    brake_acceleration_fraction: float = param(
        0.9, lo=0.05, hi=1.0,
        doc="BRAKE / FAULT deceleration, fraction of the FR3 acceleration limit")
    brake_jerk_fraction: float = param(
        0.9, lo=0.05, hi=1.0, doc="BRAKE / FAULT jerk, fraction of the FR3 jerk limit")

    def __post_init__(self) -> None:
        if self.brake_acceleration_fraction < self.hold_acceleration_fraction:
            raise ValueError("brake_acceleration_fraction must be >= hold_acceleration_fraction")
        if self.brake_jerk_fraction < self.hold_jerk_fraction:
            raise ValueError("brake_jerk_fraction must be >= hold_jerk_fraction")


@dataclass(frozen=True)
class ContactSafetyConfig:
    """Contact with the patient (section ``safety.contact``)."""

    force_threshold: float = param(
        6.0, lo=0.5, hi=50.0, unit="N",
        doc="an external force on the arm above this (|O_F_ext_hat_K| force part, from libfranka's "
            "estimate on the FR3, from MuJoCo's contact forces on the twin) is scanner-patient "
            "contact: FAULT. Far below libfranka's collision reflex thresholds, above the estimate's "
            "noise and bias with the scanner's load set")


@dataclass(frozen=True)
class SafetyConfig:
    """Every safety number (TOML section ``[safety]``); see docs/safety.md for each rule."""

    joint: JointSafetyConfig = param(default_factory=JointSafetyConfig, doc="joint-space checks")
    tcp: TcpSafetyConfig = param(default_factory=TcpSafetyConfig, doc="TCP speed caps")
    workspace: WorkspaceSafetyConfig = param(
        default_factory=WorkspaceSafetyConfig, doc="workspace box and d_out")
    staleness: StalenessConfig = param(default_factory=StalenessConfig, doc="input freshness")
    action: ActionSafetyConfig = param(default_factory=ActionSafetyConfig, doc="policy output")
    brake: BrakeConfig = param(default_factory=BrakeConfig, doc="stopper deceleration")
    contact: ContactSafetyConfig = param(default_factory=ContactSafetyConfig, doc="contact force")
    clearance: ClearanceConfig = param(default_factory=ClearanceConfig,
                                       doc="clearance shield: the wand against the memory's surfaces")


def stamp_violation(stamp_ns: int, recv_ns: int, cfg: StalenessConfig) -> str | None:
    """Why an input's stamp is outside the tolerance of the host clock, or None if it is inside.

    Args:
        stamp_ns: the sample's header stamp (int ns, host clock).
        recv_ns: when it was received (int ns, ``time.time_ns()``, the wall clock the sender
            stamps in; ``Received.recv_ns``).
        cfg: ``stamp_future_s`` / ``stamp_past_s`` bound ``stamp_ns - recv_ns``.
    """
    lead_s = (int(stamp_ns) - int(recv_ns)) * 1e-9
    if lead_s > cfg.stamp_future_s:
        return f"stamped {lead_s:.3f} s after it was received (> stamp_future_s = {cfg.stamp_future_s} s)"
    if -lead_s > cfg.stamp_past_s:
        return f"stamped {-lead_s:.3f} s before it was received (> stamp_past_s = {cfg.stamp_past_s} s)"
    return None


def load_safety_config(path: str | Path = DEFAULT_CONFIG_PATH, section: str = "safety") -> SafetyConfig:
    """Load :class:`SafetyConfig` from ``[section]`` of a TOML file (default: the shipped file).

    Raises:
        ConfigError: missing file, bad TOML, unknown key or value out of range (named).
    """
    return load_toml(SafetyConfig, path, section=section)


FOLLOWER_MARGIN_BUFFER = 0.005
"""rad: the follower's joint margin must exceed the supervisor's by at least this much."""


def check_consistency(cfg: SafetyConfig, workspace: WorkspaceConfig | None = None,
                      follower_limits: ScaledLimits | None = None) -> None:
    """Refuse settings of the control loop that the supervisor would reject at run time.

    The control loop clamps targets to ``workspace``: a box or ball reaching outside the safety
    workspace would make clamped boundary targets fail :meth:`Supervisor.check_target`. The
    follower keeps targets ``follower_limits.position_margin`` inside the joint limits: a smaller
    margin than the supervisor's would make proposals near a limit fail. Call once at start-up.

    Raises:
        ConfigError: naming the setting that does not fit.
    """
    if workspace is not None:
        half = np.asarray(cfg.workspace.half_extents)
        for i, axis in enumerate("xyz"):
            if -workspace.box_lo[i] > half[i] or workspace.box_hi[i] > half[i]:
                raise ConfigError(
                    f"workspace box along {axis} [{workspace.box_lo[i]}, {workspace.box_hi[i]}] m "
                    f"exceeds safety.workspace.half_extents[{i}] = {half[i]} m")
        if workspace.d_out > cfg.workspace.d_out:
            raise ConfigError(f"workspace d_out = {workspace.d_out} m exceeds "
                              f"safety.workspace.d_out = {cfg.workspace.d_out} m")
    need = cfg.joint.position_margin + FOLLOWER_MARGIN_BUFFER
    if follower_limits is not None and follower_limits.position_margin < need - 1e-12:
        raise ConfigError(f"trajectory.position_margin = {follower_limits.position_margin} rad must be at "
                          f"least safety.joint.position_margin + {FOLLOWER_MARGIN_BUFFER} = {need:.3f} rad "
                          "(a target clamped exactly at the supervisor's margin is refused on the "
                          "follower's smallest overshoot, and the arm stalls there)")


# ----------------------------------------------------------------------------- value types

class Reaction(enum.IntEnum):
    """What the supervisor does, ordered by severity (``max`` of two is the stronger one)."""

    PASS = 0
    HOLD = 1
    BRAKE = 2
    FAULT = 3

    def __str__(self) -> str:
        return self.name.lower()


class Rule(str, enum.Enum):
    """Every safety rule; the value is the name recorded in events and the status message."""

    JOINT_STATE_STALE = "joint_state_stale"
    JOINT_STATE_LOST = "joint_state_lost"
    JOINT_STATE_INVALID = "joint_state_invalid"
    DEPTH_STALE = "depth_stale"
    LIVELINESS_LOST = "liveliness_lost"
    CONTACT = "contact"
    CLEARANCE = "clearance"
    FOREIGN_COMMAND = "foreign_command"
    ESTOP = "estop"
    EXTERNAL_FAULT = "external_fault"
    ACTION_NONFINITE = "action_nonfinite"
    ACTION_RANGE = "action_range"
    TARGET_INVALID = "target_invalid"
    TARGET_WORKSPACE_BOX = "target_workspace_box"
    TARGET_D_OUT = "target_d_out"
    COMMAND_INVALID = "command_invalid"
    COMMAND_POSITION = "command_position"
    COMMAND_VELOCITY = "command_velocity"
    COMMAND_ACCELERATION = "command_acceleration"
    COMMAND_JERK = "command_jerk"
    COMMAND_DISCONTINUITY = "command_discontinuity"
    COMMAND_STOPPING = "command_stopping"
    TCP_SPEED = "tcp_speed"
    TCP_ANGULAR_SPEED = "tcp_angular_speed"
    TCP_WORKSPACE = "tcp_workspace"
    COMMAND_REJECTED_REPEATEDLY = "command_rejected_repeatedly"
    ENVELOPE = "envelope"
    RESET = "reset"


@dataclass(frozen=True)
class SafetyEvent:
    """One thing to record: ``rule`` became ``active`` (onset) or stopped (``active=False``),
    with the ``reaction`` it caused, a human-readable ``detail`` and ``stamp_ns`` (int ns);
    ``value`` and ``limit`` (SI) where the rule measures one (clearance: the wand's clearance and
    the configured one, m; contact: the external force and the threshold, N), else 0."""

    rule: Rule
    reaction: Reaction
    detail: str
    stamp_ns: int
    active: bool = True
    value: float = 0.0
    limit: float = 0.0


@dataclass(frozen=True)
class ActionVerdict:
    """Result of :meth:`Supervisor.check_action`; ``event`` is set when rejected."""

    ok: bool
    reason: str = ""
    event: SafetyEvent | None = None


@dataclass(frozen=True)
class TargetVerdict:
    """Result of :meth:`Supervisor.check_target`; ``event`` is set when rejected."""

    ok: bool
    reason: str = ""
    event: SafetyEvent | None = None


@dataclass(frozen=True, eq=False)
class WorkspaceFrame:
    """The dental workspace expressed in ``base``.

    p_base_centre: (3,) m, the dental centre in base. R_base_world: (3, 3), the rotation of
    ``world`` in ``base`` (the box axes are world axes); identity in the twin.
    """

    p_base_centre: np.ndarray
    R_base_world: np.ndarray = field(default_factory=lambda: np.eye(3))


@dataclass(frozen=True, eq=False)
class JointCommand:
    """A joint setpoint: q (7,) rad, dq (7,) rad/s, ddq (7,) rad/s²."""

    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray


@dataclass(frozen=True, eq=False)
class ProposedCommand:
    """The follower's next sample and the TCP motion it implies (computed by the caller).

    q, dq, ddq: (7,) rad, rad/s, rad/s². tcp_position: (3,) m in base at ``q``.
    tcp_twist: (6,) in base axes, (v (3,) m/s, ω (3,) rad/s) = J(q) · dq.
    """

    q: Any
    dq: Any
    ddq: Any
    tcp_position: Any
    tcp_twist: Any


@dataclass(frozen=True, eq=False)
class TickInputs:
    """Everything one control tick knows (stamps are receive times on the caller's monotonic
    clock, ns; ages are ``now_ns`` minus them).

    now_ns: this tick's time. joint_state_stamp_ns / depth_stamp_ns: when the latest joint
    state / depth frame arrived, None if never. q_meas, dq_meas: (7,) latest measured state.
    alive: liveliness per driver name. contact: the twin reports scanner–jaw contact.
    contact_force: N, the magnitude of the latest estimated external force on the arm (the force
    part of ``ArmStatus.o_f_ext_hat_k``; the FR3's estimate, the twin's MuJoCo contact force),
    None if none known. estop: an e-stop message arrived. foreign_command: what the arm driver reported this tick
    about another ``joint_command`` publisher (it follows one, or refused its commands), None if
    nothing. proposed: the follower's sample, None for "stand still".
    """

    now_ns: int
    joint_state_stamp_ns: int | None = None
    q_meas: Any = None
    dq_meas: Any = None
    depth_stamp_ns: int | None = None
    alive: Mapping[str, bool] = field(default_factory=dict)
    contact: bool = False
    contact_force: float | None = None
    estop: bool = False
    foreign_command: str | None = None
    proposed: ProposedCommand | None = None


@dataclass(frozen=True, eq=False)
class TickDecision:
    """What to do this tick.

    reaction: the strongest reaction in force. command: the setpoint to publish (inside the
    envelope), or None to publish nothing. reasons: rules active this tick. events: onsets and
    clears to record. resync_follower: ``command`` is not the proposal (a seed or a HOLD stop):
    re-seed the follower from it, ``follower.reset(c.q, c.dq, c.ddq)``, before the next step.
    Never set under BRAKE / FAULT: while latched, proposals are ignored, and the first tick after
    :meth:`Supervisor.reset` re-seeds from the measured state.
    """

    reaction: Reaction
    command: JointCommand | None
    reasons: tuple[Rule, ...]
    events: tuple[SafetyEvent, ...]
    resync_follower: bool

    @property
    def adopt_targets(self) -> bool:
        """True under PASS, and under a HOLD whose only cause is ``clearance`` (the arm stands,
        and the policy may choose another target, which is checked again); otherwise keep the
        last safe target."""
        return self.reaction is Reaction.PASS or (
            self.reaction is Reaction.HOLD and set(self.reasons) == {Rule.CLEARANCE})


@dataclass(frozen=True)
class SafetyStatus:
    """For the status message: scan state, last reaction, the latched cause and active rules."""

    scan_state: ScanState
    reaction: Reaction
    latched: SafetyEvent | None
    active: tuple[Rule, ...]


class ResetRefused(RuntimeError):
    """:meth:`Supervisor.reset` cannot clear the latch yet; the message says why."""


# ----------------------------------------------------------------------------- helpers

def _vec(x: Any, n: int) -> np.ndarray | None:
    """``x`` as a float64 (n,) array, or None when it cannot be one (shape, type)."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        return None
    return a.copy() if a.shape == (n,) else None


def _ns(seconds: float) -> int:
    """Seconds → int nanoseconds (rounded), for exact comparisons with stamps."""
    return round(seconds * 1e9)


def _require_stamp(name: str, value: Any, optional: bool) -> None:
    """Raise TypeError unless ``value`` is an int stamp (ns), or None when ``optional``."""
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"TickInputs.{name} = {value!r} must be an int (ns)")


def envelope_violations(cmd: tuple[np.ndarray, np.ndarray, np.ndarray],
                        prev: tuple[np.ndarray, np.ndarray, np.ndarray], dt: float,
                        cfg: JointSafetyConfig) -> list[tuple[Rule, str]]:
    """Hard-envelope check of commands, each against the command published before it.

    Args:
        cmd: (q, dq, ddq), each (K, 7) (or (7,)): K commands, rad, rad/s, rad/s².
        prev: (q, dq, ddq) of the same shape: the command published just before each row
            (a command at rest may be its own predecessor).
        dt: s between a command and its predecessor.
        cfg: the tolerances.

    Returns:
        (rule, detail) per violated rule, naming the first offending joint; empty when every
        row is inside: finite, Q_MIN <= q <= Q_MAX, dq within the position-dependent velocity
        limits, |ddq| <= DDQ_MAX, jerk <= DDDQ_MAX, a velocity step within DDQ_MAX dt, and a
        position step within J dt³/12 of the trapezoid of the two velocities (the most a
        jerk-bounded motion can differ from it).
    """
    q, dq, ddq, q0, dq0, ddq0 = (np.atleast_2d(np.asarray(a, dtype=np.float64)) for a in (*cmd, *prev))
    if not all(np.isfinite(a).all() for a in (q, dq, ddq, q0, dq0, ddq0)):  # .all(): the hot path
        return [(Rule.COMMAND_INVALID, "command is not finite")]
    vt, at = cfg.velocity_tolerance, cfg.acceleration_tolerance
    lower, upper = velocity_limits(np.clip(q, Q_MIN, Q_MAX))
    jerk = np.abs(ddq - ddq0) / dt
    dv = np.abs(dq - dq0)
    dp = np.abs(q - q0 - 0.5 * (dq + dq0) * dt)
    checks = (
        (Rule.COMMAND_POSITION, (q < Q_MIN) | (q > Q_MAX),
         lambda i: f"q = {q.flat[i]:.4f} rad outside the FR3 limits"),
        (Rule.COMMAND_VELOCITY, (dq < lower - vt) | (dq > upper + vt),
         lambda i: f"dq = {dq.flat[i]:.4f} rad/s outside [{lower.flat[i]:.4f}, {upper.flat[i]:.4f}] "
                   f"at q = {q.flat[i]:.4f}"),
        (Rule.COMMAND_ACCELERATION, np.abs(ddq) > DDQ_MAX + at,
         lambda i: f"ddq = {ddq.flat[i]:.3f} rad/s^2 beyond {DDQ_MAX.flat[i % 7]:.1f}"),
        (Rule.COMMAND_JERK, jerk > DDDQ_MAX + cfg.jerk_tolerance,
         lambda i: f"jerk {jerk.flat[i]:.0f} rad/s^3 beyond {DDDQ_MAX.flat[i % 7]:.0f}"),
        (Rule.COMMAND_ACCELERATION, dv > (DDQ_MAX + at) * dt,
         lambda i: f"velocity step {dv.flat[i]:.4f} rad/s in {dt * 1e3:.1f} ms exceeds the "
                   "acceleration limit"),
        (Rule.COMMAND_DISCONTINUITY, dp > DDDQ_MAX * dt ** 3 / 12.0 + vt * dt,
         lambda i: f"position step inconsistent with its velocities by {dp.flat[i]:.5f} rad"),
    )
    out: list[tuple[Rule, str]] = []
    for rule, bad, text in checks:
        if bad.any() and all(r is not rule for r, _ in out):
            i = int(np.flatnonzero(bad)[0])
            out.append((rule, f"joint {i % 7 + 1}: {text(i)}"))
    return out


class _Stopper:
    """Time-optimal jerk-limited stop of all joints (ruckig velocity interface, no sync)."""

    def __init__(self, acceleration_max: np.ndarray, jerk_max: np.ndarray) -> None:
        self._otg = Ruckig(7)
        self._inp = InputParameter(7)
        self._traj = Trajectory(7)
        self._inp.control_interface = ControlInterface.Velocity
        self._inp.synchronization = Synchronization.No
        self._inp.max_velocity = DQ_MAX
        self._inp.max_acceleration = acceleration_max
        self._inp.max_jerk = jerk_max
        self._inp.target_velocity = np.zeros(7)
        self._inp.target_acceleration = np.zeros(7)

    def plan(self, cmd: JointCommand, dt: float, max_samples: int | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The stop from ``cmd`` sampled every ``dt`` up to standstill (or ``max_samples``).

        Returns (q, dq, ddq) each (K, 7), the last sample at rest; None if ruckig refuses.
        """
        if not (cmd.dq.any() or cmd.ddq.any()):
            return cmd.q[None].copy(), np.zeros((1, 7)), np.zeros((1, 7))
        self._inp.current_position = cmd.q
        self._inp.current_velocity = cmd.dq
        self._inp.current_acceleration = cmd.ddq
        if self._otg.calculate(self._inp, self._traj) not in (Result.Working, Result.Finished):
            return None
        n = max(1, math.ceil(self._traj.duration / dt - 1e-9))
        if max_samples is not None:
            n = min(n, max_samples)
        qs, dqs, ddqs = (np.empty((n, 7)) for _ in range(3))
        for k in range(n):
            t = (k + 1) * dt
            if t >= self._traj.duration:
                qs[k] = self._traj.at_time(self._traj.duration)[0]
                dqs[k] = 0.0
                ddqs[k] = 0.0
            else:
                qs[k], dqs[k], ddqs[k] = self._traj.at_time(t)
        return qs, dqs, ddqs


def _outside(p_base: np.ndarray, ws: WorkspaceFrame, cfg: WorkspaceSafetyConfig) -> tuple[float, float]:
    """How far the TCP position p_base (3,) m is outside: (Euclidean distance to the box, distance
    beyond the d_out ball), m, each 0 inside."""
    rel_world = np.asarray(ws.R_base_world).T @ (p_base - np.asarray(ws.p_base_centre))
    box = float(np.linalg.norm(np.maximum(np.abs(rel_world) - np.asarray(cfg.half_extents), 0.0)))
    return box, max(0.0, float(np.linalg.norm(rel_world)) - cfg.d_out)


def _box_violation(p_base: np.ndarray, ws: WorkspaceFrame, cfg: WorkspaceSafetyConfig,
                   tolerance: float) -> tuple[Rule, str] | None:
    """Is the TCP position p_base (3,) m outside the box or the d_out ball (plus tolerance)?"""
    rel_world = np.asarray(ws.R_base_world).T @ (p_base - np.asarray(ws.p_base_centre))
    half = np.asarray(cfg.half_extents)
    if (np.abs(rel_world) > half + tolerance).any():
        return (Rule.TARGET_WORKSPACE_BOX,
                f"TCP offset {np.round(rel_world, 4).tolist()} m from the dental centre is outside "
                f"the box ±{list(cfg.half_extents)} m")
    dist = float(np.linalg.norm(rel_world))
    if dist > cfg.d_out + tolerance:
        return Rule.TARGET_D_OUT, f"TCP {dist:.4f} m from the dental centre, beyond d_out = {cfg.d_out} m"
    return None


# ----------------------------------------------------------------------------- supervisor

class Supervisor:
    """The runtime's safety supervisor; owns the scan state machine (:attr:`scan`).

    Args:
        config: the safety configuration.
        dt: s, the control period (0.01 for 100 Hz); commands are spaced by it.
        follower_acceleration: (7,) rad/s², the acceleration of the follower that will be
            re-seeded from HOLD commands (``JointFollower.ddq_max``); the HOLD stopper stays
            below it so that every HOLD command is a valid follower state. None: no such cap.
        tcp_position: forward kinematics q (7,) rad → TCP position (3,) m in base, the same the
            caller computes ``ProposedCommand.tcp_position`` with. With it, a scanning proposal
            outside the workspace (+ ``tcp_tolerance``) that moves the TCP no further out than
            the last command's TCP is accepted, so the arm can always come back (as for the
            joint margin band); None: every proposal outside is rejected.
        shield: the clearance shield in joint space (its FK gives T_world_scanner at a q); every
            proposal is checked from the last command to the proposal extrapolated along its
            velocity, and one that would bring the wand below the clearance is held (rule
            ``clearance``; it does not count toward ``command_rejected_repeatedly``). None, or
            ``clearance.enabled`` false: no shield.

    Both stoppers' per-joint decelerations are also capped by the braking-curve-safe values of
    :func:`oralscan.drivers.fr3.otg.safe_acceleration` for the supervisor's position margin,
    so a stop stays under libfranka's position-dependent velocity limits.

    Raises:
        ValueError: bad ``dt`` or ``follower_acceleration``.
        ConfigError: the position margin is too small for a braking-safe deceleration.
    """

    def __init__(self, config: SafetyConfig, dt: float,
                 follower_acceleration: np.ndarray | None = None,
                 tcp_position: Callable[[np.ndarray], np.ndarray] | None = None,
                 shield: MotionShield | None = None) -> None:
        if not (isinstance(dt, (int, float)) and 1e-4 <= dt <= 0.1):
            raise ValueError(f"dt = {dt!r} s must be between 1e-4 and 0.1")
        self.config = config
        self.dt = float(dt)
        self.scan = ScanStateMachine()
        b = config.brake
        curve_safe = safe_acceleration(ScaledLimits(1.0, config.joint.position_margin), self.dt)
        hold_acc = np.minimum(DDQ_MAX * b.hold_acceleration_fraction, curve_safe)
        if follower_acceleration is not None:
            cap = _vec(follower_acceleration, 7)
            if cap is None or not np.all(np.isfinite(cap)) or np.any(cap <= 0.0):
                raise ValueError(f"follower_acceleration = {follower_acceleration!r} must be 7 "
                                 "positive rad/s^2")
            hold_acc = np.minimum(hold_acc, cap * (1.0 - 1e-6))  # strictly inside, for reset()
        self._hold = _Stopper(hold_acc, DDDQ_MAX * b.hold_jerk_fraction)
        self._brake = _Stopper(np.maximum(hold_acc, np.minimum(DDQ_MAX * b.brake_acceleration_fraction,
                                                               curve_safe)),
                               DDDQ_MAX * b.brake_jerk_fraction)
        self._workspace: WorkspaceFrame | None = None
        self._tcp_position = tcp_position
        self._shield = shield if config.clearance.enabled else None
        self._last: JointCommand | None = None
        self._t0: int | None = None
        self._seen_alive: set[str] = set()
        self._active: dict[Rule, tuple[Reaction, str]] = {}
        self._latched: SafetyEvent | None = None
        self._latch_level = Reaction.PASS
        self._rejections = 0
        self._reaction = Reaction.PASS
        self._measured: dict[Rule, tuple[float, float]] = {}   # this tick's (value, limit) per rule

    # -- pure checks (any thread) ---------------------------------------------------------

    def check_action(self, action: Any, stamp_ns: int = 0) -> ActionVerdict:
        """Validate the policy's raw action.

        Args:
            action: (6,) raw, unscaled (δx, δy, δz, δφ, δθ, δψ) as the policy output it.
            stamp_ns: stamp for the event, int ns.

        Returns:
            ok, or rejected with the rule (ACTION_NONFINITE, ACTION_RANGE) in the event.
        """
        a = _vec(action, 6)
        if a is None or not np.all(np.isfinite(a)):
            detail = (f"action {a.tolist()} is not finite" if a is not None
                      else "action is not 6 numbers")
            return ActionVerdict(False, detail, SafetyEvent(Rule.ACTION_NONFINITE, Reaction.HOLD,
                                                            detail, int(stamp_ns)))
        bound = self.config.action.abs_max
        if np.any(np.abs(a) > bound):
            i = int(np.argmax(np.abs(a)))
            detail = f"action[{i}] = {a[i]:.4g} beyond ±{bound}"
            return ActionVerdict(False, detail, SafetyEvent(Rule.ACTION_RANGE, Reaction.HOLD,
                                                            detail, int(stamp_ns)))
        return ActionVerdict(True)

    def check_target(self, T_base_tcp_target: Any, workspace: WorkspaceFrame,
                     stamp_ns: int = 0) -> TargetVerdict:
        """Validate a TCP target pose against the workspace box and d_out.

        Args:
            T_base_tcp_target: (4, 4) target pose of ``tcp`` in ``base``.
            workspace: the dental workspace in base.
            stamp_ns: stamp for the event, int ns.
        """
        def reject(rule: Rule, detail: str) -> TargetVerdict:
            return TargetVerdict(False, detail, SafetyEvent(rule, Reaction.HOLD, detail, int(stamp_ns)))

        try:
            T = np.asarray(T_base_tcp_target, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            return reject(Rule.TARGET_INVALID, "target is not a numeric array")
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            return reject(Rule.TARGET_INVALID,
                          f"target must be a finite (4, 4) transform, got shape {T.shape}")
        R = T[:3, :3]
        if (not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9)
                or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.0):
            return reject(Rule.TARGET_INVALID, "target is not a rigid transform (rotation not orthonormal)")
        hit = _box_violation(T[:3, 3], workspace, self.config.workspace,
                             self.config.workspace.target_tolerance)
        return reject(*hit) if hit else TargetVerdict(True)

    # -- control-loop API -----------------------------------------------------------------

    def set_workspace(self, workspace: WorkspaceFrame | None) -> None:
        """The workspace the followed TCP must stay in while SCANNING (None: none known yet,
        every scanning proposal is then rejected)."""
        self._workspace = workspace

    @property
    def last_command(self) -> JointCommand | None:
        """The last command returned by :meth:`on_tick` (None before the first)."""
        return self._last

    def status(self) -> SafetyStatus:
        """Scan state, last reaction, the latched cause and the active rules."""
        return SafetyStatus(self.scan.state, self._reaction, self._latched, tuple(self._active))

    def fault(self, reason: str, detail: str, now_ns: int) -> SafetyEvent:
        """Latch a fault raised outside the supervisor (policy crashed, recorder disk full).

        The next :meth:`on_tick` brakes. Returns the event to record.
        """
        event = SafetyEvent(Rule.EXTERNAL_FAULT, Reaction.FAULT, f"{reason}: {detail}", int(now_ns))
        if self._latched is None:
            self._latched = event
        self._latch_level = Reaction.FAULT
        if self.scan.state is not ScanState.FAULT:
            self.scan.fault(Rule.EXTERNAL_FAULT.value, event.detail, int(now_ns))
        return event

    def reset(self, now_ns: int) -> SafetyEvent:
        """Clear a latched fault or e-stop (the operator's explicit acknowledgement).

        Refused while nothing is latched, while a latching cause is still present on the last
        tick (e-stop, contact, lost driver, lost joint state), or while the arm is still braking.
        On success the command stream is re-seeded from the next fresh measured state and a
        faulted scan moves on to RETRACT (IDLE if it faulted while idle).

        Returns the RESET event to record. Raises ResetRefused otherwise.
        """
        if self._latched is None:
            raise ResetRefused("nothing to reset: no fault or e-stop is latched")
        present = [r.value for r, (reaction, _) in self._active.items() if reaction >= Reaction.BRAKE]
        if present:
            raise ResetRefused(f"cannot reset while {', '.join(present)} is still present")
        if self._last is not None and (np.any(self._last.dq) or np.any(self._last.ddq)):
            raise ResetRefused("cannot reset while the arm is still braking")
        cause = self._latched
        self._latched = None
        self._latch_level = Reaction.PASS
        self._rejections = 0
        self._last = None
        state = self.scan.reset() if self.scan.state is ScanState.FAULT else self.scan.state
        return SafetyEvent(Rule.RESET, Reaction.PASS,
                           f"cleared {cause.rule.value} ({cause.detail}); scan state {state.value}",
                           int(now_ns), active=False)

    def on_tick(self, inputs: TickInputs) -> TickDecision:
        """Run every rule for one control tick and return the command to publish."""
        _require_stamp("now_ns", inputs.now_ns, optional=False)
        _require_stamp("joint_state_stamp_ns", inputs.joint_state_stamp_ns, optional=True)
        _require_stamp("depth_stamp_ns", inputs.depth_stamp_ns, optional=True)
        now = int(inputs.now_ns)
        if self._t0 is None:
            self._t0 = now
        self._measured = {}
        active = self._watch_inputs(inputs, now)
        q_meas = _vec(inputs.q_meas, 7)
        command: JointCommand | None = None
        accepted = False
        level = max([r for r, _ in active.values()], default=Reaction.PASS)

        if self.scan.state is ScanState.FAULT and self._latched is None:
            record = self.scan.latched_fault
            active[Rule.EXTERNAL_FAULT] = (Reaction.FAULT, f"{record.reason}: {record.detail}")
            level = Reaction.FAULT

        if self._last is None:
            fresh = (Rule.JOINT_STATE_INVALID not in active and Rule.JOINT_STATE_STALE not in active
                     and Rule.JOINT_STATE_LOST not in active and q_meas is not None)
            if fresh:
                command = JointCommand(np.clip(q_meas, Q_MIN, Q_MAX), np.zeros(7), np.zeros(7))
        elif max(level, self._latch_level) is Reaction.PASS and inputs.proposed is not None:
            rejected = self._check_proposal(inputs.proposed)
            if rejected:
                self._rejections += any(rule is not Rule.CLEARANCE for rule, _ in rejected)
                for rule, detail in rejected:
                    active.setdefault(rule, (Reaction.HOLD, detail))
                if self._rejections >= self.config.joint.reject_fault_ticks:
                    active[Rule.COMMAND_REJECTED_REPEATEDLY] = (
                        Reaction.FAULT, f"{self._rejections} consecutive proposals rejected")
            else:
                self._rejections = 0
                p = inputs.proposed
                command = JointCommand(_vec(p.q, 7), _vec(p.dq, 7), _vec(p.ddq, 7))
                accepted = True
        level = max([r for r, _ in active.values()] + [self._latch_level], default=Reaction.PASS)

        if command is None and self._last is not None:
            command = self._stop_step(self._last, strong=level >= Reaction.BRAKE)
            if command is None:
                active[Rule.ENVELOPE] = (Reaction.FAULT, "no stopping command inside the envelope")
                level = Reaction.FAULT
        self._latch(active, level, now)
        events = self._diff_events(active, now)
        self._active = active
        if command is not None:
            self._last = command
        self._reaction = level
        resync = command is not None and not accepted and level < Reaction.BRAKE
        return TickDecision(level, command, tuple(active), tuple(events), resync)

    # -- internals ------------------------------------------------------------------------

    def _watch_inputs(self, inputs: TickInputs, now: int) -> dict[Rule, tuple[Reaction, str]]:
        """The input-condition rules (they need no proposal). Ages are compared in int ns."""
        st = self.config.staleness
        active: dict[Rule, tuple[Reaction, str]] = {}
        after_grace = now - self._t0 > _ns(st.liveliness_grace_s)
        if inputs.estop:
            active[Rule.ESTOP] = (Reaction.BRAKE, "e-stop message received")
        if inputs.contact:
            active[Rule.CONTACT] = (Reaction.FAULT, "scanner-jaw contact reported")
        force = inputs.contact_force
        if force is not None and not (isinstance(force, (int, float, np.floating)) and math.isfinite(force)):
            active[Rule.CONTACT] = (Reaction.FAULT, f"external force {force!r} is not a finite number (N)")
        elif force is not None and force > self.config.contact.force_threshold:
            self._measured[Rule.CONTACT] = (float(force), self.config.contact.force_threshold)
            active[Rule.CONTACT] = (Reaction.FAULT, f"external force {float(force):.1f} N above the contact "
                                                    f"threshold {self.config.contact.force_threshold} N")
        if inputs.foreign_command:
            active[Rule.FOREIGN_COMMAND] = (Reaction.FAULT, str(inputs.foreign_command))
        alive = inputs.alive if isinstance(inputs.alive, Mapping) else {}
        for name in st.required_drivers:
            flag = alive.get(name)
            if isinstance(flag, (bool, np.bool_)) and flag:
                self._seen_alive.add(name)
            elif name in self._seen_alive:
                active.setdefault(Rule.LIVELINESS_LOST, (Reaction.FAULT, f"driver '{name}' lost liveliness"))
            elif after_grace:
                active.setdefault(Rule.LIVELINESS_LOST, (
                    Reaction.FAULT, f"driver '{name}' not alive {st.liveliness_grace_s} s after start"))
        stamp = inputs.joint_state_stamp_ns
        if stamp is None:
            if after_grace:
                active[Rule.JOINT_STATE_LOST] = (Reaction.FAULT, "no joint state ever received")
            else:
                active[Rule.JOINT_STATE_STALE] = (Reaction.HOLD, "no joint state received yet")
        else:
            age = max(0, now - int(stamp))  # a stamp a little ahead of now_ns is a race, not stale
            if age > _ns(st.joint_state_fault_s):
                active[Rule.JOINT_STATE_LOST] = (Reaction.FAULT, f"joint state {age / 1e6:.1f} ms old")
            elif age > _ns(st.joint_state_hold_s):
                active[Rule.JOINT_STATE_STALE] = (Reaction.HOLD, f"joint state {age / 1e6:.1f} ms old")
            q, dq = _vec(inputs.q_meas, 7), _vec(inputs.dq_meas, 7)
            if q is None or dq is None or not (np.isfinite(q).all() and np.isfinite(dq).all()):
                active[Rule.JOINT_STATE_INVALID] = (
                    Reaction.FAULT, "measured joint state is not 7 finite positions and velocities")
        if self.scan.state is ScanState.SCANNING:
            d = inputs.depth_stamp_ns
            age = None if d is None else max(0, now - int(d))
            if age is None or age > _ns(st.depth_hold_s):
                text = "no depth frame yet" if age is None else f"depth {age / 1e6:.1f} ms old"
                active[Rule.DEPTH_STALE] = (Reaction.HOLD, text)
        return active

    def _check_proposal(self, p: ProposedCommand) -> list[tuple[Rule, str]]:
        """Every check a proposal must pass against the last command (empty = accept)."""
        cfg = self.config
        q, dq, ddq = _vec(p.q, 7), _vec(p.dq, 7), _vec(p.ddq, 7)
        pos, twist = _vec(p.tcp_position, 3), _vec(p.tcp_twist, 6)
        if any(a is None or not np.isfinite(a).all() for a in (q, dq, ddq, pos, twist)):
            return [(Rule.COMMAND_INVALID, "proposal is not finite arrays of shapes (7,)x3, (3,), (6,)")]
        out = self._joint_violations(JointCommand(q, dq, ddq))
        tc = cfg.tcp
        v, w = float(np.linalg.norm(twist[:3])), float(np.linalg.norm(twist[3:]))
        if v > tc.speed_max + tc.speed_tolerance:
            out.append((Rule.TCP_SPEED, f"TCP speed {v:.4f} m/s beyond the cap {tc.speed_max} m/s"))
        if w > tc.angular_speed_max + tc.angular_speed_tolerance:
            out.append((Rule.TCP_ANGULAR_SPEED,
                        f"TCP angular speed {w:.3f} rad/s beyond the cap {tc.angular_speed_max} rad/s"))
        if self.scan.state is ScanState.SCANNING:
            if self._workspace is None:
                out.append((Rule.TCP_WORKSPACE, "scanning without a workspace set"))
            else:
                hit = _box_violation(pos, self._workspace, cfg.workspace, cfg.workspace.tcp_tolerance)
                if hit and not self._comes_back(pos):
                    out.append((Rule.TCP_WORKSPACE, hit[1] + " and moves further out"
                                if self._tcp_position is not None else hit[1]))
        if self._shield is not None and not out:
            verdict = self._shield.check(self._last.q, q, dq)
            if not verdict.ok:
                self._measured[Rule.CLEARANCE] = (verdict.clearance, verdict.limit)
                out.append((Rule.CLEARANCE, verdict.detail))
        return out

    def _comes_back(self, pos: np.ndarray) -> bool:
        """Does the TCP at ``pos`` (3,) m lie no further outside the box, and no further beyond
        d_out, than the last command's TCP (exact comparison: standing still is allowed)?"""
        if self._tcp_position is None:
            return False
        last = _vec(self._tcp_position(self._last.q), 3)
        if last is None or not np.isfinite(last).all():
            return False
        new, old = (_outside(p, self._workspace, self.config.workspace) for p in (pos, last))
        return new[0] <= old[0] and new[1] <= old[1]

    def _joint_violations(self, c: JointCommand) -> list[tuple[Rule, str]]:
        """Joint-space checks of a proposal: the envelope against the last command, the margin
        band, and both stops (hold, brake) from it, sampled every tick, inside the envelope."""
        last, cfg = self._last, self.config.joint
        lo, hi = Q_MIN + cfg.position_margin, Q_MAX - cfg.position_margin

        def band(x: np.ndarray) -> np.ndarray:
            return np.maximum(0.0, np.maximum(lo - x, x - hi))
        out = []
        bad = band(c.q) > band(last.q) + 1e-12
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            out.append((Rule.COMMAND_POSITION,
                        f"joint {i + 1}: q = {c.q[i]:.4f} rad moves into the {cfg.position_margin} rad "
                        f"margin [{lo[i]:.4f}, {hi[i]:.4f}]"))
        plans = [self._hold.plan(c, self.dt), self._brake.plan(c, self.dt)]
        if any(plan is None for plan in plans):
            return out + [(Rule.COMMAND_STOPPING, "no stop can be planned from this command")]
        rows = [np.concatenate((x[None], plans[0][k], plans[1][k])) for k, x in enumerate((c.q, c.dq, c.ddq))]
        prevs = [np.concatenate((y[None], x[None], plans[0][k][:-1], x[None], plans[1][k][:-1]))
                 for k, (x, y) in enumerate(zip((c.q, c.dq, c.ddq), (last.q, last.dq, last.ddq)))]
        if not envelope_violations(rows, prevs, self.dt, cfg):  # the common case: one check for all
            return out
        own = envelope_violations((c.q, c.dq, c.ddq), (last.q, last.dq, last.ddq), self.dt, cfg)
        return out + (own or [(Rule.COMMAND_STOPPING, "a stop from this command would leave the FR3 limits")])

    def _stop_step(self, last: JointCommand, strong: bool) -> JointCommand | None:
        """Next stopper sample from ``last`` inside the envelope, trying the other profile if the
        preferred one would leave it; None when neither can."""
        order = (self._brake, self._hold) if strong else (self._hold, self._brake)
        for stopper in order:
            plan = stopper.plan(last, self.dt, max_samples=1)
            if plan is not None and not envelope_violations(
                    plan, (last.q, last.dq, last.ddq), self.dt, self.config.joint):
                return JointCommand(plan[0][0], plan[1][0], plan[2][0])
        return None

    def _latch(self, active: dict[Rule, tuple[Reaction, str]], level: Reaction, now: int) -> None:
        """Latch BRAKE / FAULT causes; a FAULT also faults the scan state machine."""
        if level < Reaction.BRAKE:
            return
        latching = [(r, rule, d) for rule, (r, d) in active.items() if r >= Reaction.BRAKE]
        if not latching:
            return
        reaction, rule, detail = max(latching, key=lambda x: x[0])
        if self._latched is None:
            self._latched = SafetyEvent(rule, reaction, detail, now)
        self._latch_level = max(self._latch_level, reaction)
        if self.scan.state is not ScanState.FAULT:
            self.scan.fault(rule.value, detail, now)

    def _diff_events(self, active: dict[Rule, tuple[Reaction, str]], now: int) -> list[SafetyEvent]:
        """Onset events for rules that started (or got stronger), clear events for those that
        stopped."""
        events = []
        for rule, (reaction, detail) in active.items():
            before = self._active.get(rule)
            if before is None or before[0] < reaction:
                events.append(SafetyEvent(rule, reaction, detail, now, True, *self._measured.get(rule, (0.0, 0.0))))
        for rule in self._active.keys() - active.keys():
            latched = self._latched is not None and self._latched.rule is rule
            events.append(SafetyEvent(rule, Reaction.PASS,
                                      "cleared (stays latched until reset)" if latched else "cleared",
                                      now, active=False))
        return events
