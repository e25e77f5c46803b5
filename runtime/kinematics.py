"""FR3 + scanner kinematics (Pinocchio): FK, frame Jacobians and damped-least-squares IK.

The model is the shipped URDF (:data:`oralscan.drivers.fr3.description.URDF_PATH`) unless another
URDF is given; the flange→scanner and scanner→tcp transforms can be overridden (e.g. by a hand-eye
calibration) without re-rendering the URDF, and joint-encoder offsets (a kinematic calibration)
folded into the joint placements.

Frames: ``"flange"`` (= URDF ``fr3_flange``), ``"scanner"`` (optical frame), ``"tcp"`` (scanpoint),
or any other URDF link name. All poses are ``T_base_frame`` (4,4), metres.

An instance may be shared by threads: each thread gets its own Pinocchio ``Data`` (:attr:`Kinematics.data`).
"""

from __future__ import annotations

import math
import threading
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from oralscan.drivers.fr3.description import URDF_PATH

__all__ = ["Kinematics", "IkResult", "DEFAULT_DAMPING", "DEFAULT_MAX_STEP", "MAX_JOINT_OFFSET"]

#: DLS damping λ (paper: λ = 0.01), used as (J Jᵀ + λ² I)
DEFAULT_DAMPING = 0.01
#: default bound on one IK step, max |Δq_i| (rad)
DEFAULT_MAX_STEP = 0.1
#: rad, the largest encoder offset a model accepts (a calibration's offsets are mrad)
MAX_JOINT_OFFSET = 0.05

_ALIASES = {"flange": "fr3_flange", "scanner": "scanner", "tcp": "tcp"}


class IkResult(NamedTuple):
    """Result of :meth:`Kinematics.solve_ik` (unpacks as ``q, ok, err``)."""

    q: np.ndarray    #: (7,) rad, last iterate (inside joint limits)
    ok: bool         #: both tolerances met
    err: np.ndarray  #: (2,) [position error (m), rotation error (rad)] at ``q``


def _vector(name: str, x, n: int) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name} must be finite, got {x}")
    return x


def _transform(name: str, T) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError(f"{name} must be finite")
    R = T[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0
            or np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-12):
        raise ValueError(f"{name} is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return T


def _positive(name: str, x: float) -> float:
    x = float(x)
    if not np.isfinite(x) or x <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {x}")
    return x


class Kinematics:
    """Pinocchio model of the FR3 with the scanner mount.

    Args:
        urdf_text_or_path: URDF XML text, or a path to a URDF file; None = shipped URDF.
        T_flange_scanner: (4,4) override of the URDF's flange→scanner mount, or None.
        T_scanner_tcp: (4,4) override of the URDF's scanner→tcp offset, or None.
        joint_offsets: (7,) rad encoder offsets (measured − true joint angle, from a kinematic
            calibration), or None (zeros). Every method takes and returns *measured* joints:
            ``fk(q)`` is the URDF's FK at ``q − joint_offsets``, IK returns the measured angles
            that reach the target, and the joint limits stay the encoders' (the robot checks
            its limits on what its encoders read). Each offset is folded into its joint's
            placement (a turn about the joint axis by ``−offset``), so no call pays for it.
    """

    def __init__(self, urdf_text_or_path: str | Path | None = None,
                 T_flange_scanner: np.ndarray | None = None,
                 T_scanner_tcp: np.ndarray | None = None,
                 joint_offsets: np.ndarray | None = None) -> None:
        src = URDF_PATH if urdf_text_or_path is None else urdf_text_or_path
        if isinstance(src, str) and "<robot" in src:
            self.model = pin.buildModelFromXML(src)
        else:
            path = Path(src)
            if not path.is_file():
                raise ValueError(f"urdf_text_or_path: no URDF file at {path}")
            self.model = pin.buildModelFromUrdf(str(path))
        if self.model.nq != 7:
            raise ValueError(f"urdf_text_or_path: expected 7 joints, the model has {self.model.nq}")
        for name in _ALIASES.values():
            if not self.model.existFrame(name):
                raise ValueError(f"urdf_text_or_path: the URDF has no frame {name!r}")
        T_st = (self._urdf_relative("scanner", "tcp") if T_scanner_tcp is None
                else _transform("T_scanner_tcp", T_scanner_tcp))
        if T_flange_scanner is not None:
            self._set_child_frame("fr3_flange", ("scanner", "scanner_mount"),
                                  _transform("T_flange_scanner", T_flange_scanner))
        self._set_child_frame("scanner", ("tcp", "tcp_joint"), T_st)
        self.joint_offsets = np.zeros(7) if joint_offsets is None else _vector("joint_offsets", joint_offsets, 7)
        """(7,) rad measured − true joint angles folded into the model."""
        if np.abs(self.joint_offsets).max() > MAX_JOINT_OFFSET:
            raise ValueError(f"joint_offsets {self.joint_offsets.tolist()} rad: each must be within "
                             f"±{MAX_JOINT_OFFSET} rad (an encoder offset, not a pose)")
        self._fold_joint_offsets()
        self._local = threading.local()   # pinocchio Data per thread: see :attr:`data`
        self._fids: dict[str, int] = {}    # frame name or alias -> pinocchio frame id
        self.q_min = np.array(self.model.lowerPositionLimit, dtype=float)
        self.q_max = np.array(self.model.upperPositionLimit, dtype=float)

    @property
    def data(self) -> pin.Data:
        """The pinocchio work space of the calling thread. One object is shared by threads (the
        service's control tick and its perception worker); a single Data would let
        one thread's ``forwardKinematics`` land between another's ``forwardKinematics`` and
        ``updateFramePlacement`` (the GIL may switch between the two calls) and give it the
        other's pose."""
        data = getattr(self._local, "data", None)
        if data is None:
            data = self._local.data = self.model.createData()
        return data

    def __getstate__(self) -> dict:
        """Pickle / copy without the per-thread work spaces (each process makes its own)."""
        state = self.__dict__.copy()
        del state["_local"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._local = threading.local()

    # -- frames ------------------------------------------------------------------------
    def _fid(self, frame: str) -> int:
        fid = self._fids.get(frame) if isinstance(frame, str) else None
        if fid is not None:  # looked up before (the control tick asks for the same few every tick)
            return fid
        name = _ALIASES.get(frame, frame) if isinstance(frame, str) else frame
        if not isinstance(name, str) or not self.model.existFrame(name):
            raise ValueError(f"frame must be 'tcp', 'flange', 'scanner' or a URDF link name, got {frame!r}")
        fid = self._fids[frame] = self.model.getFrameId(name)
        return fid

    def _urdf_relative(self, parent: str, child: str) -> np.ndarray:
        fp = self.model.frames[self.model.getFrameId(parent)]
        fc = self.model.frames[self.model.getFrameId(child)]
        return (fp.placement.inverse() * fc.placement).homogeneous

    def _set_child_frame(self, parent: str, names: tuple[str, ...], T_parent_child: np.ndarray) -> None:
        placement = self.model.frames[self.model.getFrameId(parent)].placement * pin.SE3(T_parent_child)
        for name in names:
            if self.model.existFrame(name):
                fid = self.model.getFrameId(name)
                frame = self.model.frames[fid]
                frame.placement = placement
                self.model.frames[fid] = frame

    def _fold_joint_offsets(self) -> None:
        """``placement_j · Rz(q_j − b_j) = (placement_j · Rz(−b_j)) · Rz(q_j)``: every FR3 joint
        turns about its own z axis, so a turn of the joint placement carries the offset."""
        for j in range(1, self.model.njoints):
            b = float(self.joint_offsets[self.model.joints[j].idx_q])
            if b == 0.0:
                continue
            if self.model.joints[j].shortname() != "JointModelRZ":
                raise ValueError(f"joint_offsets: joint {self.model.names[j]!r} is a "
                                 f"{self.model.joints[j].shortname()}, not a revolute joint about z")
            c, s = math.cos(-b), math.sin(-b)
            turn = pin.SE3(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.zeros(3))
            self.model.jointPlacements[j] = self.model.jointPlacements[j] * turn

    @property
    def T_flange_scanner(self) -> np.ndarray:
        """(4,4) the mount in use (URDF or override)."""
        return self._urdf_relative("fr3_flange", "scanner")

    @property
    def T_scanner_tcp(self) -> np.ndarray:
        """(4,4) the scanner→tcp offset in use (URDF or override)."""
        return self._urdf_relative("scanner", "tcp")

    # -- kinematics ----------------------------------------------------------------------
    def fk(self, q: np.ndarray, frame: str = "tcp") -> np.ndarray:
        """Forward kinematics.

        Args:
            q: (7,) rad joint positions.
            frame: "tcp", "flange", "scanner" or a URDF link name.

        Returns:
            (4,4) ``T_base_frame`` (m).
        """
        q = _vector("q", q, 7)
        fid = self._fid(frame)
        data = self.data
        pin.forwardKinematics(self.model, data, q)
        return pin.updateFramePlacement(self.model, data, fid).homogeneous.copy()

    def jacobian(self, q: np.ndarray, frame: str = "tcp") -> np.ndarray:
        """Frame Jacobian in ``LOCAL_WORLD_ALIGNED``: the frame origin's linear velocity and the
        frame's angular velocity, both in base axes.

        Args:
            q: (7,) rad.
            frame: as in :meth:`fk`.

        Returns:
            (6,7): rows (v_x, v_y, v_z [m/s], ω_x, ω_y, ω_z [rad/s]) per unit joint rate.
        """
        q = _vector("q", q, 7)
        fid = self._fid(frame)
        return pin.computeFrameJacobian(self.model, self.data, q, fid, pin.LOCAL_WORLD_ALIGNED).copy()

    def ik_step(self, q: np.ndarray, T_base_target: np.ndarray, damping: float = DEFAULT_DAMPING,
                max_step: float = DEFAULT_MAX_STEP, frame: str = "tcp",
                bounds: tuple[np.ndarray, np.ndarray] | None = None,
                rotation_weight: float = 1.0) -> np.ndarray:
        """One damped-least-squares step toward an SE(3) target.

        The error is ``e = log6(T_base_frame⁻¹ T_base_target)`` (6,) in the frame's own axes,
        ``Δq = Jᵀ (J Jᵀ + λ² I)⁻¹ e`` with the LOCAL frame Jacobian (its rotation rows and error
        scaled by ``rotation_weight``), scaled down uniformly so that ``max |Δq_i| <= max_step``,
        and ``q + Δq`` is clamped into the joint limits.

        With ``bounds``, a joint the step would carry outside them is fixed at its bound and the
        step re-solved with the other joints and the error left (joint-limit clamping), so the
        arm keeps moving the frame with the joints that can; a joint already outside may only
        move back. A small ``rotation_weight`` then lets the orientation give way to the
        position when the remaining joints cannot do both (the retract).

        Args:
            q: (7,) rad current joints.
            T_base_target: (4,4) target pose of ``frame`` in base.
            damping: λ (default 0.01, the paper's value).
            max_step: rad, bound on each joint's step.
            frame: as in :meth:`fk`.
            bounds: ((7,), (7,)) rad joint range for the step, or None (the joint limits only).
            rotation_weight: m per rad, weight of the rotation error against the position error.

        Returns:
            q_next: (7,) rad, inside [q_min, q_max] (and ``bounds``, or no further outside).
        """
        q = _vector("q", q, 7)
        T = _transform("T_base_target", T_base_target)
        damping = float(damping)
        if not np.isfinite(damping) or damping < 0.0:
            raise ValueError(f"damping must be finite and >= 0, got {damping}")
        max_step = _positive("max_step", max_step)
        w = _positive("rotation_weight", rotation_weight)
        fid = self._fid(frame)
        data = self.data
        pin.forwardKinematics(self.model, data, q)
        current = pin.updateFramePlacement(self.model, data, fid)
        S = np.array([1.0, 1.0, 1.0, w, w, w])
        err = S * pin.log6(current.actInv(pin.SE3(T))).vector
        J = S[:, None] * pin.computeFrameJacobian(self.model, data, q, fid, pin.LOCAL)
        if bounds is None:
            dq = J.T @ np.linalg.solve(J @ J.T + damping * damping * np.eye(6), err)
            biggest = np.abs(dq).max()
            if biggest > max_step:
                dq *= max_step / biggest
            return np.clip(q + dq, self.q_min, self.q_max)
        lo = np.maximum(_vector("bounds[0]", bounds[0], 7), self.q_min)
        hi = np.minimum(_vector("bounds[1]", bounds[1], 7), self.q_max)
        step_lo, step_hi = np.minimum(lo - q, 0.0), np.maximum(hi - q, 0.0)  # allowed Δq range
        dq, free = np.zeros(7), np.ones(7, dtype=bool)
        while free.any():
            Jf = J[:, free]
            trial = dq.copy()
            trial[free] = Jf.T @ np.linalg.solve(Jf @ Jf.T + damping * damping * np.eye(6), err - J @ dq)
            biggest = np.abs(trial).max()
            if biggest > max_step:
                trial *= max_step / biggest
            out = free & ((trial < step_lo) | (trial > step_hi))
            if not out.any():
                dq = trial
                break
            dq[out] = np.clip(trial[out], step_lo[out], step_hi[out])  # fixed at the bound
            free &= ~out
        return np.clip(q + np.clip(dq, step_lo, step_hi), self.q_min, self.q_max)

    def pose_error(self, q: np.ndarray, T_base_target: np.ndarray, frame: str = "tcp") -> np.ndarray:
        """(2,) [‖p_target − p‖ (m), rotation angle of R_frameᵀ R_target (rad)] at ``q``."""
        T = self.fk(q, frame)
        target = _transform("T_base_target", T_base_target)
        R_err = T[:3, :3].T @ target[:3, :3]
        angle = float(np.linalg.norm(pin.log3(R_err)))
        return np.array([float(np.linalg.norm(target[:3, 3] - T[:3, 3])), angle])

    def solve_ik(self, q0: np.ndarray, T_target: np.ndarray, tol_pos: float = 1e-4,
                 tol_rot: float = 1e-3, max_iters: int = 100, damping: float = DEFAULT_DAMPING,
                 max_step: float = DEFAULT_MAX_STEP, frame: str = "tcp") -> IkResult:
        """Iterate :meth:`ik_step` from ``q0`` until within ``tol_pos`` (m) and ``tol_rot`` (rad).

        Returns:
            :class:`IkResult` ``(q (7,), ok, err (2,))``; ``ok`` False after ``max_iters``.
        """
        q = _vector("q0", q0, 7)
        T = _transform("T_target", T_target)
        tol_pos, tol_rot = _positive("tol_pos", tol_pos), _positive("tol_rot", tol_rot)
        if int(max_iters) < 1:
            raise ValueError(f"max_iters must be >= 1, got {max_iters}")
        q = np.clip(q, self.q_min, self.q_max)
        err = self.pose_error(q, T, frame)
        for _ in range(int(max_iters)):
            if err[0] <= tol_pos and err[1] <= tol_rot:
                return IkResult(q, True, err)
            q = self.ik_step(q, T, damping, max_step, frame)
            err = self.pose_error(q, T, frame)
        return IkResult(q, bool(err[0] <= tol_pos and err[1] <= tol_rot), err)
