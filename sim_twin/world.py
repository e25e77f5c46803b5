"""The MuJoCo world of the digital twin: the FR3 + scanner URDF and a static jaw.

The robot is the very URDF Pinocchio uses (:mod:`oralscan.drivers.fr3.description`), parsed into
an ``MjSpec`` whose world is the twin's world (``T_world_base`` = identity); the jaw, the drives
and the physics options are composed into that spec, the jaw as a static body at ``T_world_jaw``.
Joints are driven at 1 kHz by joint-space PD,
``tau = kp (q_target - q) + kd (dq_target - dq)`` (a MuJoCo position and a velocity actuator per
joint, damping integrated implicitly), clipped in total at the FR3 effort limits, on top of exact
gravity compensation (``gravcomp`` on every robot body).

MuJoCo collides meshes through their convex hulls, and a dental arch is far from convex (the
scanner works inside it), so the jaw is decomposed into convex pieces: triangles are grouped by
the grid cell (``jaw_cell_size``) of their centroid, and each group's vertices plus copies pushed
``jaw_thickness`` inward (against the vertex normals — faces must be counter-clockwise seen from
outside) form one convex mesh geom. Contacts between any robot geom and the jaw are recorded as
:class:`ContactEvent` s; robot links do not collide with each other.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import mujoco
import numpy as np

from oralscan.drivers.config import param
from oralscan.drivers.fr3 import limits as fr3
from oralscan.drivers.fr3.description import JOINT_NAMES, URDF_PATH
from oralscan.drivers.transforms import quat_wxyz_from_matrix

__all__ = ["World", "WorldConfig", "ContactEvent"]

_ROBOT_BODIES = tuple(f"fr3_link{i}" for i in range(8)) + ("fr3_flange", "scanner", "tcp")


@dataclass(frozen=True)
class WorldConfig:
    """Config section ``world``: MuJoCo twin physics and joint drive."""

    timestep: float = param(0.001, lo=0.0001, hi=0.005, unit="s", doc="physics step (1 kHz)")
    kp: tuple[float, float, float, float, float, float, float] = param(
        (2000.0, 2000.0, 2000.0, 2000.0, 800.0, 600.0, 300.0), lo=0.0, hi=1e5, unit="N m/rad",
        doc="joint PD stiffness")
    kd: tuple[float, float, float, float, float, float, float] = param(
        (100.0, 100.0, 80.0, 80.0, 30.0, 25.0, 10.0), lo=0.0, hi=1e4, unit="N m s/rad",
        doc="joint PD damping (also the velocity feed-forward gain)")
    armature: tuple[float, float, float, float, float, float, float] = param(
        (0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05), lo=0.0, hi=10.0, unit="kg m^2",
        doc="reflected rotor inertia per joint")
    joint_damping: tuple[float, float, float, float, float, float, float] = param(
        (0.5, 0.5, 0.5, 0.5, 0.2, 0.2, 0.2), lo=0.0, hi=100.0, unit="N m s/rad",
        doc="passive joint friction (viscous)")
    jaw_cell_size: float = param(0.004, lo=0.0005, hi=0.05, unit="m",
                                 doc="grid cell of the jaw's convex decomposition")
    jaw_thickness: float = param(0.001, lo=0.0001, hi=0.01, unit="m",
                                 doc="inward thickness given to each jaw surface piece")
    max_contact_events: int = param(10000, lo=1, hi=10_000_000,
                                    doc="contact events kept between contacts() calls (oldest dropped)")


class ContactEvent(NamedTuple):
    """A robot–jaw contact present after a physics step."""

    time_ns: int          #: simulation time
    robot_geom: str       #: robot geom name (scanner geoms start with "scanner_")
    jaw_geom: str         #: jaw piece name ("jaw_<i>")
    penetration: float    #: m, >= 0


def _check(name: str, x, shape: tuple[int, ...]) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} must be finite")
    return x


def _jaw_pieces(vertices: np.ndarray, faces: np.ndarray, cell: float, thickness: float) -> list[np.ndarray]:
    """Convex pieces (each (K,3) points, jaw frame) covering the surface, see module doc."""
    tri = vertices[faces]                                   # (M,3,3)
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vert_n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vert_n, faces[:, k], face_n)
    norm = np.linalg.norm(vert_n, axis=1, keepdims=True)
    vert_n = np.divide(vert_n, norm, out=np.zeros_like(vert_n), where=norm > 0)
    keys = np.floor(tri.mean(axis=1) / cell).astype(np.int64)
    _, group = np.unique(keys, axis=0, return_inverse=True)
    group = group.ravel()
    order = np.argsort(group, kind="stable")
    splits = np.flatnonzero(np.diff(group[order])) + 1
    pieces = []
    for members in np.split(order, splits):
        idx = np.unique(faces[members])
        surface = vertices[idx]
        pieces.append(np.vstack([surface, surface - thickness * vert_n[idx]]))
    return pieces


class World:
    """The twin's MuJoCo world: FR3 + scanner, and a static jaw.

    Args:
        jaw_vertices: (N,3) m, in the jaw frame.
        jaw_faces: (M,3) int vertex indices, counter-clockwise seen from outside.
        T_world_jaw: (4,4) pose of the jaw in the world.
        config: physics and drive parameters.
        urdf_text: robot URDF (default: the shipped ``fr3.urdf``).
    """

    def __init__(self, jaw_vertices: np.ndarray, jaw_faces: np.ndarray, T_world_jaw: np.ndarray,
                 config: WorldConfig | None = None, urdf_text: str | None = None) -> None:
        self.config = cfg = config or WorldConfig()
        V = np.asarray(jaw_vertices, dtype=float)
        F = np.asarray(jaw_faces)
        if V.ndim != 2 or V.shape[1] != 3 or len(V) < 4 or not np.all(np.isfinite(V)):
            raise ValueError(f"jaw_vertices must be finite with shape (N>=4, 3), got {V.shape}")
        if (F.ndim != 2 or F.shape[1] != 3 or len(F) < 1 or not np.issubdtype(F.dtype, np.integer)
                or F.min() < 0 or F.max() >= len(V)):
            raise ValueError(f"jaw_faces must be (M>=1, 3) integer indices into jaw_vertices, got {F.shape}")
        T_world_jaw = _check("T_world_jaw", T_world_jaw, (4, 4))

        # The robot spec is the world: its root (fr3_link0) sits at the world origin.
        spec = mujoco.MjSpec.from_string(urdf_text or URDF_PATH.read_text(encoding="utf-8"))
        spec.modelname = "oralscan_twin"
        spec.option.timestep = cfg.timestep
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        for body in spec.bodies:
            if body.name in _ROBOT_BODIES:
                body.gravcomp = 1.0
        for geom in spec.geoms:
            geom.contype, geom.conaffinity = 1, 0        # robot: touches the jaw only
        for j, name in enumerate(JOINT_NAMES):
            joint = spec.joint(name)
            joint.armature = cfg.armature[j]
            joint.damping = [cfg.joint_damping[j], 0.0, 0.0]
            stiff = spec.add_actuator(name=f"kp_{name}", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
            stiff.set_to_position(kp=cfg.kp[j])
            damp = spec.add_actuator(name=f"kd_{name}", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
            damp.set_to_velocity(kv=cfg.kd[j])
            for act in (stiff, damp):
                act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        jaw = spec.worldbody.add_body(name="jaw", pos=T_world_jaw[:3, 3], quat=quat_wxyz_from_matrix(T_world_jaw[:3, :3]))
        names = []
        for i, points in enumerate(_jaw_pieces(V, F.astype(np.int64), cfg.jaw_cell_size, cfg.jaw_thickness)):
            spec.add_mesh(name=f"jaw_mesh_{i}", uservert=points.ravel().tolist())
            jaw.add_geom(name=f"jaw_{i}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"jaw_mesh_{i}",
                         contype=0, conaffinity=1)
            names.append(f"jaw_{i}")
        self.jaw_geom_names = tuple(names)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in JOINT_NAMES])
        self._vadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in JOINT_NAMES])
        self._act_q = np.array([m.actuator(f"kp_{n}").id for n in JOINT_NAMES])
        self._act_dq = np.array([m.actuator(f"kd_{n}").id for n in JOINT_NAMES])
        if not np.allclose(m.jnt_actfrcrange[[m.joint(n).id for n in JOINT_NAMES], 1], fr3.TAU_MAX):
            raise ValueError("urdf_text: joint effort limits differ from the FR3's")
        jaw_body = m.body("jaw").id
        self._is_jaw_geom = m.geom_bodyid == jaw_body
        self._events: deque[ContactEvent] = deque(maxlen=cfg.max_contact_events)
        self.dropped_events = 0
        self.reset(np.clip(np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]), fr3.Q_MIN, fr3.Q_MAX))

    # -- state -------------------------------------------------------------------------
    def reset(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        """Place the arm at ``q`` (7,) rad [moving at ``dq`` (7,) rad/s], target = q, time 0."""
        q = _check("q", q, (7,))
        dq = np.zeros(7) if dq is None else _check("dq", dq, (7,))
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._qadr] = q
        self.data.qvel[self._vadr] = dq
        self.set_target(q, dq)
        mujoco.mj_forward(self.model, self.data)
        self._events.clear()
        self.dropped_events = 0

    def set_target(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        """Joint target ``q`` (7,) rad and target velocity ``dq`` (7,) rad/s (default 0)."""
        q = _check("q", q, (7,))
        dq = np.zeros(7) if dq is None else _check("dq", dq, (7,))
        self.data.ctrl[self._act_q] = q
        self.data.ctrl[self._act_dq] = dq

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps, recording robot–jaw contacts after each."""
        if int(n) < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        for _ in range(int(n)):
            mujoco.mj_step(self.model, self.data)
            self._record_contacts()

    def _record_contacts(self) -> None:
        d, m = self.data, self.model
        if d.ncon == 0:
            return
        g1, g2 = d.contact.geom1[:d.ncon], d.contact.geom2[:d.ncon]
        jaw1, jaw2 = self._is_jaw_geom[g1], self._is_jaw_geom[g2]
        hits = np.flatnonzero(jaw1 ^ jaw2)
        t = self.time_ns
        for i in hits:
            robot, jaw = (g2[i], g1[i]) if jaw1[i] else (g1[i], g2[i])
            if len(self._events) == self._events.maxlen:
                self.dropped_events += 1
            self._events.append(ContactEvent(t, m.geom(robot).name, m.geom(jaw).name,
                                             max(0.0, -float(d.contact.dist[i]))))

    # -- read-out ------------------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        """(7,) rad joint positions."""
        return self.data.qpos[self._qadr].copy()

    @property
    def dq(self) -> np.ndarray:
        """(7,) rad/s joint velocities."""
        return self.data.qvel[self._vadr].copy()

    @property
    def tau(self) -> np.ndarray:
        """(7,) N m drive torques of the last step (gravity compensation not included)."""
        return self.data.qfrc_actuator[self._vadr].copy()

    @property
    def time_ns(self) -> int:
        """Simulation time (int ns)."""
        return int(round(self.data.time * 1e9))

    def T_world_frame(self, name: str) -> np.ndarray:
        """(4,4) pose of a body (``"tcp"``, ``"scanner"``, ``"fr3_flange"``, ``"jaw"`` …) in the world."""
        bid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
        if bid < 0:
            raise ValueError(f"name must be a body of the world, got {name!r}")
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[bid].reshape(3, 3)
        T[:3, 3] = self.data.xpos[bid]
        return T

    def external_wrench(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the jaw exerts on the robot now, in libfranka's terms (the twin's stand-in for
        the FR3's external-force estimate).

        Returns:
            (tau_ext (7,) N m, the joint torques J_c(q)ᵀ F summed over robot–jaw contacts;
            O_F_ext_hat_K (6,), the summed force (N) and its torque (N m) about the flange
            origin, in world = base axes; K_F_ext_hat_K (6,), the same in flange axes).
            Zeros when nothing touches.
        """
        d, m = self.data, self.model
        tau, wrench = np.zeros(7), np.zeros(6)
        if d.ncon:
            g1, g2 = d.contact.geom1[:d.ncon], d.contact.geom2[:d.ncon]
            jaw1, jaw2 = self._is_jaw_geom[g1], self._is_jaw_geom[g2]
            flange = self.T_world_frame("fr3_flange")[:3, 3]
            f6 = np.zeros(6)
            jacp = np.zeros((3, m.nv))
            for i in np.flatnonzero(jaw1 ^ jaw2):
                mujoco.mj_contactForce(m, d, int(i), f6)
                # the contact force in the contact frame (normal first) acts on geom2 along +normal
                F = d.contact.frame[i].reshape(3, 3).T @ f6[:3]
                robot = g1[i] if jaw2[i] else g2[i]
                F_robot = F if robot == g2[i] else -F
                p = d.contact.pos[i]
                wrench[:3] += F_robot
                wrench[3:] += np.cross(p - flange, F_robot)
                mujoco.mj_jac(m, d, jacp, None, p, int(m.geom_bodyid[robot]))
                tau += jacp[:, self._vadr].T @ F_robot
        R = self.T_world_frame("fr3_flange")[:3, :3]
        return tau, wrench, np.concatenate([R.T @ wrench[:3], R.T @ wrench[3:]])

    def contacts(self) -> list[ContactEvent]:
        """Robot–jaw contact events since the last call (oldest first); clears the buffer."""
        events = list(self._events)
        self._events.clear()
        return events
