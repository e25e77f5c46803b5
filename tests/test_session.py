"""ScanSession driven in lockstep against the simulated scanner, a generated jaw and the FR3 model.

Lockstep here: each step renders the frame at the arm's joint state, the session decides, and
the arm is then *set to the IK solution* of the target (``Kinematics.solve_ik`` from the current
joints), stamped one 20 Hz period later. The simulated clock advances in 50 ms ticks until the
:class:`DecisionGate` opens, exactly as every loop must ask it.
"""

import numpy as np
import pytest

from oralscan.policy_models.export import export_random_policy
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.observation import DepthError, DepthFrame
from oralscan.runtime.policy import OnnxPolicy, Policy
from oralscan.runtime.pose_history import JointHistoryConfig, JointStateHistory
from oralscan.runtime.session import (DecisionGate, GateConfig, GateState, ScanSession, SessionConfig,
                                      SessionError, so3_exp)
from oralscan.runtime.workspace import WorkspaceConfig
from oralscan.sim_twin.jaws.generator import generate_jaw
from oralscan.sim_twin.scanner import SimScanner, SimScannerConfig

PERIOD_NS = 50_000_000
Q_SEED = np.array([0.366, 0.52, 0.305, -2.025, -1.093, 1.115, -0.455])
JAW_AT = np.array([0.45, 0.0, 0.2])


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    jaw = generate_jaw(0, "lower")
    scanner = SimScanner(SimScannerConfig(noise=False))
    scanner.set_mesh(jaw.vertices + JAW_AT, jaw.faces)
    kin = Kinematics()
    ws = WorkspaceConfig(centre=tuple(float(c) for c in jaw.dental_centre + JAW_AT))
    # start with the scanpoint on the first molar's cusp, looking straight down (world -z)
    T0 = np.eye(4)
    T0[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T0[:3, 3] = jaw.landmarks["mb_cusp_36"] + JAW_AT
    ik = kin.solve_ik(Q_SEED, T0, max_iters=300)
    assert ik.ok
    policy_path = export_random_policy(tmp_path_factory.mktemp("pol") / "random.onnx", seed=0)
    return dict(scanner=scanner, kin=kin, ws=ws, q0=ik.q, policy=OnnxPolicy(policy_path), T0=T0)


def start(world, cfg=SessionConfig(), policy=None, q0=None, success_fn=None):
    session = ScanSession(policy or world["policy"], world["kin"], cfg)
    session.reset(world["ws"], success_fn=success_fn)
    history = JointStateHistory(JointHistoryConfig(max_gap=0.2))
    q = world["q0"] if q0 is None else q0
    history.push(0, q, np.zeros(7))
    return session, history, q


def frame_at(world, q, stamp_ns):
    depth = world["scanner"].render(world["kin"].fk(q, "scanner"))
    return DepthFrame(stamp_ns, depth, world["scanner"].K)


def inside_workspace(ws, p):
    rel = p - ws.centre_array
    return bool(np.all(rel >= np.array(ws.box_lo) - 1e-12) and np.all(rel <= np.array(ws.box_hi) + 1e-12)
                and np.linalg.norm(rel) <= ws.d_out + 1e-12)


def test_random_onnx_policy_drives_50_lockstep_steps(world):
    session, history, q = start(world)
    gate = DecisionGate(GateConfig())
    kin, ws = world["kin"], world["ws"]
    now, records, waits = 0, [], 0
    while len(records) < 50:
        while not gate.ready(now, session.tcp_pose(q), session.target):
            now += PERIOD_NS  # the arm holds where IK left it; the clock runs on to max_wait
            history.push(now, q, np.zeros(7))
            waits += 1
        rec = session.step(frame_at(world, q, now), history)
        assert rec is not None
        gate.mark(now)
        records.append(rec)
        assert inside_workspace(ws, rec.T_target[:3, 3])
        ik = kin.solve_ik(q, rec.T_target, max_iters=50)
        now += PERIOD_NS
        history.push(now, ik.q, (ik.q - q) / (PERIOD_NS * 1e-9))
        q = ik.q
    assert session.termination is None and session.drops.total == 0 and session.invalid_actions == 0
    assert [r.step for r in records] == list(range(50))
    assert records[-1].n_occupied > records[0].n_occupied > 0 and records[-1].n_free > 0
    assert all(r.action_valid and r.proprio.shape == (21,) for r in records)
    # the applied motion is the scaled action composed in the TCP frame (before clamping)
    r = records[10]
    expect = np.eye(4)
    expect[:3, :3] = so3_exp(np.clip(r.action_raw[3:], -1, 1) * 0.04)
    expect[:3, 3] = np.clip(r.action_raw[:3], -1, 1) * 0.01
    assert np.allclose(r.T_target_unclamped, r.T_world_tcp @ expect)
    assert len(session.memory.cloud()) > 1000


def test_targets_are_clamped_to_box_and_ball(world):
    class Push(Policy):
        def reset(self):
            pass

        def act(self, memory, proprio):
            return np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])

    ws = WorkspaceConfig(centre=world["ws"].centre, box_lo=(-0.003, -0.003, -0.003), box_hi=(0.004, 0.004, 0.004),
                         d_out=0.005)
    session = ScanSession(Push(), world["kin"])
    session.reset(ws)
    history = JointStateHistory()
    history.push(0, world["q0"], np.zeros(7))
    rec = session.step(frame_at(world, world["q0"], 0), history)
    assert rec.clamped_by_ball and inside_workspace(ws, rec.T_target[:3, 3])
    assert np.isclose(np.linalg.norm(rec.T_target[:3, 3] - ws.centre_array), 0.005)


def test_terminations(world):
    # horizon
    session, history, q = start(world, SessionConfig(horizon=3))
    for k in range(3):
        history.push((k + 1) * PERIOD_NS, q, np.zeros(7))
        rec = session.step(frame_at(world, q, (k + 1) * PERIOD_NS), history)
    assert rec.termination == "horizon" and session.done
    with pytest.raises(SessionError, match="ended"):
        session.step(frame_at(world, q, 9 * PERIOD_NS), history)
    # success from a tracker callback
    session, history, q = start(world, success_fn=lambda mem: mem.n_occupied > 0)
    assert session.step(frame_at(world, q, 0), history).termination == "success"
    # far: the scanner looks away from the jaw, nothing is ever measured
    T = world["T0"].copy()
    T[:3, :3] = np.diag([1.0, 1.0, 1.0])  # looking up
    T[:3, 3] += [0.0, 0.0, 0.03]
    ik = world["kin"].solve_ik(world["q0"], T, max_iters=300)
    session, history, q = start(world, SessionConfig(far_patience=3), q0=ik.q)
    ends = []
    for k in range(3):
        history.push((k + 1) * PERIOD_NS, q, np.zeros(7))
        rec = session.step(frame_at(world, q, (k + 1) * PERIOD_NS), history)
        ends.append(rec.termination)
    assert ends == [None, None, "far"] and np.isinf(rec.nearest_occupied)
    # reset starts over
    session.reset(world["ws"])
    assert not session.done and session.steps == 0 and session.memory.n_occupied == 0


def snapshot(session):
    return (session.memory.states().copy(), session.steps, None if session.target is None else session.target.copy(),
            len(session.memory.cloud()))


def same(a, b):
    return (np.array_equal(a[0], b[0]) and a[1] == b[1] and a[3] == b[3]
            and ((a[2] is None and b[2] is None) or np.array_equal(a[2], b[2])))


def test_bad_inputs_raise_or_drop_and_leave_the_session_unchanged(world):
    session, history, q = start(world, SessionConfig())
    for k in range(1, 4):
        history.push(k * PERIOD_NS, q, np.zeros(7))
    assert session.step(frame_at(world, q, PERIOD_NS), history) is not None
    before = snapshot(session)
    good = frame_at(world, q, 2 * PERIOD_NS)
    bad_frames = [
        DepthFrame(good.stamp_ns, good.depth[:, :100], good.K),
        DepthFrame(good.stamp_ns, good.depth.astype(np.float64), good.K),
        DepthFrame(good.stamp_ns, np.where(np.isnan(good.depth), np.inf, good.depth).astype(np.float32), good.K),
        DepthFrame(good.stamp_ns, -np.nan_to_num(good.depth) - 0.001, good.K),
        DepthFrame(good.stamp_ns, good.depth, np.zeros((3, 3))),
    ]
    for f in bad_frames:
        with pytest.raises(DepthError):
            session.step(f, history)
        assert same(before, snapshot(session))
    drops = [
        (DepthFrame(-PERIOD_NS, good.depth, good.K), "stale"),
        (DepthFrame(10 * PERIOD_NS, good.depth, good.K), "future"),
        (DepthFrame(PERIOD_NS, good.depth, good.K), "out_of_order"),
    ]
    for f, reason in drops:
        assert session.step(f, history) is None
        assert session.drops[reason] == 1 and same(before, snapshot(session))
    gappy = JointStateHistory(JointHistoryConfig(max_gap=0.02))
    gappy.push(0, q, np.zeros(7))
    gappy.push(5 * PERIOD_NS, q, np.zeros(7))
    assert session.step(DepthFrame(2 * PERIOD_NS, good.depth, good.K), gappy) is None
    assert session.drops.as_dict() == {"stale": 1, "future": 1, "out_of_order": 1, "gap": 1}
    assert same(before, snapshot(session))
    assert session.step(good, history) is not None  # and the session goes on


def test_non_finite_action_holds_the_pose(world):
    class Broken(Policy):
        def reset(self):
            pass

        def act(self, memory, proprio):
            return np.array([np.nan, 0, 0, 0, 0, 0])

    session, history, q = start(world, policy=Broken())
    rec = session.step(frame_at(world, q, 0), history)
    assert not rec.action_valid and session.invalid_actions == 1
    assert np.allclose(rec.T_target, rec.T_world_tcp) and np.all(rec.action_scaled == 0)


def test_step_before_reset_is_an_error(world):
    session = ScanSession(world["policy"], world["kin"])
    with pytest.raises(SessionError, match="reset"):
        session.step(frame_at(world, world["q0"], 0), JointStateHistory())


def test_decision_gate_rule():
    gate = DecisionGate(GateConfig(min_period=0.05, max_wait=0.3, pos_tol=0.001, rot_tol=0.01))
    T = np.eye(4)
    far = np.eye(4)
    far[0, 3] = 0.01
    assert gate.check(0, T, None) is GateState.FIRST
    gate.mark(0)
    ms = 1_000_000
    assert gate.check(10 * ms, T, T) is GateState.WAIT_PERIOD  # never faster than 20 Hz
    assert gate.check(50 * ms, T, T) is GateState.REACHED
    assert gate.check(50 * ms, T, far) is GateState.WAIT_MOTION
    assert gate.check(299 * ms, T, far) is GateState.WAIT_MOTION
    assert gate.check(300 * ms, T, far) is GateState.TIMEOUT and gate.ready(300 * ms, T, far)
    rot = np.eye(4)
    rot[:3, :3] = so3_exp(np.array([0.0, 0.0, 0.02]))
    assert gate.check(60 * ms, T, rot) is GateState.WAIT_MOTION
    assert gate.check(60 * ms, T, far @ np.eye(4)) is GateState.WAIT_MOTION
    gate.reset()
    assert gate.ready(0, T, far)


def test_so3_exp():
    w = np.array([0.3, -0.2, 0.5])
    R = so3_exp(w)
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R @ w, w)  # the axis is fixed
    assert np.allclose(so3_exp(np.zeros(3)), np.eye(3))
