"""Joint ICP refinement of the hand-eye transform over all calibration views.

Every view's points ``p`` (scanner frame) are carried into the phantom frame with the flange
pose and the current estimates::

    y = inv(T_base_phantom) · T_base_flange_i · X · p

and the sum of squared point-to-plane distances ``n · (y - c)`` to the phantom surface (``c`` the
closest surface point, ``n`` its face normal, from open3d ``RaycastingScene``) is minimised by
Gauss–Newton with Levenberg damping on a 6-D right perturbation of X, ``X ← X · exp(δ)``
(``δ = (ω, v)``: rotation vector rad, translation m, scanner frame), and optionally a 6-D right
perturbation of ``T_base_phantom`` when the phantom's placement is not known precisely.
Closest points are recomputed every iteration (ICP); points farther than an adaptive inlier
distance from the surface are left out of a step.

Jacobians of one residual ``r = n · (y - c)`` with ``R_M`` the rotation of
``inv(T_base_phantom) F_i X`` and ``m = R_M^T n`` (the normal in scanner axes):
``∂r/∂ω_X = p × m``, ``∂r/∂v_X = m``, ``∂r/∂ω_P = n × y``, ``∂r/∂v_P = -n``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from oralscan.drivers.config import param

from .handeye import (HandEyeConfig, HandEyeResult, estimate_T_base_phantom, invert_pose,
                      make_pose, so3_exp, solve_hand_eye)
from .views import (Phantom, ViewRegistration, ViewRegistrationConfig, coarse_guesses,
                    register_view)

__all__ = ["RefineConfig", "RefineResult", "refine_hand_eye", "view_residuals", "OFFSET_JOINTS", "FlangeFK",
           "CalibrationSolution", "solve_and_refine"]


@dataclass(frozen=True)
class RefineConfig:
    """Schedule, robustness and stopping rules of the joint refinement."""

    max_iterations: int = param(60, lo=1, hi=10_000, doc="Gauss–Newton / ICP iterations at most")
    max_points_per_view: int = param(1500, lo=10, hi=10_000_000,
                                     doc="points used per view (evenly spaced subsample)")
    max_inlier_distance: float = param(3e-3, lo=1e-5, hi=0.05, unit="m",
                                       doc="inlier distance at the start (must exceed the initial "
                                           "misalignment of the views)")
    min_inlier_distance: float = param(1.5e-4, lo=1e-6, hi=0.01, unit="m",
                                       doc="the adaptive inlier distance never drops below this")
    inlier_sigmas: float = param(4.0, lo=1.0, hi=100.0,
                                 doc="adaptive inlier distance = this × current inlier RMS")
    damping: float = param(1e-6, lo=0.0, hi=1.0,
                           doc="Levenberg damping, relative to the normal matrix's diagonal")
    tol_rotation: float = param(1e-6, lo=0.0, hi=0.1, unit="rad",
                                doc="stop when every rotation update is smaller")
    tol_translation: float = param(1e-7, lo=0.0, hi=0.01, unit="m",
                                   doc="stop when every translation update is smaller")
    estimate_phantom_pose: bool = param(False, doc="also refine T_base_phantom (unknown "
                                                   "placement of the phantom in the base frame)")
    estimate_joint_offsets: bool = param(False, doc="also fit joint-encoder offsets of joints 2-6 "
                                                    "(kinematic calibration; needs the views' joints)")
    joint_offset_prior: float = param(0.005, lo=1e-5, hi=0.05, unit="rad",
                                      doc="prior sd of each offset: keeps an offset the views cannot "
                                          "separate from X or the phantom pose near 0")
    joint_offset_step: float = param(1e-6, lo=1e-9, hi=1e-3, unit="rad",
                                     doc="finite-difference step of the offsets' Jacobian")


@dataclass(frozen=True)
class RefineResult:
    """Outcome of :func:`refine_hand_eye`.

    Attributes:
        X: (4, 4) refined ``T_flange_scanner``.
        T_base_phantom: (4, 4) phantom pose in base (refined when requested, else the input).
        per_view_rms: (N,) m, RMS point-to-surface distance of each view's inliers.
        per_view_inlier_fraction: (N,) fraction of each view's points used at the end.
        rms: m, RMS point-to-surface distance over all inliers.
        initial_rms: m, the same before refinement (at the starting inlier distance).
        iterations: iterations run.
        converged: the update fell below the tolerances before ``max_iterations``.
    """

    X: np.ndarray
    T_base_phantom: np.ndarray
    per_view_rms: np.ndarray
    per_view_inlier_fraction: np.ndarray
    rms: float
    initial_rms: float
    iterations: int
    converged: bool
    joint_offsets: np.ndarray = field(default_factory=lambda: np.zeros(7))
    """(7,) rad fitted encoder offsets, measured − true (zeros when not estimated)."""
    joint_offsets_sd: np.ndarray = field(default_factory=lambda: np.zeros(7))
    """(7,) rad their posterior sd (0 where not fitted; near the prior where the views cannot tell)."""


OFFSET_JOINTS = np.arange(1, 6)
"""Joints (0-based) whose encoder offset the refinement fits. Joint 1's offset turns every view
about the base axis, exactly a turn of ``T_base_phantom``; joint 7's turns the scanner about the
flange axis, exactly a turn of X: neither can be told apart, and calibrating the base and mount
absorbs them whole."""

FlangeFK = Callable[[np.ndarray], np.ndarray]
"""Measured joints (7,) rad → ``T_base_flange`` (4, 4) of the nominal model."""


def _subsample(points: np.ndarray, n_max: int) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"view points must be (P, 3) metres, got shape {pts.shape}")
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) > n_max:
        pts = pts[np.linspace(0, len(pts) - 1, n_max).round().astype(int)]
    return pts


def _stack(points: Sequence[np.ndarray], T_base_flange: np.ndarray, n_max: int):
    if len(points) != len(T_base_flange):
        raise ValueError(f"{len(points)} views of points but {len(T_base_flange)} flange poses")
    views = [_subsample(p, n_max) for p in points]
    for i, v in enumerate(views):
        if len(v) < 3:
            raise ValueError(f"view {i} has only {len(v)} finite points")
    p = np.concatenate(views)
    view_id = np.concatenate([np.full(len(v), i) for i, v in enumerate(views)])
    return p, view_id


def _to_phantom(p: np.ndarray, view_id: np.ndarray, F: np.ndarray, X: np.ndarray,
                P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Phantom-frame points (K, 3) and per-point rotations R_M (K, 3, 3)."""
    M = np.einsum("ij,njk,kl->nil", invert_pose(P), F, X)
    R = M[view_id, :3, :3]
    y = np.einsum("kij,kj->ki", R, p) + M[view_id, :3, 3]
    return y, R


def _per_view(d: np.ndarray, inl: np.ndarray, view_id: np.ndarray, n_views: int):
    rms = np.full(n_views, np.inf)
    frac = np.zeros(n_views)
    for i in range(n_views):
        sel = view_id == i
        frac[i] = inl[sel].mean()
        if inl[sel].any():
            rms[i] = float(np.sqrt(np.mean(d[sel & inl] ** 2)))
    return rms, frac


def view_residuals(points: Sequence[np.ndarray], T_base_flange: Sequence[np.ndarray] | np.ndarray,
                   X: np.ndarray, T_base_phantom: np.ndarray, phantom: Phantom,
                   inlier_distance: float = 1e-3,
                   max_points_per_view: int = 1500) -> tuple[np.ndarray, np.ndarray]:
    """How well views fit the phantom under a calibration (e.g. to verify it on fresh views).

    Args:
        points: N arrays (P_i, 3) m, scanner frame.
        T_base_flange: (N, 4, 4) flange poses from FK.
        X: (4, 4) ``T_flange_scanner``; T_base_phantom: (4, 4).
        phantom: the reference phantom.
        inlier_distance: m, points farther from the surface are counted as outliers.
        max_points_per_view: evenly spaced subsample size per view.

    Returns:
        (per-view RMS point-to-surface distance of inliers (N,) m, inlier fraction (N,)).
    """
    F = np.asarray(T_base_flange, dtype=float)
    p, view_id = _stack(points, F, max_points_per_view)
    y, _ = _to_phantom(p, view_id, F, np.asarray(X, float), np.asarray(T_base_phantom, float))
    c, _ = phantom.closest(y)
    d = np.linalg.norm(y - c, axis=1)
    return _per_view(d, d <= inlier_distance, view_id, len(F))


def refine_hand_eye(points: Sequence[np.ndarray], T_base_flange: Sequence[np.ndarray] | np.ndarray,
                    X0: np.ndarray, T_base_phantom: np.ndarray, phantom: Phantom,
                    config: RefineConfig = RefineConfig(), joints: np.ndarray | None = None,
                    flange_fk: FlangeFK | None = None) -> RefineResult:
    """Refine ``X = T_flange_scanner`` (and optionally ``T_base_phantom`` and the encoder offsets
    ``b`` of :data:`OFFSET_JOINTS`) over all views.

    With ``estimate_joint_offsets`` each view's flange pose is ``F_i = FK(q_i − b)`` (``b``
    measured − true, from 0); the offsets' Jacobian is a forward difference of the residuals,
    and a Gaussian prior (sd ``joint_offset_prior``, against the current point noise) holds an
    offset the views cannot determine near 0. Their posterior sd is reported.

    Args:
        points: N arrays (P_i, 3) m, each view's points in the scanner frame.
        T_base_flange: (N, 4, 4) flange poses F_i = FK(q_i), m.
        X0: (4, 4) starting hand-eye transform (e.g. from :func:`~.handeye.solve_hand_eye`).
        T_base_phantom: (4, 4) phantom pose in base (starting value if estimated).
        phantom: the reference phantom (mesh in the phantom frame, m).
        config: schedule and stopping rules.
        joints: (N, 7) rad the views' measured joints, and flange_fk the nominal flange FK;
            required with ``estimate_joint_offsets``.

    Returns:
        RefineResult with the refined transforms and per-view / overall residual RMS.
    """
    F = np.asarray(T_base_flange, dtype=float)
    fit_b = config.estimate_joint_offsets
    if fit_b:
        if joints is None or flange_fk is None:
            raise ValueError("estimate_joint_offsets needs the views' joints and the flange FK")
        joints = np.asarray(joints, dtype=float)
        if joints.shape != (len(F), 7) or not np.all(np.isfinite(joints)):
            raise ValueError(f"joints must be finite ({len(F)}, 7) rad, got shape {joints.shape}")
    b = np.zeros(7)
    X = np.asarray(X0, dtype=float).copy()
    P = np.asarray(T_base_phantom, dtype=float).copy()
    for name, T in (("X0", X), ("T_base_phantom", P)):
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"{name} must be a finite (4, 4) pose")
    if F.ndim != 3 or F.shape[1:] != (4, 4):
        raise ValueError(f"T_base_flange must be (N, 4, 4), got shape {F.shape}")
    p, view_id = _stack(points, F, config.max_points_per_view)
    n_pose = 12 if config.estimate_phantom_pose else 6
    n_par = n_pose + (len(OFFSET_JOINTS) if fit_b else 0)
    thr = config.max_inlier_distance
    initial_rms = None
    converged = False
    it = 0
    for it in range(1, config.max_iterations + 1):
        if fit_b:
            F = np.array([flange_fk(q - b) for q in joints])
        y, R = _to_phantom(p, view_id, F, X, P)
        c, n = phantom.closest(y)
        diff = y - c
        d = np.linalg.norm(diff, axis=1)
        inl = d <= thr
        if inl.sum() < n_par:
            raise ValueError(f"refinement lost the phantom: only {int(inl.sum())} points within "
                             f"{thr * 1e3:.2f} mm of its surface (start closer, or raise "
                             f"max_inlier_distance)")
        rms = float(np.sqrt(np.mean(d[inl] ** 2)))
        if initial_rms is None:
            initial_rms = rms
        r = np.einsum("ki,ki->k", n, diff)[inl]
        m = np.einsum("kji,kj->ki", R[inl], n[inl])
        J = np.hstack([np.cross(p[inl], m), m])
        if config.estimate_phantom_pose:
            J = np.hstack([J, np.cross(n[inl], y[inl]), -n[inl]])
        if fit_b:
            J = np.hstack([J, _offset_jacobian(p, view_id, joints, b, X, P, flange_fk, y, n,
                                               config.joint_offset_step)[inl]])
        H = J.T @ J
        g = J.T @ r
        H[np.diag_indices(n_par)] *= 1.0 + config.damping
        if fit_b:   # prior b ~ N(0, sd²) against the point noise rms²
            w = (rms / config.joint_offset_prior) ** 2
            H[n_pose:, n_pose:] += w * np.eye(len(OFFSET_JOINTS))
            g[n_pose:] += w * b[OFFSET_JOINTS]
        delta = -np.linalg.solve(H, g)
        X = X @ make_pose(so3_exp(delta[:3]), delta[3:6])
        if config.estimate_phantom_pose:
            P = P @ make_pose(so3_exp(delta[6:9]), delta[9:12])
        if fit_b:
            b[OFFSET_JOINTS] += delta[n_pose:]
        thr = min(config.max_inlier_distance, max(config.min_inlier_distance,
                                                  config.inlier_sigmas * rms))
        steps = delta[:n_pose].reshape(-1, 2, 3)
        if (np.linalg.norm(steps[:, 0], axis=1).max() < config.tol_rotation
                and np.linalg.norm(steps[:, 1], axis=1).max() < config.tol_translation
                and np.abs(delta[n_pose:]).max(initial=0.0) < config.tol_rotation):
            converged = True
            break
    if fit_b:
        F = np.array([flange_fk(q - b) for q in joints])
    b_sd = np.zeros(7)
    if fit_b:
        b_sd[OFFSET_JOINTS] = rms * np.sqrt(np.diag(np.linalg.inv(H))[n_pose:])
    y, _ = _to_phantom(p, view_id, F, X, P)
    c, _ = phantom.closest(y)
    d = np.linalg.norm(y - c, axis=1)
    inl = d <= thr
    per_rms, frac = _per_view(d, inl, view_id, len(F))
    rms = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf")
    return RefineResult(X=X, T_base_phantom=P, per_view_rms=per_rms, per_view_inlier_fraction=frac,
                        rms=rms, initial_rms=float(initial_rms), iterations=it, converged=converged,
                        joint_offsets=b, joint_offsets_sd=b_sd)


def _offset_jacobian(p: np.ndarray, view_id: np.ndarray, joints: np.ndarray, b: np.ndarray, X: np.ndarray,
                     P: np.ndarray, flange_fk: FlangeFK, y: np.ndarray, n: np.ndarray, h: float) -> np.ndarray:
    """(K, len(OFFSET_JOINTS)) ∂(n · y)/∂b_j by forward differences: each offset moved by ``h``
    moves every point of its views through ``FK(q − b − h e_j)`` (``y`` (K, 3) the points at
    ``b``, ``n`` (K, 3) their closest-point normals)."""
    cols = []
    for j in OFFSET_JOINTS:
        e = np.zeros(7)
        e[j] = h
        F = np.array([flange_fk(q - b - e) for q in joints])
        y_j, _ = _to_phantom(p, view_id, F, X, P)
        cols.append(np.einsum("ki,ki->k", n, y_j - y) / h)
    return np.stack(cols, axis=1)


@dataclass(frozen=True)
class CalibrationSolution:
    """Outcome of :func:`solve_and_refine`.

    Attributes:
        registrations: per view, its final registration to the phantom (N entries).
        used_views: indices of the views accepted and used by both the solve and the refinement.
        hand_eye: the AX = XB solve on the accepted views.
        refinement: the joint refinement (its ``X`` and ``T_base_phantom`` are the answer).
    """

    registrations: list[ViewRegistration]
    used_views: tuple[int, ...]
    hand_eye: HandEyeResult
    refinement: RefineResult

    @property
    def X(self) -> np.ndarray:
        """(4, 4) calibrated ``T_flange_scanner``."""
        return self.refinement.X


def solve_and_refine(points: Sequence[np.ndarray], T_base_flange: Sequence[np.ndarray] | np.ndarray,
                     phantom: Phantom, X_nominal: np.ndarray, T_base_phantom: np.ndarray, *,
                     method: str = "park_martin",
                     handeye_config: HandEyeConfig = HandEyeConfig(),
                     view_config: ViewRegistrationConfig = ViewRegistrationConfig(),
                     refine_config: RefineConfig = RefineConfig()) -> CalibrationSolution:
    """The whole solve: register views → AX = XB → re-register rejected views → refine.

    1. Each view is registered from ``inv(T_base_phantom) F_i X_nominal``.
    2. X is solved by AX = XB on the accepted views (``T_base_phantom`` re-estimated from them
       when ``refine_config.estimate_phantom_pose``).
    3. Views rejected in step 1 (often a local minimum from the coarse guess) are registered
       again from guesses made with the solved X; if any is now accepted, X is solved again.
    4. X (and optionally the phantom pose) is refined over the accepted views jointly.

    Args:
        points: N arrays (P_i, 3) m, scanner frame.
        T_base_flange: (N, 4, 4) flange poses from FK.
        phantom: the reference phantom.
        X_nominal: (4, 4) nominal ``T_flange_scanner`` (the mount's design).
        T_base_phantom: (4, 4) phantom pose in base (known, or a first guess).
        method: AX = XB solver (see :data:`~.handeye.METHODS`).

    Raises:
        ValueError: fewer than 3 views register (the message lists each rejected view's reason).
        HandEyeDegenerateError: the accepted views' motions cannot determine X.
    """
    F = np.asarray(T_base_flange, dtype=float)
    if len(points) != len(F):
        raise ValueError(f"{len(points)} views of points but {len(F)} flange poses")
    P = np.asarray(T_base_phantom, dtype=float)
    regs = [register_view(p, phantom, g, view_config)
            for p, g in zip(points, coarse_guesses(F, X_nominal, P))]

    def solve(regs):
        used = [i for i, r in enumerate(regs) if r.accepted]
        if len(used) < 3:
            reasons = "; ".join(f"view {i}: {r.reason}" for i, r in enumerate(regs) if not r.accepted)
            raise ValueError(f"only {len(used)} of {len(regs)} views registered to the phantom "
                             f"(need 3): {reasons}")
        C = np.array([regs[i].T_phantom_scanner for i in used])
        he = solve_hand_eye(F[used], C, method, handeye_config)
        P_est = estimate_T_base_phantom(F[used], C, he.X) if refine_config.estimate_phantom_pose else P
        return used, he, P_est

    used, he, P_est = solve(regs)
    retry = [i for i, r in enumerate(regs) if not r.accepted]
    if retry:
        guesses = coarse_guesses(F[retry], he.X, P_est)
        for i, g in zip(retry, guesses):
            regs[i] = register_view(points[i], phantom, g, view_config)
        if any(regs[i].accepted for i in retry):
            used, he, P_est = solve(regs)
    ref = refine_hand_eye([points[i] for i in used], F[used], he.X, P_est, phantom, refine_config)
    return CalibrationSolution(registrations=regs, used_views=tuple(used), hand_eye=he,
                               refinement=ref)
