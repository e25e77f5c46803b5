"""Safety supervisor and scan state machine: one test per rule, plus randomized garbage.

Every test drives the real supervisor with a real FR3 follower (ruckig) and the real Pinocchio
kinematics, the way the control loop does: the Cartesian setpoint moves toward a goal at under
the TCP cap, a DLS IK step gives the joint target, the follower proposes the next command, the
supervisor decides. Each test asserts the reaction, that an event naming the rule was produced,
and — with a checker written here, independent of the supervisor's own — that no command it
returned leaves the FR3 limits.
"""

from __future__ import annotations

import dataclasses
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from oralscan.drivers.config import ConfigError, from_dict, to_dict
from oralscan.drivers.fr3 import limits as fr3
from oralscan.drivers.fr3.otg import JointFollower
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.safety import (
    DEFAULT_CONFIG_PATH, JointCommand, ProposedCommand, Reaction, ResetRefused, Rule, SafetyConfig, Supervisor,
    StalenessConfig, TickDecision, TickInputs, WorkspaceFrame, check_consistency, load_safety_config,
    stamp_violation)
from oralscan.runtime.state_machine import IllegalTransition, ScanState, ScanStateMachine
from oralscan.runtime.workspace import WorkspaceConfig

DT = 0.01
DT_NS = 10_000_000
MS = 1_000_000
Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])
KIN = Kinematics()
ALIVE = {"fr3_driver": True, "scanner_driver": True}


# ----------------------------------------------------------------------------- independent checker

def assert_within_limits(cmds: list, restarts: set[int] = frozenset(),
                         before: JointCommand | None = None) -> None:
    """Every command inside the FR3 limits, and each consistent with the one before it (the
    first with ``before``), except at stream restarts, which must be at rest: the first command
    when ``before`` is None, and re-seeds after a reset (indices in ``restarts``)."""
    for k, c in enumerate(cmds):
        q, dq, ddq = c.q, c.dq, c.ddq
        assert np.isfinite(q).all() and np.isfinite(dq).all() and np.isfinite(ddq).all(), k
        assert (q >= fr3.Q_MIN).all() and (q <= fr3.Q_MAX).all(), (k, q)
        lo, hi = fr3.velocity_limits(q)
        assert (dq >= lo - 1e-3).all() and (dq <= hi + 1e-3).all(), (k, dq, lo, hi)
        assert (np.abs(ddq) <= 10.0 + 1e-2).all(), (k, ddq)
        if k in restarts or (k == 0 and before is None):
            assert not dq.any() and not ddq.any(), f"restart {k} is not at rest"
            continue
        p = cmds[k - 1] if k else before
        assert (np.abs(ddq - p.ddq) / DT <= 5000.0 + 1.0).all(), (k, "jerk")
        assert (np.abs(dq - p.dq) <= (10.0 + 1e-2) * DT).all(), (k, "velocity step")
        trapezoid = p.q + 0.5 * (dq + p.dq) * DT
        assert (np.abs(q - trapezoid) <= 5000.0 * DT ** 3 / 12 + 1e-3 * DT).all(), (k, "jump")


# ----------------------------------------------------------------------------- the control loop

class Rig:
    """The control loop around one supervisor: perfect tracking (measured = last command)."""

    def __init__(self, cfg: SafetyConfig | None = None, goal_offset=(0.03, 0.02, -0.01),
                 dynamics: float = 0.5, tcp_speed: float = 0.04, alive: dict | None = None,
                 tcp_position=None) -> None:
        self.follower = JointFollower(DT, fr3.ScaledLimits(dynamics, 0.05))
        self.sup = Supervisor(cfg or SafetyConfig(), DT, follower_acceleration=self.follower.ddq_max,
                              tcp_position=tcp_position)
        self.now = 0
        self.js_stamp: int | None = 0
        self.depth_stamp: int | None = 0
        self.alive = dict(ALIVE if alive is None else alive)
        self.q_meas = Q0.copy()
        self.T_set = KIN.fk(Q0)
        self.goal = self.T_set[:3, 3] + np.asarray(goal_offset)
        self.tcp_speed = tcp_speed
        self.adopt = True
        self.commands: list = []
        self.restarts: set[int] = set()
        self.events: list = []
        self.decisions: list[TickDecision] = []
        self.fresh_joint = True
        self.fresh_depth = True
        self.reset_pending = False
        d = self.tick(proposed=None)
        assert d.command is not None and d.resync_follower

    def propose(self) -> ProposedCommand:
        """The caller's step: move the setpoint (if adopting), IK, follower, FK and Jacobian."""
        if self.adopt:
            step = self.goal - self.T_set[:3, 3]
            n = float(np.linalg.norm(step))
            if n > self.tcp_speed * DT:
                step *= self.tcp_speed * DT / n
            self.T_set[:3, 3] += step
        s = self.follower.step(KIN.ik_step(self.follower.state.q, self.T_set))
        return ProposedCommand(s.q, s.dq, s.ddq, KIN.fk(s.q)[:3, 3], KIN.jacobian(s.q) @ s.dq)

    def tick(self, proposed="auto", contact=False, estop=False, **changes) -> TickDecision:
        self.now += DT_NS
        if self.fresh_joint:
            self.js_stamp = self.now
        if self.fresh_depth:
            self.depth_stamp = self.now
        if proposed == "auto":
            proposed = self.propose()
        inputs = TickInputs(now_ns=self.now, joint_state_stamp_ns=self.js_stamp, q_meas=self.q_meas,
                            dq_meas=np.zeros(7), depth_stamp_ns=self.depth_stamp, alive=self.alive,
                            contact=contact, estop=estop, proposed=proposed)
        if changes:
            inputs = dataclasses.replace(inputs, **changes)
        d = self.sup.on_tick(inputs)
        self.record(d)
        return d

    def record(self, d: TickDecision) -> None:
        self.decisions.append(d)
        self.events.extend(d.events)
        self.adopt = d.adopt_targets
        if d.command is not None:
            if self.reset_pending:
                self.restarts.add(len(self.commands))
                self.reset_pending = False
            self.commands.append(d.command)
            self.q_meas = d.command.q.copy()
        if d.resync_follower:
            self.follower.reset(d.command.q, d.command.dq, d.command.ddq)

    def reset(self):
        event = self.sup.reset(self.now)
        self.reset_pending = True
        self.events.append(event)
        return event

    def run(self, n: int, **kw) -> list[TickDecision]:
        return [self.tick(**kw) for _ in range(n)]

    def rules(self, active=True) -> set[Rule]:
        return {e.rule for e in self.events if e.active == active}

    def check(self) -> None:
        assert_within_limits(self.commands, self.restarts)

    def scanning(self, centre_offset=(0.0, 0.0, 0.0)) -> "Rig":
        """Put the scan into SCANNING with a workspace around the current TCP (its centre
        ``centre_offset`` m away from it)."""
        self.sup.scan.start()
        self.sup.scan.approached()
        self.sup.set_workspace(WorkspaceFrame(KIN.fk(Q0)[:3, 3] + np.asarray(centre_offset)))
        return self


def moving_rig(**kw) -> Rig:
    """A rig whose arm is moving at about the TCP cap."""
    rig = Rig(**kw)
    ds = rig.run(30)
    assert all(d.reaction is Reaction.PASS for d in ds), [d.events for d in ds]
    assert np.abs(rig.commands[-1].dq).max() > 0.02
    return rig


def ticks_to_rest(decisions: list[TickDecision]) -> int:
    return next(i for i, d in enumerate(decisions) if not d.command.dq.any() and not d.command.ddq.any())


# ----------------------------------------------------------------------------- configuration

def test_shipped_config_matches_defaults_and_is_validated(tmp_path):
    assert load_safety_config() == SafetyConfig()
    assert DEFAULT_CONFIG_PATH.is_file()
    data = to_dict(SafetyConfig())
    data["tcp"]["speed_max"] = 3.0
    with pytest.raises(ConfigError, match=r"tcp\.speed_max"):
        from_dict(SafetyConfig, data, prefix="safety")
    with pytest.raises(ConfigError, match="joint_state_fault_s"):
        from_dict(SafetyConfig, {"staleness": {"joint_state_hold_s": 0.2, "joint_state_fault_s": 0.1}})
    bad = tmp_path / "s.toml"
    bad.write_text("[safety.joint]\nposition_margn = 0.1\n")
    with pytest.raises(ConfigError, match="position_margn"):
        load_safety_config(bad)


def test_stamps_outside_the_tolerance_of_their_receipt_are_named():
    cfg = StalenessConfig(stamp_future_s=0.5, stamp_past_s=5.0)
    recv = 1_800_000_000 * 10**9
    assert stamp_violation(recv, recv, cfg) is None
    assert stamp_violation(recv + 400_000_000, recv, cfg) is None        # 0.4 s ahead: inside
    assert stamp_violation(recv - 4_900_000_000, recv, cfg) is None      # 4.9 s behind: inside
    ahead = stamp_violation(recv + 3600 * 10**9, recv, cfg)
    assert ahead is not None and "3600.000 s after" in ahead and "stamp_future_s" in ahead
    behind = stamp_violation(0, recv, cfg)
    assert behind is not None and "before" in behind and "stamp_past_s" in behind
    with pytest.raises(ConfigError, match="stamp_past_s"):
        from_dict(SafetyConfig, {"staleness": {"stamp_past_s": 0.0}})


def test_consistency_with_the_control_loop_settings():
    cfg = SafetyConfig()
    check_consistency(cfg, WorkspaceConfig(), fr3.ScaledLimits(0.5, 0.055))
    with pytest.raises(ConfigError, match="position_margin"):  # equal margins stall at a limit
        check_consistency(cfg, follower_limits=fr3.ScaledLimits(0.5, 0.05))
    with pytest.raises(ConfigError, match="half_extents"):
        check_consistency(cfg, WorkspaceConfig(box_hi=(0.08, 0.055, 0.03)))
    with pytest.raises(ConfigError, match="position_margin"):
        check_consistency(cfg, follower_limits=fr3.ScaledLimits(0.5, 0.01))


# ----------------------------------------------------------------------------- the normal case

def test_following_a_line_at_the_speed_cap_passes_every_tick():
    rig = Rig(tcp_speed=SafetyConfig().tcp.speed_max).scanning()
    ds = rig.run(150)
    assert all(d.reaction is Reaction.PASS and not d.resync_follower for d in ds)
    assert rig.events == []
    rig.check()


def test_no_command_before_the_first_joint_state_then_seed_from_it():
    sup = Supervisor(SafetyConfig(), DT)
    d = sup.on_tick(TickInputs(now_ns=0, alive=ALIVE))
    assert d.reaction is Reaction.HOLD and d.command is None
    assert Rule.JOINT_STATE_STALE in d.reasons
    d = sup.on_tick(TickInputs(now_ns=DT_NS, joint_state_stamp_ns=DT_NS, q_meas=Q0, dq_meas=np.zeros(7),
                               alive=ALIVE))
    assert d.reaction is Reaction.PASS and d.resync_follower
    np.testing.assert_array_equal(d.command.q, Q0)
    assert not d.command.dq.any()
    assert any(e.rule is Rule.JOINT_STATE_STALE and not e.active for e in d.events)


# ----------------------------------------------------------------------------- one test per rule

def test_stale_joint_state_holds_after_30ms_and_faults_after_100ms():
    rig = moving_rig()
    rig.fresh_joint = False
    frozen = rig.js_stamp
    ds = rig.run(12)
    ages = [(rig.now - (11 - i) * DT_NS - frozen) / MS for i in range(12)]
    for age, d in zip(ages, ds):
        expected = Reaction.PASS if age <= 30 else Reaction.HOLD if age <= 100 else Reaction.FAULT
        assert d.reaction is expected, (age, d.reaction)
    assert {Rule.JOINT_STATE_STALE, Rule.JOINT_STATE_LOST} <= rig.rules()
    stale = next(e for e in rig.events if e.rule is Rule.JOINT_STATE_STALE)
    assert stale.reaction is Reaction.HOLD and "ms old" in stale.detail
    assert rig.sup.scan.state is ScanState.FAULT
    rig.run(20)
    assert not rig.commands[-1].dq.any()
    rig.check()


def test_stale_joint_state_hold_clears_when_fresh_again():
    rig = moving_rig()
    rig.fresh_joint = False
    ds = rig.run(5)
    assert ds[-1].reaction is Reaction.HOLD and ds[-1].resync_follower
    rig.fresh_joint = True
    ds = rig.run(40)
    assert ds[0].reaction is Reaction.PASS and ds[-1].reaction is Reaction.PASS
    assert Rule.JOINT_STATE_STALE in rig.rules(active=False)
    assert rig.sup.scan.state is ScanState.IDLE
    rig.check()


def test_stale_depth_holds_the_pose_only_while_scanning():
    rig = Rig()
    rig.fresh_depth = False
    rig.run(30)
    assert Rule.DEPTH_STALE not in rig.rules()  # idle: depth is not needed
    rig.fresh_depth = True
    rig.scanning()
    rig.run(10)
    rig.fresh_depth = False
    ds = rig.run(40)
    held = [d for d in ds if d.reaction is Reaction.HOLD]
    assert held and all(Rule.DEPTH_STALE in d.reasons for d in held)
    assert ds[-1].reaction is Reaction.HOLD and not ds[-1].command.dq.any()  # pose held
    pose = ds[-1].command.q
    assert np.array_equal(rig.run(3)[-1].command.q, pose)
    rig.fresh_depth = True
    assert rig.tick().reaction is Reaction.PASS
    assert Rule.DEPTH_STALE in rig.rules(active=False)
    rig.check()


def test_lost_driver_liveliness_faults():
    rig = moving_rig()
    rig.alive = {"fr3_driver": True, "scanner_driver": False}
    d = rig.tick()
    assert d.reaction is Reaction.FAULT and Rule.LIVELINESS_LOST in d.reasons
    event = next(e for e in d.events if e.rule is Rule.LIVELINESS_LOST)
    assert "scanner_driver" in event.detail and event.reaction is Reaction.FAULT
    assert rig.sup.scan.latched_fault.reason == "liveliness_lost"
    rig.run(20)
    rig.check()


def test_invalid_measured_joint_state_faults():
    rig = moving_rig()
    d = rig.tick(q_meas=np.full(7, np.nan))
    assert d.reaction is Reaction.FAULT and Rule.JOINT_STATE_INVALID in d.reasons
    assert any(e.rule is Rule.JOINT_STATE_INVALID and e.reaction is Reaction.FAULT for e in d.events)
    rig.run(20)
    rig.check()


def test_driver_never_alive_faults_after_the_startup_grace():
    cfg = from_dict(SafetyConfig, {"staleness": {"liveliness_grace_s": 0.2}})
    rig = Rig(cfg=cfg, alive={"fr3_driver": True})
    ds = rig.run(25)
    assert ds[5].reaction is Reaction.PASS
    assert ds[-1].reaction is Reaction.FAULT and Rule.LIVELINESS_LOST in rig.rules()
    rig.check()


@pytest.mark.parametrize("action, rule", [
    ([0.1, np.nan, 0, 0, 0, 0], Rule.ACTION_NONFINITE),
    ([0.1, 0, np.inf, 0, 0, 0], Rule.ACTION_NONFINITE),
    ([0.1, 0, 0, 0, 0, 1e9], Rule.ACTION_RANGE),
    ([0.1, 0, 0, 0, 0, -5.5], Rule.ACTION_RANGE),
    ([0.1, 0, 0], Rule.ACTION_NONFINITE),
    ("garbage", Rule.ACTION_NONFINITE),
])
def test_invalid_policy_action_is_rejected(action, rule):
    sup = Supervisor(SafetyConfig(), DT)
    v = sup.check_action(action, stamp_ns=7)
    assert not v.ok and v.event.rule is rule and v.event.reaction is Reaction.HOLD
    assert v.event.stamp_ns == 7 and v.reason
    assert sup.check_action([1.0, -1.0, 0.5, 4.9, 0.0, -2.0]).ok


def test_workspace_box_and_d_out_on_targets():
    sup = Supervisor(SafetyConfig(), DT)
    ws = WorkspaceFrame(np.array([0.5, 0.0, 0.2]))

    def target(offset, R=np.eye(3)):
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = ws.p_base_centre + np.asarray(offset)
        return T

    assert sup.check_target(target([0.05, -0.05, 0.029]), ws).ok
    assert sup.check_target(target([0.0, 0.0551, 0.0]), ws).ok  # within the clamp tolerance
    v = sup.check_target(target([0.0, 0.0, 0.035]), ws)
    assert not v.ok and v.event.rule is Rule.TARGET_WORKSPACE_BOX and v.event.reaction is Reaction.HOLD
    # with the grid-sized box d_out = 0.08 m only trims the corners: check it with a tighter ball
    tight = Supervisor(from_dict(SafetyConfig, {"workspace": {"d_out": 0.06}}), DT)
    assert tight.check_target(target([0.04, 0.04, 0.0]), ws).ok  # 0.0566 m
    v = tight.check_target(target([0.045, 0.045, 0.0]), ws)  # inside the box, 0.0636 m away
    assert not v.ok and v.event.rule is Rule.TARGET_D_OUT and "d_out" in v.reason
    for bad in (target([0, 0, 0], R=2 * np.eye(3)), np.full((4, 4), np.nan), np.eye(3)):
        assert sup.check_target(bad, ws).event.rule is Rule.TARGET_INVALID
    # the box axes are world axes: with world rotated 90° about z in base, x and y swap
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    rotated = WorkspaceFrame(ws.p_base_centre, Rz)
    assert sup.check_target(target([0.054, 0.0, 0.0]), rotated).ok
    assert not sup.check_target(target([0.0, 0.054, 0.0]), rotated).ok


def test_followed_tcp_outside_the_workspace_is_held():
    rig = Rig(goal_offset=(0.0, 0.0, 0.05)).scanning()  # the goal is 5 cm above: outside the box
    ds = rig.run(120)
    held = [d for d in ds if d.reaction is Reaction.HOLD]
    assert held and Rule.TCP_WORKSPACE in rig.rules()
    z = [KIN.fk(c.q)[2, 3] - KIN.fk(Q0)[2, 3] for c in rig.commands]
    assert max(z) <= 0.030 + 0.005 + 1e-3
    rig.check()


def tcp_position(q: np.ndarray) -> np.ndarray:
    """The supervisor's FK: TCP position (3,) m in base at q (7,) rad (as the rig proposes)."""
    return KIN.fk(q)[:3, 3]


def outside(rig: Rig, cfg: SafetyConfig, centre: np.ndarray) -> list[tuple[float, float]]:
    """(distance to the box, distance beyond d_out) in m of every command's TCP."""
    half = np.asarray(cfg.workspace.half_extents)
    out = []
    for c in rig.commands:
        rel = tcp_position(c.q) - centre
        out.append((float(np.linalg.norm(np.maximum(np.abs(rel) - half, 0.0))),
                    max(0.0, float(np.linalg.norm(rel)) - cfg.workspace.d_out)))
    return out


# The TCP starts 8 mm above the box (3 mm beyond tcp_tolerance), or 3 mm beyond d_out + tolerance
# while inside the box; "back" heads for the centre, "out" further away.
WORKSPACE_CASES = {
    "box": (SafetyConfig(), (0.0, 0.0, -0.038), {"back": (0.0, 0.0, -0.03), "out": (0.0, 0.0, 0.03)}),
    "d_out": (dataclasses.replace(SafetyConfig(), workspace=dataclasses.replace(
        SafetyConfig().workspace, d_out=0.02)), (0.0, 0.0, -0.028),
        {"back": (0.0, 0.0, -0.02), "out": (0.02, 0.0, 0.0)}),
}


@pytest.mark.parametrize("case", sorted(WORKSPACE_CASES))
def test_followed_tcp_outside_the_workspace_may_come_back(case):
    cfg, offset, goals = WORKSPACE_CASES[case]
    strict = Rig(cfg, goal_offset=goals["back"]).scanning(offset)  # without FK: the old deadlock
    strict.run(60)
    assert Rule.TCP_WORKSPACE in strict.rules() and strict.sup.scan.state is ScanState.FAULT
    assert strict.sup.status().latched.rule is Rule.COMMAND_REJECTED_REPEATEDLY

    rig = Rig(cfg, goal_offset=goals["back"], tcp_position=tcp_position).scanning(offset)
    ds = rig.run(150)
    assert all(d.reaction is Reaction.PASS for d in ds), rig.rules()
    assert Rule.TCP_WORKSPACE not in rig.rules()
    dist = outside(rig, cfg, KIN.fk(Q0)[:3, 3] + np.asarray(offset))
    assert dist[0][0] + dist[0][1] > 0.0075
    for a, b in zip(dist, dist[1:]):
        assert b[0] <= a[0] and b[1] <= a[1], (a, b)
    assert dist[-1] == (0.0, 0.0)   # back inside
    rig.check()


@pytest.mark.parametrize("case", sorted(WORKSPACE_CASES))
def test_followed_tcp_outside_the_workspace_moving_further_out_is_held(case):
    cfg, offset, goals = WORKSPACE_CASES[case]
    rig = Rig(cfg, goal_offset=goals["out"], tcp_position=tcp_position).scanning(offset)
    ds = rig.run(60)
    assert ds[0].reaction is Reaction.HOLD and Rule.TCP_WORKSPACE in ds[0].reasons
    assert any(e.rule is Rule.TCP_WORKSPACE and "further out" in e.detail for e in rig.events)
    dist = outside(rig, cfg, KIN.fk(Q0)[:3, 3] + np.asarray(offset))
    assert all(d[0] <= dist[0][0] + 1e-12 and d[1] <= dist[0][1] + 1e-12 for d in dist)
    assert rig.sup.status().latched.rule is Rule.COMMAND_REJECTED_REPEATEDLY   # as before
    rig.check()


def test_tcp_standing_still_outside_the_workspace_passes():
    cfg, offset, _ = WORKSPACE_CASES["box"]
    rig = Rig(cfg, goal_offset=(0.0, 0.0, 0.0), tcp_position=tcp_position).scanning(offset)
    ds = rig.run(60)
    assert all(d.reaction is Reaction.PASS for d in ds) and Rule.TCP_WORKSPACE not in rig.rules()


def test_scanner_jaw_contact_faults_and_latches():
    rig = moving_rig()
    rig.sup.scan.start()
    d = rig.tick(contact=True)
    assert d.reaction is Reaction.FAULT and Rule.CONTACT in d.reasons
    assert any(e.rule is Rule.CONTACT and e.reaction is Reaction.FAULT for e in d.events)
    assert rig.sup.scan.state is ScanState.FAULT
    ds = rig.run(30)
    assert all(d.reaction is Reaction.FAULT and not d.resync_follower for d in ds)
    assert rig.sup.status().latched.rule is Rule.CONTACT
    rig.check()


def test_foreign_joint_command_publisher_faults_and_reset_waits_for_it_to_go():
    rig = moving_rig()
    rig.sup.scan.start()
    text = "the arm driver refused 3 joint_command sample(s) from another publisher"
    d = rig.tick(foreign_command=text)
    assert d.reaction is Reaction.FAULT and Rule.FOREIGN_COMMAND in d.reasons
    assert any(e.rule is Rule.FOREIGN_COMMAND and e.detail == text for e in d.events)
    assert rig.sup.scan.state is ScanState.FAULT
    with pytest.raises(ResetRefused, match="foreign_command"):
        rig.sup.reset(rig.now)
    ds = rig.run(60)  # the report is gone: brake to rest, then the reset is accepted
    assert all(d.reaction is Reaction.FAULT and not d.resync_follower for d in ds)
    assert rig.sup.status().latched.rule is Rule.FOREIGN_COMMAND
    assert rig.sup.reset(rig.now).rule is Rule.RESET
    rig.check()


def test_estop_brakes_at_once_harder_than_a_hold_and_latches():
    hold_rig, brake_rig = moving_rig(), moving_rig()  # identical, deterministic histories
    hold_rig.fresh_joint = False
    hold_rig.run(3)  # ages 10, 20, 30 ms: still passing
    brake_rig.run(3)
    start = brake_rig.commands[-1]
    holds = hold_rig.run(30)
    assert holds[0].reaction is Reaction.HOLD
    brakes = [brake_rig.tick(estop=True)] + brake_rig.run(30)
    first = brakes[0]
    assert first.reaction is Reaction.BRAKE and Rule.ESTOP in first.reasons
    assert any(e.rule is Rule.ESTOP and e.reaction is Reaction.BRAKE for e in first.events)
    assert np.abs(first.command.dq).sum() < np.abs(start.dq).sum()  # decelerating this very tick
    assert all(d.reaction is Reaction.BRAKE for d in brakes)  # latched
    assert ticks_to_rest(brakes) <= ticks_to_rest(holds)
    travel = [np.abs(r.commands[-1].q - start.q).sum() for r in (brake_rig, hold_rig)]
    assert travel[0] < travel[1], travel  # the brake stops shorter
    assert brake_rig.sup.scan.state is ScanState.FAULT
    hold_rig.check()
    brake_rig.check()


@pytest.mark.parametrize("corrupt, rule", [
    (lambda p, last: dataclasses.replace(p, q=last.q + 0.02), Rule.COMMAND_DISCONTINUITY),
    (lambda p, last: dataclasses.replace(p, dq=p.dq + 0.5), Rule.COMMAND_ACCELERATION),
    (lambda p, last: dataclasses.replace(p, dq=np.full(7, 3.0)), Rule.COMMAND_VELOCITY),
    (lambda p, last: dataclasses.replace(p, ddq=np.full(7, 12.0)), Rule.COMMAND_ACCELERATION),
    (lambda p, last: dataclasses.replace(p, q=np.where(np.arange(7) == 3, -0.1, p.q)), Rule.COMMAND_POSITION),
    (lambda p, last: dataclasses.replace(p, dq=np.full(7, np.nan)), Rule.COMMAND_INVALID),
    (lambda p, last: dataclasses.replace(p, tcp_twist=np.ones(3)), Rule.COMMAND_INVALID),
])
def test_out_of_limit_proposal_is_rejected_and_held(corrupt, rule):
    rig = moving_rig()
    last = rig.sup.last_command
    d = rig.tick(proposed=corrupt(rig.propose(), last))
    assert d.reaction is Reaction.HOLD and rule in d.reasons and d.resync_follower
    assert any(e.rule is rule and e.reaction is Reaction.HOLD for e in d.events)
    assert rig.tick().reaction is Reaction.PASS  # the next good proposal passes again
    rig.run(10)
    rig.check()


def seeded(dt: float = DT, q: np.ndarray = Q0) -> Supervisor:
    """A supervisor seeded at rest at ``q`` (tick 1, fresh joint state, drivers alive)."""
    sup = Supervisor(SafetyConfig(), dt)
    assert sup.on_tick(TickInputs(DT_NS, DT_NS, q, np.zeros(7), alive=ALIVE)).command is not None
    return sup


def at_rest_tick(sup: Supervisor, k: int, proposed: ProposedCommand) -> TickDecision:
    now = (k + 1) * DT_NS
    return sup.on_tick(TickInputs(now, now, sup.last_command.q, np.zeros(7), alive=ALIVE, proposed=proposed))


def test_jerk_rule_at_a_1khz_supervisor():
    """At 100 Hz the acceleration limit already bounds the jerk (20 rad/s² in 10 ms); at 1 kHz it
    does not: 8 rad/s² from rest in 1 ms is 8000 rad/s³."""
    sup = seeded(dt=0.001)
    ddq = np.where(np.arange(7) == 0, 8.0, 0.0)
    d = at_rest_tick(sup, 1, ProposedCommand(Q0, np.zeros(7), ddq, KIN.fk(Q0)[:3, 3], np.zeros(6)))
    assert d.reaction is Reaction.HOLD and d.reasons == (Rule.COMMAND_JERK,)
    assert any(e.rule is Rule.COMMAND_JERK and "joint 1" in e.detail for e in d.events)
    ok = at_rest_tick(sup, 2, ProposedCommand(Q0, np.zeros(7), ddq / 2, KIN.fk(Q0)[:3, 3], np.zeros(6)))
    assert ok.reaction is Reaction.PASS  # 4000 rad/s³


def test_margin_band_may_only_be_left():
    q_band = Q0.copy()
    q_band[0] = fr3.Q_MAX[0] - 0.02  # started inside the 0.05 rad margin band
    sup = seeded(q=q_band)
    dq = np.where(np.arange(7) == 0, 0.01, 0.0)  # one step deeper into the band
    q = q_band + 0.5 * dq * DT
    d = at_rest_tick(sup, 1, ProposedCommand(q, dq, dq / DT, KIN.fk(q)[:3, 3], np.zeros(6)))
    assert d.reaction is Reaction.HOLD and Rule.COMMAND_POSITION in d.reasons
    assert "margin" in next(e.detail for e in d.events if e.rule is Rule.COMMAND_POSITION)
    follower = JointFollower(DT, fr3.ScaledLimits(0.5, 0.05))
    follower.reset(sup.last_command.q)
    for k in range(2, 4):  # back toward the interior: accepted
        s = follower.step(Q0)
        p = ProposedCommand(s.q, s.dq, s.ddq, KIN.fk(s.q)[:3, 3], KIN.jacobian(s.q) @ s.dq)
        assert at_rest_tick(sup, k, p).reaction is Reaction.PASS
    assert sup.last_command.q[0] < q_band[0]


def test_a_command_that_could_not_stop_inside_the_limits_is_rejected():
    """Accelerating joint 5 toward its upper limit: proposals are accepted while a stop from them
    stays inside, then refused (COMMAND_STOPPING) well before the margin band is reached."""
    q = Q0.copy()
    q[4] = fr3.Q_MAX[4] - 0.4
    sup = seeded(q=q)
    dq, ddq = np.zeros(7), np.zeros(7)
    for k in range(1, 60):
        new_ddq = np.where(np.arange(7) == 4, 9.0, 0.0)
        new_dq = dq + 0.5 * (ddq + new_ddq) * DT
        new_q = q + 0.5 * (dq + new_dq) * DT
        d = at_rest_tick(sup, k, ProposedCommand(new_q, new_dq, new_ddq, KIN.fk(new_q)[:3, 3], np.zeros(6)))
        if d.reaction is not Reaction.PASS:
            break
        q, dq, ddq = new_q, new_dq, new_ddq
    assert d.reasons == (Rule.COMMAND_STOPPING,) and k > 5
    assert q[4] < fr3.Q_MAX[4] - 0.05  # still outside the margin band when refused
    stops = [d] + [at_rest_tick(sup, k + i, None) for i in range(1, 40)]
    cmds = [x.command for x in stops]
    assert_within_limits(cmds, before=JointCommand(q, dq, ddq))
    assert cmds[-1].q[4] <= fr3.Q_MAX[4] and not cmds[-1].dq.any()


def test_repeated_rejections_escalate_to_a_fault():
    cfg = from_dict(SafetyConfig, {"joint": {"reject_fault_ticks": 5}})
    rig = moving_rig(cfg=cfg)
    ds = [rig.tick(proposed=dataclasses.replace(rig.propose(), dq=np.full(7, 3.0))) for _ in range(6)]
    assert [d.reaction for d in ds[:4]] == [Reaction.HOLD] * 4
    assert ds[4].reaction is Reaction.FAULT and Rule.COMMAND_REJECTED_REPEATEDLY in ds[4].reasons
    rig.run(20)
    rig.check()


@pytest.mark.parametrize("twist, rule, reaction", [
    ([0.07, 0, 0, 0, 0, 0], Rule.TCP_SPEED, Reaction.HOLD),
    ([0.04, 0.03, 0.0, 0, 0, 0], None, Reaction.PASS),  # 0.05 m/s: at the cap
    ([0.05, 0.0, 0.02, 0, 0, 0], None, Reaction.PASS),  # 0.054 m/s: within the tolerance
    ([0, 0, 0, 0.0, 0.7, 0.0], Rule.TCP_ANGULAR_SPEED, Reaction.HOLD),
])
def test_tcp_speed_cap(twist, rule, reaction):
    rig = moving_rig()
    p = dataclasses.replace(rig.propose(), tcp_twist=np.array(twist, dtype=float))
    d = rig.tick(proposed=p)
    assert d.reaction is reaction
    if rule is not None:
        assert rule in d.reasons and any(e.rule is rule for e in d.events)
    rig.run(5)
    rig.check()


def test_tcp_speed_cap_catches_a_fast_follower():
    """A follower told to track a setpoint moving at 3× the cap is held, never passed through."""
    rig = Rig(tcp_speed=0.15, goal_offset=(0.05, 0.0, 0.0))
    ds = rig.run(40)
    assert Rule.TCP_SPEED in rig.rules()
    for d, c in zip(ds, rig.commands[1:]):
        if d.reaction is Reaction.PASS:
            assert np.linalg.norm((KIN.jacobian(c.q) @ c.dq)[:3]) <= 0.06 + 1e-9
    rig.check()


def test_latched_fault_is_cleared_only_by_reset():
    rig = moving_rig()
    rig.sup.scan.start()
    rig.sup.scan.approached()
    rig.sup.set_workspace(WorkspaceFrame(KIN.fk(Q0)[:3, 3]))
    with pytest.raises(ResetRefused, match="nothing to reset"):
        rig.reset()
    rig.tick(contact=True)
    with pytest.raises(ResetRefused, match="contact"):
        rig.reset()
    rig.tick()
    with pytest.raises(ResetRefused, match="braking"):
        rig.reset()
    ds = rig.run(40)
    assert all(d.reaction is Reaction.FAULT for d in ds)  # the cause is gone: still latched
    assert rig.sup.status().latched.rule is Rule.CONTACT
    event = rig.reset()
    assert event.rule is Rule.RESET and "contact" in event.detail
    assert rig.sup.scan.state is ScanState.RETRACT and rig.sup.scan.latched_fault is None
    d = rig.tick()
    assert d.reaction is Reaction.PASS and d.resync_follower  # re-seeded from the measured state
    np.testing.assert_array_equal(d.command.q, rig.commands[-2].q)
    assert rig.tick().reaction is Reaction.PASS
    rig.sup.scan.retracted()
    assert rig.sup.status().scan_state is ScanState.IDLE
    rig.check()


def test_external_faults_latch_and_brake():
    rig = moving_rig()
    event = rig.sup.fault("policy", "raised ValueError", rig.now)
    assert event.rule is Rule.EXTERNAL_FAULT and rig.sup.scan.state is ScanState.FAULT
    assert rig.tick().reaction is Reaction.FAULT
    other = moving_rig()
    other.sup.scan.fault("recorder", "disk full", other.now)  # raised on the state machine directly
    d = other.tick()
    assert d.reaction is Reaction.FAULT and Rule.EXTERNAL_FAULT in d.reasons
    assert "disk full" in next(e.detail for e in d.events if e.rule is Rule.EXTERNAL_FAULT)
    rig.run(20)
    other.run(20)
    rig.check()
    other.check()


def test_garbage_tick_stamps_are_a_programming_error():
    sup = Supervisor(SafetyConfig(), DT)
    with pytest.raises(TypeError, match="now_ns"):
        sup.on_tick(TickInputs(now_ns=1.5))
    with pytest.raises(TypeError, match="joint_state_stamp_ns"):
        sup.on_tick(TickInputs(now_ns=1, joint_state_stamp_ns=float("nan")))
    with pytest.raises(ValueError, match="dt"):
        Supervisor(SafetyConfig(), 0.5)


# ----------------------------------------------------------------------------- state machine

def test_scan_state_machine_happy_path_and_fault_history():
    sm = ScanStateMachine()
    sm.start()
    sm.approached()
    assert sm.state is ScanState.SCANNING
    sm.finished("success")
    assert sm.state is ScanState.DONE and sm.finish_reason == "success"
    sm.retract()
    sm.retracted()
    assert sm.state is ScanState.IDLE
    sm.start()
    sm.fault("contact", "scanner touched tooth 26", 5)
    sm.fault("liveliness_lost", "scanner", 6)
    assert sm.latched_fault.reason == "contact" and len(sm.fault_history) == 2
    assert sm.reset() is ScanState.RETRACT
    sm.retracted()
    sm.fault("estop", "", 7)
    assert sm.reset() is ScanState.IDLE  # nothing was in the mouth


@pytest.mark.parametrize("moves, bad", [
    ([], "approached"), ([], "finished"), ([], "retracted"), ([], "reset"), ([], "retract"),
    (["start"], "start"), (["start"], "retracted"), (["start", "approached"], "start"),
    (["start", "approached"], "approached"), (["start", "approached"], "retract"),
    (["start", "approached", "finished"], "start"), (["start", "approached", "finished"], "finished"),
    (["fault"], "start"), (["fault"], "retracted"), (["fault"], "finished"),
])
def test_illegal_transitions_are_refused(moves, bad):
    sm = ScanStateMachine()
    for m in moves:
        getattr(sm, m)(*(("why",) if m in ("finished", "fault") else ()))
    before = sm.state
    with pytest.raises(IllegalTransition, match=f"{bad}\\(\\) is not allowed in state '{before.value}'"):
        getattr(sm, bad)(*(("why",) if bad == "finished" else ()))
    assert sm.state is before


# ----------------------------------------------------------------------------- randomized garbage

_GARBAGE = st.sampled_from(["good", "noise", "big", "nan", "inf", "shape", "none", "stale_copy"])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(_GARBAGE, st.floats(1e-6, 2.0),
                          st.sampled_from([0, 0, 0, 0, 0, 0, 20, 45, 150, -5, None]),
                          st.sampled_from([0, 0, 0, 200, None]), st.integers(0, 99), st.integers(0, 99),
                          st.integers(0, 2 ** 31)),
                min_size=20, max_size=60))
def test_random_garbage_never_yields_a_command_outside_the_limits(steps):
    rig = Rig()
    rig.fresh_joint = rig.fresh_depth = False
    for kind, scale, js_age, depth_age, alive, dice, seed in steps:
        rng = np.random.default_rng(seed)
        p = rig.propose()
        if kind == "noise":
            p = dataclasses.replace(p, q=p.q + rng.normal(0, scale * 1e-3, 7),
                                    dq=p.dq + rng.normal(0, scale * 0.1, 7), ddq=p.ddq + rng.normal(0, scale, 7))
        elif kind == "big":
            p = dataclasses.replace(p, q=rng.uniform(-4, 5, 7), dq=rng.normal(0, 3 * scale, 7),
                                    ddq=rng.normal(0, 20 * scale, 7), tcp_twist=rng.normal(0, scale, 6))
        elif kind in ("nan", "inf"):
            bad = np.where(rng.random(7) < 0.5, np.nan if kind == "nan" else np.inf, 0.0)
            p = dataclasses.replace(p, dq=p.dq + bad)
        elif kind == "shape":
            p = dataclasses.replace(p, q=p.q[:5], tcp_position="x")
        elif kind == "none":
            p = None
        elif kind == "stale_copy" and rig.commands:
            c = rig.commands[max(0, len(rig.commands) - 5)]
            p = dataclasses.replace(p, q=c.q, dq=c.dq, ddq=c.ddq)
        rig.alive = {"fr3_driver": True, "scanner_driver": alive > 2}
        js = None if js_age is None else rig.now + DT_NS - js_age * MS
        depth = None if depth_age is None else rig.now + DT_NS - depth_age * MS
        q_meas = rng.normal(0, 1, 7) if dice in (20, 21) else rig.q_meas
        try:
            if dice < 10:
                rig.reset()
            elif dice < 13:
                rig.sup.scan.start()
            elif dice < 16:
                rig.sup.scan.approached()
                rig.sup.set_workspace(WorkspaceFrame(KIN.fk(Q0)[:3, 3]))
        except (ResetRefused, IllegalTransition):
            pass
        rig.tick(proposed=p, joint_state_stamp_ns=js, depth_stamp_ns=depth, q_meas=q_meas,
                 contact=dice == 97, estop=dice == 98)
    assert rig.commands
    rig.check()
    for d in rig.decisions:
        assert all(isinstance(r, Rule) for r in d.reasons)
        assert d.command is not None or d.reaction is not Reaction.PASS
    assert all(isinstance(e.stamp_ns, int) and e.detail for e in rig.events)
