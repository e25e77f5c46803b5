"""Observation contract: depth validation, quaternion convention, the 21-D proprioception."""

import numpy as np
import pinocchio as pin
import pytest

from oralscan.drivers.transforms import quat_wxyz_from_matrix
from oralscan.runtime.observation import (DEPTH_SHAPE, OBS_SPEC, PROPRIO_DIM, DepthError, build_proprio,
                                          check_depth, check_intrinsics)


def random_rotation(rng):
    return pin.exp3(rng.normal(size=3) * rng.uniform(0, 3))


def test_spec_matches_the_project_decisions():
    assert OBS_SPEC.memory_shape == (3, 51, 55, 30)
    assert OBS_SPEC.channels == ("unknown", "free", "occupied")
    assert PROPRIO_DIM == OBS_SPEC.proprio_dim == 21
    assert OBS_SPEC.action_scale == (0.01, 0.01, 0.01, 0.04, 0.04, 0.04)
    assert DEPTH_SHAPE == (120, 144)


def test_quaternion_is_wxyz_with_nonnegative_w_and_matches_pinocchio():
    rng = np.random.default_rng(0)
    rotations = [random_rotation(rng) for _ in range(200)]
    # near-180° rotations exercise every branch
    rotations += [pin.exp3(np.pi * a) for a in np.eye(3)] + [pin.exp3(np.array([0.0, 0.0, np.pi - 1e-3]))]
    for R in rotations:
        q = quat_wxyz_from_matrix(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        ref = pin.Quaternion(R)  # coeffs() = (x, y, z, w)
        ref_wxyz = np.array([ref.w, ref.x, ref.y, ref.z])
        assert np.allclose(q, ref_wxyz, atol=1e-9) or np.allclose(q, -ref_wxyz, atol=1e-9)
        assert np.allclose(pin.Quaternion(q[0], q[1], q[2], q[3]).toRotationMatrix(), R, atol=1e-9)


def test_proprio_layout_and_frames():
    rng = np.random.default_rng(1)
    q, dq = rng.normal(size=7), rng.normal(size=7)
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = [0.46, 0.01, 0.21]
    centre = np.array([0.45, 0.0, 0.2])
    p = build_proprio(q, dq, T, centre)
    assert p.shape == (21,) and p.dtype == np.float32
    assert np.allclose(p[0:7], q, atol=1e-6) and np.allclose(p[7:14], dq, atol=1e-6)
    assert np.allclose(p[14:17], [0.01, 0.01, 0.01], atol=1e-7)
    assert np.allclose(p[17:21], quat_wxyz_from_matrix(T[:3, :3]), atol=1e-7) and p[17] >= 0


def test_proprio_rejects_bad_input():
    T = np.eye(4)
    with pytest.raises(ValueError, match="shapes"):
        build_proprio(np.zeros(6), np.zeros(7), T, np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        build_proprio(np.full(7, np.nan), np.zeros(7), T, np.zeros(3))


def test_depth_validation():
    good = np.full(DEPTH_SHAPE, np.nan, dtype=np.float32)
    good[10:20, 10:20] = 0.01
    assert check_depth(good) is not None
    for bad, msg in [(good[:, :100], "shape"), (good.astype(np.float64), "dtype"),
                     (np.where(np.isnan(good), np.inf, good).astype(np.float32), "infinite"),
                     (np.where(np.isnan(good), -0.01, good).astype(np.float32), "negative"),
                     (good.tolist(), "numpy")]:
        with pytest.raises(DepthError, match=msg):
            check_depth(bad)


def test_intrinsics_validation():
    K = np.array([[103.5, 0.0, 71.5], [0.0, 103.5, 59.5], [0.0, 0.0, 1.0]])
    assert np.array_equal(check_intrinsics(K), K)
    for bad in [K[:2], np.where(K == 103.5, -1.0, K), np.where(K == 0.0, 0.5, K), K * np.nan]:
        with pytest.raises(DepthError):
            check_intrinsics(bad)
