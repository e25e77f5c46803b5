"""The hand-eye calibration file (TOML): write, load and validate, and the nominal-mount check.

Layout (all lengths in metres, angles in radians; quaternion order ``(w, x, y, z)``, written with
``w >= 0``, accepted with either sign on load)::

    format_version = 1
    robot_id = "fr3-lab-1"
    scanner_id = "lilivis-0042"
    date = "2026-05-09T07:35:25+00:00"     # ISO-8601
    method = "park_martin+refine"

    [T_flange_scanner]                     # maps scanner-frame points into the flange frame
    translation = [0.001, -0.002, 0.201]   # m
    quaternion_wxyz = [0.5, 0.5, 0.5, 0.5]

    joint_offsets = [0.0, -0.0010, 0.0010, 0.0, 0.0, 0.0, 0.0]   # rad, measured − true (optional)

    [residuals]
    surface_rms = 9.2e-6                   # m, joint ICP point-to-surface RMS
    per_view_rms = [9.1e-6, ...]           # m
    rotation_rms = 1.1e-4                  # rad, AX = XB per-motion rotation residual RMS
    translation_rms = 7.0e-6               # m, AX = XB per-motion translation residual RMS
    n_views = 12

A file that is missing, unreadable, not TOML, missing a key, holding an unknown key, a
non-finite number or a non-unit quaternion raises :class:`CalibrationError` naming the file and
the problem. :func:`check_against_nominal` refuses a calibration farther from the nominal mount
(by default the shipped scanner-mount config, ``oralscan.drivers.fr3.description``) than
configurable bounds; :func:`load_checked_calibration` does both, for the runtime.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from oralscan.drivers.config import ConfigError, from_dict, param, to_dict
from oralscan.drivers.fr3 import description

from oralscan.drivers.transforms import make_pose, matrix_from_quat_wxyz, pose_error, quat_wxyz_from_matrix
from oralscan.runtime.kinematics import Kinematics

__all__ = ["CalibrationError", "MountTransform", "CalibrationResiduals", "HandEyeCalibration",
           "NominalBounds", "write_calibration", "load_calibration", "check_against_nominal",
           "load_checked_calibration", "nominal_T_flange_scanner", "FORMAT_VERSION"]

FORMAT_VERSION = 1
_QUAT_TOL = 1e-6


class CalibrationError(ConfigError):
    """A calibration file is missing, corrupt, inconsistent or too far from the nominal mount."""


@dataclass(frozen=True)
class MountTransform:
    """``T_flange_scanner`` as translation and unit quaternion."""

    translation: tuple[float, float, float] = param(lo=-1.0, hi=1.0, unit="m",
                                                    doc="scanner origin in the flange frame")
    quaternion_wxyz: tuple[float, float, float, float] = param(
        lo=-1.0, hi=1.0, doc="rotation flange←scanner as a unit quaternion (w, x, y, z)")

    def __post_init__(self) -> None:
        norm = math.sqrt(sum(float(c) ** 2 for c in self.quaternion_wxyz))
        if abs(norm - 1.0) > _QUAT_TOL:
            raise ValueError(f"quaternion_wxyz = {list(self.quaternion_wxyz)} "
                             f"has norm {norm:.9g}; it must be a unit quaternion "
                             f"(|norm - 1| <= {_QUAT_TOL:g})")


@dataclass(frozen=True)
class CalibrationResiduals:
    """How well the calibration explains its own data."""

    surface_rms: float = param(lo=0.0, hi=0.1, unit="m",
                               doc="RMS point-to-surface distance after joint refinement")
    per_view_rms: tuple[float, ...] = param(lo=0.0, hi=0.1, unit="m",
                                            doc="RMS point-to-surface distance of each view")
    rotation_rms: float = param(lo=0.0, hi=math.pi, unit="rad",
                                doc="AX = XB per-motion rotation residual RMS")
    translation_rms: float = param(lo=0.0, hi=1.0, unit="m",
                                   doc="AX = XB per-motion translation residual RMS")
    n_views: int = param(lo=0, hi=1_000_000, doc="views used in the solve")


def _check_date(text: str) -> None:
    try:
        datetime.fromisoformat(text)
    except ValueError:
        raise ValueError(f"date = {text!r} is not an ISO-8601 date-time") from None


@dataclass(frozen=True)
class HandEyeCalibration:
    """Contents of one calibration file."""

    robot_id: str = param(doc="identifier of the robot arm the calibration belongs to")
    scanner_id: str = param(doc="identifier of the scanner the calibration belongs to")
    date: str = param(doc="when the calibration was solved, ISO-8601")
    method: str = param(doc="how X was obtained, e.g. 'park_martin+refine'")
    T_flange_scanner: MountTransform = param(doc="the hand-eye transform")
    residuals: CalibrationResiduals = param(doc="fit quality of the solve")
    joint_offsets: tuple[float, float, float, float, float, float, float] = param(
        (0.0,) * 7, lo=-0.05, hi=0.05, unit="rad",
        doc="encoder offsets, measured − true, joints 1-7 (a kinematic calibration; zeros: none fitted)")
    format_version: int = param(FORMAT_VERSION, lo=FORMAT_VERSION, hi=FORMAT_VERSION,
                                doc="file layout version")

    def __post_init__(self) -> None:
        for name in ("robot_id", "scanner_id", "method"):
            if not getattr(self, name).strip():
                raise ValueError(f"{name} must not be empty")
        _check_date(self.date)

    def matrix(self) -> np.ndarray:
        """``T_flange_scanner`` (4, 4), m."""
        return make_pose(matrix_from_quat_wxyz(np.array(self.T_flange_scanner.quaternion_wxyz)),
                         np.array(self.T_flange_scanner.translation))

    @classmethod
    def from_matrix(cls, X: np.ndarray, *, method: str, robot_id: str, scanner_id: str,
                    residuals: CalibrationResiduals, date: str | None = None,
                    joint_offsets: np.ndarray | None = None) -> "HandEyeCalibration":
        """Build from ``X = T_flange_scanner`` (4, 4) and the encoder offsets (7,) rad (None:
        zeros); ``date`` defaults to now (UTC)."""
        X = np.asarray(X, dtype=float)
        if X.shape != (4, 4) or not np.all(np.isfinite(X)):
            raise CalibrationError(f"T_flange_scanner must be a finite (4, 4) pose, got {X.shape}")
        q = quat_wxyz_from_matrix(X[:3, :3])
        return cls(robot_id=robot_id, scanner_id=scanner_id,
                   date=date or datetime.now(timezone.utc).isoformat(timespec="seconds"),
                   method=method,
                   T_flange_scanner=MountTransform(tuple(float(v) for v in X[:3, 3]),
                                                   tuple(float(v) for v in q)),
                   residuals=residuals,
                   joint_offsets=tuple(float(v) for v in (np.zeros(7) if joint_offsets is None
                                                          else np.asarray(joint_offsets, dtype=float).reshape(7))))

    def kinematics(self) -> Kinematics:
        """The runtime's robot model with this calibration: its mount and encoder offsets."""
        return Kinematics(T_flange_scanner=self.matrix(), joint_offsets=np.array(self.joint_offsets))


@dataclass(frozen=True)
class NominalBounds:
    """How far a calibration may lie from the nominal scanner mount before it is refused."""

    max_translation: float = param(0.010, lo=0.0, hi=0.2, unit="m",
                                   doc="largest accepted distance of the calibrated scanner "
                                       "origin from the nominal one")
    max_rotation: float = param(math.radians(5.0), lo=0.0, hi=math.pi, unit="rad",
                                doc="largest accepted rotation between calibrated and nominal")


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} to TOML")


def _toml_text(data: dict) -> str:
    head = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    lines = ["# OralScan hand-eye calibration (lengths m, angles rad, quaternion w, x, y, z)"]
    lines += head
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def write_calibration(path: str | Path, calibration: HandEyeCalibration) -> Path:
    """Write ``calibration`` to ``path`` (TOML, atomically: temp file then rename).

    Raises:
        CalibrationError: the calibration holds an invalid value (checked as on load).
    """
    path = Path(path)
    data = to_dict(calibration)
    try:
        from_dict(HandEyeCalibration, data)
    except ConfigError as exc:
        raise CalibrationError(f"refusing to write calibration {path}: {exc}") from None
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(_toml_text(data), encoding="utf-8")
    tmp.replace(path)
    return path


def load_calibration(path: str | Path) -> HandEyeCalibration:
    """Read and validate a calibration file.

    Raises:
        CalibrationError: naming the file and the problem (missing, not TOML, missing or unknown
            key, non-finite number, non-unit quaternion, bad date).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError(f"calibration file {path} does not exist (solve a calibration "
                               f"first, or point the runtime at the right file)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"calibration file {path} cannot be read: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"calibration file {path} is not valid TOML: {exc}") from None
    try:
        return from_dict(HandEyeCalibration, data)
    except ConfigError as exc:
        raise CalibrationError(f"calibration file {path}: {exc}") from None


def nominal_T_flange_scanner(mount_path: str | Path | None = None) -> np.ndarray:
    """(4, 4) design ``T_flange_scanner`` of the scanner mount config (the shipped
    ``scanner_mount.toml`` when ``mount_path`` is None), from ``oralscan.drivers.fr3.description``."""
    mount = description.load_mount() if mount_path is None else description.load_mount(mount_path)
    return description.T_flange_scanner(mount)


def check_against_nominal(X: np.ndarray, T_flange_scanner_nominal: np.ndarray | None = None,
                          bounds: NominalBounds = NominalBounds(),
                          source: str = "calibration") -> tuple[float, float]:
    """Refuse a hand-eye transform too far from the nominal mount.

    Args:
        X: (4, 4) calibrated ``T_flange_scanner``.
        T_flange_scanner_nominal: (4, 4) the mount's design transform; None: the shipped mount
            config's (:func:`nominal_T_flange_scanner`).
        bounds: accepted distance (m) and rotation (rad).
        source: what to name in the error (e.g. the file path).

    Returns:
        (translation offset m, rotation offset rad) from nominal.

    Raises:
        CalibrationError: either offset exceeds its bound.
    """
    if T_flange_scanner_nominal is None:
        T_flange_scanner_nominal = nominal_T_flange_scanner()
    dt, dr = pose_error(np.asarray(X, float), np.asarray(T_flange_scanner_nominal, float))
    if dt > bounds.max_translation or dr > bounds.max_rotation:
        raise CalibrationError(
            f"{source}: T_flange_scanner is {dt * 1e3:.1f} mm and {math.degrees(dr):.2f}° from "
            f"the nominal scanner mount (allowed {bounds.max_translation * 1e3:.1f} mm and "
            f"{math.degrees(bounds.max_rotation):.2f}°): check the mount and re-run the "
            f"calibration, or use the calibration that belongs to this robot and scanner")
    return dt, dr


def load_checked_calibration(path: str | Path, T_flange_scanner_nominal: np.ndarray | None = None,
                             bounds: NominalBounds = NominalBounds(), *,
                             robot_id: str | None = None,
                             scanner_id: str | None = None) -> HandEyeCalibration:
    """:func:`load_calibration`, then refuse it if it belongs to another robot or scanner (when
    ``robot_id`` / ``scanner_id`` are given) or lies outside ``bounds`` of the nominal mount
    (None: the shipped mount config's). Raises :class:`CalibrationError`."""
    cal = load_calibration(path)
    for name, want in (("robot_id", robot_id), ("scanner_id", scanner_id)):
        if want is not None and getattr(cal, name) != want:
            raise CalibrationError(f"calibration file {path}: {name} = {getattr(cal, name)!r} "
                                   f"but this system is {want!r}")
    check_against_nominal(cal.matrix(), T_flange_scanner_nominal, bounds,
                          source=f"calibration file {path}")
    return cal
