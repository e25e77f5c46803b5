"""Calibrate-then-scan on the twin: ``oralscan-calibrate``'s collect and solve on an arm whose
readings carry the injected pose errors, and the calibration the scan then integrates with.

On a robot the joint-encoder bias, the clock offset between scanner and joints and the error of
the mount prior are there while the arm is calibrated as well as while it scans. The calibration
solves the hand-eye transform ``X = T_flange_scanner`` and the phantom's placement
``T_base_phantom`` from the biased readings, so it absorbs what it can of them (all of a joint-1
bias: a turn of every reading about the base axis turns the solved placement the same way). The
scan then places its frames with what the calibration produced:

    T_world_base_cal = T_world_phantom · T_base_phantom_cal⁻¹      (the bench fixture in world)
    T_world_scanner  = T_world_base_cal · FK(q_b) · X_cal · (scan-side errors)

and its world CD is judged against the true jaw.

:func:`calibrate_twin` runs the tool's own parts in lockstep — :func:`~oralscan.calibration.plan.plan_poses`
with the prior mount, the :class:`~oralscan.calibration.collect.CollectSequencer` (DLS IK → ruckig →
safety supervisor) on an arm that follows its setpoints exactly, the simulated scanner rendering
from the true pose at 20 Hz, a :class:`~oralscan.calibration.recording.CollectRecording` (MCAP)
written as on the bus and read back with :func:`~oralscan.calibration.recording.load_views`, then
:func:`~oralscan.calibration.offline.solve_views` with ``[solve.refine] estimate_phantom_pose``
and the tool's nominal-distance check. Where each error acts (:func:`calibration_errors`,
:func:`scan_errors`):

- **joint bias**: every recorded joint reading (calibration) and every scan reading;
- **stamp offset**: each recorded joint reading is the one ``stamp_offset`` older (calibration:
  the arm is still while a view is captured, so it costs nothing there) and the scan's pairing;
- **hand-eye**: the tool's prior mount is off by it (``X_true · [Exp(ω) | t]``): it plans and
  moves with that mount, and the scan uses the solved X instead; no hand-eye error is added to
  the scan;
- **drift** and **jitter**: the scan only. Drift is what changed since the arm was calibrated
  (its clock starts with the scan); the calibration's views are static, so a per-frame jitter
  of the pose averages out there and is not simulated.

The phantom is a fixed bench phantom (the generator's jaw ``phantom_seed``, lower arch) whose
frame sits at ``phantom_position`` in base = world, 5 cm beyond the patient placement: at 0.45 m
one planned view leaves joint 4 pinned at the follower's margin (``tests/test_calibration_cli.py``).
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from oralscan.calibration.collect import CollectConfig, CollectSequencer, Measurement
from oralscan.calibration.config import SolveConfig, load_phantom
from oralscan.calibration.offline import solve_views
from oralscan.calibration.plan import CalibrationPlan, PlanConfig, plan_poses
from oralscan.calibration.recording import CollectRecording, load_views
from oralscan.calibration.refine import RefineConfig
from oralscan.drivers import protocol
from oralscan.drivers.config import param
from oralscan.drivers.fr3 import description
from oralscan.drivers.protocol import Keys
from oralscan.drivers.transforms import invert_pose, make_pose, pose_error, so3_exp
from oralscan.runtime.handeye_file import check_against_nominal
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.observation import DEPTH_MAX, DEPTH_MIN
from oralscan.runtime.runtime_config import RuntimeConfig, load_runtime_config
from oralscan.runtime.safety import WorkspaceFrame
from oralscan.sim_twin.jaws import generate_jaw
from oralscan.sim_twin.perturbed import write_phantom
from oralscan.sim_twin.pose_errors import PoseErrorConfig, RuntimeCalibration
from oralscan.sim_twin.scanner import SimScanner

__all__ = ["TwinCalibrationConfig", "TwinCalibration", "calibration_errors", "scan_errors", "prior_kinematics",
           "injection_sites", "reading_at", "calibrate_twin"]

_ALIVE = {"fr3_driver": True, "scanner_driver": True}


@dataclass(frozen=True)
class TwinCalibrationConfig:
    """The bench calibration of :func:`calibrate_twin`."""

    phantom_seed: int = param(0, lo=0, hi=10**9, doc="generator seed of the phantom jaw (lower arch)")
    phantom_position: tuple[float, float, float] = param(
        (0.5, 0.0, 0.2), lo=-2.0, hi=2.0, unit="m", doc="phantom frame origin in base = world (unrotated)")
    n_poses: int = param(8, lo=3, hi=200, doc="planned calibration views")
    n_candidates: int = param(200, lo=10, hi=100_000, doc="candidate views the plan draws")
    plan_seed: int = param(0, lo=0, hi=2**31 - 1, doc="seed of the plan's candidate draws")
    frames_per_view: int = param(2, lo=1, hi=100, doc="depth frames recorded at each view")
    settle_time: float = param(0.2, lo=0.0, hi=10.0, unit="s", doc="the arm must be still this long before capture")
    noise_seed: int = param(0, lo=0, hi=2**31 - 1, doc="scanner-noise seed of the collect")
    phantom_samples: int = param(100_000, lo=1000, hi=10_000_000, doc="surface samples of the ICP target")
    max_ticks: int = param(100_000, lo=100, hi=10_000_000, doc="control ticks the collect may take at most")
    joint_offsets: bool = param(True, doc="the solve also fits encoder offsets of joints 2-6 (kinematic "
                                          "calibration, [solve.refine] estimate_joint_offsets)")


@dataclass(frozen=True, eq=False)
class TwinCalibration:
    """What the calibration produced and how far it is from the truth.

    Attributes:
        X: (4, 4) solved ``T_flange_scanner``.
        T_base_phantom: (4, 4) solved phantom placement in base.
        T_world_base: (4, 4) the base in world the scan uses, ``T_world_phantom · T_base_phantom⁻¹``.
        surface_rms: m, the refinement's RMS point-to-surface distance.
        n_views: views the solve used.
        X_error: (m, rad) of X against the true mount.
        base_error: (m, rad) of ``T_world_base`` against the true base (at its origin).
        joint_offsets: (7,) rad the solved encoder offsets (zeros when not fitted);
        joint_offsets_sd: (7,) rad their posterior sd.
    """

    X: np.ndarray
    T_base_phantom: np.ndarray
    T_world_base: np.ndarray
    surface_rms: float
    n_views: int
    X_error: tuple[float, float]
    base_error: tuple[float, float]
    joint_offsets: np.ndarray
    joint_offsets_sd: np.ndarray

    @property
    def runtime(self) -> RuntimeCalibration:
        """The mount, base and encoder offsets the scan integrates with."""
        return RuntimeCalibration(self.X, self.T_world_base, self.joint_offsets)


def calibration_errors(errors: PoseErrorConfig) -> PoseErrorConfig:
    """The part of ``errors`` the calibration's recorded joint readings carry: joint bias and
    stamp offset (the hand-eye error acts through :func:`prior_kinematics`)."""
    return PoseErrorConfig(joint_bias=errors.joint_bias, stamp_offset=errors.stamp_offset)


def scan_errors(errors: PoseErrorConfig) -> PoseErrorConfig:
    """The part of ``errors`` the scan after calibration has: all but the hand-eye error, which the
    calibration measured (the scan integrates with the solved X)."""
    return replace(errors, handeye_translation=(0.0, 0.0, 0.0), handeye_rotation=(0.0, 0.0, 0.0))


def prior_kinematics(kinematics: Kinematics, errors: PoseErrorConfig) -> Kinematics:
    """The tool's prior: ``kinematics`` (the true model) with its mount off by the hand-eye error,
    ``X_true · [Exp(handeye_rotation) | handeye_translation]`` (scanner side)."""
    if not (any(errors.handeye_translation) or any(errors.handeye_rotation)):
        return kinematics
    E = make_pose(so3_exp(np.asarray(errors.handeye_rotation)), np.asarray(errors.handeye_translation))
    return Kinematics(T_flange_scanner=kinematics.T_flange_scanner @ E, T_scanner_tcp=kinematics.T_scanner_tcp)


def reading_at(history: list[tuple[int, np.ndarray, np.ndarray]], stamp_ns: int,
               errors: PoseErrorConfig) -> tuple[np.ndarray, np.ndarray]:
    """The joint reading (q (7,) rad, dq (7,) rad/s) the runtime receives at ``stamp_ns``: the
    newest true state of ``history`` (ascending (stamp int ns, q, dq)) at or before
    ``stamp_ns + stamp_offset``, its q plus the joint bias (the oldest state when none is that old).

    Raises:
        ValueError: empty history.
    """
    if not history:
        raise ValueError("reading_at: empty joint history")
    want = int(stamp_ns) + int(round(errors.stamp_offset * 1e9))
    pick = history[0]
    for s in history:
        if s[0] > want:
            break
        pick = s
    return pick[1] + np.asarray(errors.joint_bias, dtype=np.float64), pick[2]


def calibrate_twin(kinematics: Kinematics, errors: PoseErrorConfig = PoseErrorConfig(),
                   cfg: TwinCalibrationConfig = TwinCalibrationConfig(), workdir: Path | None = None) -> TwinCalibration:
    """Collect and solve a hand-eye calibration on the twin with ``errors`` acting on it (module
    docstring).

    Args:
        kinematics: the true robot model (the scanner renders from its mount).
        errors: the injected errors (only the calibration's part acts here).
        cfg: the bench.
        workdir: folder for the phantom PLY and the collect MCAP (None: a temporary one).

    Raises:
        PlanError, ValueError, HandEyeDegenerateError, CalibrationError: as ``oralscan-calibrate``
            (no plan, too few views, degenerate motions, a result too far from the prior).
        RuntimeError: the collect ended in a fault or ran past ``cfg.max_ticks``.
    """
    if workdir is None:
        with tempfile.TemporaryDirectory(prefix="oralscan_twin_cal_") as d:
            return calibrate_twin(kinematics, errors, cfg, Path(d))
    workdir = Path(workdir)
    cal_err = calibration_errors(errors)
    prior = prior_kinematics(kinematics, errors)
    base = load_runtime_config()
    rt = replace(base, workspace=replace(base.workspace, centre=tuple(float(c) for c in cfg.phantom_position)))
    P = make_pose(np.eye(3), np.asarray(cfg.phantom_position, dtype=np.float64))
    jaw = generate_jaw(cfg.phantom_seed, "lower")
    mesh = write_phantom(workdir / "phantom.ply", jaw)
    phantom = load_phantom(mesh, n_samples=cfg.phantom_samples)
    scanner = SimScanner()
    scanner.set_mesh(np.asarray(jaw.vertices) + P[:3, 3], np.asarray(jaw.faces))
    cam = scanner.camera_info
    ws = WorkspaceFrame(np.asarray(rt.workspace.centre, dtype=np.float64))
    plan = plan_poses(prior, phantom, P, description.load_mount(), rt.safety, ws, np.asarray(rt.control.seed_q),
                      (cam.K, cam.width, cam.height, (DEPTH_MIN, DEPTH_MAX)), rt.trajectory.position_margin,
                      PlanConfig(n_poses=cfg.n_poses, n_candidates=cfg.n_candidates, seed=cfg.plan_seed))
    keys = Keys()
    rec = CollectRecording(workdir / "collect.mcap", keys, {
        "robot_id": "twin", "scanner_id": "twin-scanner", "robot": "twin",
        "T_flange_scanner_nominal": prior.T_flange_scanner.reshape(-1).tolist(),
        "T_base_phantom": P.reshape(-1).tolist(), "phantom_mesh": str(mesh)})
    try:
        _lockstep_collect(plan, prior, rt, ws, scanner, kinematics, cal_err, rec, cfg)
    finally:
        rec.close()
    solve = SolveConfig(refine=RefineConfig(estimate_phantom_pose=True, estimate_joint_offsets=cfg.joint_offsets))
    data = load_views(workdir / "collect.mcap", solve.max_frames_per_view)
    rep = solve_views(data, phantom, P, Kinematics(), solve)
    check_against_nominal(rep.X, data.T_flange_scanner_nominal, source="the twin's solved calibration")
    P_cal = rep.refinement.T_base_phantom
    T_world_base = P @ invert_pose(P_cal)        # world = base on the twin: the fixture sits at P
    return TwinCalibration(rep.X, P_cal, T_world_base, float(rep.refinement.rms), len(rep.used_views),
                           pose_error(rep.X, kinematics.T_flange_scanner), pose_error(T_world_base, np.eye(4)),
                           rep.refinement.joint_offsets.copy(), rep.refinement.joint_offsets_sd.copy())


def _lockstep_collect(plan: CalibrationPlan, prior: Kinematics, rt: RuntimeConfig, ws: WorkspaceFrame,
                      scanner: SimScanner, true_kin: Kinematics, errors: PoseErrorConfig, rec: CollectRecording,
                      cfg: TwinCalibrationConfig) -> None:
    """The collect sequencer on an arm that takes every setpoint exactly, ticked at the control rate;
    the scanner renders from the true pose at 20 Hz; received messages of an open window recorded
    as the bus would (joint readings through :func:`reading_at`)."""
    keys = rec.keys
    seq = CollectSequencer(plan, prior, rt, CollectConfig(settle_time=cfg.settle_time,
                                                          frames_per_view=cfg.frames_per_view), ws)
    rng = np.random.default_rng(cfg.noise_seed)
    dt_ns = int(round(1e9 / rt.control.rate_hz))
    every = max(1, int(round(rt.control.rate_hz / 20.0)))
    keep = int(math.ceil(-errors.stamp_offset * 1e9 / dt_ns)) + 2
    q, dq = np.asarray(plan.q_approach, dtype=np.float64).copy(), np.zeros(7)
    history: list[tuple[int, np.ndarray, np.ndarray]] = []
    n_depth, depth_stamp, depth = 0, None, None
    tick = 0
    while not seq.finished:
        if tick >= cfg.max_ticks:
            raise RuntimeError(f"the twin's calibration collect did not finish in {cfg.max_ticks} ticks "
                               f"(phase {seq.phase}, view {seq.view})")
        now = 1_000_000_000 + tick * dt_ns
        history.append((now, q.copy(), dq.copy()))
        del history[:-keep]
        if tick % every == 0:
            depth = scanner.render(true_kin.fk(q, "scanner"), rng)
            n_depth, depth_stamp = n_depth + 1, now
        r = seq.tick(now, Measurement(q.copy(), dq.copy(), now, depth_stamp, n_depth, _ALIVE, False))
        if r.capturing or r.closed_window:
            q_read, dq_read = reading_at(history, now, errors)
            rec.record_msg(keys.joint_states, protocol.JOINT_STATE, protocol.joint_state(now, q_read, dq_read), now)
            if tick % every == 0:
                rec.record_msg(keys.camera_info, protocol.CAMERA_INFO,
                               protocol.camera_info(now, scanner.K, scanner.camera_info.width,
                                                    scanner.camera_info.height), now)
                rec.record_msg(keys.depth, protocol.IMAGE, protocol.depth_image(now, depth), now)
        if r.closed_window:
            rec.mark_view(*r.closed_window)
        if r.decision.command is not None:
            q, dq = np.asarray(r.decision.command.q, dtype=np.float64).copy(), np.asarray(
                r.decision.command.dq, dtype=np.float64).copy()
        tick += 1
    if seq.error is not None:
        raise RuntimeError(f"the twin's calibration collect failed: {seq.error}")


def injection_sites(errors: PoseErrorConfig) -> tuple[str, str]:
    """(calibration, scan): short texts naming which of ``errors`` act where under
    calibrate-then-scan ("—" for none)."""
    cal, scan = [], []
    if any(errors.handeye_translation) or any(errors.handeye_rotation):
        cal.append("prior mount off by the hand-eye error")
    if any(errors.joint_bias):
        cal.append("joint bias")
        scan.append("joint bias")
    if errors.stamp_offset != 0.0:
        cal.append("stamp offset")
        scan.append("stamp offset")
    if any(errors.drift_translation_rate) or any(errors.drift_rotation_rate):
        scan.append("drift")
    if errors.jitter_translation_sd > 0.0 or errors.jitter_rotation_sd > 0.0:
        scan.append("jitter")
    return ", ".join(cal) or "—", ", ".join(scan) or "—"
