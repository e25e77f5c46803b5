"""The MuJoCo twin world: same URDF as Pinocchio, joint tracking at 1 kHz, jaw contacts."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from oralscan.drivers.config import ConfigError, from_dict
from oralscan.drivers.fr3 import limits as L
from oralscan.drivers.fr3.otg import JointFollower
from oralscan.runtime.kinematics import Kinematics
from oralscan.sim_twin.world import World, WorldConfig

Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])


@pytest.fixture(scope="module")
def kin():
    return Kinematics()


def _sphere(radius=0.02):
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=20)
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def _jaw_ahead_of_tcp(kin, distance):
    """A jaw pose `distance` ahead of the tcp at Q0, along the scanner's view (+z)."""
    T_tcp = kin.fk(Q0)
    T = np.eye(4)
    T[:3, 3] = T_tcp[:3, 3] + distance * T_tcp[:3, 2]
    return T


@pytest.fixture(scope="module")
def world(kin):
    V, F = _sphere()
    return World(V, F, _jaw_ahead_of_tcp(kin, 0.03))


def test_mujoco_and_pinocchio_agree_on_frames_in_world(world, kin):
    rng = np.random.default_rng(0)
    for q in rng.uniform(L.Q_MIN, L.Q_MAX, (200, 7)):
        world.reset(q)
        np.testing.assert_allclose(world.q, q)
        for frame, body in (("tcp", "tcp"), ("scanner", "scanner"), ("flange", "fr3_flange")):
            np.testing.assert_allclose(world.T_world_frame(body), kin.fk(q, frame), atol=1e-9)
    T_jaw = _jaw_ahead_of_tcp(kin, 0.03)
    np.testing.assert_allclose(world.T_world_frame("jaw"), T_jaw, atol=1e-12)


def test_step_target_is_tracked_with_gravity_compensation(world):
    world.reset(Q0)
    target = Q0 + np.array([0.1, -0.1, 0.1, 0.1, -0.1, 0.1, -0.1])
    world.set_target(target)
    world.step(1500)
    assert world.time_ns == 1_500_000_000
    assert np.abs(world.q - target).max() < 1e-4
    assert np.abs(world.dq).max() < 1e-3
    assert np.all(np.abs(world.tau) <= L.TAU_MAX + 1e-9)
    assert world.contacts() == []


def test_follower_trajectory_is_tracked_at_1khz(world):
    follower = JointFollower(0.001, L.ScaledLimits(0.5))
    world.reset(Q0)
    follower.reset(Q0)
    target = Q0 + np.array([0.4, 0.3, -0.3, 0.4, 0.5, -0.4, 0.6])
    worst = 0.0
    for _ in range(2000):
        s = follower.step(target)
        world.set_target(s.q, s.dq)
        world.step()
        worst = max(worst, np.abs(world.q - s.q).max())
    assert worst < 0.02
    assert np.abs(world.q - target).max() < 1e-3


def test_wand_driven_into_jaw_reports_contacts(world, kin):
    world.reset(Q0)
    world.step(100)
    assert world.contacts() == []  # the sphere surface is 10 mm beyond the tcp
    T_goal = kin.fk(Q0)
    T_goal[:3, 3] += 0.03 * T_goal[:3, 2]  # tcp into the sphere's centre
    q_goal, ok, _ = kin.solve_ik(Q0, T_goal)
    assert ok
    world.set_target(q_goal)
    world.step(500)
    events = world.contacts()
    assert events
    assert all(e.robot_geom.startswith("scanner_") and e.jaw_geom.startswith("jaw_") for e in events)
    assert max(e.penetration for e in events) > 0
    assert all(0 < e.time_ns <= world.time_ns for e in events)
    assert np.abs(world.q - q_goal).max() > 1e-3  # the jaw stops the wand
    assert world.contacts() == [] or world.contacts() == []  # drained


def test_concave_jaw_is_not_its_convex_hull(kin):
    # The wand passes through the hole of a torus: MuJoCo's convex hull of the whole mesh would
    # touch it, the cell decomposition must not.
    torus = o3d.geometry.TriangleMesh.create_torus(torus_radius=0.03, tube_radius=0.008)
    V, F = np.asarray(torus.vertices), np.asarray(torus.triangles)
    T_flange = kin.fk(Q0, "flange")
    T = np.eye(4)
    T[:3, :3] = T_flange[:3, :3]  # torus axis (its z) along the wand (flange z)
    T[:3, 3] = T_flange[:3, 3] + 0.15 * T_flange[:3, 2]
    w = World(V, F, T)
    w.reset(Q0)
    w.step(50)
    assert w.contacts() == []
    assert len(w.jaw_geom_names) > 20


def test_bad_inputs(world, kin):
    V, F = _sphere()
    with pytest.raises(ValueError, match="jaw_vertices"):
        World(V[:, :2], F, np.eye(4))
    with pytest.raises(ValueError, match="jaw_faces"):
        World(V, F + len(V), np.eye(4))
    with pytest.raises(ValueError, match="T_world_jaw"):
        World(V, F, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="q"):
        world.set_target(np.full(7, np.nan))
    with pytest.raises(ValueError, match="name"):
        world.T_world_frame("camera")
    with pytest.raises(ConfigError, match="timestep"):
        from_dict(WorldConfig, {"timestep": 0.1})
