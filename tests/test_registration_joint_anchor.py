"""The scan-end joint-bias anchor (PoseCorrector.anchor with the runtime's FK and the frames' joints)."""

from __future__ import annotations

import numpy as np
import pytest

from oralscan.drivers.transforms import make_pose, so3_exp
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.registration import PoseCorrector, RegistrationConfig

Q_HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
"""(7,) rad a scanning posture of the FR3."""

TRUE_BIAS = np.array([0.0, -0.001, 0.001, 0.001, -0.001, 0.001, -0.001])
"""(7,) rad measured − true joints (joint 1 at 0: its bias is a rigid turn of the world about the
base axis, which no scan can tell from the model's placement)."""


@pytest.fixture(scope="module")
def kin() -> Kinematics:
    return Kinematics()


def _data(kin: Kinematics, bias: np.ndarray, n: int = 40, seed: int = 3, drift: float = 0.0):
    """Kinematic poses K_i = FK(q_i) at measured joints q_i = q_true_i + bias, and the model-frame
    poses M_i = P⁻¹ · (true pose, drifting by ``drift`` m/s along x) · noise (10 µm, 0.1 mrad)
    a registration would find; frames 0.2 s apart."""
    rng = np.random.default_rng(seed)
    P = make_pose(so3_exp(np.array([0.002, -0.001, 0.003])), np.array([0.0008, -0.0005, 0.0003]))
    K, M, q, stamps = [], [], [], []
    for i in range(n):
        q_true = Q_HOME + rng.uniform(-0.25, 0.25, 7)
        q_meas = q_true + bias
        T_true = kin.fk(q_true, "scanner")
        T_true[:3, 3] += np.array([drift * 0.2 * i, 0.0, 0.0])
        noise = make_pose(so3_exp(rng.normal(0.0, 1e-4, 3)), rng.normal(0.0, 1e-5, 3))
        K.append(kin.fk(q_meas, "scanner"))
        M.append(np.linalg.inv(P) @ T_true @ noise)
        q.append(q_meas)
        stamps.append(200_000_000 * i)
    return K, M, q, stamps, P


def _corrector(K, M, q, stamps) -> PoseCorrector:
    corrector = PoseCorrector(RegistrationConfig(enabled=True))
    corrector.pairs = list(zip(K, M))
    corrector.pair_joints = list(q)
    corrector.pair_stamps = list(stamps)
    return corrector


def test_a_known_joint_bias_is_recovered_and_the_model_placed_in_world(kin):
    K, M, q, stamps, P = _data(kin, TRUE_BIAS)
    corrector = _corrector(K, M, q, stamps)
    est = corrector.anchor(lambda qq: kin.fk(qq, "scanner"))
    assert est is not None and est.model == "joint"
    assert est.residual < 3e-5 and est.constant_residual > 2.0 * est.residual
    # joints 2–6 to 0.1 mrad (of 1 mrad); joints 1 and 7 are not fitted (they are P and Z)
    np.testing.assert_allclose(est.joint_bias[1:6], TRUE_BIAS[1:6], atol=1e-4)
    assert est.joint_bias[0] == 0.0 and est.joint_bias[6] == 0.0
    assert np.all(est.joint_bias_sd[1:6] < 2e-4)                # well determined (prior sd 2 mrad)
    # the model lands where the scanner really was: P to 50 µm over the field of view
    T_true = [P @ Mi for Mi in M]
    x = np.array([[u, v, 0.0115, 1.0] for u in (-0.008, 0.0, 0.008) for v in (-0.0066, 0.0, 0.0066)])
    placed = np.array([(est.T_world_model @ Mi @ x.T)[:3] for Mi in M])
    truth = np.array([(T @ x.T)[:3] for T in T_true])
    assert np.sqrt(np.mean(np.square(placed - truth))) < 5e-5
    # without the joints (an older caller) the joint model is not tried
    corrector.pair_joints = [None] * len(K)
    est = corrector.anchor(lambda qq: kin.fk(qq, "scanner"))
    assert est is not None and est.model != "joint" and "joint_residual" not in corrector.anchor_fit


def test_perfect_poses_give_no_joint_correction(kin):
    K, M, q, stamps, P = _data(kin, np.zeros(7))
    corrector = _corrector(K, M, q, stamps)
    est = corrector.anchor(lambda qq: kin.fk(qq, "scanner"))
    assert est is not None and est.model == "placement"         # nothing explains more than P alone
    np.testing.assert_allclose(est.T_world_model, P, atol=1e-4)
    np.testing.assert_array_equal(est.T_camera_correction, np.eye(4))
    fit = corrector.anchor_fit
    assert fit["joint_residual"] > 0.5 * fit["constant_residual"]
    assert fit["noise_floor"] > 0.5 * fit["placement_residual"]  # the residual is the frames' own noise
    assert np.all(np.abs(fit["joint_bias"]) < 1e-4)             # b ≈ 0


def test_drift_is_not_taken_for_a_joint_bias(kin):
    K, M, q, stamps, _ = _data(kin, np.zeros(7), drift=1.5e-4)   # 1.2 mm over the 8 s
    corrector = _corrector(K, M, q, stamps)
    est = corrector.anchor(lambda qq: kin.fk(qq, "scanner"))
    assert est is not None and est.model == "placement+drift"   # the drift model, not a bias
    assert corrector.anchor_fit["constant_drift_residual"] < corrector.anchor_fit["joint_residual"]
    # the kinematic poses fall behind the drifting true ones: v = kinematic − registered = −1.5e-4 m/s
    np.testing.assert_allclose(est.drift[3:], [-1.5e-4, 0.0, 0.0], atol=2e-5)
