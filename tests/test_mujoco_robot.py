"""The twin's MuJoCo arm behind the FR3 driver's robot interface (Zenoh loopback port 7473)."""

from __future__ import annotations

import time

import numpy as np
import open3d as o3d
import pytest

from oralscan.drivers import bus
from oralscan.drivers import protocol as p
from oralscan.drivers.fr3.driver import FR3Driver
from oralscan.drivers.fr3.robot_interface import RobotControlError, RobotMode
from oralscan.sim_twin.mujoco_robot import MujocoRobot
from oralscan.sim_twin.world import World, WorldConfig

KEYS = p.Keys("twin_arm_test")
Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])


def _world(config=None):
    """A world whose jaw (a 2 cm sphere) sits 1.5 m away, out of the arm's reach."""
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=0.02, resolution=8)
    T_world_jaw = np.eye(4)
    T_world_jaw[:3, 3] = [1.5, 0.0, 0.0]
    world = World(np.asarray(mesh.vertices), np.asarray(mesh.triangles), T_world_jaw, config)
    world.reset(Q0)
    return world


def _wait(predicate, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def test_the_driver_moves_the_mujoco_arm_to_a_commanded_target():
    world = _world()
    robot = MujocoRobot(world, realtime=True)
    target = Q0 + np.array([0.25, -0.15, 0.2, 0.2, -0.3, 0.15, -0.4])
    states = bus.RingBuffer(1000)
    with bus.open_session(listen=[bus.endpoint(7473)]) as a, \
            bus.open_session(connect=[bus.endpoint(7473)]) as b:
        assert bus.wait_for_peers(b) and bus.wait_for_peers(a)
        driver = FR3Driver(a, robot, keys=KEYS)
        driver.start()
        try:
            assert driver.wait_ready()
            bus.subscribe(b, KEYS.joint_states, p.JOINT_STATE, states.put)
            pub = bus.Publisher(b, KEYS.joint_command, p.JOINT_STATE)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.5:
                pub.put(p.joint_state(time.time_ns(), target, np.zeros(7)))
                time.sleep(0.01)
            assert not driver.fault_latched, driver.fault_text
            assert driver.stats.commands_applied > 50
            q_end = world.q
        finally:
            driver.stop()
    assert np.abs(q_end - target).max() < 1e-3
    _, q_bus, _ = p.joint_state_arrays(states.drain()[-1].decode())
    assert np.abs(q_bus - target).max() < 1e-3
    assert robot.reflexes == 0


def test_a_jump_beyond_the_rate_limits_raises_a_reflex_and_the_arm_holds():
    world = _world()
    robot = MujocoRobot(world, realtime=False)
    control = robot.start_joint_position_control()
    state, period = control.readOnce()
    assert period == 1e-3 and state.robot_mode == RobotMode.MOVE
    t0 = state.time_ns
    control.writeOnce(state.q_d + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.01]))  # 10 rad/s in 1 ms
    with pytest.raises(RobotControlError) as exc:
        control.readOnce()
    assert "joint_motion_generator_velocity_limits_violation" in exc.value.errors
    q_hold = world.q
    for _ in range(200):
        state = robot.read_once()
    assert state.robot_mode == RobotMode.REFLEX and state.time_ns == t0 + 201 * 1_000_000
    assert np.abs(world.q - q_hold).max() < 1e-4 and np.abs(world.q - Q0).max() < 1e-4  # held
    with pytest.raises(RobotControlError):
        robot.start_joint_position_control()
    robot.automatic_error_recovery()
    control = robot.start_joint_position_control()
    state, _ = control.readOnce()
    control.writeOnce(state.q_d)
    assert robot.mode == RobotMode.MOVE and robot.moving


def test_the_world_timestep_must_divide_the_libfranka_period():
    with pytest.raises(ValueError, match="must divide"):
        MujocoRobot(_world(WorldConfig(timestep=0.0003)))
    half = _world(WorldConfig(timestep=0.0005))
    t0 = half.time_ns
    MujocoRobot(half, realtime=False).read_once()
    assert half.time_ns == t0 + 1_000_000  # two physics steps per libfranka period
