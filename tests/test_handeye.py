"""AX = XB solvers on synthetic pose pairs: exact and noisy recovery, degenerate motions refused.

Accuracy reached (12 views, all 66 view pairs, flange rotations ~20° rms, seeds 0–7): with camera
pose noise of 10 µm / 0.01° per view every method recovers X within 0.08 mm and 0.02°; with
0.1 mm / 0.05° within 0.42 mm and 0.15°. The bounds asserted below have about 2× margin.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from oralscan.calibration.handeye import (
    METHODS, HandEyeConfig, HandEyeDegenerateError, estimate_T_base_phantom, invert_pose,
    make_pose, matrix_from_quat_wxyz, pose_error, quat_wxyz_from_matrix, relative_motions, so3_exp, so3_log,
    solve_ax_xb, solve_hand_eye)

# nominal mount: scanner x = flange y, scanner y = flange z, scanner z = flange x, 0.2 m out
X_NOMINAL = make_pose(np.array([[0, 0, 1.0], [1, 0, 0], [0, 1, 0]]), np.array([0, 0, 0.20]))


def _rand_pose(rng, rot_scale, trans_scale):
    w = rng.normal(size=3)
    w *= rng.uniform(0, rot_scale) / np.linalg.norm(w)
    return make_pose(so3_exp(w), rng.normal(size=3) * trans_scale)


def _scene(seed, n_views=12):
    """True X, phantom pose P, flange poses F and exact scanner-in-phantom poses C."""
    rng = np.random.default_rng(seed)
    X = X_NOMINAL @ _rand_pose(rng, 0.08, 0.004)
    P = _rand_pose(rng, 3.0, 0.3)
    F = np.array([make_pose(so3_exp(rng.normal(size=3) * 0.35),
                            np.array([0.45, 0.0, 0.3]) + rng.normal(size=3) * 0.05)
                  for _ in range(n_views)])
    C = np.einsum("ij,njk,kl->nil", invert_pose(P), F, X)  # F_i X = P C_i
    return rng, X, P, F, C


def _perturb(rng, T, sigma_t, sigma_r):
    return T @ make_pose(so3_exp(rng.normal(size=3) * sigma_r), rng.normal(size=3) * sigma_t)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-3.1, 3.1), min_size=3, max_size=3))
def test_so3_log_exp_and_quaternion_round_trip(w):
    R = so3_exp(np.array(w))
    assert np.allclose(so3_exp(so3_log(R)), R, atol=1e-9)
    q = quat_wxyz_from_matrix(R)
    assert q[0] >= 0.0 and abs(np.linalg.norm(q) - 1.0) < 1e-12
    assert np.allclose(matrix_from_quat_wxyz(q), R, atol=1e-12)


def test_so3_log_near_pi():
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    R = so3_exp(axis * (math.pi - 1e-7))
    assert np.allclose(so3_exp(so3_log(R)), R, atol=1e-9)


def test_motion_order_is_A_X_equals_X_B():
    _, X, P, F, C = _scene(0)
    A, B, idx = relative_motions(F, C)
    assert len(idx) == 66
    assert np.allclose(np.einsum("nij,jk->nik", A, X), np.einsum("ij,njk->nik", X, B), atol=1e-12)
    # the other composition order (world-side motions F_j inv(F_i)) does not satisfy AX = XB
    i, j = idx[5]
    A_wrong = F[j] @ invert_pose(F[i])
    assert not np.allclose(A_wrong @ X, X @ B[5], atol=1e-3)


@pytest.mark.parametrize("method", METHODS)
def test_exact_pose_pairs_recover_X(method):
    _, X, _, F, C = _scene(1)
    result = solve_hand_eye(F, C, method)
    dt, dr = pose_error(result.X, X)
    assert dt < 1e-9 and dr < 1e-9
    assert result.method == method
    assert result.rotation_rms < 1e-9 and result.translation_rms < 1e-9
    assert result.rotation_residuals.shape == result.translation_residuals.shape == (66,)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("sigma_t, sigma_r, max_dt, max_dr", [
    (1e-5, math.radians(0.01), 0.15e-3, math.radians(0.04)),
    (1e-4, math.radians(0.05), 0.8e-3, math.radians(0.25)),
])
def test_noisy_pose_pairs_recover_X(method, sigma_t, sigma_r, max_dt, max_dr):
    for seed in range(3):
        rng, X, _, F, C = _scene(seed)
        Cn = np.array([_perturb(rng, c, sigma_t, sigma_r) for c in C])
        result = solve_hand_eye(F, Cn, method)
        dt, dr = pose_error(result.X, X)
        assert dt < max_dt and dr < max_dr, (seed, dt, math.degrees(dr))
        # residuals reflect the noise level, not zero and not huge
        assert 0.0 < result.rotation_rms < 20 * sigma_r


def test_consecutive_pairs_also_work():
    _, X, _, F, C = _scene(2)
    result = solve_hand_eye(F, C, "tsai_lenz", HandEyeConfig(pairs="consecutive"))
    assert len(result.rotation_residuals) == 11
    assert max(pose_error(result.X, X)) < 1e-9


def test_phantom_pose_estimate():
    _, X, P, F, C = _scene(3)
    dt, dr = pose_error(estimate_T_base_phantom(F, C, X), P)
    assert dt < 1e-12 and dr < 1e-9


def _about_z_scene(angles, tilt=0.0):
    """Flange poses rotating about base z only (plus an optional small tilt about x)."""
    rng = np.random.default_rng(7)
    X = X_NOMINAL @ _rand_pose(rng, 0.05, 0.003)
    F = np.array([make_pose(so3_exp(np.array([tilt * (k % 2), 0.0, a])),
                            np.array([0.4, 0.0, 0.3]) + rng.normal(size=3) * 0.05)
                  for k, a in enumerate(angles)])
    C = np.einsum("njk,kl->njl", F, X)  # phantom = base
    return F, C


def test_parallel_axes_refused_with_helpful_message():
    F, C = _about_z_scene(np.radians([0, 20, 45, 70, 95, 120]))
    with pytest.raises(HandEyeDegenerateError) as err:
        solve_hand_eye(F, C)
    msg = str(err.value)
    assert "rotation axes of all 15 rotating motions lie within 0.0° of [0.00, 0.00, 1.00]" in msg
    assert "add views rotated about [1.00, 0.00, 0.00] or [0.00, 1.00, 0.00]" in msg
    assert "by at least 15°" in msg
    assert isinstance(err.value, ValueError)


def test_nearly_parallel_axes_refused_but_spread_axes_accepted():
    F, C = _about_z_scene(np.radians([0, 30, 60, 90, 120, 150]), tilt=math.radians(1.0))
    with pytest.raises(HandEyeDegenerateError, match=r"lie within \d\.\d° of \[0\.00, 0\.00, 1\.00\]"):
        solve_hand_eye(F, C)
    F, C = _about_z_scene(np.radians([0, 30, 60, 90, 120, 150]), tilt=math.radians(20.0))
    assert solve_hand_eye(F, C).rotation_rms < 1e-9


def test_too_little_rotation_refused():
    F, C = _about_z_scene(np.radians([0, 1, 2, 3]))
    with pytest.raises(HandEyeDegenerateError) as err:
        solve_hand_eye(F, C)
    msg = str(err.value)
    assert "too little rotation: only 0 of 6 motions rotate by at least 5.0° (largest 3.00°)" in msg
    assert "add views rotated by at least 15° about two different axes" in msg


def test_too_few_views_refused():
    _, _, _, F, C = _scene(4)
    with pytest.raises(HandEyeDegenerateError, match=r"at least 2 motions \(3 views\), got 1"):
        solve_hand_eye(F[:2], C[:2])


def test_bad_input_rejected():
    _, _, _, F, C = _scene(5, n_views=4)
    A, B, _ = relative_motions(F, C)
    with pytest.raises(ValueError, match="unknown hand-eye method 'nope'"):
        solve_ax_xb(A, B, "nope")
    with pytest.raises(ValueError, match="A has 6 motions but B has 5"):
        solve_ax_xb(A, B[:5])
    bad = A.copy()
    bad[2, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"A\[2\] is not finite"):
        solve_ax_xb(bad, B)
    bad = A.copy()
    bad[3, :3, :3] *= 1.1
    with pytest.raises(ValueError, match=r"A\[3\] is not a rigid transform"):
        solve_ax_xb(bad, B)
    with pytest.raises(ValueError, match="must be a list of 4x4 poses"):
        solve_ax_xb(A[:, :3], B)
