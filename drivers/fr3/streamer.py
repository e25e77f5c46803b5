"""The FR3 driver's 1 kHz joint streamer: from stamped ~100 Hz setpoints to 1 kHz commands.

The streamer keeps the latest setpoint (joint position and velocity, stamped in the streamer's
clock on arrival) in a lock-protected slot and, every 1 ms cycle, runs the ruckig
:class:`~oralscan.drivers.fr3.otg.JointFollower` one step toward it. Between setpoints the target
is extrapolated along the setpoint's velocity for at most ``extrapolation`` seconds, plus a
constant ``lookahead``: aiming slightly ahead of a moving setpoint leaves the time-optimal
follower room to match its velocity (aiming exactly at it makes ruckig overshoot and circle back
whenever it is a little slow), so a moving stream is followed within about one setpoint period.
If no setpoint has arrived for longer than ``setpoint_timeout`` the follower brakes,
jerk-limited, to a standstill and holds; a new setpoint resumes tracking from wherever the brake
has got to. Non-finite setpoints are
rejected and counted; out-of-order stamps likewise. Every output satisfies the follower's
guarantees (FR3 position, position-dependent velocity, acceleration and jerk limits), so
successive commands never form a discontinuity for libfranka.

The same code runs against the real arm (pylibfranka) and the twin's MuJoCo arm.
"""

from __future__ import annotations

import enum
import threading
from dataclasses import dataclass

import numpy as np

from oralscan.drivers.config import param
from oralscan.drivers.fr3.limits import ScaledLimits
from oralscan.drivers.fr3.otg import FollowerSample, JointFollower

__all__ = ["StreamerConfig", "StreamerMode", "JointStreamer"]


@dataclass(frozen=True)
class StreamerConfig:
    """Config section ``streamer`` of the FR3 driver."""

    dt: float = param(0.001, lo=0.0001, hi=0.01, unit="s", doc="command period (libfranka: 1 ms)")
    setpoint_timeout: float = param(0.05, lo=0.001, hi=1.0, unit="s",
                                    doc="brake to a standstill when no setpoint arrived for this long")
    extrapolation: float = param(0.02, lo=0.0, hi=0.1, unit="s",
                                 doc="follow a setpoint along its velocity for at most this long")
    lookahead: float = param(0.01, lo=0.0, hi=0.1, unit="s",
                             doc="aim this far ahead along the setpoint velocity (about one setpoint "
                                 "period), so a moving target always leaves room to match its speed")
    dynamics_factor: float = param(1.0, lo=0.0, lo_open=True, hi=1.0,
                                   doc="fraction of the FR3 velocity/acceleration/jerk limits used")
    position_margin: float = param(0.05, lo=0.0, hi=0.5, unit="rad",
                                   doc="targets stay this far inside the FR3 position limits")

    def __post_init__(self) -> None:
        if self.extrapolation >= self.setpoint_timeout:
            raise ValueError(f"extrapolation = {self.extrapolation!r} must be shorter than "
                             f"setpoint_timeout = {self.setpoint_timeout!r} (s)")


class StreamerMode(enum.Enum):
    """What the last cycle did."""

    IDLE = "idle"          #: no setpoint since reset: holding (braking) in place
    TRACKING = "tracking"  #: following a fresh setpoint
    BRAKING = "braking"    #: setpoints timed out, still moving
    STOPPED = "stopped"    #: setpoints timed out, at rest


class JointStreamer:
    """1 kHz joint command stream toward the latest setpoint.

    Args:
        config: streamer config.

    Counters (read-only ints): ``accepted``, ``rejected_nonfinite``, ``rejected_out_of_order``,
    ``timeouts`` (transitions from tracking to braking).
    """

    def __init__(self, config: StreamerConfig | None = None) -> None:
        self.config = cfg = config or StreamerConfig()
        self._follower = JointFollower(cfg.dt, ScaledLimits(cfg.dynamics_factor, cfg.position_margin))
        self._lock = threading.Lock()
        self._timeout_ns = int(round(cfg.setpoint_timeout * 1e9))
        self._extrapolation_ns = int(round(cfg.extrapolation * 1e9))
        self._setpoint: tuple[np.ndarray, np.ndarray, int] | None = None
        self.mode = StreamerMode.IDLE
        self.accepted = self.rejected_nonfinite = self.rejected_out_of_order = self.timeouts = 0

    @property
    def follower(self) -> JointFollower:
        """The follower (its limits: ``q_lo``, ``q_hi``, ``dq_max``, ``ddq_max``, ``dddq_max``)."""
        return self._follower

    def reset(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        """Start from the measured robot state ``q`` (7,) rad, ``dq`` (7,) rad/s; forget setpoints."""
        self._follower.reset(q, dq)
        with self._lock:
            self._setpoint = None
        self.mode = StreamerMode.IDLE

    def clear_setpoint(self) -> None:
        """Forget the held setpoint (thread-safe): from the next :meth:`cycle` the follower
        brakes to rest with its own jerk-limited profile and then holds (e-stop)."""
        with self._lock:
            self._setpoint = None

    def set_setpoint(self, q: np.ndarray, dq: np.ndarray | None, stamp_ns: int) -> bool:
        """Offer a setpoint (thread-safe; call from the bus callback).

        Args:
            q: (7,) rad target position.
            dq: (7,) rad/s target velocity, or None for 0.
            stamp_ns: arrival time in the streamer's clock (int ns).

        Returns:
            True if accepted; False if rejected (non-finite values, or older than the held one).

        Raises:
            ValueError: wrong shape (a programming error, unlike bad values on the bus).
        """
        q = np.array(q, dtype=float)
        dq = np.zeros(7) if dq is None else np.array(dq, dtype=float)
        if q.shape != (7,) or dq.shape != (7,):
            raise ValueError(f"setpoint q and dq must have shape (7,), got {q.shape} and {dq.shape}")
        with self._lock:
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
                self.rejected_nonfinite += 1
                return False
            if self._setpoint is not None and int(stamp_ns) < self._setpoint[2]:
                self.rejected_out_of_order += 1
                return False
            self._setpoint = (q, dq, int(stamp_ns))
            self.accepted += 1
            return True

    def cycle(self, now_ns: int) -> FollowerSample:
        """One command period at time ``now_ns`` (streamer clock): the command (q, dq, ddq) (7,)."""
        with self._lock:
            setpoint = self._setpoint
        age = None if setpoint is None else int(now_ns) - setpoint[2]
        if setpoint is not None and age <= self._timeout_ns:
            q, dq, _ = setpoint
            lead = min(max(age, 0), self._extrapolation_ns) * 1e-9 + self.config.lookahead
            self.mode = StreamerMode.TRACKING
            return self._follower.step(q + dq * lead, dq)
        if setpoint is not None and self.mode is StreamerMode.TRACKING:
            self.timeouts += 1
        sample = self._follower.brake()
        if setpoint is None:
            self.mode = StreamerMode.IDLE
        else:
            self.mode = StreamerMode.STOPPED if self._follower.at_rest() else StreamerMode.BRAKING
        return sample
