"""Hand-eye calibration AX = XB: classical closed-form solvers and degenerate-motion checks.

Frames and the equation solved. ``X = T_flange_scanner`` (4, 4) maps scanner-frame points into
the flange frame. For view ``i`` the robot reports the flange pose ``F_i = T_base_flange`` (FK)
and the scanner's registration to the fixed phantom gives ``C_i = T_phantom_scanner``. With the
phantom fixed in the base (``P = T_base_phantom``), ``F_i X = P C_i`` for every view, so for a
pair of views ``(i, j)``::

    A = inv(F_i) F_j   (flange motion, in flange frame i)
    B = inv(C_i) C_j   (scanner motion, in scanner frame i)
    A X = X B

Solvers (all take motions ``A, B: (M, 4, 4)``, translations in m):

- ``park_martin``: rotation by least squares on the log-map (rotation vectors) —
  ``log R_A = R_X log R_B`` — solved as an orthogonal Procrustes problem (SVD), then the
  translation by linear least squares on ``(R_A - I) t_X = R_X t_B - t_A``.
- ``tsai_lenz``: rotation from modified Rodrigues vectors ``2 sin(θ/2) n``, linear in the
  half-angle parameterisation, then the same translation least squares (its parameterisation
  diverges for an X rotated by nearly 180°; the default mount is 120° from the flange).
- ``daniilidis``: rotation and translation together from the null space of the stacked
  unit-dual-quaternion equations ``q_A q_X = q_X q_B``.

Before solving, :func:`check_motions` refuses motion sets that cannot determine X (fewer than two
rotating motions, or all rotation axes nearly parallel) with a :class:`HandEyeDegenerateError`
whose message says which views to add.

Also here: the small SO(3)/SE(3) helpers the calibration package shares (rotation vectors,
quaternions ``(w, x, y, z)`` with ``w >= 0``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from oralscan.drivers.config import param
from oralscan.drivers.transforms import (invert_pose, make_pose, matrix_from_quat_wxyz, pose_error,
                                         quat_wxyz_from_matrix, rotation_angle, skew, so3_exp, so3_log)

__all__ = [
    "HandEyeConfig", "HandEyeDegenerateError", "HandEyeResult", "METHODS",
    "check_motions", "solve_ax_xb", "solve_hand_eye", "relative_motions",
    "estimate_T_base_phantom", "pair_residuals",
    "skew", "so3_exp", "so3_log", "rotation_angle", "make_pose", "invert_pose",
    "quat_wxyz_from_matrix", "matrix_from_quat_wxyz", "pose_error",
]


def _quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions ``(w, x, y, z)``."""
    pw, pv = p[0], p[1:]
    qw, qv = q[0], q[1:]
    return np.concatenate([[pw * qw - pv @ qv], pw * qv + qw * pv + np.cross(pv, qv)])


# --------------------------------------------------------------------------------------------
# Configuration, errors, result
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class HandEyeConfig:
    """When a set of motions is too poor to determine X, and how views are paired."""

    min_rotation: float = param(math.radians(5.0), lo=1e-4, hi=math.pi / 2, unit="rad",
                                doc="a motion must rotate at least this much to count toward "
                                    "determining the rotation of X")
    min_axis_spread: float = param(math.radians(5.0), lo=1e-4, hi=math.pi / 2, unit="rad",
                                   doc="the rotation axes of the rotating motions must leave a "
                                       "common line by at least this angle (else the rotation "
                                       "about that line and the translation along it are lost)")
    suggested_rotation: float = param(math.radians(15.0), lo=1e-3, hi=math.pi / 2, unit="rad",
                                      doc="rotation the degenerate-motion message asks the "
                                          "operator to add views with")
    pairs: str = param("all", choices=("all", "consecutive"),
                       doc="which view pairs form motions: every pair (i < j) or neighbours")


class HandEyeDegenerateError(ValueError):
    """The motions cannot determine X; the message says which views to add."""


@dataclass(frozen=True)
class HandEyeResult:
    """Outcome of an AX = XB solve.

    Attributes:
        X: (4, 4) ``T_flange_scanner``.
        method: solver name (one of :data:`METHODS`).
        rotation_residuals: (M,) rad, angle of ``(A X)^-1 (X B)`` per motion.
        translation_residuals: (M,) m, ``|t(A X) - t(X B)|`` per motion.
    """

    X: np.ndarray
    method: str
    rotation_residuals: np.ndarray
    translation_residuals: np.ndarray

    @property
    def rotation_rms(self) -> float:
        """RMS of the per-motion rotation residuals, rad."""
        return float(np.sqrt(np.mean(self.rotation_residuals**2)))

    @property
    def translation_rms(self) -> float:
        """RMS of the per-motion translation residuals, m."""
        return float(np.sqrt(np.mean(self.translation_residuals**2)))


# --------------------------------------------------------------------------------------------
# Input handling and checks
# --------------------------------------------------------------------------------------------

def _as_poses(name: str, T: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
    """Validate a stack of rigid transforms; returns (N, 4, 4) float64."""
    arr = np.asarray(T, dtype=float)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be a list of 4x4 poses, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.argwhere(~np.isfinite(arr).all(axis=(1, 2)))[0, 0])
        raise ValueError(f"{name}[{bad}] is not finite")
    R = arr[:, :3, :3]
    orth = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bottom = np.abs(arr[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    bad = np.flatnonzero((orth > 1e-6) | (det < 0.0) | (bottom > 1e-9))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{name}[{i}] is not a rigid transform (|R^T R - I| = {orth[i]:.2e}, "
                         f"det R = {det[i]:.6f}, last row {arr[i, 3].tolist()})")
    return arr


def _fmt_vec(v: np.ndarray) -> str:
    """A direction as text, e.g. "[0.00, 0.00, 1.00]" (no "-0.00")."""
    return "[" + ", ".join(f"{x:.2f}" for x in np.round(v, 2) + 0.0) + "]"


def _perpendicular_suggestions(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to ``e`` (3,), as close to coordinate axes as possible."""
    cands = [np.eye(3)[k] - e * e[k] for k in range(3)]
    order = np.argsort([-np.linalg.norm(c) for c in cands])
    u = cands[order[0]] / np.linalg.norm(cands[order[0]])
    v = np.cross(e, u)
    v /= np.linalg.norm(v)
    return u, (-v if v[np.argmax(np.abs(v))] < 0 else v)


def check_motions(A: np.ndarray, config: HandEyeConfig = HandEyeConfig()) -> None:
    """Refuse flange motions that cannot determine X.

    Args:
        A: (M, 4, 4) flange motions ``inv(F_i) F_j`` (only their rotations matter here).
        config: thresholds.

    Raises:
        HandEyeDegenerateError: fewer than two motions rotate by ``min_rotation`` or more, or the
            rotation axes of all rotating motions lie within ``min_axis_spread`` of one line.
            The message names the line (flange frame) and the rotations to add.
    """
    A = np.asarray(A, dtype=float)
    add = math.degrees(config.suggested_rotation)
    m = len(A)
    if m < 2:
        raise HandEyeDegenerateError(
            f"hand-eye needs at least 2 motions (3 views), got {m}: add views rotated by at "
            f"least {add:.0f}° about two different axes")
    rotvecs = np.array([so3_log(a[:3, :3]) for a in A])
    angles = np.linalg.norm(rotvecs, axis=1)
    rotating = angles >= config.min_rotation
    n_rot = int(rotating.sum())
    if n_rot < 2:
        raise HandEyeDegenerateError(
            f"too little rotation: only {n_rot} of {m} motions rotate by at least "
            f"{math.degrees(config.min_rotation):.1f}° (largest {math.degrees(angles.max()):.2f}°): "
            f"add views rotated by at least {add:.0f}° about two different axes")
    axes = rotvecs[rotating] / angles[rotating, None]
    # principal line of the axes (sign-free): top eigenvector of the scatter matrix
    _, V = np.linalg.eigh(axes.T @ axes)
    e = V[:, -1]
    e = -e if e[np.argmax(np.abs(e))] < 0 else e
    spread = float(np.arccos(np.clip(np.abs(axes @ e), 0.0, 1.0)).max())
    if spread < config.min_axis_spread:
        u, v = _perpendicular_suggestions(e)
        raise HandEyeDegenerateError(
            f"rotation axes of all {n_rot} rotating motions lie within "
            f"{math.degrees(spread):.1f}° of {_fmt_vec(e)} (flange frame): add views rotated "
            f"about {_fmt_vec(u)} or {_fmt_vec(v)} (perpendicular to it) by at least {add:.0f}°")


# --------------------------------------------------------------------------------------------
# Solvers
# --------------------------------------------------------------------------------------------

def _translation_lsq(A: np.ndarray, B: np.ndarray, R_X: np.ndarray) -> np.ndarray:
    """t_X (3,) m from ``(R_A - I) t_X = R_X t_B - t_A`` stacked over motions."""
    M = (A[:, :3, :3] - np.eye(3)).reshape(-1, 3)
    rhs = (np.einsum("ij,nj->ni", R_X, B[:, :3, 3]) - A[:, :3, 3]).reshape(-1)
    t, *_ = np.linalg.lstsq(M, rhs, rcond=None)
    return t


def _park_martin(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    alpha = np.array([so3_log(a[:3, :3]) for a in A])
    beta = np.array([so3_log(b[:3, :3]) for b in B])
    H = beta.T @ alpha  # Σ β α^T
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return make_pose(R, _translation_lsq(A, B, R))


def _mrp(R: np.ndarray) -> np.ndarray:
    """Tsai's modified Rodrigues vector 2 sin(θ/2) n of ``R: (3, 3)``."""
    w = so3_log(R)
    theta = float(np.linalg.norm(w))
    return w * (2.0 * math.sin(0.5 * theta) / theta) if theta > 1e-12 else w


def _tsai_lenz(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    pa = np.array([_mrp(a[:3, :3]) for a in A])
    pb = np.array([_mrp(b[:3, :3]) for b in B])
    M = np.concatenate([skew(x + y) for x, y in zip(pa, pb)])
    rhs = (pb - pa).reshape(-1)
    p_prime, *_ = np.linalg.lstsq(M, rhs, rcond=None)
    p = 2.0 * p_prime / math.sqrt(1.0 + p_prime @ p_prime)
    n2 = p @ p
    R = (1.0 - 0.5 * n2) * np.eye(3) + 0.5 * (np.outer(p, p) + math.sqrt(max(4.0 - n2, 0.0)) * skew(p))
    return make_pose(R, _translation_lsq(A, B, R))


def _dual_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit dual quaternion (real, dual), each (4,) (w, x, y, z), of the pose ``T: (4, 4)``."""
    q = quat_wxyz_from_matrix(T[:3, :3])
    d = 0.5 * _quat_mul(np.concatenate([[0.0], T[:3, 3]]), q)
    return q, d


def _daniilidis(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    rows = []
    for a_T, b_T in zip(A, B):
        qa, da = _dual_quat(a_T)
        qb, db = _dual_quat(b_T)
        if qa[0] * qb[0] < 0.0:  # same screw angle → same-sign scalar parts
            qb, db = -qb, -db
        a, b, ad, bd = qa[1:], qb[1:], da[1:], db[1:]
        top = np.hstack([(a - b)[:, None], skew(a + b), np.zeros((3, 4))])
        bot = np.hstack([(ad - bd)[:, None], skew(ad + bd), (a - b)[:, None], skew(a + b)])
        rows += [top, bot]
    _, _, Vt = np.linalg.svd(np.vstack(rows))
    v1, v2 = Vt[-2], Vt[-1]
    u1, w1, u2, w2 = v1[:4], v1[4:], v2[:4], v2[4:]
    # (λ1, λ2) with q·q' = 0 (quadratic form Q) and |q| = 1 (quadratic form N)
    Q = np.array([[u1 @ w1, 0.5 * (u1 @ w2 + u2 @ w1)], [0.5 * (u1 @ w2 + u2 @ w1), u2 @ w2]])
    N = np.array([[u1 @ u1, u1 @ u2], [u1 @ u2, u2 @ u2]])
    ev, E = np.linalg.eigh(Q)
    ratio = math.sqrt(max(-ev[0] / ev[1], 0.0)) if abs(ev[1]) > 1e-300 else 0.0
    best, best_norm = None, -1.0
    for sign in (1.0, -1.0):
        lam = E @ np.array([1.0, sign * ratio])
        norm = float(lam @ N @ lam)
        if norm > best_norm:
            best, best_norm = lam, norm
    lam = best / math.sqrt(best_norm)
    q = lam[0] * u1 + lam[1] * u2
    d = lam[0] * w1 + lam[1] * w2
    q_conj = q * np.array([1.0, -1.0, -1.0, -1.0])
    t = 2.0 * _quat_mul(d, q_conj)[1:]
    return make_pose(matrix_from_quat_wxyz(q), t)


_SOLVERS = {"park_martin": _park_martin, "tsai_lenz": _tsai_lenz, "daniilidis": _daniilidis}
METHODS: tuple[str, ...] = tuple(_SOLVERS)


def pair_residuals(A: np.ndarray, B: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-motion residuals of ``A X = X B``: (rotation rad (M,), translation m (M,))."""
    AX = np.einsum("nij,jk->nik", A, X)
    XB = np.einsum("ij,njk->nik", X, B)
    rot = np.array([rotation_angle(p[:3, :3].T @ q[:3, :3]) for p, q in zip(AX, XB)])
    trans = np.linalg.norm(AX[:, :3, 3] - XB[:, :3, 3], axis=1)
    return rot, trans


def solve_ax_xb(A: Sequence[np.ndarray] | np.ndarray, B: Sequence[np.ndarray] | np.ndarray,
                method: str = "park_martin",
                config: HandEyeConfig = HandEyeConfig()) -> HandEyeResult:
    """Solve ``A_k X = X B_k`` for ``X = T_flange_scanner``.

    Args:
        A: (M, 4, 4) flange motions ``inv(F_i) F_j`` (m).
        B: (M, 4, 4) scanner motions ``inv(C_i) C_j`` for the same view pairs (m).
        method: one of :data:`METHODS`.
        config: degenerate-motion thresholds.

    Returns:
        HandEyeResult with X (4, 4) and per-motion residuals.

    Raises:
        ValueError: bad shapes, non-finite or non-rigid input, unknown method.
        HandEyeDegenerateError: the motions cannot determine X (message says what to add).
    """
    if method not in _SOLVERS:
        raise ValueError(f"unknown hand-eye method {method!r}: choose one of {list(METHODS)}")
    A = _as_poses("A", A)
    B = _as_poses("B", B)
    if len(A) != len(B):
        raise ValueError(f"A has {len(A)} motions but B has {len(B)}")
    check_motions(A, config)
    X = _SOLVERS[method](A, B)
    rot, trans = pair_residuals(A, B, X)
    return HandEyeResult(X=X, method=method, rotation_residuals=rot, translation_residuals=trans)


def relative_motions(T_base_flange: Sequence[np.ndarray] | np.ndarray,
                     T_phantom_scanner: Sequence[np.ndarray] | np.ndarray,
                     pairs: str = "all") -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """Motion pairs from absolute poses.

    Args:
        T_base_flange: (N, 4, 4) flange poses F_i from FK.
        T_phantom_scanner: (N, 4, 4) scanner poses C_i from registration to the phantom.
        pairs: "all" (every i < j) or "consecutive" (i, i + 1).

    Returns:
        A (M, 4, 4) = inv(F_i) F_j, B (M, 4, 4) = inv(C_i) C_j, and the (i, j) index pairs.
    """
    F = _as_poses("T_base_flange", T_base_flange)
    C = _as_poses("T_phantom_scanner", T_phantom_scanner)
    if len(F) != len(C):
        raise ValueError(f"{len(F)} flange poses but {len(C)} scanner poses")
    if pairs == "all":
        idx = [(i, j) for i in range(len(F)) for j in range(i + 1, len(F))]
    elif pairs == "consecutive":
        idx = [(i, i + 1) for i in range(len(F) - 1)]
    else:
        raise ValueError(f"pairs = {pairs!r}: choose 'all' or 'consecutive'")
    Fi, Ci = invert_pose(F), invert_pose(C)
    A = np.array([Fi[i] @ F[j] for i, j in idx]).reshape(-1, 4, 4)
    B = np.array([Ci[i] @ C[j] for i, j in idx]).reshape(-1, 4, 4)
    return A, B, idx


def solve_hand_eye(T_base_flange: Sequence[np.ndarray] | np.ndarray,
                   T_phantom_scanner: Sequence[np.ndarray] | np.ndarray,
                   method: str = "park_martin",
                   config: HandEyeConfig = HandEyeConfig()) -> HandEyeResult:
    """X = T_flange_scanner from N views' flange poses (FK) and scanner-in-phantom poses.

    Args:
        T_base_flange: (N, 4, 4) F_i, m.
        T_phantom_scanner: (N, 4, 4) C_i, m.
        method: one of :data:`METHODS`.
        config: thresholds and the pairing of views into motions.

    Raises:
        HandEyeDegenerateError, ValueError: see :func:`solve_ax_xb`.
    """
    A, B, _ = relative_motions(T_base_flange, T_phantom_scanner, config.pairs)
    return solve_ax_xb(A, B, method, config)


def estimate_T_base_phantom(T_base_flange: Sequence[np.ndarray] | np.ndarray,
                            T_phantom_scanner: Sequence[np.ndarray] | np.ndarray,
                            X: np.ndarray) -> np.ndarray:
    """The phantom's pose in base (4, 4), averaged over views: ``P ≈ F_i X inv(C_i)``.

    Rotation: chordal mean (SVD projection of the summed rotations); translation: mean (m).
    """
    F = _as_poses("T_base_flange", T_base_flange)
    C = _as_poses("T_phantom_scanner", T_phantom_scanner)
    P = np.einsum("nij,jk,nkl->nil", F, X, invert_pose(C))
    U, _, Vt = np.linalg.svd(P[:, :3, :3].sum(axis=0))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    return make_pose(R, P[:, :3, 3].mean(axis=0))
