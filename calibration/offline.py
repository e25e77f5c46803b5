"""Solve and verify a hand-eye calibration from a collect recording, with progress.

:func:`solve_views` runs the pipeline of :func:`oralscan.calibration.refine.solve_and_refine` step
by step so that it can report each one: views whose arm was not still are left out → each view is
registered to the phantom from its coarse guess ``inv(T_base_phantom) F_i X_nominal`` → AX = XB
on the accepted views (the phantom pose re-estimated when the refinement estimates it) → views
rejected at first are registered again from the solved X → joint ICP refinement of X over all
accepted views. ``F_i = FK(q_i)`` of the flange (the hand-eye transform plays no part in it);
with ``[solve.refine] estimate_joint_offsets`` the refinement also fits encoder offsets ``b``
and uses ``FK(q_i − b)`` (a kinematic calibration: the offsets go into the calibration file).

:func:`verify_views` checks a calibration on fresh views: each view is registered to the phantom
from ``inv(T_base_phantom) F_i X``; the view's own hand-eye estimate ``X_i = inv(F_i)
T_base_phantom C_i`` is compared with X (translation, rotation), and the view's RMS distance to
the phantom surface under X is measured. With a correct X and a correctly placed phantom the
disagreements are at the level of the registration noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from oralscan.drivers.transforms import invert_pose, pose_error
from oralscan.runtime.kinematics import Kinematics

from .handeye import HandEyeResult, estimate_T_base_phantom, solve_hand_eye
from .recording import CollectedData
from .refine import RefineResult, refine_hand_eye, view_residuals
from .views import Phantom, ViewRegistration, coarse_guesses, register_view
from .config import SolveConfig, VerifyConfig

__all__ = ["SolveStep", "SolveReport", "VerifyReport", "solve_views", "verify_views"]


@dataclass(frozen=True)
class SolveStep:
    """Progress of a solve or verify: ``stage`` ("register", "handeye", "reregister", "refine",
    "verify"), ``done`` of ``total`` items, and a short ``detail``."""

    stage: str
    done: int
    total: int
    detail: str = ""


ProgressFn = Callable[[SolveStep], None]


@dataclass(frozen=True, eq=False)
class SolveReport:
    """Outcome of :func:`solve_views`.

    Attributes:
        X: (4, 4) the refined ``T_flange_scanner``.
        hand_eye: the AX = XB solve (its X is the refinement's start).
        refinement: the joint refinement.
        registrations: per recorded view, its final registration (None: left out before).
        used_views: indices (into the recording's views) used by the solve and the refinement.
        skipped: recording view index → why it was left out.
    """

    X: np.ndarray
    hand_eye: HandEyeResult
    refinement: RefineResult
    registrations: list[ViewRegistration | None]
    used_views: tuple[int, ...]
    skipped: dict[int, str]


@dataclass(frozen=True, eq=False)
class VerifyReport:
    """Outcome of :func:`verify_views`.

    Attributes:
        translation: (N,) m, per registered view, |t(X_i) − t(X)|.
        rotation: (N,) rad, per registered view, angle of X_i⁻¹ X.
        surface_rms: (N,) m, per registered view, RMS point-to-surface distance under X.
        views: recording view indices of those N views.
        skipped: recording view index → why it was not used.
        passed: medians within the :class:`VerifyConfig` bounds.
    """

    translation: np.ndarray
    rotation: np.ndarray
    surface_rms: np.ndarray
    views: tuple[int, ...]
    skipped: dict[int, str]
    passed: bool

    @property
    def median_translation(self) -> float:
        return float(np.median(self.translation))

    @property
    def median_rotation(self) -> float:
        return float(np.median(self.rotation))


def _still_views(data: CollectedData, cfg: SolveConfig) -> tuple[list[int], dict[int, str]]:
    keep, skipped = [], {}
    for i, v in enumerate(data.views):
        if v.max_speed > cfg.max_view_speed:
            skipped[i] = (f"the arm moved during the view (joint speed {v.max_speed:.2e} rad/s > "
                          f"{cfg.max_view_speed:.2e})")
        elif v.q_spread > cfg.max_view_spread:
            skipped[i] = (f"the arm moved during the view (joints spread {v.q_spread:.2e} rad > "
                          f"{cfg.max_view_spread:.2e})")
        else:
            keep.append(i)
    return keep, skipped


def _flange_poses(data: CollectedData, idx: list[int], kin: Kinematics) -> np.ndarray:
    return np.array([kin.fk(data.views[i].q, "flange") for i in idx]).reshape(-1, 4, 4)


def solve_views(data: CollectedData, phantom: Phantom, T_base_phantom: np.ndarray,
                kinematics: Kinematics, config: SolveConfig = SolveConfig(),
                progress: ProgressFn | None = None) -> SolveReport:
    """X = T_flange_scanner from a collect recording (see the module docstring).

    Args:
        data: the recording's views.
        phantom: the reference phantom; T_base_phantom: (4, 4) its placement (or first guess).
        kinematics: FK of the flange (any hand-eye).
        config: solver settings.
        progress: called after each step.

    Raises:
        ValueError: fewer than 3 usable views (the message lists why each was left out).
        HandEyeDegenerateError: the accepted views' motions cannot determine X.
    """
    report = progress or (lambda step: None)
    X_nom = data.T_flange_scanner_nominal
    still, skipped = _still_views(data, config)
    F = _flange_poses(data, still, kinematics)
    P = np.asarray(T_base_phantom, float)
    points = [data.views[i].points for i in still]
    regs: list[ViewRegistration] = []
    for k, (pts, guess) in enumerate(zip(points, coarse_guesses(F, X_nom, P))):
        regs.append(register_view(pts, phantom, guess, config.views))
        report(SolveStep("register", k + 1, len(still), regs[-1].reason or
                         f"fitness {regs[-1].fitness:.3f}, rmse {regs[-1].rmse * 1e6:.1f} µm"))

    def solve_accepted() -> tuple[list[int], HandEyeResult, np.ndarray]:
        used = [k for k, r in enumerate(regs) if r.accepted]
        if len(used) < 3:
            why = {still[k]: r.reason for k, r in enumerate(regs) if not r.accepted} | skipped
            raise ValueError(f"only {len(used)} of {len(data.views)} views are usable (need 3): "
                             + "; ".join(f"view {i}: {r}" for i, r in sorted(why.items())))
        C = np.array([regs[k].T_phantom_scanner for k in used])
        he = solve_hand_eye(F[used], C, config.method, config.handeye)
        P_est = estimate_T_base_phantom(F[used], C, he.X) if config.refine.estimate_phantom_pose else P
        report(SolveStep("handeye", len(used), len(still),
                         f"{config.method}: residual RMS {he.translation_rms * 1e6:.1f} µm, "
                         f"{math.degrees(he.rotation_rms):.4f}°"))
        return used, he, P_est

    used, he, P_est = solve_accepted()
    retry = [k for k, r in enumerate(regs) if not r.accepted]
    if retry:
        for n, (k, guess) in enumerate(zip(retry, coarse_guesses(F[retry], he.X, P_est))):
            regs[k] = register_view(points[k], phantom, guess, config.views)
            report(SolveStep("reregister", n + 1, len(retry), regs[k].reason or "accepted"))
        if any(regs[k].accepted for k in retry):
            used, he, P_est = solve_accepted()
    report(SolveStep("refine", 0, 1, f"{len(used)} views"))
    joints = np.array([data.views[still[k]].q for k in used]).reshape(-1, 7)
    ref = refine_hand_eye([points[k] for k in used], F[used], he.X, P_est, phantom, config.refine, joints,
                          lambda q: kinematics.fk(q, "flange"))
    report(SolveStep("refine", 1, 1, f"RMS {ref.rms * 1e6:.2f} µm after {ref.iterations} iterations"))
    for k, r in enumerate(regs):
        if not r.accepted:
            skipped[still[k]] = r.reason
    by_view: list[ViewRegistration | None] = [None] * len(data.views)
    for k, r in enumerate(regs):
        by_view[still[k]] = r
    return SolveReport(ref.X, he, ref, by_view, tuple(still[k] for k in used), dict(sorted(skipped.items())))


def verify_views(data: CollectedData, phantom: Phantom, T_base_phantom: np.ndarray,
                 kinematics: Kinematics, X: np.ndarray, solve_config: SolveConfig = SolveConfig(),
                 config: VerifyConfig = VerifyConfig(), progress: ProgressFn | None = None) -> VerifyReport:
    """Check ``X`` (4, 4) on fresh views (see the module docstring).

    Raises:
        ValueError: no view could be registered (the reasons).
    """
    report = progress or (lambda step: None)
    still, skipped = _still_views(data, solve_config)
    F = _flange_poses(data, still, kinematics)
    P = np.asarray(T_base_phantom, float)
    X = np.asarray(X, float)
    used, dts, drs = [], [], []
    for k, guess in enumerate(coarse_guesses(F, X, P)):
        reg = register_view(data.views[still[k]].points, phantom, guess, solve_config.views)
        if reg.accepted:
            X_i = invert_pose(F[k]) @ P @ reg.T_phantom_scanner
            dt, dr = pose_error(X_i, X)
            used.append(k)
            dts.append(dt)
            drs.append(dr)
        else:
            skipped[still[k]] = reg.reason
        report(SolveStep("verify", k + 1, len(still), reg.reason or
                         f"{dts[-1] * 1e6:.1f} µm, {math.degrees(drs[-1]):.4f}°"))
    if not used:
        raise ValueError("no fresh view registered to the phantom: "
                         + "; ".join(f"view {i}: {r}" for i, r in sorted(skipped.items())))
    rms, _ = view_residuals([data.views[still[k]].points for k in used], F[used], X, P, phantom,
                            inlier_distance=config.inlier_distance)
    dts, drs = np.array(dts), np.array(drs)
    passed = bool(np.median(dts) <= config.max_translation and np.median(drs) <= config.max_rotation)
    return VerifyReport(dts, drs, rms, tuple(still[k] for k in used), dict(sorted(skipped.items())),
                        passed)
