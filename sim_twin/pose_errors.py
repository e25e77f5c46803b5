"""Pose-error injection for the twin: what the runtime believes vs. where the scanner really is.

The scanner always renders from the **true** pose (nominal FK of the arm's joints). The errors
act on the pose the runtime **integrates** the frame with, in this order:

    q_b     = q(t_capture + stamp_offset) + joint_bias          (joint history lookup)
    T_b     = T_world_base · FK_b(q_b)                           (FK_b: hand-eye error)
                                        (calibrate-then-scan: T_world_base and FK_b's mount the
                                         calibrated ones, :class:`RuntimeCalibration`)
    T_b     = [Exp(ω_d · τ) R_b | p_b + v_d · τ]                 (drift, τ = time since scan start)
    T_b     = T_b · [Exp(n_ω) | n_t],  n ~ N(0, σ²) per frame    (jitter, scanner frame)

- **hand-eye error**: the runtime's mount is ``T_flange_scanner_true · [Exp(handeye_rotation) |
  handeye_translation]`` (scanner side);
- **joint-encoder bias**: a constant offset added to every joint reading;
- **time offset**: the frame is paired with the joint state ``stamp_offset`` from its capture
  (≤ 0: the joint states the runtime pairs it with are that much older, as when the frame stamp
  lags the joint clock; the lockstep frame is stamped at the newest joint state, so a positive
  offset would have no joint state to bracket it);
- **slow drift**: translation at ``drift_translation_rate`` (world axes) and rotation at
  ``drift_rotation_rate`` (world axes, about the scanner's optical centre) since the scan started
  (thermal growth, base creep);
- **per-frame jitter**: independent Gaussian translation and rotation in the scanner frame
  (vibration, timing noise).

Control and proprioception stay on the nominal model: the policy, the IK and the decision gate
see the true joints, so every error condition executes the same path and renders the same frames
(same scanner-noise seed) and the difference between conditions is the integration pose alone.

:class:`PerturbedScanSession` is a :class:`~oralscan.runtime.session.ScanSession` whose capture
pose goes through the errors (it replaces the session's capture-pose resolver) and then, when a
:class:`~oralscan.runtime.registration.PoseCorrector` is given, through the session's own online
correction hook (``docs/registration.md``). :class:`PerturbedRollout` runs lockstep episodes with it.

Training: :class:`PoseErrorRandomization` (off by default) and :func:`sample_pose_errors` draw
one :class:`PoseErrorConfig` per episode from ranges, so a policy can see realistic memories.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from oralscan.drivers.config import param
from oralscan.drivers.transforms import make_pose, so3_exp
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.observation import DepthFrame
from oralscan.runtime.policy import Policy
from oralscan.runtime.pose_history import (CapturedPose, CapturePoseResolver, DropCounter, JointSample,
                                           JointStateHistory, StampError)
from oralscan.runtime.registration import AnchorEstimate, PoseCorrector, RegistrationReport
from oralscan.runtime.session import ScanSession, SessionConfig, StepRecord
from oralscan.sim_twin.rollout import EpisodeResult, LockstepRollout

__all__ = ["PoseErrorConfig", "RuntimeCalibration", "PoseErrorRandomization", "sample_pose_errors",
           "push_rest_history", "PoseErrorModel", "PoseLog", "PROBE_POINTS", "SurfaceFit", "PerturbedScanSession", "PerturbedRollout", "PerturbedEpisode"]

_V3 = tuple[float, float, float]


@dataclass(frozen=True)
class PoseErrorConfig:
    """The errors of one episode (all zero: perfect poses)."""

    handeye_translation: _V3 = param((0.0, 0.0, 0.0), lo=-0.01, hi=0.01, unit="m",
                                     doc="hand-eye translation error, scanner frame")
    handeye_rotation: _V3 = param((0.0, 0.0, 0.0), lo=-0.2, hi=0.2, unit="rad",
                                  doc="hand-eye rotation error (rotation vector), scanner frame")
    joint_bias: tuple[float, float, float, float, float, float, float] = param(
        (0.0,) * 7, lo=-0.05, hi=0.05, unit="rad", doc="offset added to every joint reading")
    stamp_offset: float = param(0.0, lo=-0.2, hi=0.0, unit="s",
                                doc="the frame is paired with the joint state this far from its capture (<= 0)")
    drift_translation_rate: _V3 = param((0.0, 0.0, 0.0), lo=-0.001, hi=0.001, unit="m/s",
                                        doc="drift of the believed scanner position, world axes")
    drift_rotation_rate: _V3 = param((0.0, 0.0, 0.0), lo=-0.01, hi=0.01, unit="rad/s",
                                     doc="drift of the believed scanner orientation, world axes")
    jitter_translation_sd: float = param(0.0, lo=0.0, hi=0.005, unit="m", doc="per-frame translation jitter sd, per axis")
    jitter_rotation_sd: float = param(0.0, lo=0.0, hi=0.1, unit="rad", doc="per-frame rotation jitter sd, per axis")

    @property
    def is_zero(self) -> bool:
        """True when every error is zero (perfect poses)."""
        return (not any(self.handeye_translation) and not any(self.handeye_rotation) and not any(self.joint_bias)
                and self.stamp_offset == 0.0 and not any(self.drift_translation_rate)
                and not any(self.drift_rotation_rate) and self.jitter_translation_sd == 0.0
                and self.jitter_rotation_sd == 0.0)


@dataclass(frozen=True, eq=False)
class RuntimeCalibration:
    """The calibration the runtime integrates with instead of the true model (calibrate-then-scan,
    :mod:`oralscan.sim_twin.calibrated`): the hand-eye errors then act on top of this mount."""

    T_flange_scanner: np.ndarray
    """(4, 4) the calibrated mount (the solved X)."""
    T_world_base: np.ndarray
    """(4, 4) the calibrated robot base in world (from the solved phantom placement)."""
    joint_offsets: np.ndarray | None = None
    """(7,) rad the calibrated encoder offsets (measured − true; None: not calibrated, zeros)."""


@dataclass(frozen=True)
class PoseErrorRandomization:
    """Per-episode randomisation of the pose errors for training (``enabled = false``: none).

    Each magnitude is drawn uniformly in [0, max] with a uniformly random direction (per-joint
    biases and the stamp offset uniformly in [−max, max] and [−max, 0])."""

    enabled: bool = param(False, doc="draw pose errors per training episode")
    handeye_translation_max: float = param(0.001, lo=0.0, hi=0.01, unit="m", doc="largest hand-eye translation error")
    handeye_rotation_max: float = param(0.01, lo=0.0, hi=0.2, unit="rad", doc="largest hand-eye rotation error")
    joint_bias_max: float = param(0.001, lo=0.0, hi=0.05, unit="rad", doc="largest bias of each joint")
    stamp_offset_max: float = param(0.02, lo=0.0, hi=0.2, unit="s", doc="largest stamp offset magnitude")
    drift_translation_rate_max: float = param(1e-4, lo=0.0, hi=0.001, unit="m/s", doc="largest drift speed")
    drift_rotation_rate_max: float = param(5e-4, lo=0.0, hi=0.01, unit="rad/s", doc="largest drift rotation rate")
    jitter_translation_sd_max: float = param(1e-4, lo=0.0, hi=0.005, unit="m", doc="largest translation jitter sd")
    jitter_rotation_sd_max: float = param(1e-3, lo=0.0, hi=0.1, unit="rad", doc="largest rotation jitter sd")


def _random_vector(rng: np.random.Generator, max_norm: float) -> _V3:
    d = rng.normal(size=3)
    d /= max(float(np.linalg.norm(d)), 1e-12)
    return tuple(float(x) for x in d * rng.uniform(0.0, max_norm))


def sample_pose_errors(cfg: PoseErrorRandomization, rng: np.random.Generator) -> PoseErrorConfig:
    """One episode's errors drawn from ``cfg`` (all zero when ``cfg.enabled`` is false).

    The training environment calls this at every episode reset and passes the result to
    :class:`PerturbedScanSession` (or :meth:`PerturbedRollout.run_perturbed`)."""
    if not cfg.enabled:
        return PoseErrorConfig()
    return PoseErrorConfig(
        handeye_translation=_random_vector(rng, cfg.handeye_translation_max),
        handeye_rotation=_random_vector(rng, cfg.handeye_rotation_max),
        joint_bias=tuple(float(x) for x in rng.uniform(-cfg.joint_bias_max, cfg.joint_bias_max, 7)),
        stamp_offset=float(-rng.uniform(0.0, cfg.stamp_offset_max)),
        drift_translation_rate=_random_vector(rng, cfg.drift_translation_rate_max),
        drift_rotation_rate=_random_vector(rng, cfg.drift_rotation_rate_max),
        jitter_translation_sd=float(rng.uniform(0.0, cfg.jitter_translation_sd_max)),
        jitter_rotation_sd=float(rng.uniform(0.0, cfg.jitter_rotation_sd_max)))


def push_rest_history(history: JointStateHistory, errors: PoseErrorConfig, tick: float,
                      q: np.ndarray, dq: np.ndarray) -> None:
    """Joint states of the arm at rest (``q``, ``dq`` (7,)) every ``tick`` s from before t = 0 up
    to t = 0, so that a negative stamp offset brackets a scan's first frames."""
    tick_ns = int(round(tick * 1e9))
    for k in range(-int(np.ceil(-errors.stamp_offset / tick)), 1):
        history.push(k * tick_ns, q, dq)


class PoseErrorModel:
    """The believed capture pose under :class:`PoseErrorConfig` (module docstring).

    Args:
        kinematics: the true robot model (its mount is the true hand-eye).
        errors: the injected errors.
        T_world_base: (4, 4) robot base in world.
        seed: seed of the jitter draws.
        calibration: the runtime's calibrated mount and base (None: the true ones).
    """

    def __init__(self, kinematics: Kinematics, errors: PoseErrorConfig, T_world_base: np.ndarray = np.eye(4),
                 seed: int = 0, calibration: RuntimeCalibration | None = None) -> None:
        self.errors = errors
        self.T_world_base = np.asarray(T_world_base, dtype=np.float64)
        self.T_world_base_believed = (self.T_world_base if calibration is None
                                      else np.asarray(calibration.T_world_base, dtype=np.float64))
        """(4, 4) the robot base in world the runtime places its frames with."""
        self._true = kinematics
        E = make_pose(so3_exp(np.asarray(errors.handeye_rotation)), np.asarray(errors.handeye_translation))
        mount = kinematics.T_flange_scanner if calibration is None else np.asarray(calibration.T_flange_scanner)
        self.believed_kinematics = (kinematics if calibration is None and not (
            any(errors.handeye_translation) or any(errors.handeye_rotation))
                                    else Kinematics(T_flange_scanner=mount @ E,
                                                    T_scanner_tcp=kinematics.T_scanner_tcp,
                                                    joint_offsets=None if calibration is None
                                                    else calibration.joint_offsets))
        """The runtime's robot model (its mount: the calibrated or true one, times the hand-eye error;
        the calibrated encoder offsets)."""
        self.joint_bias = np.asarray(errors.joint_bias, dtype=np.float64)
        """(7,) rad added to every joint reading."""
        self.offset_ns = int(round(errors.stamp_offset * 1e9))
        """int ns, the injected stamp offset."""
        self._seed = seed
        self.reset()

    def reset(self, start_ns: int = 0) -> None:
        """A new scan starting at ``start_ns`` (int ns, the drift's zero): jitter reseeded."""
        self._start_ns = int(start_ns)
        self._rng = np.random.default_rng(self._seed)

    def true_pose(self, history: JointStateHistory, stamp_ns: int) -> np.ndarray:
        """(4, 4) where the scanner really was at ``stamp_ns`` (raises StampError)."""
        return self.T_world_base @ self._true.fk(history.at(stamp_ns).q, "scanner")

    def believed_pose(self, history: JointStateHistory, stamp_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(T_world_scanner (4, 4) believed, joints q_b (7,) rad) for a frame stamped ``stamp_ns``.

        Raises:
            StampError: the (offset) stamp is not bracketed by the history.
        """
        e = self.errors
        q = history.at(int(stamp_ns) + self.offset_ns).q + self.joint_bias
        T = self.T_world_base_believed @ self.believed_kinematics.fk(q, "scanner")
        tau = (int(stamp_ns) - self._start_ns) * 1e-9
        if any(e.drift_rotation_rate):
            T[:3, :3] = so3_exp(np.asarray(e.drift_rotation_rate) * tau) @ T[:3, :3]
        T[:3, 3] += np.asarray(e.drift_translation_rate) * tau
        if e.jitter_translation_sd > 0.0 or e.jitter_rotation_sd > 0.0:
            n_t = self._rng.normal(0.0, e.jitter_translation_sd, 3)
            n_w = self._rng.normal(0.0, e.jitter_rotation_sd, 3)
            T = T @ make_pose(so3_exp(n_w), n_t)
        return T, q


PROBE_POINTS = np.array([[x, y, 0.0115] for x in (-0.008, 0.0, 0.008) for y in (-0.0066, 0.0, 0.0066)])
"""(9, 3) m, scanner frame: a 3 × 3 grid over the 16 × 13.3 mm field of view at 11.5 mm."""


@dataclass
class PoseLog:
    """Per integrated frame: true, believed (kinematic) and used poses, the registration report."""

    T_true: list[np.ndarray] = field(default_factory=list)
    T_kin: list[np.ndarray] = field(default_factory=list)
    T_used: list[np.ndarray] = field(default_factory=list)
    reports: list[RegistrationReport] = field(default_factory=list)

    def surface_errors(self, which: str = "used") -> np.ndarray:
        """(n,) m: RMS displacement, ``which`` ("used" | "kin") pose vs the true pose, of the
        probe points (:data:`PROBE_POINTS`: the field of view at the mid working distance) —
        how far the frame's surface lands from where it belongs."""
        poses = self.T_used if which == "used" else self.T_kin
        out = np.empty(len(poses))
        for i, (T, T0) in enumerate(zip(poses, self.T_true)):
            d = PROBE_POINTS @ (T[:3, :3] - T0[:3, :3]).T + (T[:3, 3] - T0[:3, 3])
            out[i] = np.sqrt(np.mean(np.einsum("ij,ij->i", d, d)))
        return out


class SurfaceFit:
    """Distances to, and the best rigid fit onto, the true jaw surface (a triangle mesh).

    Registration to the growing model keeps frames consistent with each other but cannot observe
    where the first frames put the whole model: a constant world-side offset of the first frames
    moves the whole scan rigidly. Trueness studies of intraoral scanners compare shapes after a
    best fit; :meth:`fit` gives that view of a twin scan (trimmed point-to-surface ICP: closest
    points on the mesh, Kabsch, ``iterations`` times, pairs farther than ``max_distance`` left out).

    Args:
        vertices: (V, 3) m, faces: (F, 3) int — the jaw mesh in the reconstruction's frame.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, dtype=np.float32)),
                                  o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))

    def closest(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) float64 m: the closest mesh point to each of ``points`` (N, 3)."""
        q = o3d.core.Tensor(np.asarray(points, dtype=np.float32))
        return self._scene.compute_closest_points(q)["points"].numpy().astype(np.float64)

    def distances(self, points: np.ndarray) -> np.ndarray:
        """(N,) m: distance from each point (N, 3) to the mesh."""
        return np.linalg.norm(np.asarray(points, dtype=np.float64) - self.closest(points), axis=1)

    def fit(self, points: np.ndarray, max_distance: float = 0.001, iterations: int = 15) -> tuple[np.ndarray, np.ndarray]:
        """(fitted points (N, 3) float64 m, T (4, 4) applied) of the best rigid fit onto the mesh."""
        P = np.asarray(points, dtype=np.float64)
        T = np.eye(4)
        cur = P.copy()
        for _ in range(iterations):
            Q = self.closest(cur)
            keep = np.linalg.norm(cur - Q, axis=1) <= max_distance
            if keep.sum() < 3:
                break
            a, b = cur[keep], Q[keep]
            ca, cb = a.mean(axis=0), b.mean(axis=0)
            U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
            D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
            R = Vt.T @ D @ U.T
            step = make_pose(R, cb - R @ ca)
            cur = cur @ R.T + step[:3, 3]
            T = step @ T
        return cur, T


class _BelievedPoseResolver(CapturePoseResolver):
    """Capture pose = the believed pose (errors applied) at the lookup stamp; its joint state is
    the one the runtime reads for the frame (the stamp offset and the joint bias applied)."""

    def __init__(self, model: PoseErrorModel, kinematics: Kinematics) -> None:
        super().__init__(kinematics, model.T_world_base)
        self._model = model

    def resolve(self, history: JointStateHistory, stamp_ns: int, drops: DropCounter) -> CapturedPose | None:
        try:
            T_kin, q = self._model.believed_pose(history, stamp_ns)
            s = history.at(int(stamp_ns) + self._model.offset_ns)
            joints = JointSample(s.stamp_ns, q, s.dq)
        except StampError as exc:
            drops.count(exc.reason)
            return None
        return CapturedPose(int(stamp_ns), joints, T_kin)


class PerturbedScanSession(ScanSession):
    """A scan session whose frames are integrated with an erroneous (and optionally corrected) pose.

    The errors replace the session's capture-pose resolver; the correction is the session's own
    hook (:class:`~oralscan.runtime.session.ScanSession` ``corrector``).

    Args:
        policy, kinematics, cfg, T_world_base: as :class:`ScanSession` (``kinematics`` is the
            true model: control and proprioception use it).
        errors: the injected errors (default none).
        corrector: the online correction, or None (integrate the believed pose).
        seed: jitter seed.
        calibration: the runtime's calibrated mount and base (None: the true ones).
    """

    def __init__(self, policy: Policy, kinematics: Kinematics, cfg: SessionConfig = SessionConfig(),
                 T_world_base: np.ndarray = np.eye(4), errors: PoseErrorConfig = PoseErrorConfig(),
                 corrector: PoseCorrector | None = None, seed: int = 0,
                 calibration: RuntimeCalibration | None = None) -> None:
        super().__init__(policy, kinematics, cfg, T_world_base, corrector)
        self.error_model = PoseErrorModel(kinematics, errors, self.T_world_base, seed, calibration)
        self.log = PoseLog()
        self._resolver = _BelievedPoseResolver(self.error_model, kinematics)

    def reset(self, workspace, success_fn=None, start_ns: int = 0) -> None:
        """As :meth:`ScanSession.reset`; also resets the errors' clock (``start_ns``) and the
        pose log."""
        super().reset(workspace, success_fn)
        self.error_model.reset(start_ns)
        self.log = PoseLog()

    def _path_joints(self, history: JointStateHistory, stamp_ns: int) -> JointSample:
        """The runtime's joint clock is off by the injected stamp offset and its readings by the
        joint bias (the corrector's seed path sees the same joint states as its seed)."""
        return self._reading(history.at(int(stamp_ns) + self.error_model.offset_ns))

    def _reading(self, sample: JointSample) -> JointSample:
        """The reading carries the injected joint bias."""
        return JointSample(sample.stamp_ns, sample.q + self.error_model.joint_bias, sample.dq)

    def scanner_fk(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) T_world_scanner at joints ``q`` (7,) rad with the runtime's (believed) base and mount."""
        return self.error_model.T_world_base_believed @ self.error_model.believed_kinematics.fk(q, "scanner")

    def step(self, frame: DepthFrame, history: JointStateHistory) -> StepRecord | None:
        """As :meth:`ScanSession.step`, with the perturbed capture pose; logs the poses of an
        integrated frame and every registration report."""
        before = None if self.corrector is None else self.corrector.last_report
        record = super().step(frame, history)
        if self.corrector is not None and self.corrector.last_report is not before:
            self.log.reports.append(self.corrector.last_report)
        if record is not None:      # the scanner rendered from the true pose at the frame's stamp
            self.log.T_true.append(self.error_model.true_pose(history, frame.stamp_ns))
            self.log.T_kin.append(record.T_world_scanner_kinematic)
            self.log.T_used.append(record.T_world_scanner_capture)
        return record


@dataclass
class PerturbedEpisode:
    """A lockstep episode under pose errors: the rollout's result (its reconstruction re-anchored
    when ``anchor`` is not None, :meth:`ScanSession.reconstruction`) and the pose log."""

    result: EpisodeResult
    log: PoseLog
    corrector: PoseCorrector | None
    anchor: AnchorEstimate | None = None


class PerturbedRollout(LockstepRollout):
    """Lockstep episodes (:class:`~oralscan.sim_twin.rollout.LockstepRollout`) whose session is a
    :class:`PerturbedScanSession`: the same loop (:meth:`LockstepRollout.run_session`), frames
    rendered from the true pose, the joint history filled back to before the stamp offset."""

    def run_perturbed(self, policy: Policy, errors: PoseErrorConfig = PoseErrorConfig(),
                      corrector: PoseCorrector | None = None, seed: int | None = None,
                      policy_name: str | None = None,
                      calibration: RuntimeCalibration | None = None) -> PerturbedEpisode:
        """One episode; ``seed`` (default ``cfg.seed``) seeds the scanner noise and the jitter;
        ``calibration``: the runtime integrates with this mount and base (calibrate-then-scan)."""
        cfg = self.cfg
        seed = cfg.seed if seed is None else int(seed)
        session = PerturbedScanSession(policy, self.kinematics, cfg.session, self.T_world_base, errors, corrector,
                                       seed, calibration)
        result, anchor = self.run_session(session, policy_name, seed=seed,
                                          prefill=lambda h, q, dq: push_rest_history(h, errors, cfg.tick, q, dq))
        return PerturbedEpisode(result, session.log, corrector, anchor)
