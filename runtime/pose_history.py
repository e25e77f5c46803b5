"""Joint-state history and the scanner pose at a depth frame's capture time.

A depth frame is integrated with the pose the scanner had *when the frame was captured*, not
when it arrived: the joint states are kept in a ring (:class:`JointStateHistory`), linearly
interpolated to the frame's stamp, and put through forward kinematics, whose model holds the
hand-eye transform (``Kinematics(T_flange_scanner=...)``, calibrated or nominal):

    T_world_scanner(t) = T_world_base · FK_scanner(q(t))

A frame the history cannot bracket is never used with a guessed pose: it is dropped and counted
by reason in a :class:`DropCounter` — ``stale`` (older than the oldest joint state kept),
``future`` (newer than the newest joint state), ``gap`` (the two bracketing joint states are
further apart than ``max_gap``) or ``empty`` (no joint state yet).

Thread safety: :meth:`JointStateHistory.push` (event loop) and :meth:`JointStateHistory.at`
(perception worker) may run on different threads; a lock guards the ring.
"""

from __future__ import annotations

import bisect
import threading
from collections import Counter
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from oralscan.drivers.config import param

__all__ = ["JointHistoryConfig", "JointSample", "StampError", "DropCounter", "JointStateHistory",
           "CapturedPose", "ForwardKinematics", "CapturePoseResolver"]


@dataclass(frozen=True)
class JointHistoryConfig:
    """Joint-state history settings."""

    capacity: int = param(2048, lo=2, hi=1_000_000, doc="joint states kept (2048 ≈ 2 s at 1 kHz, 20 s at 100 Hz)")
    max_gap: float = param(0.05, lo=1e-4, hi=1.0, unit="s",
                           doc="largest gap between the joint states bracketing a frame; wider → drop 'gap'")


@dataclass(frozen=True)
class JointSample:
    """Joint state at one instant: ``stamp_ns`` int ns, ``q`` (7,) rad, ``dq`` (7,) rad/s."""

    stamp_ns: int
    q: np.ndarray
    dq: np.ndarray


class StampError(LookupError):
    """A stamp the history cannot bracket; ``reason`` is one of empty, stale, future, gap."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class DropCounter:
    """Counts dropped inputs by reason (e.g. ``drops.count("stale")``)."""

    def __init__(self) -> None:
        self._counts: Counter[str] = Counter()

    def count(self, reason: str) -> None:
        """Record one drop for ``reason``."""
        self._counts[reason] += 1

    def __getitem__(self, reason: str) -> int:
        return self._counts[reason]

    @property
    def total(self) -> int:
        """All drops, every reason."""
        return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        """{reason: count} for the reasons seen so far."""
        return dict(self._counts)

    def clear(self) -> None:
        """Reset every count to zero."""
        self._counts.clear()


class JointStateHistory:
    """Ring buffer of joint states in stamp order, with linear interpolation.

    Args:
        cfg: capacity and the largest bracketing gap.
    """

    def __init__(self, cfg: JointHistoryConfig = JointHistoryConfig()) -> None:
        self.cfg = cfg
        self._stamps = np.zeros(cfg.capacity, dtype=np.int64)
        self._q = np.zeros((cfg.capacity, 7))
        self._dq = np.zeros((cfg.capacity, 7))
        self._start = 0
        self._n = 0
        self._lock = threading.Lock()
        self.rejected = DropCounter()
        """Joint states refused by :meth:`push` (reason ``out_of_order``)."""

    def __len__(self) -> int:
        return self._n

    def push(self, stamp_ns: int, q: np.ndarray, dq: np.ndarray) -> bool:
        """Append a joint state; the oldest falls out when full.

        Args:
            stamp_ns: int ns, must be later than the newest kept stamp.
            q: (7,) rad; dq: (7,) rad/s, finite.

        Returns:
            True if stored; False (counted as ``out_of_order``) for a stamp not after the newest.
            Raises ValueError for wrong shapes or non-finite values.
        """
        q = np.asarray(q, dtype=np.float64)
        dq = np.asarray(dq, dtype=np.float64)
        if q.shape != (7,) or dq.shape != (7,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            raise ValueError(f"joint state must be finite q (7,), dq (7,); got {q.shape}, {dq.shape}: "
                             f"q={q.tolist()}, dq={dq.tolist()}")
        stamp_ns = int(stamp_ns)
        cap = self.cfg.capacity
        with self._lock:
            if self._n and stamp_ns <= self._stamps[(self._start + self._n - 1) % cap]:
                self.rejected.count("out_of_order")
                return False
            i = (self._start + self._n) % cap
            self._stamps[i], self._q[i], self._dq[i] = stamp_ns, q, dq
            if self._n < cap:
                self._n += 1
            else:
                self._start = (self._start + 1) % cap
        return True

    def latest(self) -> JointSample:
        """The newest joint state. Raises :class:`StampError` ('empty') when there is none."""
        with self._lock:
            if self._n == 0:
                raise StampError("empty", "no joint state received yet")
            i = (self._start + self._n - 1) % self.cfg.capacity
            return JointSample(int(self._stamps[i]), self._q[i].copy(), self._dq[i].copy())

    def at(self, stamp_ns: int) -> JointSample:
        """Joint state linearly interpolated to ``stamp_ns`` (int ns).

        Raises:
            StampError: reason 'empty', 'stale' (before the oldest kept state), 'future'
                (after the newest) or 'gap' (bracketing states more than ``max_gap`` apart).
        """
        stamp_ns = int(stamp_ns)
        cap = self.cfg.capacity
        with self._lock:
            n, start = self._n, self._start
            if n == 0:
                raise StampError("empty", "no joint state received yet")
            stamps = self._stamps
            oldest, newest = int(stamps[start]), int(stamps[(start + n - 1) % cap])
            if stamp_ns < oldest:
                raise StampError("stale", f"stamp {stamp_ns} ns is {(oldest - stamp_ns) / 1e6:.3f} ms older "
                                          f"than the oldest joint state kept")
            if stamp_ns > newest:
                raise StampError("future", f"stamp {stamp_ns} ns is {(stamp_ns - newest) / 1e6:.3f} ms newer "
                                           f"than the newest joint state")
            k = bisect.bisect_left(range(n), stamp_ns, key=lambda j: stamps[(start + j) % cap])
            hi = (start + k) % cap
            if int(stamps[hi]) == stamp_ns:
                return JointSample(stamp_ns, self._q[hi].copy(), self._dq[hi].copy())
            lo = (start + k - 1) % cap
            t0, t1 = int(stamps[lo]), int(stamps[hi])
            if (t1 - t0) * 1e-9 > self.cfg.max_gap:
                raise StampError("gap", f"stamp {stamp_ns} ns falls in a {(t1 - t0) / 1e6:.3f} ms gap of the "
                                        f"joint states (max {self.cfg.max_gap * 1e3:.1f} ms)")
            w = (stamp_ns - t0) / (t1 - t0)
            q = (1.0 - w) * self._q[lo] + w * self._q[hi]
            dq = (1.0 - w) * self._dq[lo] + w * self._dq[hi]
        return JointSample(stamp_ns, q, dq)


class ForwardKinematics(Protocol):
    """What the resolver needs of :class:`oralscan.runtime.kinematics.Kinematics`."""

    def fk(self, q: np.ndarray, frame: str = "tcp") -> np.ndarray: ...


@dataclass(frozen=True)
class CapturedPose:
    """Where the scanner was when a frame was captured.

    Attributes:
        stamp_ns: the frame's capture stamp, int ns.
        joints: the joint state interpolated to ``stamp_ns``.
        T_world_scanner: (4, 4) optical-frame pose in world.
    """

    stamp_ns: int
    joints: JointSample
    T_world_scanner: np.ndarray


class CapturePoseResolver:
    """Scanner pose at a frame's capture stamp from the joint history.

    Args:
        kinematics: FK whose "scanner" frame includes the hand-eye (flange→scanner) transform.
        T_world_base: (4, 4) robot base in world (identity in the twin).
    """

    def __init__(self, kinematics: ForwardKinematics, T_world_base: np.ndarray = np.eye(4)) -> None:
        self.kinematics = kinematics
        self.T_world_base = np.array(T_world_base, dtype=np.float64)
        if self.T_world_base.shape != (4, 4) or not np.all(np.isfinite(self.T_world_base)):
            raise ValueError(f"T_world_base must be a finite (4, 4) matrix, got {self.T_world_base!r}")

    def resolve(self, history: JointStateHistory, stamp_ns: int, drops: DropCounter) -> CapturedPose | None:
        """The pose at ``stamp_ns``, or None after counting the drop reason in ``drops``."""
        try:
            joints = history.at(stamp_ns)
        except StampError as exc:
            drops.count(exc.reason)
            return None
        return CapturedPose(int(stamp_ns), joints, self.T_world_base @ self.kinematics.fk(joints.q, "scanner"))
