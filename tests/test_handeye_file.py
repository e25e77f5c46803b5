"""The calibration TOML: round trip, every bad-file case, and the nominal-mount check."""

import math
import tomllib

import numpy as np
import pytest

from oralscan.runtime.handeye_file import (
    CalibrationError, CalibrationResiduals, HandEyeCalibration, NominalBounds,
    check_against_nominal, load_calibration, load_checked_calibration, nominal_T_flange_scanner,
    write_calibration)
from oralscan.calibration.handeye import make_pose, pose_error, so3_exp
from oralscan.drivers.config import ConfigError
from oralscan.drivers.fr3.description import T_flange_scanner

X_NOMINAL = T_flange_scanner()
X_CAL = X_NOMINAL @ make_pose(so3_exp(np.radians([2.0, -1.5, 1.0])), np.array([3e-3, -2.5e-3, 2e-3]))
RESIDUALS = CalibrationResiduals(surface_rms=9.05e-6, per_view_rms=(8.9e-6, 9.2e-6, 9.0e-6),
                                 rotation_rms=1.2e-4, translation_rms=6.5e-6, n_views=3)


def _calibration(X=X_CAL, **kw):
    args = dict(method="park_martin+refine", robot_id="fr3-lab-1", scanner_id="lilivis-0042",
                residuals=RESIDUALS, date="2026-05-09T07:35:25+00:00")
    args.update(kw)
    return HandEyeCalibration.from_matrix(X, **args)


@pytest.fixture
def good_file(tmp_path):
    return write_calibration(tmp_path / "handeye.toml", _calibration())


def _edit(path, old, new):
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))
    return path


def test_round_trip(good_file):
    cal = load_calibration(good_file)
    assert cal == _calibration()
    dt, dr = pose_error(cal.matrix(), X_CAL)
    assert dt < 1e-15 and dr < 1e-12
    data = tomllib.loads(good_file.read_text())
    assert set(data) == {"format_version", "robot_id", "scanner_id", "date", "method",
                         "T_flange_scanner", "residuals", "joint_offsets"}
    assert data["joint_offsets"] == [0.0] * 7
    assert data["T_flange_scanner"]["quaternion_wxyz"][0] >= 0.0
    assert data["residuals"]["per_view_rms"] == [8.9e-6, 9.2e-6, 9.0e-6]


def test_joint_offsets_round_trip_and_reach_the_runtime_model(tmp_path):
    """A kinematic calibration's encoder offsets: written, read back, refused out of range, and
    the model the runtime builds from the file places the scanner at FK(q − offsets)."""
    b = np.array([0.0, -1e-3, 1e-3, 1e-3, -1e-3, 1e-3, 0.0])
    path = write_calibration(tmp_path / "handeye.toml", _calibration(joint_offsets=b))
    cal = load_calibration(path)
    np.testing.assert_array_equal(cal.joint_offsets, b)
    q = np.array([0.1, -0.4, 0.2, -2.0, 0.1, 1.8, 0.6])
    from oralscan.runtime.kinematics import Kinematics
    np.testing.assert_allclose(cal.kinematics().fk(q, "scanner"),
                               Kinematics(T_flange_scanner=X_CAL).fk(q - b, "scanner"), atol=1e-12)
    text = path.read_text()
    assert "joint_offsets = [0.0, -0.001, 0.001, 0.001, -0.001, 0.001, 0.0]" in text
    path.write_text(text.replace("joint_offsets = [0.0, -0.001,", "joint_offsets = [0.0, -0.3,"))
    with pytest.raises(CalibrationError, match=r"joint_offsets"):
        load_calibration(path)
    path.write_text(text.replace("joint_offsets = [0.0, -0.001,", "joint_offsets = [-0.001,"))
    with pytest.raises(CalibrationError, match=r"joint_offsets"):
        load_calibration(path)


def test_a_file_without_joint_offsets_means_none(good_file):
    text = good_file.read_text()
    good_file.write_text("\n".join(l for l in text.splitlines() if not l.startswith("joint_offsets")))
    np.testing.assert_array_equal(load_calibration(good_file).joint_offsets, np.zeros(7))


def test_default_date_is_iso8601_utc():
    cal = HandEyeCalibration.from_matrix(X_CAL, method="tsai_lenz", robot_id="r", scanner_id="s",
                                         residuals=RESIDUALS)
    assert cal.date.endswith("+00:00") and "T" in cal.date


def test_negative_w_quaternion_accepted_on_load(good_file):
    q = load_calibration(good_file).T_flange_scanner.quaternion_wxyz
    text = good_file.read_text()
    flipped = "quaternion_wxyz = [" + ", ".join(repr(-v) for v in q) + "]"
    good_file.write_text("\n".join(flipped if line.startswith("quaternion_wxyz") else line
                                   for line in text.splitlines()))
    assert pose_error(load_calibration(good_file).matrix(), X_CAL)[1] < 1e-12


def test_missing_file(tmp_path):
    path = tmp_path / "none.toml"
    with pytest.raises(CalibrationError, match=f"{path} does not exist"):
        load_calibration(path)


def test_corrupt_file(good_file):
    good_file.write_text(good_file.read_text()[:120] + "\n[[[ garbage")
    with pytest.raises(CalibrationError, match=f"{good_file} is not valid TOML"):
        load_calibration(good_file)


def test_non_unit_quaternion(good_file):
    good_file.write_text("\n".join(
        "quaternion_wxyz = [0.9, 0.1, 0.1, 0.1]" if line.startswith("quaternion_wxyz") else line
        for line in good_file.read_text().splitlines()))
    with pytest.raises(CalibrationError) as err:
        load_calibration(good_file)
    assert str(good_file) in str(err.value)
    assert "quaternion_wxyz = [0.9, 0.1, 0.1, 0.1] has norm 0.916515139" in str(err.value)
    assert "must be a unit quaternion" in str(err.value)


@pytest.mark.parametrize("literal", ["nan", "inf", "-inf"])
def test_non_finite_translation(good_file, literal):
    good_file.write_text("\n".join(
        f"translation = [0.0, {literal}, 0.2]" if line.startswith("translation") else line
        for line in good_file.read_text().splitlines()))
    with pytest.raises(CalibrationError, match=r"T_flange_scanner\.translation\[1\] = .* must be finite"):
        load_calibration(good_file)


def test_non_finite_residual(good_file):
    _edit(good_file, "surface_rms = 9.05e-06", "surface_rms = nan")
    with pytest.raises(CalibrationError, match=r"residuals\.surface_rms = nan must be finite"):
        load_calibration(good_file)


def test_missing_and_unknown_keys(good_file):
    text = good_file.read_text()
    good_file.write_text("\n".join(l for l in text.splitlines() if not l.startswith("scanner_id")))
    with pytest.raises(CalibrationError, match="scanner_id is required"):
        load_calibration(good_file)
    good_file.write_text(text.replace("[residuals]", "[residuals]\nrms_typo = 1.0"))
    with pytest.raises(CalibrationError, match=r"unknown key\(s\) residuals\.rms_typo"):
        load_calibration(good_file)


def test_bad_date_and_version(good_file):
    text = good_file.read_text()
    good_file.write_text(text.replace("2026-05-09T07:35:25+00:00", "yesterday"))
    with pytest.raises(CalibrationError, match="'yesterday' is not an ISO-8601 date-time"):
        load_calibration(good_file)
    good_file.write_text(text.replace("format_version = 1", "format_version = 7"))
    with pytest.raises(CalibrationError, match="format_version = 7 is out of range"):
        load_calibration(good_file)


def test_calibration_error_is_a_config_error():
    assert issubclass(CalibrationError, ConfigError) and issubclass(CalibrationError, ValueError)


def test_write_refuses_invalid(tmp_path):
    bad = _calibration(residuals=CalibrationResiduals(math.nan, (), 0.0, 0.0, 3))
    with pytest.raises(CalibrationError, match="refusing to write calibration .*surface_rms"):
        write_calibration(tmp_path / "x.toml", bad)
    assert not (tmp_path / "x.toml").exists()


def test_nominal_check():
    dt, dr = check_against_nominal(X_CAL, X_NOMINAL)
    assert 4e-3 < dt < 5e-3 and 2.5 < math.degrees(dr) < 3.0
    far_t = X_NOMINAL @ make_pose(np.eye(3), np.array([0.0, 0.012, 0.0]))
    with pytest.raises(CalibrationError) as err:
        check_against_nominal(far_t, X_NOMINAL)
    assert ("T_flange_scanner is 12.0 mm and 0.00° from the nominal scanner mount "
            "(allowed 10.0 mm and 5.00°)") in str(err.value)
    far_r = X_NOMINAL @ make_pose(so3_exp(np.radians([0.0, 6.0, 0.0])), np.zeros(3))
    with pytest.raises(CalibrationError, match=r"0\.0 mm and 6\.00° from the nominal"):
        check_against_nominal(far_r, X_NOMINAL)
    check_against_nominal(far_r, X_NOMINAL, NominalBounds(max_rotation=math.radians(7.0)))


def test_load_checked(good_file):
    cal = load_checked_calibration(good_file, X_NOMINAL, robot_id="fr3-lab-1",
                                   scanner_id="lilivis-0042")
    assert cal.robot_id == "fr3-lab-1"
    with pytest.raises(CalibrationError, match=f"calibration file {good_file}: T_flange_scanner is 4.4 mm"):
        load_checked_calibration(good_file, X_NOMINAL, NominalBounds(max_translation=0.002))
    with pytest.raises(CalibrationError, match="robot_id = 'fr3-lab-1' but this system is 'fr3-lab-2'"):
        load_checked_calibration(good_file, X_NOMINAL, robot_id="fr3-lab-2")


def test_default_nominal_is_the_shipped_mount(good_file, tmp_path):
    assert np.allclose(nominal_T_flange_scanner(), X_NOMINAL)
    assert load_checked_calibration(good_file).robot_id == "fr3-lab-1"
    mount = tmp_path / "mount.toml"
    mount.write_text("[scanner_mount]\nwindow_offset = [0.010, 0.0, 0.180]\n")
    with pytest.raises(CalibrationError, match=r"is 17\.9 mm and 2\.69° from the nominal"):
        load_checked_calibration(good_file, nominal_T_flange_scanner(mount))
