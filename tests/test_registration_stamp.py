"""Stamp-offset estimation and the motion guard of the online correction
(oralscan.runtime.registration) on real SimScanner frames of a ridged height field."""

from __future__ import annotations

import numpy as np
import pytest

from oralscan.drivers.transforms import make_pose
from oralscan.runtime.memory import TriStateMemory
from oralscan.runtime.registration import PoseCorrector, RegistrationConfig, depth_points
from oralscan.runtime.workspace import WorkspaceConfig
from oralscan.sim_twin.scanner import SimScanner, SimScannerConfig

WS = WorkspaceConfig(centre=(0.0, 0.0, 0.0))
SPEED = 0.02          # m/s along world x
DELTA = 0.015         # s: the true capture is this much after the frame stamp on the joint clock
PERIOD = 0.05         # s between frames


def _heightfield() -> tuple[np.ndarray, np.ndarray]:
    """A 60 × 60 mm ridged triangle mesh z = f(x, y) (m) around the origin."""
    n = 121
    x, y = np.meshgrid(np.linspace(-0.03, 0.03, n), np.linspace(-0.03, 0.03, n), indexing="ij")
    z = 0.0015 * np.sin(x / 0.003) * np.cos(y / 0.004) + 0.001 * np.sin((x + 2 * y) / 0.005)
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    f = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    return v, f


def _look_down(x: float) -> np.ndarray:
    """(4, 4) T_world_scanner 11.5 mm above (x, 0, 0), optical axis along world −z."""
    return make_pose(np.diag([1.0, -1.0, -1.0]), np.array([x, 0.0, 0.0115]))


@pytest.fixture(scope="module")
def scanner() -> SimScanner:
    sc = SimScanner(SimScannerConfig(noise=False))
    sc.set_mesh(*_heightfield())
    return sc


def _scan(scanner: SimScanner, speed: float, n_frames: int = 14):
    """Frames of a scanner moving at ``speed`` along x whose stamps lag the joint clock by
    DELTA; every frame is corrected and integrated. Returns the corrector and, per frame, the
    surface error (m, probe RMS) of the seed and of the integrated pose."""
    x0 = -0.007
    mem = TriStateMemory(WS)
    for x in (x0 - 0.002, x0, x0 + 0.002):                  # a model to register to
        T = _look_down(x)
        mem.update(scanner.render(T), scanner.K, T)
    pc = PoseCorrector(RegistrationConfig(enabled=True))
    probe = np.array([[x, y, 0.0115] for x in (-0.008, 0.0, 0.008) for y in (-0.0066, 0.0, 0.0066)])

    def err(T, T0):
        d = probe @ (T[:3, :3] - T0[:3, :3]).T + (T[:3, 3] - T0[:3, 3])
        return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))

    errors = []
    for k in range(n_frames):
        stamp = k * PERIOD
        T_true = _look_down(x0 + speed * (stamp + DELTA))    # where the scanner was at capture

        def path(offsets_ns, stamp=stamp):                  # the joint clock's pose at stamp + offset
            return np.array([_look_down(x0 + speed * (stamp + d * 1e-9)) for d in offsets_ns])

        shift = pc.stamp_shift_ns
        T_seed = path(np.array([shift]))[0]
        T, rep = pc.correct(depth_points(scanner.render(T_true), scanner.K), T_seed, mem.cloud(), path, shift)
        assert rep.integrate, rep
        mem.update(scanner.render(T_true), scanner.K, T)
        errors.append((err(T_seed, T_true), err(T, T_true)))
    return pc, np.array(errors)


def test_a_known_stamp_offset_is_recovered(scanner):
    pc, errors = _scan(scanner, SPEED)
    assert pc.stamp_established
    assert abs(pc.stamp_offset - DELTA) < 0.0015, pc.stamp_offset        # within 1.5 ms of 15 ms
    assert pc.stamp_offset_sd < 0.003
    assert pc.stamp_shift_ns == int(round(pc.stamp_offset * 1e9))
    assert np.all(errors[:3, 0] > 2.5e-4)                   # v·δ = 0.3 mm before the estimate
    assert np.all(errors[-3:, 0] < 5e-5), errors            # seeds at stamp + δ̂ afterwards
    assert np.all(errors[1:, 1] < 5e-5), errors             # and every corrected frame is in place
    assert pc.updates <= 2                                  # moving frames do not drag the offset


def test_no_motion_gives_no_stamp_estimate(scanner):
    pc, errors = _scan(scanner, 0.0, n_frames=6)
    assert not pc.stamp_established
    assert pc.stamp_offset == 0.0 and pc.stamp_shift_ns == 0
    assert pc.stamp_offset_sd == pc.cfg.stamp_offset_max
    assert np.all(errors < 2e-5)


def test_stamp_estimation_off_leaves_the_seed(scanner):
    cfg = RegistrationConfig(enabled=True, stamp_estimation=False)
    assert not PoseCorrector(cfg).stamp_established and PoseCorrector(cfg).stamp_shift_ns == 0


def test_motion_guard_skips_an_unchecked_fast_frame(scanner):
    """Before any model exists a frame moving 20 mm/s could be misplaced by 20 mm/s × 50 ms =
    1 mm by an unknown stamp offset: it is not integrated; a frame at rest is."""
    pc = PoseCorrector(RegistrationConfig(enabled=True))
    T = _look_down(0.0)
    pts = depth_points(scanner.render(T), scanner.K)
    moving = lambda offs: np.array([_look_down(SPEED * d * 1e-9) for d in offs])   # noqa: E731
    _, rep = pc.correct(pts, T, np.zeros((0, 3)), moving)
    assert rep.reason == "no_model" and not rep.integrate and rep.motion > 9e-4
    _, rep = pc.correct(pts, T, np.zeros((0, 3)))
    assert rep.reason == "no_model" and rep.integrate and rep.motion == 0.0
    off = PoseCorrector(RegistrationConfig(enabled=True, motion_guard=False))
    assert off.correct(pts, T, np.zeros((0, 3)), moving)[1].integrate
