"""Online pose correction (oralscan.runtime.registration) on real SimScanner frames.

The scene is a ridged height field (structure along both axes, so registration is well posed)
or a plane (degenerate); the model is built by the real TriStateMemory from true poses.
"""

from __future__ import annotations

import numpy as np
import pytest

from oralscan.drivers.config import ConfigError, from_dict
from oralscan.drivers.transforms import invert_pose, make_pose, so3_exp
from oralscan.runtime.memory import TriStateMemory
from oralscan.runtime.registration import PoseCorrector, RegistrationConfig, depth_points
from oralscan.runtime.workspace import WorkspaceConfig
from oralscan.sim_twin.scanner import SimScanner, SimScannerConfig, depth_to_points

WS = WorkspaceConfig(centre=(0.0, 0.0, 0.0))
PROBE = np.array([[x, y, 0.0115] for x in (-0.008, 0.0, 0.008) for y in (-0.0066, 0.0, 0.0066)])


def _surface_error(T: np.ndarray, T_true: np.ndarray) -> float:
    """m, RMS displacement of the field of view at 11.5 mm between two scanner poses."""
    d = PROBE @ (T[:3, :3] - T_true[:3, :3]).T + (T[:3, 3] - T_true[:3, 3])
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def _heightfield(flat: bool) -> tuple[np.ndarray, np.ndarray]:
    """A 60 × 60 mm triangle mesh z = f(x, y) (m) around the origin."""
    n = 121
    x, y = np.meshgrid(np.linspace(-0.03, 0.03, n), np.linspace(-0.03, 0.03, n), indexing="ij")
    z = np.zeros_like(x) if flat else (0.0015 * np.sin(x / 0.003) * np.cos(y / 0.004)
                                       + 0.001 * np.sin((x + 2 * y) / 0.005))
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]
    i = i.ravel()
    f = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    return v, f


def _look_down(x: float, y: float) -> np.ndarray:
    """(4, 4) T_world_scanner 11.5 mm above (x, y, 0), optical axis along world −z."""
    R = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    return make_pose(R, np.array([x, y, 0.0115]))


@pytest.fixture(scope="module")
def ridged() -> SimScanner:
    sc = SimScanner(SimScannerConfig(noise=False))
    sc.set_mesh(*_heightfield(flat=False))
    return sc


@pytest.fixture(scope="module")
def flat() -> SimScanner:
    sc = SimScanner(SimScannerConfig(noise=False))
    sc.set_mesh(*_heightfield(flat=True))
    return sc


def _model(scanner: SimScanner, poses: list[np.ndarray]) -> TriStateMemory:
    mem = TriStateMemory(WS)
    for T in poses:
        mem.update(scanner.render(T), scanner.K, T)
    return mem


def _points(scanner: SimScanner, T: np.ndarray) -> np.ndarray:
    return depth_points(scanner.render(T), scanner.K)


def test_depth_points_match_the_scanner_back_projection(ridged):
    depth = ridged.render(_look_down(0.001, 0.0))
    np.testing.assert_allclose(depth_points(depth, ridged.K), depth_to_points(depth, ridged.K), atol=1e-12)


def test_known_offset_is_recovered(ridged):
    mem = _model(ridged, [_look_down(x, y) for x in (-0.003, 0.003) for y in (-0.002, 0.002)])
    T_true = _look_down(0.0005, 0.001)
    E = make_pose(so3_exp(np.array([0.004, -0.006, 0.005])), np.array([0.0004, -0.0003, 0.0002]))
    T_kin = T_true @ E                                     # a hand-eye-like scanner-side error
    pc = PoseCorrector(RegistrationConfig(enabled=True))
    T, rep = pc.correct(_points(ridged, T_true), T_kin, mem.cloud())
    assert rep.status == "accepted" and rep.integrate, rep
    assert _surface_error(T_kin, T_true) > 3e-4
    assert _surface_error(T, T_true) < 2e-5
    # the offset is the inverse of the injected error (camera side)
    np.testing.assert_allclose(pc.T_corr, invert_pose(E), atol=5e-4)
    assert pc.accepted == 1 and pc.updates == 1 and not pc.rejected


def test_world_side_offset_is_recovered(ridged):
    mem = _model(ridged, [_look_down(x, 0.0) for x in (-0.003, 0.0, 0.003)])
    T_true = _look_down(0.001, 0.0005)
    A = make_pose(so3_exp(np.array([0.0, 0.0, 0.004])), np.array([-0.0005, 0.0003, 0.0001]))
    pc = PoseCorrector(RegistrationConfig(enabled=True, frame="world"))
    T, rep = pc.correct(_points(ridged, T_true), A @ T_true, mem.cloud())
    assert rep.status == "accepted"
    assert _surface_error(T, T_true) < 2e-5
    np.testing.assert_allclose(pc.T_corr, invert_pose(A), atol=5e-4)


def test_frame_with_too_little_overlap_is_rejected_not_applied(ridged):
    mem = _model(ridged, [_look_down(-0.012, 0.0)])
    T_true = _look_down(0.004, 0.0)                        # 16 mm away: a sliver of overlap
    T_kin = T_true @ make_pose(np.eye(3), np.array([0.0003, 0.0, 0.0]))
    pc = PoseCorrector(RegistrationConfig(enabled=True, min_model_points=500))
    T, rep = pc.correct(_points(ridged, T_true), T_kin, mem.cloud())
    assert rep.status == "rejected" and rep.reason in ("no_overlap", "low_fitness"), rep
    assert rep.integrate                                   # new surface: integrated, uncorrected
    np.testing.assert_array_equal(T, T_kin)
    np.testing.assert_array_equal(pc.T_corr, np.eye(4))
    assert pc.accepted == 0 and pc.rejected[rep.reason] == 1


def test_rejected_frame_keeps_the_last_offset(ridged):
    mem = _model(ridged, [_look_down(x, 0.0) for x in (-0.003, 0.0, 0.003)])
    E = make_pose(np.eye(3), np.array([0.0003, 0.0002, 0.0]))
    pc = PoseCorrector(RegistrationConfig(enabled=True))
    pc.correct(_points(ridged, _look_down(0.0, 0.0)), _look_down(0.0, 0.0) @ E, mem.cloud())
    offset = pc.T_corr.copy()
    far = _look_down(0.025, 0.025)
    T, rep = pc.correct(_points(ridged, far), far @ E, mem.cloud())
    assert rep.status == "rejected" and rep.reason == "no_overlap"
    np.testing.assert_allclose(T, far @ E @ offset)
    np.testing.assert_array_equal(pc.T_corr, offset)


def test_no_model_yet_is_rejected(ridged):
    pc = PoseCorrector(RegistrationConfig(enabled=True))
    T_kin = _look_down(0.0, 0.0)
    T, rep = pc.correct(_points(ridged, T_kin), T_kin, np.zeros((0, 3), np.float32))
    assert (rep.status, rep.reason) == ("rejected", "no_model")
    np.testing.assert_array_equal(T, T_kin)


def test_plane_is_degenerate(flat):
    mem = _model(flat, [_look_down(x, 0.0) for x in (-0.003, 0.0, 0.003)])
    T_true = _look_down(0.001, 0.0)
    pc = PoseCorrector(RegistrationConfig(enabled=True))
    T_kin = T_true @ make_pose(np.eye(3), np.array([0.0003, 0.0, 0.0]))
    T, rep = pc.correct(_points(flat, T_true), T_kin, mem.cloud())
    assert (rep.status, rep.reason) == ("rejected", "degenerate")
    assert rep.constraint < 1e-3
    np.testing.assert_array_equal(T, T_kin)


def test_inconsistent_frame_is_skipped_then_integrated_after_max_skips(ridged):
    mem = _model(ridged, [_look_down(x, 0.0) for x in (-0.003, 0.0, 0.003)])
    T_true = _look_down(0.0005, 0.0)
    T_kin = T_true @ make_pose(np.eye(3), np.array([0.0005, 0.0, 0.0]))
    pc = PoseCorrector(RegistrationConfig(enabled=True, max_step_translation=1e-4, max_skips=2))
    pts = _points(ridged, T_true)
    reports = [pc.correct(pts, T_kin, mem.cloud())[1] for _ in range(3)]
    assert [r.reason for r in reports] == ["step_too_large"] * 3
    assert [r.integrate for r in reports] == [False, False, True]
    assert pc.rejected["step_too_large"] == 3


def test_deadband_keeps_the_offset_for_a_perfect_pose(ridged):
    mem = _model(ridged, [_look_down(x, 0.0) for x in (-0.003, 0.0, 0.003)])
    T_true = _look_down(0.0005, 0.0005)
    pc = PoseCorrector(RegistrationConfig(enabled=True))
    T, rep = pc.correct(_points(ridged, T_true), T_true, mem.cloud())
    assert rep.status == "accepted" and rep.displacement < pc.cfg.min_update
    assert pc.updates == 0
    np.testing.assert_array_equal(T, T_true)


def test_disabled_returns_the_kinematic_pose(ridged):
    pc = PoseCorrector()
    assert not pc.cfg.enabled
    T_kin = _look_down(0.0, 0.0)
    T, rep = pc.correct(_points(ridged, T_kin), T_kin, np.zeros((0, 3)))
    assert rep.status == "disabled"
    np.testing.assert_array_equal(T, T_kin)


def test_bad_inputs_and_config():
    pc = PoseCorrector(RegistrationConfig(enabled=True))
    with pytest.raises(ValueError, match="T_world_camera_kin"):
        pc.correct(np.zeros((10, 3)), np.full((4, 4), np.nan), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="points_scanner"):
        pc.correct(np.zeros((10, 2)), np.eye(4), np.zeros((0, 3)))
    with pytest.raises(ConfigError, match="frame"):
        from_dict(RegistrationConfig, {"frame": "base"})
    with pytest.raises(ConfigError, match="gain"):
        from_dict(RegistrationConfig, {"gain": 0.0})
    with pytest.raises(ConfigError, match="max_correspondence"):
        from_dict(RegistrationConfig, {"max_correspondence": []})
