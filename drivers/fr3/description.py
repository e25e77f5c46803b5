"""The FR3 + intraoral-scanner description: one URDF for Pinocchio and MuJoCo.

The URDF is *rendered* from Franka's published kinematic chain, the FR3 limits
(:mod:`oralscan.drivers.fr3.limits`) and a scanner-mount config (:class:`ScannerMountConfig`), so a
calibrated mount gives a matching URDF. The shipped ``fr3.urdf`` is the rendering of the default
mount (``scanner_mount.toml``); regenerate it with ``python -m oralscan.drivers.fr3.description``.

Links: ``fr3_link0`` (base) … ``fr3_link7``, ``fr3_flange`` (fixed, 0.107 m along link 7's z),
``scanner`` (fixed at ``T_flange_scanner``, the optical frame: z along the view, x right, y down;
it carries the wand's collision geometry) and ``tcp`` (fixed at ``T_scanner_tcp``). Collision
geometry is capsules, each written as a cylinder plus two end spheres (exactly a capsule, and
both urdfdom and MuJoCo parse it). Inertias are those of solid capsules of the link's mass, so
they are positive definite and satisfy the triangle inequality. A ``<mujoco>`` block keeps
fixed-joint bodies (``fusestatic="false"``) so MuJoCo has ``fr3_flange``, ``scanner`` and ``tcp``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from oralscan.drivers.config import ConfigError, load_toml, param
from oralscan.drivers.fr3 import limits

__all__ = [
    "JOINT_NAMES", "FRAME_NAMES", "URDF_PATH", "MOUNT_PATH", "ScannerMountConfig",
    "render_urdf", "T_flange_scanner", "T_scanner_tcp", "load_mount",
]

JOINT_NAMES: tuple[str, ...] = tuple(f"fr3_joint{i}" for i in range(1, 8))
#: frames every consumer may rely on (URDF link names = MuJoCo body names)
FRAME_NAMES: tuple[str, ...] = tuple(f"fr3_link{i}" for i in range(8)) + ("fr3_flange", "scanner", "tcp")
URDF_PATH = Path(__file__).with_name("fr3.urdf")
MOUNT_PATH = Path(__file__).with_name("scanner_mount.toml")

_HALF_PI = math.pi / 2
# Franka's chain (kinematics.yaml): joint i origin (xyz m, rpy rad) in link i-1.
_JOINT_ORIGINS = (
    ((0.0, 0.0, 0.333), (0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (-_HALF_PI, 0.0, 0.0)),
    ((0.0, -0.316, 0.0), (_HALF_PI, 0.0, 0.0)),
    ((0.0825, 0.0, 0.0), (_HALF_PI, 0.0, 0.0)),
    ((-0.0825, 0.384, 0.0), (-_HALF_PI, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (_HALF_PI, 0.0, 0.0)),
    ((0.088, 0.0, 0.0), (_HALF_PI, 0.0, 0.0)),
)
FLANGE_OFFSET = 0.107  # m, link 7 origin → flange along link 7 z

# Per link: mass (kg) and collision capsules (p0 (3,) m, p1 (3,) m, radius m) in the link frame.
_LINKS = (
    ("fr3_link0", 2.4, (((-0.04, 0.0, 0.05), (-0.04, 0.0, 0.14), 0.09),)),
    ("fr3_link1", 2.9, (((0.0, 0.0, -0.283), (0.0, 0.0, -0.05), 0.06),)),
    ("fr3_link2", 2.7, (((0.0, 0.0, -0.06), (0.0, 0.0, 0.06), 0.06),)),
    ("fr3_link3", 2.4, (((0.0, 0.0, -0.22), (0.0, 0.0, -0.07), 0.06),)),
    ("fr3_link4", 2.4, (((0.0, 0.0, -0.06), (0.0, 0.0, 0.06), 0.06),)),
    ("fr3_link5", 2.6, (((0.0, 0.0, -0.31), (0.0, 0.0, -0.21), 0.06),
                        ((0.0, 0.08, -0.20), (0.0, 0.08, -0.06), 0.025))),
    ("fr3_link6", 1.5, (((0.0, 0.0, -0.07), (0.0, 0.0, 0.01), 0.05),)),
    ("fr3_link7", 0.6, (((0.0, 0.0, -0.06), (0.0, 0.0, 0.06), 0.04),)),
)


@dataclass(frozen=True)
class ScannerMountConfig:
    """Where the intraoral scanner sits on the flange (config section ``scanner_mount``).

    The wand is a capsule along flange +z from the flange face to ``wand_length``; its optical
    window (origin of the ``scanner`` frame) is at ``window_offset`` in flange coordinates —
    by default on the wand's surface, 0.20 m out, looking along flange +x.
    """

    wand_length: float = param(0.215, lo=0.02, hi=0.5, unit="m",
                               doc="wand extent along flange +z from the flange face")
    wand_radius: float = param(0.010, lo=0.002, hi=0.05, unit="m",
                               doc="radius of the wand's collision capsule")
    window_offset: tuple[float, float, float] = param(
        (0.010, 0.0, 0.200), lo=-0.5, hi=0.5, unit="m",
        doc="scanner optical-frame origin in flange coordinates (x, y, z)")
    rotation_rpy: tuple[float, float, float] = param(
        (_HALF_PI, 0.0, _HALF_PI), lo=-math.pi, hi=math.pi, unit="rad",
        doc="R_flange_scanner as URDF roll, pitch, yaw: R = Rz(yaw) Ry(pitch) Rx(roll)")
    tcp_offset: float = param(0.0115, lo=0.0, hi=0.05, unit="m",
                              doc="tcp (scanpoint) along scanner +z: mid working distance")
    mass: float = param(0.45, lo=0.0, hi=3.0, unit="kg",
                        doc="scanner and mount mass, lumped at the wand's centre")

    def __post_init__(self) -> None:
        if not 0.0 < self.window_offset[2] <= self.wand_length:
            raise ConfigError(f"window_offset[2] = {self.window_offset[2]!r} must lie on the wand: "
                              f"allowed 0 < value <= wand_length = {self.wand_length!r} (m)")
        if self.wand_length < 2 * self.wand_radius:
            raise ConfigError(f"wand_length = {self.wand_length!r} must be at least twice "
                              f"wand_radius = {self.wand_radius!r} (m)")


def load_mount(path: str | Path = MOUNT_PATH, section: str = "scanner_mount") -> ScannerMountConfig:
    """Load a :class:`ScannerMountConfig` from the ``[section]`` table of a TOML file.

    Raises:
        ConfigError: missing file, bad TOML, unknown key or out-of-range value (names the key).
    """
    return load_toml(ScannerMountConfig, path, section=section)


def _rpy_matrix(rpy: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """(3,3) rotation Rz(yaw) Ry(pitch) Rx(roll) from URDF rpy (rad)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def _matrix_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF rpy (rad) of a (3,3) rotation (inverse of :func:`_rpy_matrix`)."""
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if math.hypot(R[0, 0], R[1, 0]) < 1e-12:  # gimbal lock: put everything into roll
        return math.atan2(-R[1, 2], R[1, 1]), pitch, 0.0
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


def _transform(xyz, R) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = xyz
    return T


def T_flange_scanner(mount: ScannerMountConfig | None = None) -> np.ndarray:
    """(4,4) transform mapping scanner-frame points into the flange frame (m)."""
    mount = mount or ScannerMountConfig()
    return _transform(mount.window_offset, _rpy_matrix(mount.rotation_rpy))


def T_scanner_tcp(mount: ScannerMountConfig | None = None) -> np.ndarray:
    """(4,4) transform mapping tcp-frame points into the scanner frame: tcp_offset along +z."""
    mount = mount or ScannerMountConfig()
    return _transform((0.0, 0.0, mount.tcp_offset), np.eye(3))


def _f(x: float) -> str:
    """Shortest text that round-trips the float exactly (keeps both parsers bit-identical)."""
    x = float(x)
    return "0" if x == 0.0 else repr(x)


def _v(xs) -> str:
    return " ".join(_f(x) for x in xs)


def _capsule_inertia(capsules, mass: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre of mass (3,) m and inertia about it (3,3) kg m² of solid capsules sharing ``mass``
    by volume (each approximated by a solid cylinder spanning its full length)."""
    vols, coms, inertias = [], [], []
    for p0, p1, r in capsules:
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        length = float(np.linalg.norm(p1 - p0)) + 2 * r
        vols.append(math.pi * r * r * length)
        coms.append(0.5 * (p0 + p1))
        axis = (p1 - p0) / max(np.linalg.norm(p1 - p0), 1e-12)
        i_axial, i_perp = 0.5 * r * r, (3 * r * r + length * length) / 12.0
        inertias.append(i_perp * np.eye(3) + (i_axial - i_perp) * np.outer(axis, axis))
    masses = mass * np.array(vols) / sum(vols)
    com = sum(m * c for m, c in zip(masses, coms)) / mass
    inertia = np.zeros((3, 3))
    for m, c, i_unit in zip(masses, coms, inertias):
        d = c - com
        inertia += m * i_unit + m * (d @ d * np.eye(3) - np.outer(d, d))
    return com, inertia


def _inertial_xml(capsules, mass: float) -> str:
    com, I = _capsule_inertia(capsules, mass)
    return (f'    <inertial>\n      <origin xyz="{_v(com)}" rpy="0 0 0"/>\n'
            f'      <mass value="{_f(mass)}"/>\n'
            f'      <inertia ixx="{_f(I[0, 0])}" ixy="{_f(I[0, 1])}" ixz="{_f(I[0, 2])}" '
            f'iyy="{_f(I[1, 1])}" iyz="{_f(I[1, 2])}" izz="{_f(I[2, 2])}"/>\n    </inertial>\n')


def _capsule_xml(name: str, p0, p1, r: float) -> str:
    """A capsule as three collision elements: cylinder ``name`` and spheres ``name_s0/_s1``."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    z = axis / length
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    rpy = _matrix_rpy(np.column_stack([x, np.cross(z, x), z]))
    out = (f'    <collision name="{name}">\n      <origin xyz="{_v(0.5 * (p0 + p1))}" rpy="{_v(rpy)}"/>\n'
           f'      <geometry><cylinder radius="{_f(r)}" length="{_f(length)}"/></geometry>\n'
           f'    </collision>\n')
    for i, p in enumerate((p0, p1)):
        out += (f'    <collision name="{name}_s{i}">\n      <origin xyz="{_v(p)}" rpy="0 0 0"/>\n'
                f'      <geometry><sphere radius="{_f(r)}"/></geometry>\n    </collision>\n')
    return out


def _fixed_joint_xml(name: str, parent: str, child: str, T: np.ndarray) -> str:
    return (f'  <joint name="{name}" type="fixed">\n    <parent link="{parent}"/>\n'
            f'    <child link="{child}"/>\n'
            f'    <origin xyz="{_v(T[:3, 3])}" rpy="{_v(_matrix_rpy(T[:3, :3]))}"/>\n  </joint>\n')


def render_urdf(mount: ScannerMountConfig | None = None) -> str:
    """The FR3 + scanner URDF text for ``mount`` (default mount if None).

    Returns:
        URDF XML (str) loadable by ``pinocchio.buildModelFromXML`` and
        ``mujoco.MjModel.from_xml_string``.
    """
    mount = mount or ScannerMountConfig()
    parts = ['<?xml version="1.0"?>\n',
             "<!-- Generated by oralscan.drivers.fr3.description.render_urdf; do not edit. -->\n",
             '<robot name="fr3_scanner">\n',
             '  <mujoco>\n    <compiler angle="radian" discardvisual="false" fusestatic="false"/>\n'
             '  </mujoco>\n']
    for i, (name, mass, capsules) in enumerate(_LINKS):
        parts.append(f'  <link name="{name}">\n')
        parts.append(_inertial_xml(capsules, mass))
        for j, (p0, p1, r) in enumerate(capsules):
            parts.append(_capsule_xml(f"{name}_c{j}", p0, p1, r))
        parts.append("  </link>\n")
        if i < 7:
            xyz, rpy = _JOINT_ORIGINS[i]
            parts.append(
                f'  <joint name="{JOINT_NAMES[i]}" type="revolute">\n'
                f'    <parent link="{name}"/>\n    <child link="{_LINKS[i + 1][0]}"/>\n'
                f'    <origin xyz="{_v(xyz)}" rpy="{_v(rpy)}"/>\n    <axis xyz="0 0 1"/>\n'
                f'    <limit lower="{_f(limits.Q_MIN[i])}" upper="{_f(limits.Q_MAX[i])}" '
                f'effort="{_f(limits.TAU_MAX[i])}" velocity="{_f(limits.DQ_MAX[i])}"/>\n'
                f"  </joint>\n")
    parts.append('  <link name="fr3_flange"/>\n')
    parts.append(_fixed_joint_xml("fr3_joint8", "fr3_link7", "fr3_flange",
                                  _transform((0.0, 0.0, FLANGE_OFFSET), np.eye(3))))
    # The wand in scanner coordinates (it is defined along flange +z).
    T_sf = np.linalg.inv(T_flange_scanner(mount))
    r, length = mount.wand_radius, mount.wand_length
    p0 = (T_sf @ np.array([0.0, 0.0, r, 1.0]))[:3]
    p1 = (T_sf @ np.array([0.0, 0.0, length - r, 1.0]))[:3]
    wand = ((p0, p1, r),)
    parts.append('  <link name="scanner">\n')
    if mount.mass > 0.0:
        parts.append(_inertial_xml(wand, mount.mass))
    parts.append(_capsule_xml("scanner_wand", p0, p1, r))
    parts.append("  </link>\n")
    parts.append(_fixed_joint_xml("scanner_mount", "fr3_flange", "scanner", T_flange_scanner(mount)))
    parts.append('  <link name="tcp"/>\n')
    parts.append(_fixed_joint_xml("tcp_joint", "scanner", "tcp", T_scanner_tcp(mount)))
    parts.append("</robot>\n")
    return "".join(parts)


def main() -> None:
    """Regenerate the shipped ``fr3.urdf`` from ``scanner_mount.toml``."""
    URDF_PATH.write_text(render_urdf(load_mount(MOUNT_PATH)), encoding="utf-8")
    print(f"wrote {URDF_PATH}")


if __name__ == "__main__":
    main()
