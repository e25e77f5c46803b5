"""Pinocchio kinematics of the FR3 + scanner: FK, Jacobian, DLS IK step and solver."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from oralscan.drivers.fr3 import description as d
from oralscan.drivers.fr3 import limits as L
from oralscan.runtime.kinematics import Kinematics

Q_SCAN = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])  # a scanning-like posture


@pytest.fixture(scope="module")
def kin():
    return Kinematics()


def test_fk_frames_compose_with_the_mount(kin):
    q = Q_SCAN + 0.1
    T_f, T_s, T_t = kin.fk(q, "flange"), kin.fk(q, "scanner"), kin.fk(q)
    np.testing.assert_allclose(T_s, T_f @ d.T_flange_scanner(), atol=1e-12)
    np.testing.assert_allclose(T_t, T_s @ d.T_scanner_tcp(), atol=1e-12)
    np.testing.assert_allclose(kin.fk(np.zeros(7), "flange")[:3, 3], [0.088, 0.0, 0.926], atol=1e-12)


def test_mount_overrides(kin):
    T_fs = np.eye(4)
    T_fs[:3, 3] = [0.0, 0.02, 0.15]
    T_st = np.eye(4)
    T_st[2, 3] = 0.02
    q = Q_SCAN
    k1 = Kinematics(T_flange_scanner=T_fs)
    np.testing.assert_allclose(k1.fk(q), kin.fk(q, "flange") @ T_fs @ d.T_scanner_tcp(), atol=1e-12)
    k2 = Kinematics(d.render_urdf(), T_flange_scanner=T_fs, T_scanner_tcp=T_st)
    np.testing.assert_allclose(k2.fk(q), kin.fk(q, "flange") @ T_fs @ T_st, atol=1e-12)
    np.testing.assert_allclose(k2.T_flange_scanner, T_fs, atol=1e-12)
    np.testing.assert_allclose(k2.jacobian(q)[:, 0], np.cross([0, 0, 1], k2.fk(q)[:3, 3]).tolist() + [0, 0, 1],
                               atol=1e-12)  # joint 1 spins about base z


def test_jacobian_is_local_world_aligned(kin):
    q = Q_SCAN + np.array([0.2, 0.1, -0.3, 0.2, 0.5, -0.2, 0.3])
    J = kin.jacobian(q, "tcp")
    assert J.shape == (6, 7)
    eps = 1e-6
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = eps
        Tp, Tm = kin.fk(q + dq), kin.fk(q - dq)
        np.testing.assert_allclose((Tp[:3, 3] - Tm[:3, 3]) / (2 * eps), J[:3, i], atol=1e-7)
        omega = pin.log3(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * eps)
        np.testing.assert_allclose(omega, J[3:, i], atol=1e-7)


def test_ik_reaches_500_random_targets(kin):
    rng = np.random.default_rng(1)
    failures = []
    for i in range(500):
        q_true = np.clip(Q_SCAN + rng.uniform(-0.5, 0.5, 7), L.Q_MIN + 0.05, L.Q_MAX - 0.05)
        target = kin.fk(q_true)
        seed = q_true + rng.normal(0.0, 0.1, 7)
        q, ok, err = kin.solve_ik(seed, target, tol_pos=1e-4, tol_rot=1e-3, max_iters=100)
        if not ok:
            failures.append((i, err))
        assert np.all(q >= L.Q_MIN) and np.all(q <= L.Q_MAX)
        np.testing.assert_allclose(kin.pose_error(q, target), err)
    assert not failures, failures[:5]


def test_ik_step_moves_toward_target_and_is_bounded(kin):
    target = kin.fk(Q_SCAN + 0.05)
    q = Q_SCAN.copy()
    for _ in range(5):
        q_next = kin.ik_step(q, target, max_step=0.01)
        assert np.abs(q_next - q).max() <= 0.01 + 1e-15
        assert kin.pose_error(q_next, target)[0] < kin.pose_error(q, target)[0]
        q = q_next


@pytest.mark.parametrize("q_sing", [
    np.array([0.0, 0.0, 0.0, -0.16, 0.0, np.pi, 0.0]),      # elbow stretched, shoulder and wrist aligned
    np.array([0.3, 0.5, -0.2, -0.155, 0.0, 2.0, 0.5]),     # elbow stretched (joint 4 at its limit)
    np.array([0.0, -0.3, 0.0, -2.2, 0.0, np.pi, 0.785]),   # wrist aligned (joints 5 and 7)
])
def test_ik_near_singularity_stays_bounded_and_inside_limits(kin, q_sing):
    # a target the arm cannot reach exactly: 0.5 m further out and rotated
    T = kin.fk(q_sing)
    target = T.copy()
    target[:3, 3] += T[:3, :3] @ np.array([0.3, 0.3, 0.3])
    target[:3, :3] = T[:3, :3] @ pin.exp3(np.array([0.0, 0.4, 0.0]))
    q = q_sing
    for _ in range(200):
        q_next = kin.ik_step(q, target, damping=0.01, max_step=0.05)
        assert np.all(np.isfinite(q_next))
        assert np.abs(q_next - q).max() <= 0.05 + 1e-12
        assert np.all(q_next >= L.Q_MIN) and np.all(q_next <= L.Q_MAX)
        q = q_next


@pytest.mark.parametrize("call", [
    lambda k: k.fk(np.zeros(6)),
    lambda k: k.fk(np.full(7, np.nan)),
    lambda k: k.fk(np.zeros(7), frame="camera"),
    lambda k: k.jacobian(np.zeros((7, 1))),
    lambda k: k.ik_step(np.zeros(7), np.eye(3)),
    lambda k: k.ik_step(np.zeros(7), np.full((4, 4), np.nan)),
    lambda k: k.ik_step(np.zeros(7), 2 * np.eye(4)),
    lambda k: k.ik_step(np.zeros(7), np.eye(4), damping=np.nan),
    lambda k: k.ik_step(np.zeros(7), np.eye(4), max_step=0.0),
    lambda k: k.solve_ik(np.zeros(7), np.eye(4), max_iters=0),
    lambda k: Kinematics(T_flange_scanner=np.zeros((3, 3))),
    lambda k: Kinematics("/nonexistent/fr3.urdf"),
])
def test_bad_inputs_raise_value_error(kin, call):
    with pytest.raises(ValueError):
        call(kin)


def test_error_names_the_argument(kin):
    with pytest.raises(ValueError, match="T_base_target"):
        kin.ik_step(Q_SCAN, np.full((4, 4), np.inf))
    with pytest.raises(ValueError, match="q0"):
        kin.solve_ik(np.full(7, np.nan), np.eye(4))


def test_bounded_ik_step_fixes_joints_at_their_bounds_and_moves_with_the_others(kin):
    """Joints 6 and 7 start at their bounds: every bounded step stays inside, and position-first
    steps (small rotation weight) still carry the TCP 2 cm up; clipping a plain step does not."""
    lo, hi = L.Q_MIN + 0.06, L.Q_MAX - 0.06
    q0 = np.array([0.43743, 1.22619, -0.60358, -0.47075, -0.05373, lo[5], lo[6]])
    T = kin.fk(q0)
    T[:3, 3] += [0.0, 0.0, 0.02]
    qa, qb = q0.copy(), q0.copy()
    for _ in range(400):
        qa = np.clip(kin.ik_step(qa, T), lo, hi)
        qb = kin.ik_step(qb, T, bounds=(lo, hi), rotation_weight=0.01)
        assert np.all(qb >= lo - 1e-12) and np.all(qb <= hi + 1e-12)
    assert kin.pose_error(qb, T)[0] < 1e-4
    assert kin.pose_error(qa, T)[0] > 1e-3


def test_bounded_ik_step_never_moves_a_joint_further_out(kin):
    q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])
    lo, hi = (L.Q_MIN + 0.06).copy(), L.Q_MAX - 0.06
    lo[5] = q[5] + 0.02  # joint 6 starts below its bound
    T = kin.fk(q)
    T[:3, 3] += [0.0, 0.0, 0.04]
    for _ in range(100):
        q_next = kin.ik_step(q, T, bounds=(lo, hi))
        assert q_next[5] >= q[5] - 1e-12
        q = q_next



def test_joint_offsets_make_the_model_of_the_measured_joints(kin):
    """Encoder offsets b (measured − true): FK, Jacobian and IK take measured joints, so fk(q)
    is the plain model's FK at q − b, and IK answers with the angles the encoders will read."""
    b = np.array([1e-3, -2e-3, 0.5e-3, 1e-3, -1e-3, 2e-3, -0.7e-3])
    kb = Kinematics(joint_offsets=b)
    rng = np.random.default_rng(4)
    for _ in range(10):
        q = rng.uniform(0.8 * kin.q_min, 0.8 * kin.q_max)
        for frame in ("tcp", "scanner", "flange", "fr3_link4"):
            np.testing.assert_allclose(kb.fk(q, frame), kin.fk(q - b, frame), atol=1e-12)
        np.testing.assert_allclose(kb.jacobian(q), kin.jacobian(q - b), atol=1e-12)
    q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.8])
    target = kin.fk(q0 + np.array([0.05, 0.05, -0.05, 0.1, 0.05, -0.05, 0.1]))
    res = kb.solve_ik(q0, target, tol_pos=1e-7, tol_rot=1e-6)
    assert res.ok
    np.testing.assert_allclose(kin.fk(res.q - b), target, atol=1e-6)
    np.testing.assert_array_equal(kb.q_min, kin.q_min)          # limits stay the encoders'


@pytest.mark.parametrize("bad", [np.full(7, 0.2), np.full(6, 1e-3), np.r_[np.nan, np.zeros(6)]])
def test_bad_joint_offsets_are_refused(bad):
    with pytest.raises(ValueError, match="joint_offsets"):
        Kinematics(joint_offsets=bad)
