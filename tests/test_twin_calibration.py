"""Calibrate-then-scan on the twin (oralscan.sim_twin.calibrated): which errors act where, the
calibrated runtime model, and ``oralscan-calibrate``'s collect + solve absorbing a joint-1
encoder bias into the base the scan then uses (issue 24).

The default tests run one small lockstep calibration (5 views); the slow test runs the bench's
calibrate-then-scan protocol (``benchmarks/bench_registration.py``) on one held-out jaw.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from oralscan.drivers.transforms import make_pose, pose_error, so3_exp
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.pose_history import JointStateHistory
from oralscan.sim_twin.calibrated import (TwinCalibrationConfig, calibrate_twin, calibration_errors,
                                          injection_sites, prior_kinematics, reading_at, scan_errors)
from oralscan.sim_twin.pose_errors import PoseErrorConfig, PoseErrorModel, RuntimeCalibration

ALL = PoseErrorConfig(handeye_translation=(0.0005, -0.0003, 0.0004), handeye_rotation=(0.005, -0.0035, 0.007),
                      joint_bias=(0.001, -0.001, 0.001, 0.001, -0.001, 0.001, -0.001), stamp_offset=-0.02,
                      drift_translation_rate=(1e-4, -5e-5, 5e-5), drift_rotation_rate=(5e-4, 0.0, -3e-4),
                      jitter_translation_sd=1e-4, jitter_rotation_sd=1e-3)
Q_SCAN = np.array([0.0, 0.2, 0.0, -2.2, 0.0, 2.4, 0.785])   # a downward pose over the patient placement


@pytest.fixture(scope="module")
def kin() -> Kinematics:
    return Kinematics()


def test_calibration_and_scan_parts_split_the_errors():
    cal, scan = calibration_errors(ALL), scan_errors(ALL)
    assert cal.joint_bias == ALL.joint_bias and cal.stamp_offset == ALL.stamp_offset
    assert not any(cal.handeye_rotation) and not any(cal.drift_translation_rate) and cal.jitter_rotation_sd == 0.0
    assert not any(scan.handeye_translation) and not any(scan.handeye_rotation)     # measured by the calibration
    assert scan.joint_bias == ALL.joint_bias and scan.drift_rotation_rate == ALL.drift_rotation_rate
    assert scan.jitter_translation_sd == ALL.jitter_translation_sd and scan.stamp_offset == ALL.stamp_offset
    where_cal, where_scan = injection_sites(ALL)
    assert where_cal == "prior mount off by the hand-eye error, joint bias, stamp offset"
    assert where_scan == "joint bias, stamp offset, drift, jitter"
    assert injection_sites(PoseErrorConfig()) == ("—", "—")
    assert injection_sites(PoseErrorConfig(jitter_rotation_sd=1e-3)) == ("—", "jitter")


def test_prior_mount_is_off_by_the_handeye_error(kin):
    assert prior_kinematics(kin, PoseErrorConfig(joint_bias=(0.001,) * 7)) is kin
    prior = prior_kinematics(kin, ALL)
    E = np.linalg.inv(kin.T_flange_scanner) @ prior.T_flange_scanner
    dt, dr = pose_error(E, np.eye(4))
    assert dt == pytest.approx(np.linalg.norm(ALL.handeye_translation), rel=1e-9)
    assert dr == pytest.approx(np.linalg.norm(ALL.handeye_rotation), rel=1e-6)
    np.testing.assert_allclose(prior.T_scanner_tcp, kin.T_scanner_tcp, atol=1e-9)


def test_reading_is_the_older_state_plus_the_bias():
    hist = [(k * 10_000_000, np.full(7, 0.1 * k), np.full(7, float(k))) for k in range(6)]
    errors = PoseErrorConfig(joint_bias=(0.001,) * 7, stamp_offset=-0.02)
    q, dq = reading_at(hist, 50_000_000, errors)            # 20 ms older: the state at 30 ms
    np.testing.assert_allclose(q, np.full(7, 0.3 + 0.001))
    np.testing.assert_allclose(dq, np.full(7, 3.0))
    q, _ = reading_at(hist, 0, errors)                      # nothing that old: the oldest
    np.testing.assert_allclose(q, np.full(7, 0.001))
    q, _ = reading_at(hist, 45_000_000, PoseErrorConfig())  # no offset: the newest at or before
    np.testing.assert_allclose(q, np.full(7, 0.4))
    with pytest.raises(ValueError, match="empty"):
        reading_at([], 0, errors)


def test_error_model_integrates_with_the_calibrated_base_and_mount(kin):
    h = JointStateHistory()
    for k in range(3):
        h.push(k * 10_000_000, Q_SCAN, np.zeros(7))
    X = kin.T_flange_scanner @ make_pose(so3_exp(np.array([0.0, 0.002, 0.0])), np.array([1e-4, 0.0, 0.0]))
    B = make_pose(so3_exp(np.array([0.0, 0.0, -0.001])), np.array([2e-4, 0.0, 0.0]))
    m = PoseErrorModel(kin, PoseErrorConfig(joint_bias=(0.001,) + (0.0,) * 6), calibration=RuntimeCalibration(X, B))
    T, q = m.believed_pose(h, 10_000_000)
    np.testing.assert_allclose(q, Q_SCAN + np.r_[0.001, np.zeros(6)])
    np.testing.assert_allclose(T, B @ Kinematics(T_flange_scanner=X).fk(q, "scanner"), atol=1e-12)
    np.testing.assert_allclose(m.true_pose(h, 10_000_000), kin.fk(Q_SCAN, "scanner"), atol=1e-12)
    exact = PoseErrorModel(kin, PoseErrorConfig(), calibration=RuntimeCalibration(kin.T_flange_scanner, np.eye(4)))
    np.testing.assert_allclose(exact.believed_pose(h, 10_000_000)[0], kin.fk(Q_SCAN, "scanner"), atol=1e-12)


def test_calibration_absorbs_a_joint1_bias_into_the_base(kin, tmp_path):
    """The tool's collect + solve on readings biased by 1 mrad on joint 1 and 20 ms old: the
    mount comes out right, the base turned by the bias about its axis, and a biased reading
    placed with the calibration lands where the scanner truly is."""
    b = 0.001
    errors = PoseErrorConfig(joint_bias=(b,) + (0.0,) * 6, stamp_offset=-0.02)
    cal = calibrate_twin(kin, errors, TwinCalibrationConfig(n_poses=5, n_candidates=80, phantom_samples=30_000),
                         tmp_path)
    assert (tmp_path / "collect.mcap").is_file() and cal.n_views == 5
    assert cal.surface_rms < 20e-6                              # ~ the 10 µm depth noise
    assert cal.X_error[0] < 2e-5 and cal.X_error[1] < 2e-4     # the mount: µm, 0.01°
    turned = cal.T_world_base @ make_pose(so3_exp(np.array([0.0, 0.0, b])), np.zeros(3))
    dt, dr = pose_error(turned, np.eye(4))
    assert dr < 1.5e-4 and dt < 1e-4                            # T_world_base ≈ Rz(−b)
    assert cal.base_error[1] > 0.8 * b
    believed = cal.T_world_base @ Kinematics(T_flange_scanner=cal.X).fk(Q_SCAN + np.r_[b, np.zeros(6)], "scanner")
    dt, dr = pose_error(believed, kin.fk(Q_SCAN, "scanner"))
    assert dt < 5e-5 and dr < 2e-4                              # without calibration: 0.45 mm, 1 mrad


def test_calibration_measures_the_encoder_offsets_of_joints_2_to_6(kin, tmp_path):
    """Kinematic calibration: with a ±1 mrad bias on all 7 joints the solve fits the offsets of
    joints 2-6 (joint 1 goes into the base, joint 7 into the mount), the views fit the phantom
    as well as unbiased ones, and a biased reading placed with the calibration lands where the
    scanner truly is (without the offsets the base and mount compromise: ~0.1 mm surface RMS)."""
    b = np.array([1e-3, -1e-3, 1e-3, 1e-3, -1e-3, 1e-3, -1e-3])
    cal = calibrate_twin(kin, PoseErrorConfig(joint_bias=tuple(b)),
                         TwinCalibrationConfig(n_poses=8, n_candidates=80, phantom_samples=30_000), tmp_path)
    assert cal.surface_rms < 20e-6
    np.testing.assert_allclose(cal.joint_offsets[1:6], b[1:6], atol=5e-5)
    assert cal.joint_offsets[0] == 0.0 and cal.joint_offsets[6] == 0.0
    assert np.all(cal.joint_offsets_sd[1:6] < 5e-5)
    believed = cal.runtime.T_world_base @ Kinematics(T_flange_scanner=cal.X, joint_offsets=cal.joint_offsets).fk(
        Q_SCAN + b, "scanner")
    dt, dr = pose_error(believed, kin.fk(Q_SCAN, "scanner"))
    assert dt < 3e-5 and dr < 2e-4


def _bench():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_registration.py"
    spec = importlib.util.spec_from_file_location("bench_registration_t24", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_calibrate_then_scan_protocol_on_one_jaw():
    """The bench's headline protocol on held-out jaw 10000: the joint bias (all 7 joints) through
    calibration and scan degrades the world CD far less than the same bias after calibration (the
    kinematic calibration measures the offsets), the corrected scan stays within the perfect-pose
    bar (2 %); the table says per row where each error was injected."""
    bench = _bench()
    seed = bench.HELD_OUT_SEEDS[0]
    name = "joint bias ±1 mrad"
    tasks = [(seed, "perfect", False, {}, "scan"), (seed, name, False, {}, "calibrated"), (seed, name, True, {}, "calibrated"),
             (seed, name, False, {}, "scan")]
    rows = [bench.run_condition(t) for t in tasks]
    perfect, cal_raw, cal_cor, after = rows
    assert cal_raw["calibration"]["n_views"] >= 3 and after["calibration"] is None
    deg_cal, deg_after = cal_raw["cd"] - perfect["cd"], after["cd"] - perfect["cd"]
    assert deg_after > 3e-4                                      # 1 mrad on joint 1 alone turns the jaw 0.45 mm
    assert deg_cal < 0.25 * deg_after                            # the calibration absorbed most of it
    assert np.isfinite(cal_cor["cd"]) and cal_cor["n_points"] > 0.5 * cal_raw["n_points"]
    assert abs(cal_cor["cd"] / perfect["cd"] - 1.0) <= 0.02     # +45 % (3-jaw mean) before the offsets were fitted
    md = bench.table(rows)
    assert "| calibrate-then-scan | joint bias ±1 mrad | joint bias / joint bias | kinematic (no correction) |" in md
    assert "| after calibration | joint bias ±1 mrad | — (true mount and base) / joint bias |" in md
    assert "joint bias ±1 mrad: world-CD degradation removed" in bench.goals(rows)


def _row(jaw, protocol, error, corrected, cd, trueness):
    return dict(jaw=jaw, protocol=protocol, error=error, corrected=corrected, cd=cd, cov=0.9, cd_aligned=cd,
                cov_aligned=0.9, trueness=trueness, trueness_fitted=trueness, surface_error_median=0.0,
                surface_error_p95=0.0, cd_joint1_turned={}, calibration=None, anchor=None)


def test_bench_goals_use_the_perfect_scan_and_trueness_for_jitter():
    """The bench's goal table (synthetic rows): world-CD degradation against the perfect-pose
    scan, the jitter row on trueness, no degradation left → n/a; an interrupted run's last jaw
    is left out of the means."""
    bench = _bench()
    je, jb, he = "jitter 0.1 mm, 1 mrad", "joint bias ±1 mrad", "hand-eye 0.71 mm, 0.54°"
    rows = []
    for jaw in (1, 2):
        rows += [_row(jaw, "scan", "perfect", False, 1.000e-3, 5e-6), _row(jaw, "scan", "perfect", True, 1.010e-3, 10e-6),
                 _row(jaw, "calibrated", jb, False, 1.100e-3, 100e-6), _row(jaw, "calibrated", jb, True, 1.015e-3, 50e-6),
                 _row(jaw, "calibrated", je, False, 1.001e-3, 105e-6), _row(jaw, "calibrated", je, True, 1.004e-3, 45e-6),
                 _row(jaw, "calibrated", he, False, 0.999e-3, 5e-6), _row(jaw, "calibrated", he, True, 1.002e-3, 9e-6)]
    partial = rows + [_row(3, "scan", "perfect", False, 5e-3, 5e-6)]
    assert bench.complete_jaws(partial) == rows
    g = bench.goals(rows)
    assert "| perfect poses + correction: CD change | +1.00 % | ≤ 2 % | yes |" in g
    assert f"| {jb}: world-CD degradation removed | 85 % (degradation 0.1 mm) | ≥ 80 % | yes |" in g
    assert f"| {je}: trueness error removed | 60 % (degradation 100 µm) | ≥ 40 % | yes |" in g
    assert f"| {he}: world-CD degradation removed | n/a: no degradation left" in g
    md = bench.table(rows)
    assert f"| calibrate-then-scan | {jb} | joint bias / joint bias | corrected |" in md
    assert "| 85 % / 85 % | 53 % |" in md                     # world / fitted CD; trueness (100−50)/(100−5)
