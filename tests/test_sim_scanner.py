"""Simulated scanner: exact depth of a known plane, valid range, field of view, noise model."""

import numpy as np
import pytest

from oralscan.drivers.config import ConfigError, from_dict
from oralscan.sim_twin.scanner import SimScanner, SimScannerConfig, depth_to_points


def _plane(z: float, tilt_deg: float = 0.0, size: float = 0.2, T: np.ndarray | None = None):
    """A square facing the camera (normal −z of the scanner frame) through (0, 0, z), tilted
    about the scanner x axis; vertices mapped by T (world ← scanner)."""
    h = size / 2
    v = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    a = np.radians(tilt_deg)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    v = v @ R.T + [0.0, 0.0, z]
    if T is not None:
        v = v @ T[:3, :3].T + T[:3, 3]
    return v, np.array([[0, 2, 1], [0, 3, 2]])


def _pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    q *= np.sign(np.linalg.det(q))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q, rng.uniform(-0.2, 0.2, 3)
    return T


@pytest.mark.parametrize("d", [0.0015, 0.0115, 0.0215])
def test_plane_at_known_distance_gives_exact_depth(d):
    scanner = SimScanner(SimScannerConfig(noise=False))
    scanner.set_mesh(*_plane(d))
    depth = scanner.render(np.eye(4))
    assert depth.shape == (120, 144) and depth.dtype == np.float32
    assert np.all(np.isfinite(depth))
    assert np.abs(depth.astype(np.float64) - d).max() < 1e-9       # float32 resolution
    for seed in range(3):                    # any pose: ray casting is float32 (~1e-8 m at 0.2 m)
        T = _pose(seed)
        scanner.set_mesh(*_plane(d, T=T))
        assert np.abs(scanner.render(T).astype(np.float64) - d).max() < 2e-8


@pytest.mark.parametrize("d", [0.0005, 0.0009, 0.0225, 0.05])
def test_depth_outside_1_to_22_mm_is_nan(d):
    scanner = SimScanner(SimScannerConfig(noise=False))
    scanner.set_mesh(*_plane(d))
    assert np.all(np.isnan(scanner.render(np.eye(4))))


def test_tilted_plane_is_cut_at_the_range_limit():
    scanner = SimScanner(SimScannerConfig(noise=False))
    scanner.set_mesh(*_plane(0.02, tilt_deg=40.0))
    depth = scanner.render(np.eye(4))
    rows = np.arange(120)
    y = (rows - scanner.K[1, 2]) / scanner.K[1, 1]
    t = np.tan(np.radians(40.0))
    true = 0.02 / (1.0 - y * t)                     # depth of the tilted plane per row
    for r in rows:
        if 0.0 < true[r] <= 0.022 - 1e-6:
            assert np.all(np.isfinite(depth[r])), r
            assert np.allclose(depth[r], true[r], rtol=1e-6)
        elif true[r] > 0.022 + 1e-6 or true[r] < 0:
            assert np.all(np.isnan(depth[r])), r
    assert np.isnan(depth).any() and np.isfinite(depth).any()


def test_field_of_view_and_back_projection():
    scanner = SimScanner()
    K = scanner.K
    assert K[0, 0] == pytest.approx(103.5) and K[1, 1] == pytest.approx(103.5)
    assert (K[0, 2], K[1, 2]) == (71.5, 59.5)
    scanner = SimScanner(SimScannerConfig(noise=False))
    scanner.set_mesh(*_plane(0.0115))
    pts = depth_to_points(scanner.render(np.eye(4)), K)
    pitch = 0.0115 / K[0, 0]
    assert np.ptp(pts[:, 0]) + pitch == pytest.approx(0.016, rel=1e-6)          # 16 mm wide
    assert np.ptp(pts[:, 1]) + pitch == pytest.approx(120 / 103.5 * 0.0115, rel=1e-6)  # 13.3 mm
    pts, pix = depth_to_points(scanner.render(np.eye(4)), K, return_pixels=True)
    uv = pts @ K.T
    assert np.allclose(uv[:, :2] / uv[:, 2:], pix[:, ::-1])
    info = scanner.camera_info
    assert (info.width, info.height, info.frame_id) == (144, 120, "scanner")
    assert (info.depth_min, info.depth_max) == (0.001, 0.022) and info.D.shape == (5,)


def test_noise_model_and_switch():
    d = 0.0115
    scanner = SimScanner(SimScannerConfig(noise=True))
    scanner.set_mesh(*_plane(d))
    depth = scanner.render(np.eye(4), np.random.default_rng(1)).astype(np.float64)
    assert np.all(np.isfinite(depth))                     # head-on: no dropout
    assert abs(np.mean(depth) - d) < 1e-6
    assert np.std(depth) == pytest.approx(1e-5, rel=0.1)
    a = scanner.render(np.eye(4), np.random.default_rng(5))
    b = scanner.render(np.eye(4), np.random.default_rng(5))
    assert np.array_equal(a, b, equal_nan=True)           # reproducible with a seeded rng


def test_grazing_angle_dropout():
    # tilt 75°: incidence varies over the image around 75°, between start 65° and max 85°
    noisy = SimScanner(SimScannerConfig(noise=True))
    noisy.set_mesh(*_plane(0.011, tilt_deg=75.0))
    exact = SimScanner(SimScannerConfig(noise=False))
    exact.set_mesh(*_plane(0.011, tilt_deg=75.0))
    returned = np.isfinite(exact.render(np.eye(4)))
    kept = np.isfinite(noisy.render(np.eye(4), np.random.default_rng(2)))[returned].mean()
    assert 0.2 < kept < 0.8
    exact.set_mesh(*_plane(0.011, tilt_deg=88.0))
    assert np.all(np.isnan(exact.render(np.eye(4)))[60:70])   # beyond the max incidence


def test_back_faces_do_not_return():
    scanner = SimScanner(SimScannerConfig(noise=False))
    v, f = _plane(0.01)
    scanner.set_mesh(v, f[:, ::-1])
    assert np.all(np.isnan(scanner.render(np.eye(4))))


def test_config_and_usage_errors():
    with pytest.raises(ConfigError, match="depth_min"):
        from_dict(SimScannerConfig, {"depth_min": 0.03, "depth_max": 0.02})
    with pytest.raises(ConfigError, match="fov_width"):
        from_dict(SimScannerConfig, {"fov_width": 1.0})
    with pytest.raises(RuntimeError, match="set_mesh"):
        SimScanner().render(np.eye(4))
