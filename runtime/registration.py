"""Online pose correction: register each depth frame to the growing model.

The kinematic scanner pose (joint history → FK with the hand-eye, :mod:`.pose_history`) carries
the hand-eye calibration residual, encoder offsets, arm deflection and stamp latency. Real
intraoral scanners stitch frames by registration; :class:`PoseCorrector` does the same on top of
the kinematic pose:

1. **prediction**: ``T_pred = T_corr ⊙ T_kin``, the kinematic pose with the current filtered
   offset ``T_corr`` applied (identity until a frame is accepted). ``frame = "camera"`` applies
   the offset on the scanner side (``T_kin · T_corr``: a constant hand-eye error is a constant
   offset there), ``frame = "world"`` on the world side (``T_corr · T_kin``: a base or table
   offset is constant there);
2. **gate**: registration starts once the model (the memory's accumulated cloud, 0.25 mm cells)
   holds ``min_model_points`` points inside the predicted frame's box;
3. **ICP**: the frame's points (scanner frame, voxel-downsampled to ``source_voxel``) are
   registered to the model crop around them (the model points inside the frame points' box in
   the predicted scanner frame, grown by ``crop_margin``; downsampled to ``target_voxel``; normals
   by PCA over the 3 × 3 × 3 cells of ``normal_cell`` around each point) by open3d point-to-plane ICP seeded with ``T_pred``, coarse to fine
   over ``max_correspondence`` distances;
4. **acceptance**: fitness (fraction of frame points with a model point within the final
   correspondence distance) ≥ ``min_fitness``, point-to-point inlier RMSE ≤ ``max_inlier_rmse``,
   the geometry
   constrains all six degrees of freedom (smallest eigenvalue of the normalised point-to-plane
   information matrix ≥ ``min_constraint``: a flat or cylindrical patch lets ICP slide), the
   step from the prediction ≤ (``max_step_translation``, ``max_step_rotation``) and the total
   offset ≤ (``max_translation``, ``max_rotation``);
5. **filter**: an accepted frame whose ICP result moves its points by at least ``min_update``
   (RMS) from the prediction moves the offset toward its measurement by ``gain`` on SE(3)
   (``T_corr ← T_corr · Exp(gain · Log(T_corr⁻¹ · T_meas))``); the frame is integrated with the
   offset applied. The deadband keeps ICP's own noise out of the offset: registering every frame
   to a model built from earlier corrected frames otherwise lets the pose random-walk (the
   odometry drift of any scan-to-model tracker without loop closure). A rejected frame is counted by reason
   (:attr:`PoseCorrector.rejected`) and integrated with the prediction (the last accepted
   offset; the plain kinematic pose before any acceptance) — except a frame that overlaps the
   model but disagrees with it (:data:`INCONSISTENT`): with ``skip_inconsistent`` its report says
   ``integrate = False`` and the session drops it (reason ``registration``) rather than smear a
   wrong patch into the model that later frames would register to (at most ``max_skips`` frames
   in a row: a disagreement that persists is the model's, and the scan must go on).

6. **stamp offset** (``stamp_estimation``): an offset δ between frame stamps and joint states
   misplaces a frame by how far the kinematic path moves in δ. Each accepted frame whose path
   (``seed_path``: the kinematic poses around its stamp) moves scores every candidate δ on a
   grid by how well the path explains the registration's correction (robust, capped squared
   residuals); once ``stamp_min_frames`` frames and ``stamp_min_evidence`` of motion were seen,
   δ̂ (the minimum, parabola-refined, bounded by ``stamp_offset_max``) is used: the session
   looks the next seeds up at stamp + δ̂ (:attr:`PoseCorrector.stamp_shift_ns`). A frame whose
   path moves more than ``min_update`` within the stamp uncertainty is *transient*: integrated
   with its own registration, not folded into the offset;
7. **motion guard** (``motion_guard``): a frame registration could not check (no model yet,
   too little overlap, ...) that moves more than ``max_unverified`` within the stamp
   uncertainty is not integrated (the scan's first move, before anything can check it);
8. **anchor** (scan end, :meth:`PoseCorrector.anchor`): the accepted frames' kinematic and
   registered poses give the model's placement in world by a regularised AX = YB solve (a
   prior keeps the camera-side residual small where the rotations cannot separate it from the
   placement; its conditioning is reported). Nested models, from the placement alone through a
   constant camera-side residual (hand-eye) and a linear drift to a joint-encoder bias (with
   the runtime's FK and the frames' measured joints: ``K_i · FK(q_i)⁻¹ FK(q_i − b) · Z =
   P · M_i``, joints 2–6), are fitted, and the simplest that explains the poses is chosen: a
   richer model must cut the residual above the per-frame noise floor by a set ratio;
   ``ScanSession.reconstruction`` applies the chosen placement.

Disabled (``enabled = false``, the default) :meth:`PoseCorrector.correct` returns the kinematic
pose unchanged and costs nothing, so a runtime without the switch behaves exactly as before.

Cost: the model is never processed whole. Each frame selects the model points inside its
predicted bounding box (one vectorised comparison over the cloud), downsamples that crop and
estimates normals there only, so the work per frame is bounded by the field of view, not by the
size of the scan; no normal cache is needed. While tracking (``warm_start``) ICP runs only its
fine stage (``benchmarks/bench_registration.py``).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from oralscan.drivers.config import ConfigError, param
from oralscan.drivers.transforms import invert_pose, make_pose, rotation_angle, so3_exp, so3_log
from oralscan.runtime.observation import DEPTH_MAX, DEPTH_MIN, check_depth, check_intrinsics

if TYPE_CHECKING:   # open3d is imported on first use: the runtime imports this module for its
    import open3d as o3d  # config and session hook, and a scan without correction need not load it

SeedPath = Callable[[np.ndarray], np.ndarray]
"""The kinematic path around a frame: offsets (k,) int ns from its stamp → poses (k, 4, 4)."""

__all__ = ["RegistrationConfig", "RegistrationReport", "PoseCorrector", "AnchorEstimate", "depth_points",
           "REJECT_REASONS", "INCONSISTENT", "SeedPath", "ScannerFK"]

REJECT_REASONS = ("no_model", "few_points", "no_overlap", "low_fitness", "high_rmse", "degenerate",
                  "step_too_large", "correction_too_large")
"""Why a frame's registration can be rejected (keys of :attr:`PoseCorrector.rejected`)."""

INCONSISTENT = frozenset({"high_rmse", "step_too_large", "correction_too_large"})
"""Rejections where the frame overlaps the model but disagrees with it: with ``skip_inconsistent``
such a frame is not integrated at all (:attr:`RegistrationReport.integrate` is False)."""


@dataclass(frozen=True)
class RegistrationConfig:
    """Online registration settings (``[registration]``)."""

    enabled: bool = param(False, doc="register frames to the model; false = integrate the kinematic pose as is")
    frame: str = param("camera", choices=("camera", "world"),
                       doc="side the offset acts on: camera = T_kin·T_corr (hand-eye), world = T_corr·T_kin")
    min_model_points: int = param(2000, lo=10, hi=10_000_000,
                                  doc="model points needed in the frame's crop before registration starts")
    min_source_points: int = param(200, lo=10, hi=100_000, doc="frame points (after downsampling) needed")
    source_voxel: float = param(0.0005, lo=1e-5, hi=0.005, unit="m",
                                doc="frame downsampling voxel (ICP's cost grows with the frame points; 0.7 mm "
                                    "halves it but rejected more frames as high_rmse in the twin)")
    target_voxel: float = param(0.0005, lo=1e-5, hi=0.005, unit="m", doc="model-crop downsampling voxel")
    crop_margin: float = param(0.0015, lo=0.0, hi=0.05, unit="m",
                               doc="model crop = predicted frame bounding box grown by this")
    normal_cell: float = param(0.0006, lo=1e-4, hi=0.005, unit="m",
                               doc="model normals: PCA over the 3 × 3 × 3 cells of this size around a point")
    max_correspondence: tuple[float, ...] = param(
        (0.0015, 0.0005), lo=1e-5, hi=0.02, unit="m",
        doc="ICP correspondence distance per stage, coarse to fine (the last one scores fitness)")
    max_iterations: int = param(10, lo=1, hi=200, doc="ICP iterations per stage")
    warm_start: bool = param(True, doc="while tracking (the last frame's ICP matched min_fitness within the step "
                                       "bounds) run only the last ICP stage from the prediction; all stages when "
                                       "that matches fewer than min_fitness")
    min_fitness: float = param(0.4, lo=0.0, hi=1.0, doc="accept: fraction of frame points matched at the last stage")
    max_inlier_rmse: float = param(0.00025, lo=1e-6, hi=0.01, unit="m",
                                   doc="accept: point-to-point RMSE of the matched points")
    min_constraint: float = param(0.003, lo=0.0, hi=1.0,
                                  doc="accept: smallest eigenvalue of the normalised point-to-plane information")
    max_step_translation: float = param(0.0015, lo=0.0, hi=0.05, unit="m",
                                        doc="accept: translation of the ICP result from the prediction")
    max_step_rotation: float = param(0.035, lo=0.0, hi=1.0, unit="rad",
                                     doc="accept: rotation of the ICP result from the prediction")
    max_translation: float = param(0.005, lo=0.0, hi=0.1, unit="m", doc="accept: translation of the total offset")
    max_rotation: float = param(0.09, lo=0.0, hi=1.0, unit="rad", doc="accept: rotation of the total offset")
    min_update: float = param(0.00006, lo=0.0, hi=0.005, unit="m",
                              doc="deadband: an accepted frame moving its points by less (RMS) leaves the offset")
    gain: float = param(1.0, lo=0.0, hi=1.0, lo_open=True,
                        doc="filter gain: fraction of an accepted frame's innovation taken into the offset")
    skip_inconsistent: bool = param(True, doc="do not integrate a frame rejected as inconsistent with the model "
                                             "(high_rmse, step_too_large, correction_too_large)")
    max_skips: int = param(5, lo=0, hi=1000,
                           doc="after this many consecutive skipped frames the next one is integrated anyway")
    stamp_estimation: bool = param(True, doc="estimate the offset δ between frame stamps and joint states from "
                                             "accepted corrections against the kinematic path around each frame; "
                                             "the session looks the kinematic seed up at stamp + δ̂ (stamp_shift_ns)")
    stamp_offset_max: float = param(0.05, lo=0.001, hi=0.5, unit="s",
                                    doc="δ̂ is searched in [−this, +this]; also the stamp uncertainty assumed before "
                                        "the estimate is established (motion_guard, transient frames)")
    stamp_step: float = param(0.0025, lo=0.0001, hi=0.1, unit="s",
                              doc="grid spacing of the δ search (refined by a parabola through the minimum)")
    stamp_min_motion: float = param(0.00005, lo=0.0, hi=0.01, unit="m",
                                    doc="an accepted frame is stamp evidence when the field-of-view centre's path "
                                        "within ±stamp_offset_max moves at least this far")
    stamp_min_evidence: float = param(0.002, lo=0.0, hi=1.0, unit="m",
                                      doc="δ̂ is used once the evidence frames' path motions reach this root-sum-square")
    stamp_min_frames: int = param(8, lo=1, hi=100_000, doc="δ̂ is used once at least this many frames were evidence")
    stamp_max_residual: float = param(0.0003, lo=1e-6, hi=0.01, unit="m",
                                      doc="robust fit: a frame's squared residual under a candidate δ is capped at "
                                          "this squared (a wrong ICP minimum cannot pull the fit)")
    stamp_noise: float = param(0.00002, lo=1e-7, hi=0.001, unit="m",
                               doc="floor of the per-frame correction noise in δ̂'s standard error")
    motion_guard: bool = param(True, doc="do not integrate a frame registration could not check (no_model, "
                                         "few_points, no_overlap, low_fitness, degenerate) while it moves so fast "
                                         "that the stamp uncertainty could misplace it by more than max_unverified")
    max_unverified: float = param(0.0002, lo=0.0, hi=0.01, unit="m",
                                  doc="motion guard: largest motion of an unchecked frame's path within the "
                                      "stamp uncertainty")
    max_motion_skips: int = param(100, lo=0, hi=100_000,
                                  doc="after this many consecutive motion-guarded frames the next one is integrated")
    anchor: bool = param(True, doc="estimate the model's placement in world at scan end (regularised AX = YB "
                                   "over the accepted frames; ScanSession.reconstruction applies it)")
    anchor_min_frames: int = param(20, lo=3, hi=100_000,
                                   doc="re-anchoring needs at least this many accepted frames")
    anchor_max_frames: int = param(40, lo=3, hi=100_000,
                                   doc="re-anchoring solves over at most this many accepted frames (evenly spaced)")
    anchor_prior_translation: float = param(0.001, lo=1e-6, hi=0.1, unit="m",
                                            doc="anchor solve: prior sd of the camera-side residual Z's translation "
                                                "(directions the poses cannot separate from the anchor stay near 0)")
    anchor_prior_rotation: float = param(0.01, lo=1e-6, hi=1.0, unit="rad",
                                         doc="anchor solve: prior sd of Z's rotation")
    anchor_noise: float = param(0.00005, lo=1e-7, hi=0.01, unit="m",
                                doc="anchor solve: per-coordinate noise of a registered field-of-view point")
    anchor_max_residual: float = param(0.0005, lo=0.0, hi=0.01, unit="m",
                                       doc="re-anchor only when the chosen model explains the registered poses to "
                                           "this RMS field-of-view displacement (beyond it the registration disagrees "
                                           "with the kinematics; the first frames' placement is kept)")
    anchor_camera_ratio: float = param(0.5, lo=0.0, hi=1.0,
                                       doc="model choice: the camera-side residual Z is fitted only when it cuts the "
                                           "placement model's residual above the noise floor to this fraction")
    anchor_drift_ratio: float = param(0.8, lo=0.0, hi=1.0,
                                      doc="model choice: a linear drift is added only when it cuts the residual "
                                          "above the noise floor to this fraction")
    anchor_joint_bias: bool = param(True, doc="scan-end anchor: also fit a constant joint-encoder bias b "
                                              "(P·M_i = FK(q_i − b)·Z over the accepted frames' joints) and use it "
                                              "when it explains the poses clearly better than constant offsets")
    anchor_prior_joint: float = param(0.002, lo=1e-6, hi=0.1, unit="rad",
                                      doc="joint-bias solve: prior sd of each joint's bias")
    anchor_joint_max_ratio: float = param(0.6, lo=0.0, hi=1.0,
                                          doc="joint-bias solve: used only when its RMS residual is at most this "
                                              "fraction of the constant-offset model's")
    anchor_joint_vs_drift: float = param(0.8, lo=0.0, hi=1.0,
                                         doc="joint-bias solve: used only when its RMS residual is at most this "
                                             "fraction of a constant-plus-linear-drift model's (drift, not a bias, "
                                             "when time explains the poses as well as the joints do)")
    anchor_joint_max_residual: float = param(0.0002, lo=0.0, hi=0.01, unit="m",
                                             doc="joint-bias solve: used only when its RMS field-of-view residual "
                                                 "is at most this (the relative tests above do most of the gating)")
    anchor_joint_min_snr: float = param(5.0, lo=0.0, hi=1000.0,
                                        doc="joint-bias solve: used only when the estimated bias is this many "
                                            "posterior sds from zero (Mahalanobis distance)")
    depth_min: float = param(DEPTH_MIN, lo=0.0, hi=0.1, unit="m", doc="nearest depth used for registration")
    depth_max: float = param(DEPTH_MAX, lo=0.0, hi=0.1, unit="m", doc="farthest depth used for registration")

    def __post_init__(self) -> None:
        if not self.max_correspondence:
            raise ConfigError("max_correspondence must list at least one ICP stage")
        if self.depth_max <= self.depth_min:
            raise ConfigError(f"depth_max = {self.depth_max} must exceed depth_min = {self.depth_min}")


@dataclass(frozen=True)
class RegistrationReport:
    """What one :meth:`PoseCorrector.correct` did.

    Attributes:
        status: "accepted" | "rejected" | "disabled".
        reason: the rejection reason (one of :data:`REJECT_REASONS`), "" otherwise.
        integrate: False when the frame should not be integrated (an inconsistent frame with
            ``skip_inconsistent``); the returned pose is then the prediction, for the record.
        fitness: matched fraction of the frame's points (last ICP stage; NaN if ICP did not run).
        inlier_rmse: m, point-to-point RMSE of the matched points (NaN if ICP did not run).
        plane_rmse: m, RMS point-to-plane residual of the matched points (NaN if not run).
        constraint: smallest eigenvalue of the normalised information matrix (NaN if not run).
        step_translation, step_rotation: m, rad, ICP result relative to the prediction.
        displacement: m, RMS motion of the frame's points from the prediction to the ICP result.
        offset_translation, offset_rotation: m, rad, the filtered offset after this frame.
        n_source, n_target: frame and model-crop points used.
        motion: m, how far the field-of-view centre's kinematic path moves within the stamp
            uncertainty around the seed (0 without a path: at rest).
        stamp_offset: s, the stamp-offset estimate δ̂ after this frame (0 until established).
        elapsed_s: wall time of the call, s.
    """

    status: str
    reason: str = ""
    integrate: bool = True
    fitness: float = math.nan
    inlier_rmse: float = math.nan
    plane_rmse: float = math.nan
    constraint: float = math.nan
    step_translation: float = math.nan
    step_rotation: float = math.nan
    displacement: float = math.nan
    offset_translation: float = 0.0
    offset_rotation: float = 0.0
    n_source: int = 0
    n_target: int = 0
    motion: float = 0.0
    stamp_offset: float = 0.0
    elapsed_s: float = 0.0


@dataclass(frozen=True)
class AnchorEstimate:
    """Where the model sits in world (:meth:`PoseCorrector.anchor`).

    Attributes:
        T_world_model: (4, 4) maps model points into world (apply it to the accumulated cloud).
        T_camera_correction: (4, 4) the camera-side residual ``Z`` (identity for the placement
            models): ``T_world_camera_true ≈ T_world_camera_kin · Z`` (joint model:
            ``T_world_camera_kin · FK(q)⁻¹ FK(q − joint_bias) · Z``).
        residual: m, RMS field-of-view displacement of the chosen model (``K_i · Z`` vs ``P · M_i``).
        n_frames: accepted frames the solve used.
        z_sd: (translation m, rotation rad) the posterior sd of ``Z``'s worst-determined
            translation and rotation directions (the solve's conditioning: near the prior sds
            where the poses cannot separate ``Z`` from ``P``; NaN when ``Z`` was not fitted).
        model: which model :meth:`PoseCorrector.anchor` chose: "placement" (``K_i = P · M_i``),
            "constant" (``K_i · Z = P · M_i``), "placement+drift" / "constant+drift" (the same
            with a linear drift along the scan), or "joint" (a joint-encoder bias too:
            ``K_i · FK(q_i)⁻¹ FK(q_i − b) · Z = P · M_i``).
        joint_bias: (7,) rad the estimated bias ``b`` (measured − true joints) of the joint
            model, whichever model was chosen (None when it was not solved: no joints or FK).
        joint_bias_sd: (7,) rad posterior sd of each joint's bias (near the prior sd for joints
            whose bias the scan cannot tell from ``P`` or ``Z``, e.g. the first and last joint).
        constant_residual: m, the constant model's RMS residual.
        elapsed_s: wall time of the scan-end solve.
        noise_floor: m, the per-frame part of the residuals no model explains (the model choice
            compares residuals above it).
        drift: (6,) (rad/s, m/s) the drift rates of a "+drift" model (zeros otherwise).
    """

    T_world_model: np.ndarray
    T_camera_correction: np.ndarray
    residual: float
    n_frames: int
    z_sd: tuple[float, float] = (math.nan, math.nan)
    model: str = "constant"
    joint_bias: np.ndarray | None = None
    joint_bias_sd: np.ndarray | None = None
    constant_residual: float = math.nan
    elapsed_s: float = 0.0
    noise_floor: float = math.nan
    drift: np.ndarray = field(default_factory=lambda: np.zeros(6))


_FOV_CENTRE = np.array([0.0, 0.0, 0.0115])
"""(3,) m, scanner frame: the field-of-view centre at the mid working distance (its velocity is
the stamp-offset regressor)."""

_FOV_PROBE = np.array([[x, y, 0.0115] for x in (-0.008, 0.0, 0.008) for y in (-0.0066, 0.0, 0.0066)])
"""(9, 3) m, scanner frame: a 3 × 3 grid over the field of view at the mid working distance."""


def depth_points(depth: np.ndarray, K: np.ndarray, depth_min: float = DEPTH_MIN,
                 depth_max: float = DEPTH_MAX) -> np.ndarray:
    """Back-project the pixels whose depth lies in [depth_min, depth_max] (the memory's valid set).

    Args:
        depth: (H, W) float32 m z-depth, NaN = no return.
        K: (3, 3) pinhole intrinsics (skew allowed).

    Returns:
        (n, 3) float64 m points in the scanner (optical) frame, row-major pixel order.
    """
    depth = check_depth(depth, shape=np.shape(depth))
    K = check_intrinsics(K)
    v, u = np.nonzero((depth >= depth_min) & (depth <= depth_max))
    z = depth[v, u].astype(np.float64)
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x * z, y * z, z], axis=1)


def _skew(v: np.ndarray) -> np.ndarray:
    """(n, 3, 3) cross-product matrices of ``v`` (n, 3)."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1), np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], 1)


ScannerFK = Callable[[np.ndarray], np.ndarray]
"""FK the runtime believes: joints (7,) rad → T_world_scanner (4, 4)."""


_BIAS_JOINTS = np.arange(1, 6)
"""Joints (0-based) whose bias the joint model fits. The first joint's bias turns the whole
arm about the base axis, exactly a change of ``P``; the last joint's turns the scanner about the
flange axis, exactly a constant ``Z``: neither can be told apart, so both are left at 0 (their
effect goes into ``P`` / ``Z``)."""


@dataclass(frozen=True)
class AnchorFit:
    """Result of :func:`_solve_anchor` (all at the last Gauss–Newton iterate).

    Attributes:
        T_world_model: (4, 4) ``P``; T_camera_correction: (4, 4) ``Z`` (identity when not fitted).
        joint_bias: (7,) rad ``b`` (0 for joints not fitted); joint_bias_sd: (7,) rad its
            posterior sd (0 where not fitted).
        snr: Mahalanobis distance of the fitted ``b`` from 0 under its posterior (0 without joints).
        drift: (6,) (rad/s, m/s) the drift rates (zeros when not fitted).
        residual: m, RMS field-of-view residual; z_sd: (m, rad) Z's worst-determined sds
            (NaN when ``Z`` was not fitted).
        residuals: (n, m, 3) m the probe residuals per frame (for the noise floor).
    """

    T_world_model: np.ndarray
    T_camera_correction: np.ndarray
    joint_bias: np.ndarray
    joint_bias_sd: np.ndarray
    snr: float
    drift: np.ndarray
    residual: float
    z_sd: tuple[float, float]
    residuals: np.ndarray


def _solve_anchor(K: np.ndarray, M: np.ndarray, cfg: RegistrationConfig, q: np.ndarray | None = None,
                  fk: ScannerFK | None = None, tau: np.ndarray | None = None, camera: bool = True,
                  iterations: int = 4, h: float = 1e-6) -> AnchorFit:
    """One scan-end anchor model, regularised AX = YB with optional terms:
    ``K_i · D_i(b) · Z · x ≈ P · M_i · x + τ_i (ω × R_i x + v)`` over the field-of-view probes x.

    ``P`` (world side, the model's placement) is always fitted, free. ``Z`` (``camera``: the
    camera-side residual, e.g. hand-eye) has a Gaussian prior (``anchor_prior_translation`` /
    ``anchor_prior_rotation``): where the poses' rotations cannot separate it from ``P`` (a sweep
    about one axis) it stays near identity and ``P`` takes the placement that best agrees with the
    kinematic poses on average. ``D_i(b) = FK(q_i)⁻¹ · FK(q_i − b)`` (``q`` and ``fk`` given): a
    constant encoder bias ``b`` (measured = true + b) moves the kinematic pose by a
    configuration-dependent amount that a constant ``Z`` / ``P`` cannot absorb; only joints
    :data:`_BIAS_JOINTS` are fitted (prior sd ``anchor_prior_joint``; forward-difference Jacobian,
    step ``h`` rad). The drift term (``tau`` given: τ_i s since the first frame, ``R_i`` the
    kinematic rotation) is a rotation ``ω`` about the scanner's centre in world axes and a
    translation ``v``, growing linearly (free). Gauss–Newton from ``b = 0, Z = P = I`` on
    ``Z ← Z · Exp(ζ)``, ``P ← Exp(π) · P`` (about the probed points' centroid), point noise
    ``anchor_noise``.

    Args:
        K: (n, 4, 4) kinematic poses; M: (n, 4, 4) registered (model-frame) poses;
        q: (n, 7) rad the measured joints ``K`` was computed from and fk the runtime's scanner
            FK, or both None (no bias); tau: (n,) s frame times, or None (no drift);
        camera: fit ``Z`` (False: ``Z = I``).
    """
    x = _FOV_PROBE
    n, m = len(K), len(x)
    nb = 0 if q is None else len(_BIAS_JOINTS)
    nz = 6 if camera else 0
    nd = 0 if tau is None else 6
    KF = None if q is None else np.einsum("nij,njk->nik", K, np.array([invert_pose(fk(qi)) for qi in q]))
    b, P, Z = np.zeros(7), np.eye(4), np.eye(4)
    drift = np.zeros(6)
    zeta_total = np.zeros(6)
    prior = np.concatenate([np.full(nb, 1.0 / cfg.anchor_prior_joint ** 2),
                            np.full(nz // 2, 1.0 / cfg.anchor_prior_rotation ** 2),
                            np.full(nz // 2, 1.0 / cfg.anchor_prior_translation ** 2)])
    w = 1.0 / cfg.anchor_noise ** 2
    xh = np.concatenate([x, np.ones((m, 1))], axis=1)                            # (m, 4)
    Rx = np.einsum("nij,mj->nmi", K[:, :3, :3], x)                               # (n, m, 3) probes about the centre

    def camera_poses(bias: np.ndarray) -> np.ndarray:
        if KF is None:
            return K
        return np.einsum("nij,njk->nik", KF, np.array([fk(qi - bias) for qi in q]))   # K_i D_i(b)

    for it in range(iterations + 1):
        A = camera_poses(b)
        AZ = np.einsum("nij,jk->nik", A, Z)
        a = np.einsum("nij,mj->nmi", AZ[:, :3, :3], x) + AZ[:, None, :3, 3]              # (n, m, 3)
        c = np.einsum("ij,nmj->nmi", P[:3, :3], np.einsum("nij,mj->nmi", M[:, :3, :3], x) + M[:, None, :3, 3]) \
            + P[:3, 3]
        r = a - c
        if nd:
            r = r - tau[:, None, None] * (np.cross(drift[:3], Rx) + drift[3:])
        if it == iterations:
            break
        r = r.reshape(-1, 3)
        centre = c.reshape(-1, 3).mean(axis=0)
        blocks = []
        if nb:
            Jb = np.empty((n, m, 3, nb))
            Zx = xh @ Z.T                                                              # (m, 4)
            for k, j in enumerate(_BIAS_JOINTS):
                e = np.zeros(7)
                e[j] = h
                Jb[:, :, :, k] = (np.einsum("nij,mj->nmi", camera_poses(b + e)[:, :3, :], Zx) - a) / h
            blocks.append(Jb.reshape(-1, 3, nb))
        if nz:
            blocks.append(np.concatenate([np.einsum("nij,mjk->nmik", AZ[:, :3, :3], -_skew(x)).reshape(-1, 3, 3),
                                          np.repeat(AZ[:, :3, :3], m, axis=0)], axis=2))     # Z: (n m, 3, 6)
        blocks.append(np.concatenate([_skew(c.reshape(-1, 3) - centre),
                                      -np.broadcast_to(np.eye(3), (n * m, 3, 3))], axis=2))  # P
        if nd:
            t3 = np.repeat(tau, m)[:, None, None]
            blocks.append(np.concatenate([t3 * _skew(Rx.reshape(-1, 3)), -t3 * np.eye(3)], axis=2))
        J = np.concatenate(blocks, axis=2).reshape(len(r) * 3, -1)
        H = w * J.T @ J
        g = w * J.T @ r.reshape(-1)
        k = nb + nz
        H[:k, :k] += np.diag(prior)
        g[:k] += prior * np.concatenate([b[_BIAS_JOINTS] if nb else np.zeros(0), zeta_total if nz else np.zeros(0)])
        step = -np.linalg.solve(H, g)
        if nb:
            b[_BIAS_JOINTS] += step[:nb]
        if nz:
            zeta = step[nb:nb + 6]
            zeta_total += zeta
            Z = Z @ make_pose(so3_exp(zeta[:3]), zeta[3:])
        pi = step[k:k + 6]
        drift += step[k + 6:] if nd else 0.0
        P = make_pose(so3_exp(pi[:3]), pi[3:] + centre - so3_exp(pi[:3]) @ centre) @ P
    residual = float(np.sqrt(np.mean(np.einsum("nmi,nmi->nm", r, r))))
    cov = np.linalg.inv(H)
    sd_b, snr = np.zeros(7), 0.0
    if nb:
        cov_b = cov[:nb, :nb]
        sd_b[_BIAS_JOINTS] = np.sqrt(np.diag(cov_b))
        bb = b[_BIAS_JOINTS]
        snr = float(np.sqrt(max(0.0, bb @ np.linalg.solve(cov_b, bb))))
    z_sd = (math.nan, math.nan)
    if nz:
        z_sd = (float(np.sqrt(np.linalg.eigvalsh(cov[nb + 3:nb + 6, nb + 3:nb + 6])[-1])),
                float(np.sqrt(np.linalg.eigvalsh(cov[nb:nb + 3, nb:nb + 3])[-1])))
    return AnchorFit(P, Z, b, sd_b, snr, drift, residual, z_sd, r)


_AT_FLOOR = 1.1
"""A scan-end model whose RMS residual is within this factor of the noise floor already explains
the poses: no richer model is tried on top of it (the rest is per-frame noise)."""


def _noise_floor(residuals: np.ndarray) -> float:
    """m: the white part of a fit's probe residuals (n, m, 3), from consecutive frames:
    ``sqrt(mean |r_{i+1} − r_i|² / 2)``. Per-frame noise (jitter, ICP noise) is independent
    between frames and counts in full; a systematic error the model misses changes slowly along
    the scan and hardly counts. 0 for fewer than two frames."""
    if len(residuals) < 2:
        return 0.0
    d = np.diff(residuals, axis=0)
    return float(np.sqrt(np.mean(np.einsum("nmi,nmi->nm", d, d)) / 2.0))


def _choose_model(residual: dict[str, float], floor: float, camera_ratio: float, drift_ratio: float | None) -> str:
    """The simplest nested scan-end model that explains the poses (:meth:`PoseCorrector.anchor`).

    From ``placement``, a term — the camera-side ``Z`` (``camera_ratio``) or the drift
    (``drift_ratio``; None = no drift models) — is added when it cuts the model's residual
    above the noise floor, ``sqrt(max(r² − floor², 0))``, to that ratio, the camera term tried
    first; from ``placement``, both at once count against the product of the ratios. A model
    within :data:`_AT_FLOOR` of the floor gets nothing more.

    Args:
        residual: m, the RMS residual of "placement", "constant" and, with ``drift_ratio``,
            "placement+drift" and "constant+drift".
        floor: m, the noise floor (:func:`_noise_floor`).

    Returns:
        the chosen model's name.
    """
    def excess(name: str) -> float:
        return math.sqrt(max(residual[name] ** 2 - floor ** 2, 0.0))

    def earns(richer: str, simpler: str, ratio: float) -> bool:
        return residual[simpler] > _AT_FLOOR * floor and excess(richer) < ratio * excess(simpler)

    def name(terms: set[str]) -> str:
        return ("constant" if "camera" in terms else "placement") + ("+drift" if "drift" in terms else "")

    ratios = {"camera": camera_ratio} | ({} if drift_ratio is None else {"drift": drift_ratio})
    chosen: set[str] = set()
    while len(chosen) < len(ratios):
        step = next((t for t in ratios if t not in chosen and earns(name(chosen | {t}), name(chosen), ratios[t])),
                    None)
        if step is None:
            if not chosen and len(ratios) == 2 and earns(name(set(ratios)), name(chosen), math.prod(ratios.values())):
                chosen = set(ratios)                          # the two together, where neither alone earns
            break
        chosen.add(step)
    return name(chosen)


def _se3_log(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rotation vector (3,) rad, translation (3,) m) of a pose (4, 4) (translation kept linear)."""
    return so3_log(T[:3, :3]), T[:3, 3].copy()


def _scaled(T: np.ndarray, g: float) -> np.ndarray:
    """The pose ``T`` (4, 4) scaled by ``g`` ∈ (0, 1]: rotation angle and translation times g."""
    if g == 1.0:
        return T.copy()
    w, t = _se3_log(T)
    out = np.eye(4)
    out[:3, :3] = so3_exp(g * w)
    out[:3, 3] = g * t
    return out


def _orthonormal(T: np.ndarray) -> np.ndarray:
    """``T`` (4, 4) with its rotation block projected onto SO(3) (ICP's is only ≈ orthonormal)."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = T.copy()
    out[:3, :3] = U @ Vt
    return out


def _first_per_cell(points: np.ndarray, cell: float) -> np.ndarray:
    """Indices of the first point of ``points`` (n, 3) m in each occupied cube of ``cell`` m
    (voxel downsampling that keeps measured points, like the memory's cloud)."""
    c = np.floor((points - points.min(axis=0)) / cell).astype(np.int64)
    key = (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]
    return np.sort(np.unique(key, return_index=True)[1])


def _smallest_eigenvectors(cov: np.ndarray) -> np.ndarray:
    """(n, 3) unit eigenvectors of the smallest eigenvalue of the symmetric ``cov`` (n, 3, 3).

    Closed form (a few times faster than ``np.linalg.eigh`` on many 3 × 3 matrices): the smallest
    root of the characteristic cubic by the trigonometric method, then the longest cross product
    of two rows of ``cov − λ I`` (its rows span the plane orthogonal to the eigenvector). A
    matrix with a repeated smallest eigenvalue (no preferred direction) gets an arbitrary unit
    vector of that eigenspace.
    """
    a00, a11, a22 = cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2]
    a01, a02, a12 = cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p = np.sqrt(((a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1) / 6.0)
    ps = np.where(p > 0.0, p, 1.0)
    b00, b11, b22 = (a00 - q) / ps, (a11 - q) / ps, (a22 - q) / ps
    b01, b02, b12 = a01 / ps, a02 / ps, a12 / ps
    det = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    phi = np.arccos(np.clip(det / 2.0, -1.0, 1.0)) / 3.0
    lam = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    r0 = (a00 - lam, a01, a02)
    r1 = (a01, a11 - lam, a12)
    r2 = (a02, a12, a22 - lam)

    def cross(u, w):
        return np.stack([u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]], axis=1)

    cand = np.stack([cross(r0, r1), cross(r0, r2), cross(r1, r2)], axis=1)     # (n, 3, 3)
    norm2 = np.einsum("nij,nij->ni", cand, cand)
    best = np.argmax(norm2, axis=1)
    v = cand[np.arange(len(cov)), best]
    length = np.sqrt(norm2[np.arange(len(cov)), best])
    ok = length > 0.0
    out = np.zeros_like(v)
    out[:, 2] = 1.0
    out[ok] = v[ok] / length[ok, None]
    return out


def _grid_normals(points: np.ndarray, cell: float) -> np.ndarray:
    """(n, 3) unit normals of ``points`` (n, 3) m: the least-variance direction of the points in
    the 3 × 3 × 3 cells of ``cell`` m around each point's cell (per-cell moment sums; the 27
    neighbours looked up in a dense index grid over the points' bounding box, gathered at once;
    one closed-form eigenvector per cell).

    Pure numpy on purpose: open3d's normal estimation and voxel downsampling hold the GIL for
    their whole run, which would stall the control loop while the perception worker registers.
    """
    x = points - points.min(axis=0)
    c = np.floor(x / cell).astype(np.int64) + 1              # >= 1: a border of empty cells
    shape = c.max(axis=0) + 2
    stride = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
    flat = c @ stride
    cells, inv = np.unique(flat, return_inverse=True)
    m = len(cells)
    index = np.full(int(np.prod(shape)), m, dtype=np.int64)  # m: an empty neighbour
    index[cells] = np.arange(m)
    offsets = np.array([dx * stride[0] + dy * stride[1] + dz for dx in (-1, 0, 1) for dy in (-1, 0, 1)
                        for dz in (-1, 0, 1)], dtype=np.int64)
    neighbours = index[cells[None, :] + offsets[:, None]]   # (27, m)
    cols = [np.ones(len(x))] + [x[:, i] for i in range(3)] + [x[:, i] * x[:, j] for i in range(3) for j in range(i, 3)]
    own = np.zeros((len(cols), m + 1))                        # column m: zeros
    for r, w in enumerate(cols):
        own[r, :m] = np.bincount(inv, weights=w, minlength=m)
    total = np.take(own, neighbours[0], axis=1)              # (10, m)
    for k in range(1, len(offsets)):
        total += np.take(own, neighbours[k], axis=1)
    n = total[0]
    mean = total[1:4] / n
    cov = np.empty((m, 3, 3))
    r = 4
    for i in range(3):
        for j in range(i, 3):
            cov[:, i, j] = cov[:, j, i] = total[r] / n - mean[i] * mean[j]
            r += 1
    return _smallest_eigenvectors(cov)[inv]


def _cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    """open3d cloud of ``points`` (n, 3) m, with ``normals`` (n, 3) when given."""
    import open3d as o3d
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(points, dtype=np.float64)))
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(normals)
    return cloud


class PoseCorrector:
    """Registers frames to the accumulated model and keeps the filtered pose offset.

    One per scan session; :meth:`reset` at the start of a scan. Not thread-safe (the perception
    worker owns it).

    Args:
        cfg: registration settings.
    """

    def __init__(self, cfg: RegistrationConfig = RegistrationConfig()) -> None:
        import open3d as o3d
        self.cfg = cfg
        self._estimation = o3d.pipelines.registration.TransformationEstimationPointToPlane()
        self._criteria = o3d.pipelines.registration.ICPConvergenceCriteria(
            relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=cfg.max_iterations)
        self.rejected: Counter[str] = Counter()
        """Rejected frames by reason (:data:`REJECT_REASONS`)."""
        self.reset()

    def reset(self) -> None:
        """A new scan: identity offset, counters zeroed."""
        self.T_corr = np.eye(4)
        """(4, 4) the filtered offset (camera side or world side, see ``cfg.frame``)."""
        self.accepted = 0
        """Frames whose registration passed every check."""
        self.updates = 0
        """Accepted frames that moved the offset (displacement ≥ ``min_update``)."""
        self.pairs: list[tuple[np.ndarray, np.ndarray]] = []
        """(T_world_camera_kin, T_model_camera ICP result), both (4, 4), of every accepted frame:
        the data of :meth:`anchor`."""
        self.pair_joints: list[np.ndarray | None] = []
        """(7,) rad the measured joints each pose of :attr:`pairs` was computed from (None when
        :meth:`correct` was not given them): the data of the joint-bias anchor."""
        self.pair_stamps: list[int | None] = []
        """int ns the frame stamp of each pose of :attr:`pairs` (None when not given)."""
        self.rejected.clear()
        self._skips = 0
        self._motion_skips = 0
        self._tracking = False
        self._path: SeedPath | None = None
        self._seed_offset = 0.0
        self._path_cache: np.ndarray | None = None
        self._joints: np.ndarray | None = None
        self._stamp: int | None = None
        n = max(1, int(round(self.cfg.stamp_offset_max / self.cfg.stamp_step)))
        self._grid = np.arange(-n, n + 1) * self.cfg.stamp_step       # s, candidate offsets
        self._cost = np.zeros(len(self._grid))
        self._evidence = 0.0
        self._n_evidence = 0
        self._sd = self.cfg.stamp_offset_max
        self.stamp_offset = 0.0
        """s, the stamp-offset estimate δ̂ (true capture ≈ frame stamp + δ̂ on the joint clock);
        0 until ``stamp_min_evidence`` is reached."""
        self.last_report: RegistrationReport | None = None
        self.anchor_fit: dict | None = None
        """What the last :meth:`anchor` call fitted, chosen or not: ``model`` (the chosen one),
        ``n_frames``, ``noise_floor`` (m), each fitted model's RMS residual (m:
        ``placement_residual``, ``constant_residual``, ``placement_drift_residual`` and
        ``constant_drift_residual`` with stamps, ``joint_residual`` with joints and FK) and, for
        the joint model, ``joint_snr``, ``joint_bias`` and ``joint_bias_sd`` ((7,) rad); None
        before a solve."""

    @property
    def stamp_established(self) -> bool:
        """True once the evidence frames' path motions reach ``stamp_min_evidence`` (root-sum-square)."""
        return (self.cfg.stamp_estimation and self._n_evidence >= self.cfg.stamp_min_frames
                and self._evidence >= self.cfg.stamp_min_evidence ** 2)

    @property
    def stamp_offset_sd(self) -> float:
        """s, the uncertainty of the stamp offset: ``stamp_offset_max`` until the estimate is
        established, then the fit's standard error from the cost's curvature at its minimum
        (per-frame residual floored at ``stamp_noise``)."""
        return self._sd if self.stamp_established else self.cfg.stamp_offset_max

    @property
    def stamp_shift_ns(self) -> int:
        """int ns: look the next frame's kinematic seed up at its stamp plus this (δ̂; 0 while
        disabled or not established)."""
        if not (self.cfg.enabled and self.stamp_established):
            return 0
        return int(round(self.stamp_offset * 1e9))

    def apply(self, T_world_camera_kin: np.ndarray) -> np.ndarray:
        """(4, 4) the kinematic pose with the current offset applied (the prediction)."""
        T = np.asarray(T_world_camera_kin, dtype=np.float64)
        return T @ self.T_corr if self.cfg.frame == "camera" else self.T_corr @ T

    def _offset_of(self, T_world_camera: np.ndarray, T_kin: np.ndarray) -> np.ndarray:
        """The offset that maps ``T_kin`` onto ``T_world_camera`` (both (4, 4))."""
        if self.cfg.frame == "camera":
            return invert_pose(T_kin) @ T_world_camera
        return T_world_camera @ invert_pose(T_kin)

    def correct(self, points_scanner: np.ndarray, T_world_camera_kin: np.ndarray,
                model_cloud: np.ndarray, seed_path: SeedPath | None = None,
                seed_shift_ns: int = 0, joints_q: np.ndarray | None = None,
                stamp_ns: int | None = None) -> tuple[np.ndarray, RegistrationReport]:
        """The pose to integrate this frame with.

        Args:
            points_scanner: (n, 3) m, the frame's valid points in the scanner frame
                (:func:`depth_points`).
            T_world_camera_kin: (4, 4) the kinematic capture pose (looked up at the frame's
                stamp + ``seed_shift_ns``).
            model_cloud: (N, 3) m, the accumulated model in world (``TriStateMemory.cloud()``,
                before this frame is integrated).
            seed_path: the kinematic path around the frame: maps offsets (k,) int ns from the
                frame's stamp to the kinematic poses (k, 4, 4) looked up there (the same joint
                clock and FK as the seed, without per-frame noise); None = at rest. The
                stamp-offset fit, the motion guard and the transient rule use it.
            seed_shift_ns: int ns, the shift the seed was looked up with (normally
                :attr:`stamp_shift_ns`; 0 when that stamp could not be bracketed).
            joints_q: (7,) rad the measured joints ``T_world_camera_kin`` was computed from (kept
                with an accepted frame's pair for the joint-bias anchor); None = unknown.
            stamp_ns: int ns the frame's stamp (kept with an accepted frame's pair: the anchor's
                drift model needs the frames' times); None = unknown.

        Returns:
            (T_world_camera (4, 4), :class:`RegistrationReport`). Raises ValueError for a
            non-finite or misshaped pose or point array.
        """
        t0 = time.perf_counter()
        T_kin = np.asarray(T_world_camera_kin, dtype=np.float64)
        if T_kin.shape != (4, 4) or not np.all(np.isfinite(T_kin)):
            raise ValueError(f"T_world_camera_kin must be a finite (4, 4) matrix, got shape {T_kin.shape}")
        if not self.cfg.enabled:
            self.last_report = RegistrationReport("disabled", elapsed_s=time.perf_counter() - t0)
            return T_kin.copy(), self.last_report
        src = np.asarray(points_scanner, dtype=np.float64)
        model = np.asarray(model_cloud)
        for name, a in (("points_scanner", src), ("model_cloud", model)):
            if a.ndim != 2 or a.shape[1] != 3:
                raise ValueError(f"{name} must be (n, 3), got shape {a.shape}")
        if not np.all(np.isfinite(src)):
            raise ValueError("points_scanner holds non-finite coordinates")
        self._path = seed_path
        self._seed_offset = int(seed_shift_ns) * 1e-9
        self._path_cache: np.ndarray | None = None
        self._joints = None if joints_q is None else np.array(joints_q, dtype=np.float64).reshape(7)
        self._stamp = None if stamp_ns is None else int(stamp_ns)
        T_pred = self.apply(T_kin)
        T_out, report = self._register(src, T_kin, T_pred, model, t0)
        self.last_report = report
        return T_out, report

    def anchor(self, fk: ScannerFK | None = None) -> AnchorEstimate | None:
        """The model's placement in world from the accepted frames, or None when they cannot tell.

        Registration keeps frames consistent with the model, but the model sits wherever the
        first frames put it. The registered poses ``M_i`` (model frame) and the kinematic ones
        ``K_i`` relate as ``K_i · Z ≈ P · M_i`` plus what time- or configuration-dependent errors
        add (``P = T_world_model``; ``Z`` the camera-side residual, e.g. hand-eye).
        :func:`_solve_anchor` fits ``P`` with a choice of terms over up to ``anchor_max_frames``
        evenly spaced accepted frames, and the simplest model that explains the poses is chosen;
        each step must earn its terms:

        1. ``placement``: ``P`` alone (where the kinematic poses agree, on average, the model is);
        2. ``constant``: ``P`` and ``Z``, when that cuts the excess residual (below) to
           ``anchor_camera_ratio`` of the placement model's;
        3. ``+drift`` (with :attr:`pair_stamps`): a linear drift added to the model so far, when
           that cuts the excess residual to ``anchor_drift_ratio``; from ``placement``, both steps
           at once (``constant+drift``) count against the product of the two ratios;
        4. ``joint`` (with ``fk`` and :attr:`pair_joints`): ``P``, ``Z`` and a joint-encoder bias,
           chosen instead when its residual is ≤ ``anchor_joint_max_residual``, ≤
           ``anchor_joint_max_ratio`` × the constant model's and ≤ ``anchor_joint_vs_drift`` × the
           constant+drift model's, and its bias is ``anchor_joint_min_snr`` posterior sds from 0.

        The excess residual is the part above the noise floor (:func:`_noise_floor` of the
        richest time model's residuals: jitter, ICP noise), which no model can explain; without
        it a large per-frame jitter would make every model look alike. The chosen model is
        applied only when its residual is ≤ ``anchor_max_residual``.

        None when ``anchor`` is off, fewer than ``anchor_min_frames`` were accepted, or the chosen
        model's residual is above ``anchor_max_residual`` (the registered poses disagree with the
        kinematic ones beyond these models; the first frames' placement is kept). What every
        model fitted is kept in :attr:`anchor_fit`.

        Args:
            fk: joints (7,) rad → T_world_scanner (4, 4), the FK the kinematic poses came from;
                None = no joint model.
        """
        c = self.cfg
        if not c.anchor or len(self.pairs) < c.anchor_min_frames:
            return None
        t0 = time.perf_counter()
        pick = np.unique(np.linspace(0, len(self.pairs) - 1, min(c.anchor_max_frames, len(self.pairs))).astype(int))
        K = np.array([self.pairs[i][0] for i in pick])
        M = np.array([self.pairs[i][1] for i in pick])
        joints = [self.pair_joints[i] for i in pick] if len(self.pair_joints) == len(self.pairs) else []
        stamps = [self.pair_stamps[i] for i in pick] if len(self.pair_stamps) == len(self.pairs) else []
        tau = None
        if stamps and all(t is not None for t in stamps):
            tau = (np.array(stamps, dtype=np.float64) - stamps[0]) * 1e-9
        fits = {"placement": _solve_anchor(K, M, c, camera=False), "constant": _solve_anchor(K, M, c)}
        if tau is not None:
            fits["placement+drift"] = _solve_anchor(K, M, c, tau=tau, camera=False)
            fits["constant+drift"] = _solve_anchor(K, M, c, tau=tau)
        floor = _noise_floor(fits["constant+drift" if tau is not None else "constant"].residuals)

        model = _choose_model({k: f.residual for k, f in fits.items()}, floor, c.anchor_camera_ratio,
                              None if tau is None else c.anchor_drift_ratio)
        joint = None
        if c.anchor_joint_bias and fk is not None and joints and all(q is not None for q in joints):
            joint = fits["joint"] = _solve_anchor(K, M, c, q=np.array(joints), fk=fk)
            vs_drift = math.inf if tau is None else fits["constant+drift"].residual
            if (joint.residual <= c.anchor_joint_max_residual
                    and joint.residual <= c.anchor_joint_max_ratio * fits["constant"].residual
                    and joint.residual <= c.anchor_joint_vs_drift * vs_drift and joint.snr >= c.anchor_joint_min_snr):
                model = "joint"
        self.anchor_fit = dict(model=model, n_frames=len(pick), noise_floor=floor,
                               **{f"{k.replace('+', '_')}_residual": f.residual for k, f in fits.items()})
        if joint is not None:
            self.anchor_fit.update(joint_snr=joint.snr, joint_bias=joint.joint_bias.copy(),
                                   joint_bias_sd=joint.joint_bias_sd.copy())
        best = fits[model]
        if best.residual > c.anchor_max_residual:
            return None
        return AnchorEstimate(best.T_world_model, best.T_camera_correction, best.residual, len(pick), best.z_sd,
                              model, None if joint is None else joint.joint_bias,
                              None if joint is None else joint.joint_bias_sd, fits["constant"].residual,
                              time.perf_counter() - t0, floor, best.drift.copy())

    def _reject(self, reason: str, T_pred: np.ndarray, t0: float, **info) -> tuple[np.ndarray, RegistrationReport]:
        c = self.cfg
        self.rejected[reason] += 1
        self._tracking = reason in ("high_rmse", "degenerate", "correction_too_large")
        ot, orot = self._offset_size()
        motion = self._motion() if c.motion_guard else 0.0
        if reason in INCONSISTENT:
            integrate = not (c.skip_inconsistent and self._skips < c.max_skips)
            self._skips = 0 if integrate else self._skips + 1
        else:                                      # unchecked: guard it against the stamp uncertainty
            integrate = not (motion > c.max_unverified and self._motion_skips < c.max_motion_skips)
            self._motion_skips = 0 if integrate else self._motion_skips + 1
        return T_pred, RegistrationReport("rejected", reason, integrate, offset_translation=ot,
                                          offset_rotation=orot, motion=motion, stamp_offset=self.stamp_offset,
                                          elapsed_s=time.perf_counter() - t0, **info)

    def _path_points(self) -> np.ndarray | None:
        """(k + 1, 3) m: the field-of-view centre on the seed path at the search grid's offsets
        and (last row) at the seed's own shift; None without a path or at rest (the path's ends
        within 1 µm of the seed). Evaluated at most once per frame."""
        if self._path is None:
            return None
        if self._path_cache is None:
            offs = np.append(self._grid[[0, -1]], self._seed_offset)
            ends = self._fov_centres(offs)
            if np.max(np.linalg.norm(ends[:2] - ends[2], axis=1)) < 1e-6:
                self._path_cache = np.empty((0, 3))
            else:
                self._path_cache = self._fov_centres(np.append(self._grid, self._seed_offset))
        return self._path_cache if len(self._path_cache) else None

    def _fov_centres(self, offsets_s: np.ndarray) -> np.ndarray:
        T = np.asarray(self._path(np.round(offsets_s * 1e9).astype(np.int64)), dtype=np.float64)
        if T.shape != (len(offsets_s), 4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"seed_path must return finite ({len(offsets_s)}, 4, 4) poses, got shape {T.shape}")
        return T[:, :3, :3] @ _FOV_CENTRE + T[:, :3, 3]

    def _motion(self) -> float:
        """m: how far the field-of-view centre's path moves within the stamp uncertainty
        (``stamp_offset_sd``) of the seed — what an unknown stamp error could misplace the frame by."""
        p = self._path_points()
        if p is None:
            return 0.0
        d = np.linalg.norm(p[:-1] - p[-1], axis=1)
        near = np.abs(self._grid - self._seed_offset)
        sd = self.stamp_offset_sd
        window = near <= sd
        if not np.any(window) or sd < self.cfg.stamp_step:   # interpolate within one grid step
            k = np.argsort(near)[:2]
            return float(np.max(d[k]) * min(1.0, sd / self.cfg.stamp_step))
        return float(np.max(d[window]))

    def _stamp_evidence(self, T: np.ndarray, T_pred: np.ndarray) -> None:
        """Fold an accepted frame into the stamp-offset fit. Under a candidate offset δ_k the
        frame's field-of-view centre belongs at the path point ``p(δ_k)`` (plus the offset), so
        the registration's correction ``e = (T − T_pred) · c`` should equal ``p(δ_k) − p(δ_seed)``;
        each grid point's cost adds the squared difference, capped at ``stamp_max_residual²``
        (robust: a wrong ICP minimum cannot pull δ̂). A velocity × δ model would not do: the
        joint-space segments start and stop within a stamp offset, so the velocity at the
        frame is not the velocity over the offset. Frames whose path moves less than
        ``stamp_min_motion`` carry no evidence."""
        c = self.cfg
        p = self._path_points() if c.stamp_estimation else None
        if p is None:
            return
        d = p[:-1] - p[-1]                                     # (k, 3) path motion per candidate
        motion = float(np.max(np.linalg.norm(d, axis=1)))
        if motion < c.stamp_min_motion:
            return
        e = (T[:3, :3] - T_pred[:3, :3]) @ _FOV_CENTRE + (T[:3, 3] - T_pred[:3, 3])
        r2 = np.einsum("ij,ij->i", e - d, e - d)
        self._cost += np.minimum(r2, c.stamp_max_residual ** 2)
        self._evidence += motion ** 2
        self._n_evidence += 1
        if self.stamp_established:
            self._fit_stamp()

    def _fit_stamp(self) -> None:
        """δ̂ = the cost's minimum over the grid, refined by a parabola through it and its
        neighbours; its standard error from that parabola's curvature."""
        c = self.cfg
        J, h = self._cost, c.stamp_step
        k = int(np.argmin(J))
        self.stamp_offset, self._sd = float(self._grid[k]), c.stamp_offset_max
        if 0 < k < len(J) - 1:
            curv = (J[k - 1] - 2.0 * J[k] + J[k + 1]) / h ** 2          # d²J/dδ²
            if curv > 0.0:
                shift = float(np.clip(0.5 * (J[k - 1] - J[k + 1]) / (curv * h), -0.5, 0.5)) * h
                self.stamp_offset = float(self._grid[k] + shift)
                noise = max(J[k] / self._n_evidence, c.stamp_noise ** 2)
                self._sd = min(c.stamp_offset_max, math.sqrt(noise / (0.5 * curv)))

    def _offset_size(self) -> tuple[float, float]:
        return float(np.linalg.norm(self.T_corr[:3, 3])), rotation_angle(self.T_corr[:3, :3])

    def _register(self, src: np.ndarray, T_kin: np.ndarray, T_pred: np.ndarray, model: np.ndarray,
                  t0: float) -> tuple[np.ndarray, RegistrationReport]:
        c = self.cfg
        if len(model) < c.min_model_points:
            return self._reject("no_model", T_pred, t0)
        source = _cloud(src[_first_per_cell(src, c.source_voxel)] if len(src) else src)
        n_src = len(source.points)
        if n_src < c.min_source_points:
            return self._reject("few_points", T_pred, t0, n_source=n_src)
        crop = self._crop(model, src, T_pred)
        if len(crop) < c.min_model_points:
            return self._reject("no_overlap", T_pred, t0, n_source=n_src, n_target=len(crop))
        crop = crop[_first_per_cell(crop, c.target_voxel)]
        target = _cloud(crop, _grid_normals(crop, c.normal_cell))
        n_tgt = len(crop)
        result = None
        if c.warm_start and self._tracking and len(c.max_correspondence) > 1:
            result = self._icp(source, target, T_pred, c.max_correspondence[-1:])
            if result.fitness < c.min_fitness:
                result = None                                  # lost track: coarse to fine
        if result is None:
            result = self._icp(source, target, T_pred, c.max_correspondence)
        T = np.asarray(result.transformation)
        info = dict(n_source=n_src, n_target=n_tgt, fitness=float(result.fitness),
                    inlier_rmse=float(result.inlier_rmse))
        if result.fitness < c.min_fitness:
            return self._reject("low_fitness", T_pred, t0, **info)
        if result.inlier_rmse > c.max_inlier_rmse:
            return self._reject("high_rmse", T_pred, t0, **info)
        info["plane_rmse"], info["constraint"] = self._residual_and_constraint(
            source, target, T, np.asarray(result.correspondence_set))
        if info["constraint"] < c.min_constraint:
            return self._reject("degenerate", T_pred, t0, **info)
        step = invert_pose(T_pred) @ T
        info["step_translation"] = float(np.linalg.norm(step[:3, 3]))
        info["step_rotation"] = rotation_angle(step[:3, :3])
        if info["step_translation"] > c.max_step_translation or info["step_rotation"] > c.max_step_rotation:
            return self._reject("step_too_large", T_pred, t0, **info)
        src_pts = np.asarray(source.points)
        moved = src_pts @ (T[:3, :3] - T_pred[:3, :3]).T + (T[:3, 3] - T_pred[:3, 3])
        info["displacement"] = float(np.sqrt(np.mean(np.einsum("ij,ij->i", moved, moved))))
        measured = self._offset_of(T, T_kin)
        if (np.linalg.norm(measured[:3, 3]) > c.max_translation
                or rotation_angle(measured[:3, :3]) > c.max_rotation):
            return self._reject("correction_too_large", T_pred, t0, **info)
        self.accepted += 1
        self._skips = self._motion_skips = 0
        self._tracking = True                                 # the prediction was within reach
        T = _orthonormal(T)
        self.pairs.append((T_kin.copy(), T))
        self.pair_joints.append(self._joints)
        self.pair_stamps.append(self._stamp)
        # A frame moving so fast that the stamp uncertainty alone could explain its correction
        # is integrated with its own registration but does not move the offset (the error is
        # transient: it goes when the arm stops).
        motion = self._motion() if c.stamp_estimation else 0.0
        transient = motion > c.min_update
        self._stamp_evidence(T, T_pred)
        if not transient and info["displacement"] >= c.min_update:
            self.T_corr = _orthonormal(self.T_corr @ _scaled(invert_pose(self.T_corr) @ measured, c.gain))
            self.updates += 1
        ot, orot = self._offset_size()
        return (T.copy() if transient else self.apply(T_kin)), RegistrationReport(
            "accepted", offset_translation=ot, offset_rotation=orot, motion=motion, stamp_offset=self.stamp_offset,
            elapsed_s=time.perf_counter() - t0, **info)

    def _icp(self, source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, T: np.ndarray,
             stages: tuple[float, ...]):
        """open3d point-to-plane ICP from ``T`` (4, 4) over the correspondence distances
        ``stages`` (m, coarse to fine); the last stage's result."""
        import open3d as o3d
        reg = o3d.pipelines.registration
        result = None
        for dist in stages:
            result = reg.registration_icp(source, target, dist, T, self._estimation, self._criteria)
            T = result.transformation
        return result

    def _crop(self, model: np.ndarray, src: np.ndarray, T_pred: np.ndarray) -> np.ndarray:
        """(m, 3) float64 m: the model points inside the frame's box in the predicted scanner
        frame, grown by ``crop_margin`` (first a world-axis box around it, then the tight one)."""
        m = self.cfg.crop_margin
        lo_s = src.min(axis=0) - m
        hi_s = src.max(axis=0) + m
        corners = np.array([[x, y, z] for x in (lo_s[0], hi_s[0]) for y in (lo_s[1], hi_s[1])
                            for z in (lo_s[2], hi_s[2])])
        cw = corners @ T_pred[:3, :3].T + T_pred[:3, 3]
        lo_w, hi_w = cw.min(axis=0).astype(model.dtype), cw.max(axis=0).astype(model.dtype)
        inside = (model[:, 0] >= lo_w[0]) & (model[:, 0] <= hi_w[0])   # per column: np.all(axis=1) is slow
        for i in (1, 2):
            inside &= (model[:, i] >= lo_w[i]) & (model[:, i] <= hi_w[i])
        coarse = model[inside].astype(np.float64)
        local = (coarse - T_pred[:3, 3]) @ T_pred[:3, :3]
        inside = (local[:, 0] >= lo_s[0]) & (local[:, 0] <= hi_s[0])
        for i in (1, 2):
            inside &= (local[:, i] >= lo_s[i]) & (local[:, i] <= hi_s[i])
        return coarse[inside]

    @staticmethod
    def _residual_and_constraint(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                                 T: np.ndarray, pairs: np.ndarray) -> tuple[float, float]:
        """(RMS point-to-plane residual m, smallest eigenvalue of the normalised point-to-plane
        information matrix) of the matched pairs (k, 2) at pose ``T``.

        The residual is the distance along the model normal (ICP's own cost; reported, not
        gated: gating on it at 0.1 mm instead of the point-to-point RMSE scored worse in the
        twin table, see docs/results.md (section "Online pose correction")). Information rows ``[((p − c) × n) / L, n]`` for each matched pair (p the frame point in world, n the
        model normal, c the matched points' centroid, L their RMS radius about it), averaged:
        translation and rotation blocks are then dimensionless and a direction the geometry
        cannot fix has eigenvalue ≈ 0 (a plane: three of them).
        """
        if len(pairs) < 6:
            return math.inf, 0.0
        p = np.asarray(source.points)[pairs[:, 0]] @ T[:3, :3].T + T[:3, 3]
        n = np.asarray(target.normals)[pairs[:, 1]]
        r = np.einsum("ij,ij->i", p - np.asarray(target.points)[pairs[:, 1]], n)
        d = p - p.mean(axis=0)
        L = max(float(np.sqrt(np.mean(np.einsum("ij,ij->i", d, d)))), 1e-9)
        J = np.hstack([np.cross(d, n) / L, n])
        return float(np.sqrt(np.mean(r * r))), float(np.linalg.eigvalsh(J.T @ J / len(J))[0])
