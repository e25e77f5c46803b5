"""The FR3 + scanner description: one URDF for Pinocchio and MuJoCo, mount config, limits."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from oralscan.drivers.config import ConfigError
from oralscan.drivers.fr3 import description as d
from oralscan.drivers.fr3 import limits as L


@pytest.fixture(scope="module")
def models():
    text = d.URDF_PATH.read_text()
    pm = pin.buildModelFromXML(text)
    mm = mujoco.MjModel.from_xml_string(text)
    return pm, mm


def _assert_same_xml(a: ET.Element, b: ET.Element, path: str = "") -> None:
    """Same tags, attributes and structure; numbers compared numerically (rel 1e-9), not as text,
    so a last-digit difference between numpy/pinocchio builds is not a different description."""
    here = f"{path}/{a.tag}[{a.get('name', '')}]"
    assert a.tag == b.tag and set(a.attrib) == set(b.attrib), here
    for key, va in a.attrib.items():
        vb = b.attrib[key]
        try:
            na, nb = [float(x) for x in va.split()], [float(x) for x in vb.split()]
        except ValueError:
            assert va == vb, f"{here}@{key}: {va!r} != {vb!r}"
            continue
        assert na == pytest.approx(nb, rel=1e-9, abs=1e-12), f"{here}@{key}: {va!r} != {vb!r}"
    assert len(a) == len(b), here
    for ca, cb in zip(a, b):
        _assert_same_xml(ca, cb, here)


def test_shipped_urdf_is_the_rendering_of_the_shipped_mount():
    _assert_same_xml(ET.fromstring(d.URDF_PATH.read_text()),
                     ET.fromstring(d.render_urdf(d.load_mount(d.MOUNT_PATH))))
    assert d.load_mount(d.MOUNT_PATH) == d.ScannerMountConfig()


def test_both_parsers_see_the_same_joints_frames_and_limits(models):
    pm, mm = models
    assert pm.nq == 7 and mm.nq == 7
    assert tuple(pm.names[1:]) == d.JOINT_NAMES
    assert tuple(mm.joint(i).name for i in range(mm.njnt)) == d.JOINT_NAMES
    for name in d.FRAME_NAMES:
        assert pm.existFrame(name)
        assert mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_BODY, name) >= 0
    np.testing.assert_array_equal(pm.lowerPositionLimit, L.Q_MIN)
    np.testing.assert_array_equal(pm.upperPositionLimit, L.Q_MAX)
    np.testing.assert_array_equal(pm.velocityLimit, L.DQ_MAX)
    np.testing.assert_array_equal(pm.effortLimit, L.TAU_MAX)
    np.testing.assert_array_equal(mm.jnt_range, np.column_stack([L.Q_MIN, L.Q_MAX]))
    scanner_geoms = [mm.geom(i).name for i in range(mm.ngeom) if mm.geom_bodyid[i] == mm.body("scanner").id]
    assert scanner_geoms and all(n.startswith("scanner_") for n in scanner_geoms)


def test_inertias_are_physical(models):
    pm, mm = models
    for inertia in pm.inertias[1:]:
        assert inertia.mass > 0
        eig = np.linalg.eigvalsh(inertia.inertia)
        assert np.all(eig > 0)
        assert eig[0] + eig[1] >= eig[2] - 1e-12
    moving = mm.body_mass[mm.body("fr3_link1").id:]
    assert moving.sum() > 15.0  # an FR3 arm weighs about 18 kg


def test_fk_at_zero_matches_franka_chain(models):
    pm, _ = models
    data = pm.createData()
    pin.framesForwardKinematics(pm, data, np.zeros(7))
    flange = data.oMf[pm.getFrameId("fr3_flange")]
    # x = a4 + a5 + a7, z = d1 + d3 + d5 - flange
    expected = [0.0825 - 0.0825 + 0.088, 0.0, 0.333 + 0.316 + 0.384 - 0.107]
    np.testing.assert_allclose(flange.translation, expected, atol=1e-12)
    np.testing.assert_allclose(flange.rotation, np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    link4 = data.oMf[pm.getFrameId("fr3_link4")]
    np.testing.assert_allclose(link4.translation, [0.0825, 0, 0.333 + 0.316], atol=1e-12)
    link7 = data.oMf[pm.getFrameId("fr3_link7")]
    np.testing.assert_allclose(link7.translation, [0.088, 0, 0.333 + 0.316 + 0.384], atol=1e-12)


def test_pinocchio_and_mujoco_fk_agree(models):
    pm, mm = models
    pdata, mdata = pm.createData(), mujoco.MjData(mm)
    rng = np.random.default_rng(0)
    worst = 0.0
    for q in rng.uniform(L.Q_MIN, L.Q_MAX, (1000, 7)):
        pin.framesForwardKinematics(pm, pdata, q)
        mdata.qpos[:] = q
        mujoco.mj_kinematics(mm, mdata)
        for name in ("fr3_flange", "scanner", "tcp"):
            T = pdata.oMf[pm.getFrameId(name)]
            b = mm.body(name).id
            worst = max(worst, np.abs(T.translation - mdata.xpos[b]).max())
            np.testing.assert_allclose(mdata.xmat[b].reshape(3, 3), T.rotation, atol=1e-9)
    assert worst < 1e-9


def test_default_mount_matches_documented_frames():
    T = d.T_flange_scanner()
    R = T[:3, :3]
    np.testing.assert_allclose(R[:, 0], [0, 1, 0], atol=1e-12)  # x_s = +y_f
    np.testing.assert_allclose(R[:, 1], [0, 0, 1], atol=1e-12)  # y_s = +z_f
    np.testing.assert_allclose(R[:, 2], [1, 0, 0], atol=1e-12)  # z_s = +x_f (view)
    np.testing.assert_allclose(T[:3, 3], [0.010, 0, 0.200])
    T_st = np.eye(4)
    T_st[2, 3] = 0.0115
    np.testing.assert_allclose(d.T_scanner_tcp(), T_st)


def test_calibrated_mount_renders_matching_urdf():
    mount = d.ScannerMountConfig(window_offset=(0.012, 0.003, 0.19), rotation_rpy=(1.5, 0.1, 1.6), tcp_offset=0.01)
    pm = pin.buildModelFromXML(d.render_urdf(mount))
    data = pm.createData()
    q = np.array([0.1, -0.3, 0.2, -2.0, 0.1, 1.9, 0.7])
    pin.framesForwardKinematics(pm, data, q)
    T_f = data.oMf[pm.getFrameId("fr3_flange")].homogeneous
    T_t = data.oMf[pm.getFrameId("tcp")].homogeneous
    np.testing.assert_allclose(T_t, T_f @ d.T_flange_scanner(mount) @ d.T_scanner_tcp(mount), atol=1e-12)
    mujoco.MjModel.from_xml_string(d.render_urdf(mount))


def test_mount_config_errors_name_the_key(tmp_path):
    bad = tmp_path / "m.toml"
    bad.write_text("[scanner_mount]\nwand_radius = 0.5\n")
    with pytest.raises(ConfigError, match="wand_radius"):
        d.load_mount(bad)
    bad.write_text("[scanner_mount]\nwand_lenght = 0.2\n")
    with pytest.raises(ConfigError, match="wand_lenght"):
        d.load_mount(bad)
    bad.write_text("[scanner_mount]\nwindow_offset = [0.0, 0.0, 0.3]\n")
    with pytest.raises(ConfigError, match="window_offset"):
        d.load_mount(bad)


def test_position_dependent_velocity_limits():
    q = (L.Q_MIN + L.Q_MAX) / 2
    lo, up = L.velocity_limits(q)
    assert np.all(lo <= 0) and np.all(up >= 0)
    q1 = 2.7
    _, up = L.velocity_limits(np.array([q1, 0, 0, -1.5, 0, 2.0, 0]))
    assert up[0] == pytest.approx(min(2.62, max(0.0, -0.30 + math.sqrt(12.0 * (2.75010 - q1)))))
    lo, up = L.velocity_limits(L.Q_MAX)
    assert np.all(up < 0.3)  # near the upper limits little positive speed is left
    lo, _ = L.velocity_limits(L.Q_MIN)
    assert np.all(lo > -0.3)
    batch = np.tile(q, (4, 3, 1))
    lo, up = L.velocity_limits(batch)
    assert lo.shape == up.shape == (4, 3, 7)
    with pytest.raises(ValueError, match="q"):
        L.velocity_limits(np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        L.velocity_limits(np.full(7, np.nan))
