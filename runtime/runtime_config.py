"""The runtime's whole configuration: one TOML file → one frozen :class:`RuntimeConfig`.

Sections (each validated at load; an error names the dotted key and the allowed range):

``[bus]`` Zenoh endpoints and namespace · ``[control]`` the 100 Hz loop, IK, start and retract
poses · ``[perception]`` the 20 Hz worker · ``[policy]`` which policy file, onnxruntime threads ·
``[recording]`` where runs go, MCAP chunking, cloud period · ``[robot]`` base placement and the
hand-eye calibration file · ``[workspace]`` ``[session]`` ``[gate]`` ``[history]`` the
perception-policy core · ``[safety]`` every supervisor limit · ``[trajectory]`` ruckig shaping ·
``[registration]`` online pose correction (off by default; ``docs/registration.md``) ·
``[security]`` optional bus authentication (:class:`~oralscan.drivers.security.NodeSecurity`:
certificate, key, CA, role, router; relative paths are relative to the config file). Without it
the bus is open; ``docs/security.md`` says what each mode trusts. ``[reach]`` the
reachability check of the calibrated placement at ``scan/start`` (:mod:`oralscan.runtime.reach`).

The shipped defaults are ``runtime/configs/twin.toml`` (the twin) and ``runtime/configs/fr3.toml``
(the real arm); both are complete, commented files.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np

from oralscan.drivers.config import ConfigError, from_dict, merge_tables, param, read_toml
from oralscan.drivers.security import NodeSecurity, resolve_security_paths
from oralscan.runtime.clearance import ClearanceShield
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.policy import Policy
from oralscan.runtime.pose_history import JointHistoryConfig
from oralscan.runtime.policy import OnnxPolicyConfig
from oralscan.runtime.reach import ReachCheckConfig
from oralscan.runtime.recorder import RecorderConfig
from oralscan.runtime.registration import PoseCorrector, RegistrationConfig
from oralscan.runtime.safety import DEFAULT_CONFIG_PATH as SAFETY_BASE_PATH
from oralscan.runtime.safety import SafetyConfig, check_consistency
from oralscan.runtime.session import GateConfig, ScanSession, SessionConfig
from oralscan.runtime.trajectory import TrajectoryConfig
from oralscan.runtime.workspace import WorkspaceConfig

__all__ = ["BusConfig", "ControlConfig", "PerceptionConfig", "PolicyConfig", "RecordingConfig",
           "RobotConfig", "RuntimeConfig", "CONFIG_DIR", "load_runtime_config", "default_policy_path",
           "pose_matrix_from_config", "build_scan_session"]

CONFIG_DIR = Path(__file__).with_name("configs")
"""Folder of the shipped configuration files."""

_READY_Q = (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398)


@dataclass(frozen=True)
class BusConfig:
    """Zenoh session of the runtime (section ``bus``)."""

    namespace: str = param("oralscan", doc="key-expression prefix shared by every node")
    mode: str = param("peer", choices=("peer", "client", "router"), doc="Zenoh session mode")
    listen: tuple[str, ...] = param(("tcp/127.0.0.1:7447",),
                                    doc="endpoints this runtime listens on (open bus only)")
    connect: tuple[str, ...] = param((), doc="endpoints to connect to (drivers, routers; open bus "
                                             "only: a hardened runtime connects to security.router)")


@dataclass(frozen=True)
class ControlConfig:
    """The 100 Hz control loop (section ``control``)."""

    rate_hz: float = param(100.0, lo=10.0, hi=1000.0, unit="Hz", doc="control tick rate")
    ik_damping: float = param(0.01, lo=0.0, hi=1.0, doc="DLS damping lambda (the paper's 0.01)")
    ik_max_step: float = param(0.05, lo=0.001, hi=0.5, unit="rad",
                               doc="largest joint change one IK step may ask for (per tick)")
    start_offset: tuple[float, float, float] = param(
        (0.0, 0.018, 0.006), lo=-0.05, hi=0.05, unit="m",
        doc="scan start TCP position relative to the dental centre, world axes (default: above "
            "the incisal edges, scanner looking down)")
    approach_height: float = param(0.04, lo=0.0, hi=0.2, unit="m",
                                   doc="the approach first goes this far above the start pose, in joint space, "
                                       "then descends in a straight line")
    retract_height: float = param(0.04, lo=0.0, hi=0.2, unit="m",
                                  doc="after a scan (or a fault reset) the TCP lifts straight up this far")
    seed_q: tuple[float, float, float, float, float, float, float] = param(
        _READY_Q, lo=-5.0, hi=5.0, unit="rad", doc="IK seed for the start pose (FR3 'ready' pose)")
    reach_pos_tol: float = param(0.0005, lo=1e-5, hi=0.01, unit="m",
                                 doc="approach / retract waypoint reached within this TCP error")
    reach_rot_tol: float = param(0.01, lo=1e-4, hi=0.2, unit="rad",
                                 doc="approach / retract waypoint reached within this TCP rotation error")
    waypoint_timeout_s: float = param(20.0, lo=0.5, hi=600.0, unit="s",
                                      doc="an approach or retract waypoint not reached in this time faults")
    realtime_priority: int = param(
        0, lo=0, hi=99,
        doc="SCHED_FIFO priority of the control tick's timer thread and the event-loop thread "
            "(0: normal scheduling; needs CAP_SYS_NICE or an rtprio limit, e.g. LimitRTPRIO=)")


@dataclass(frozen=True)
class PerceptionConfig:
    """The perception-policy worker (section ``perception``)."""

    poll_s: float = param(0.05, lo=0.001, hi=1.0, unit="s",
                          doc="the worker sleeps until a depth frame arrives; it re-checks its stop "
                              "flag at least this often")
    gil_switch_interval_s: float = param(
        0.0002, lo=0.00005, hi=0.01, unit="s",
        doc="sys.setswitchinterval (process-wide): how long a thread that wants the GIL waits "
            "before the holder is asked to drop it; shorter lets the control tick in sooner")
    joint_wait_s: float = param(
        0.03, lo=0.0, hi=0.5, unit="s",
        doc="how long a frame waits for the joint state that brackets its capture stamp (plus "
            "the pose corrector's stamp-offset estimate when frames are stamped early)")
    step_timeout_s: float = param(1.0, lo=0.05, hi=30.0, unit="s",
                                  doc="a perception-policy step running longer than this is a fault")


@dataclass(frozen=True)
class PolicyConfig:
    """Which policy runs (section ``policy``)."""

    path: str = param("", doc="ONNX policy file; empty = the shipped default policy")
    onnx: OnnxPolicyConfig = param(default_factory=OnnxPolicyConfig, doc="onnxruntime threads")


@dataclass(frozen=True)
class RecordingConfig:
    """Run folders and the MCAP recording (section ``recording``)."""

    dir: str = param("runs", doc="run folders are created here as <dir>/<UTC time>/")
    mcap: RecorderConfig = param(default_factory=RecorderConfig, doc="MCAP chunking and flushing")
    cloud_every_steps: int = param(10, lo=1, hi=10_000,
                                   doc="publish and record the accumulated cloud every N decisions")
    memory_voxels_rate_hz: float = param(
        1.0, lo=0.0, hi=10.0, unit="Hz",
        doc="most often the perception worker publishes and records the memory's occupied and "
            "frontier voxels (MemoryVoxels), also at the scan's last step; 0 turns it off")
    status_rate_hz: float = param(10.0, lo=0.5, hi=100.0, unit="Hz", doc="status message rate")
    tf_every_ticks: int = param(5, lo=1, hi=1000, doc="record TF every N control ticks")
    reorder_window_s: float = param(
        0.3, lo=0.0, hi=2.0, unit="s",
        doc="messages wait this long before they are written, so the file is in log-time order "
            "though several threads record (a crash loses at most this plus the flush interval)")


@dataclass(frozen=True)
class RobotConfig:
    """Where the robot is and how the scanner sits on it (section ``robot``)."""

    base_position: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), lo=-10.0, hi=10.0, unit="m", doc="robot base origin in world")
    base_quaternion: tuple[float, float, float, float] = param(
        (1.0, 0.0, 0.0, 0.0), lo=-1.0, hi=1.0, doc="robot base orientation in world, (w, x, y, z)")
    calibration: str = param(
        "", doc="hand-eye calibration TOML (oralscan-calibrate); empty = the nominal scanner mount")
    fr3_driver_node: str = param("fr3_driver", doc="liveliness node name of the arm driver")
    scanner_driver_node: str = param("scanner_driver", doc="liveliness node name of the scanner driver")


@dataclass(frozen=True)
class RuntimeConfig:
    """Everything the runtime needs; see the module docstring for the sections."""

    bus: BusConfig = param(default_factory=BusConfig, doc="Zenoh session")
    control: ControlConfig = param(default_factory=ControlConfig, doc="100 Hz control loop")
    perception: PerceptionConfig = param(default_factory=PerceptionConfig, doc="20 Hz worker")
    policy: PolicyConfig = param(default_factory=PolicyConfig, doc="policy file")
    recording: RecordingConfig = param(default_factory=RecordingConfig, doc="recording")
    robot: RobotConfig = param(default_factory=RobotConfig, doc="robot placement, hand-eye")
    workspace: WorkspaceConfig = param(default_factory=WorkspaceConfig, doc="dental workspace")
    session: SessionConfig = param(default_factory=SessionConfig, doc="scan session")
    gate: GateConfig = param(default_factory=GateConfig, doc="decision step rule")
    history: JointHistoryConfig = param(default_factory=JointHistoryConfig, doc="joint-state history")
    safety: SafetyConfig = param(default_factory=SafetyConfig, doc="safety supervisor")
    trajectory: TrajectoryConfig = param(default_factory=TrajectoryConfig, doc="joint trajectory shaping")
    registration: RegistrationConfig = param(default_factory=RegistrationConfig,
                                             doc="online pose correction (registration to the growing model)")
    security: NodeSecurity | None = param(None, doc="bus authentication (mutual TLS through the "
                                                    "router, docs/security.md); absent: open bus")
    reach: ReachCheckConfig = param(default_factory=ReachCheckConfig,
                                    doc="reachability of the placement, checked at scan/start")

    def __post_init__(self) -> None:
        if abs(self.trajectory.dt * self.control.rate_hz - 1.0) > 1e-9:
            raise ValueError(f"trajectory.dt = {self.trajectory.dt} s must equal 1 / control.rate_hz "
                             f"= {1.0 / self.control.rate_hz} s")
        q = np.asarray(self.robot.base_quaternion)
        if abs(np.linalg.norm(q) - 1.0) > 1e-6:
            raise ValueError(f"robot.base_quaternion = {list(self.robot.base_quaternion)} is not a unit quaternion")


def pose_matrix_from_config(position, quaternion_wxyz) -> np.ndarray:
    """(4, 4) pose from a position (3,) m and a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in quaternion_wxyz)
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = position
    return T


def build_scan_session(cfg: RuntimeConfig, policy: Policy, kinematics: Kinematics) -> ScanSession:
    """The scan session a runtime configuration describes — the one construction the service
    and ``oralscan-replay`` share, so a replay reruns exactly what the live worker ran.

    ``cfg.session`` shapes the session; the base placement (``cfg.robot``) gives ``T_world_base``;
    ``[registration] enabled`` adds the pose corrector (:class:`PoseCorrector`) and
    ``[safety.clearance] enabled`` the clearance shield (:class:`ClearanceShield`, its field fed
    from the memory; the service hands it to the supervisor as :attr:`ScanSession.shield`).
    The session still needs :meth:`ScanSession.reset` with the scan's workspace.

    Args:
        cfg: the runtime configuration (for a replay: the recorded one).
        policy: the policy the session runs.
        kinematics: FK with the hand-eye and TCP transforms in use.
    """
    shield = ClearanceShield(cfg.workspace, cfg.safety.clearance) if cfg.safety.clearance.enabled else None
    corrector = PoseCorrector(cfg.registration) if cfg.registration.enabled else None
    T_world_base = pose_matrix_from_config(cfg.robot.base_position, cfg.robot.base_quaternion)
    return ScanSession(policy, kinematics, cfg.session, T_world_base, corrector, shield)


def load_runtime_config(path: str | Path | None = None) -> RuntimeConfig:
    """Load and cross-check a runtime config (default: the shipped twin config).

    The ``[safety]`` section is layered: ``runtime/configs/safety.toml`` (the shipped supervisor
    limits, :data:`SAFETY_BASE_PATH`) first, then the file's own ``[safety]`` keys on top, so a
    config overrides only what it names and every other limit comes from safety.toml.

    Raises:
        ConfigError: missing or malformed file, bad value (named), or sections that disagree
            (e.g. the safety box is not the workspace box).
    """
    given = path is not None
    path = Path(path) if given else CONFIG_DIR / "twin.toml"
    data = read_toml(path)
    base = read_toml(SAFETY_BASE_PATH).get("safety", {})
    data["safety"] = merge_tables(base, data.get("safety", {}))
    try:
        cfg = from_dict(RuntimeConfig, data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    if cfg.security is not None and given:
        cfg = replace(cfg, security=resolve_security_paths(cfg.security, path.parent))
    try:
        check_consistency(cfg.safety, cfg.workspace, cfg.trajectory.limits)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return cfg


def default_policy_path() -> Path:
    """The shipped policy file (package data of ``oralscan.policy_models``, found by path only).

    ``roboralscan.onnx``: the paper's network trained in the twin (``oralscan-train``; see
    ``docs/training.md`` and ``policy_models/weights/roboralscan.json`` for how and how well).
    """
    return Path(str(resources.files("oralscan.policy_models").joinpath("weights", "roboralscan.onnx")))
