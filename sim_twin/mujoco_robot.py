"""The twin's FR3 behind the FR3 driver's robot interface: the MuJoCo world as a pylibfranka robot.

:class:`MujocoRobot` implements :class:`~oralscan.drivers.fr3.robot_interface.RobotInterface` on
top of :class:`~oralscan.sim_twin.world.World`, so the twin runs the very driver the real arm
runs: ``FR3Driver(session, MujocoRobot(world))``.

- Every read (``readOnce`` during a motion, ``read_once`` otherwise) advances the world by one
  libfranka period (1 ms, ``round(1 ms / world timestep)`` physics steps) and returns the state:
  ``q``, ``dq`` and ``tau_J`` (the drive torques) of the world, ``time_ns`` = simulation time,
  and libfranka's external-force estimate from the world's robot–jaw contact forces
  (:meth:`~oralscan.sim_twin.world.World.external_wrench`: ``O_F_ext_hat_K``, ``K_F_ext_hat_K``,
  ``tau_ext_hat_filtered``), so the driver's ``ArmStatus`` carries contact as the FR3's does.
  With ``realtime=True`` each read first waits for the next 1 ms tick of the wall clock, as the
  robot's packets pace a real driver; with ``realtime=False`` the world runs as fast as the
  caller loops.
- ``writeOnce(q)`` sets the world's joint target to ``q`` with the command's finite-difference
  velocity as the velocity target (the joint PD's feed-forward).
- Errors map like the robot's (:class:`~oralscan.drivers.fr3.robot_interface.SimulatedRobot`):
  a command stream that breaks libfranka's limits (position, position-dependent velocity,
  10 rad/s², 5000 rad/s³) aborts the motion with a reflex on the next read and the arm holds
  where it is; a motion cannot start in reflex; ``automatic_error_recovery`` clears it; reflexes
  and link failures can be injected.
- ``set_collision_behavior`` and ``set_load`` are recorded (the world's URDF already carries
  the scanner's mass; contacts are reported by the world itself, not as collision reflexes).

The world is stepped by the thread that reads the robot (the driver's control thread), under
:attr:`MujocoRobot.world_lock`; another thread (the twin node rendering the scanner) holds that
lock while it reads the world, so it never sees a half-finished step.
"""

from __future__ import annotations

import threading

import numpy as np

from oralscan.drivers.fr3.otg import LIBFRANKA_DT
from oralscan.drivers.fr3.robot_interface import SimulatedRobot
from oralscan.sim_twin.world import World

__all__ = ["MujocoRobot"]


class MujocoRobot(SimulatedRobot):
    """The MuJoCo world's arm as an FR3 (see the module docstring).

    Args:
        world: the twin's world (its timestep must divide 1 ms).
        realtime: pace each read to the wall clock (1 kHz); False runs free.
        record: keep this many of the latest commands in ``writes`` (0: none).

    Raises:
        ValueError: the world's timestep does not divide libfranka's 1 ms period.
    """

    def __init__(self, world: World, realtime: bool = True, record: int = 0) -> None:
        super().__init__(LIBFRANKA_DT, realtime, record)
        steps = LIBFRANKA_DT / world.config.timestep
        if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
            raise ValueError(f"world timestep {world.config.timestep!r} s must divide the "
                             f"libfranka period {LIBFRANKA_DT} s")
        self.world = world
        self._substeps = int(round(steps))

    @property
    def world_lock(self) -> threading.RLock:
        """The lock every world step happens under; hold it to read the world from another thread."""
        return self._lock

    def _advance(self) -> None:
        self.world.step(self._substeps)

    def _measure(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        w = self.world
        return w.q, w.dq, w.tau, w.time_ns

    def _command(self, q: np.ndarray, dq: np.ndarray) -> None:
        self.world.set_target(q, dq)

    def _external(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.world.external_wrench()
