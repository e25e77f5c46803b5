"""Online joint trajectory follower for the FR3 (ruckig), provably inside the FR3 limits.

:class:`JointFollower` is called once per control cycle (100 Hz in the runtime, 1 kHz in the
driver's streamer) with the latest joint target and returns the state one cycle ahead. Every
output state, and the finite differences between successive outputs, respects the joint position
limits, libfranka's position-dependent velocity limits, and the (scaled) acceleration and jerk
limits.

Why a plain "feed ruckig the velocity curve every cycle" is not enough
-----------------------------------------------------------------------
The position-dependent limit ``upper(q) = -c + sqrt(k (a - q))`` only allows a braking
deceleration of about ``k/2`` (2.6 rad/s² for joint 2), while ruckig brakes time-optimally with the
full acceleration limit (10 rad/s²): a fast approach to a target near a limit leaves the curve.
Lowering ruckig's velocity limit below the current velocity does not help either: ruckig then
brakes over several cycles and the limit is violated in the meantime.

The scheme used here (and its proof)
------------------------------------
1. Targets are clamped into ``[q_min + m, q_max - m]`` (``m`` = ``ScaledLimits.position_margin``);
   a target speed is clamped so that both a stop after the target and a run-up from rest before
   it, each bounded by ``|v| dt + v²/(2A) + |v| A/(2J)`` (a jerk-limited stop from zero
   acceleration, plus one cycle at the target speed after a plan ends), fit inside that range.
   A joint that reached or passed a target held unchanged gets target velocity zero (ruckig
   would otherwise continue at the target velocity).
2. Every ruckig plan then ends at rest, or passes through a target state that can stop, inside
   the range. Since the time-optimal plan brakes at the limit, the earliest possible stop from
   any state on a plan lies inside the range too (by induction over cycles). Along any stop with
   deceleration at most ``A``, energy gives ``v² <= 2 A u`` where ``u`` is the remaining distance
   to the range's edge (states before the acceleration has turned have an even lower velocity).
3. Per joint, the acceleration is ``dynamics_factor · A``, with ``A`` the largest value
   ``<= 10`` for which ``v <= sqrt(2 A u)`` implies ``v <= upper(q + δ)`` for all ``u >= 0`` with
   ``v <= v_max`` (the hardware caps; a smaller factor lowers speed and deceleration, which keeps
   this true, and keeps the acceleration monotone in the factor), with ``δ = v_max · min(dt, 1 ms)``
   (so the finite-difference velocity of a 1 ms step — libfranka's cycle — also fits the curve at
   the step's end; at the step's start it fits without δ). With ``D = a - (q_max - m) - δ`` this is
   ``max_{0 <= s <= v_max} (s + c)²/k - s²/(2A) <= D`` — see :func:`safe_acceleration`; the lower
   curve is handled alike with ``a'``. Joints with a small ``k`` (2, 3, 4, 6) thus get a lower
   acceleration; a larger margin buys back acceleration.
4. In addition, each cycle the velocity bounds given to ruckig are the position-dependent limits
   at the current position (never below the current velocity, by 2–3), so ruckig never has to
   enter its multi-cycle brake profile.

DoFs are not time-synchronised (``Synchronization.No``): each joint follows its target
time-optimally, which keeps the follower responsive and lets one ruckig instance run a batch of
independent arms (``batch=B``) for vectorised simulation and testing.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import ruckig

from oralscan.drivers.config import ConfigError
from oralscan.drivers.fr3 import limits as fr3

__all__ = ["JointFollower", "FollowerSample", "safe_acceleration", "LIBFRANKA_DT"]

#: s, libfranka's control period
LIBFRANKA_DT = 0.001


class FollowerSample(NamedTuple):
    """One follower output: joint state one cycle ahead. Shapes (7,) or (B, 7)."""

    q: np.ndarray    #: rad
    dq: np.ndarray   #: rad/s
    ddq: np.ndarray  #: rad/s²


def _worst_excess(A: float, v_cap: float, c: float, k: float) -> float:
    """max over 0 <= s <= v_cap of (s + c)²/k − s²/(2A): the distance (rad) beyond a stop at the
    range edge that the curve's zero must lie to keep the braking curve under the limit curve."""
    s = v_cap if 2.0 * A >= k else min(v_cap, 2.0 * A * c / (k - 2.0 * A))
    return (s + c) ** 2 / k - s * s / (2.0 * A)


def safe_acceleration(limits: fr3.ScaledLimits, dt: float) -> np.ndarray:
    """Per-joint acceleration (rad/s²) whose braking curve stays under libfranka's
    position-dependent velocity limit for targets clamped at ``limits.position_margin``.

    Args:
        limits: the scaled limits.
        dt: s, cycle time (sets the finite-difference allowance ``δ = v_max · min(dt, 1 ms)``).

    Returns:
        (7,) rad/s², each in (0, limits.ddq_max[j]], proportional to the dynamics factor.

    Raises:
        ConfigError: the margin is too small for some joint at this dt (names the joint and
            the smallest workable margin).
    """
    # Computed for the full hardware caps, then scaled by the dynamics factor: scaling lowers
    # both the speed and the deceleration, so it stays safe, and a follower with a larger factor
    # (the streamer) can always keep up with one with a smaller factor (the runtime).
    v_cap, a_cap = fr3.DQ_MAX, fr3.DDQ_MAX
    out = np.empty(7)
    for j in range(7):
        c, k = fr3.PV_C[j], fr3.PV_K[j]
        room = (min(fr3.PV_A_UPPER[j] - limits.q_max[j], fr3.PV_A_LOWER[j] + limits.q_min[j])
                - v_cap[j] * min(dt, LIBFRANKA_DT))
        floor = c * c / k
        if room <= floor * 1.01:
            need = limits.position_margin + floor * 1.01 - room
            raise ConfigError(f"limits.position_margin = {limits.position_margin!r} is too small for "
                              f"fr3_joint{j + 1} at dt = {dt!r} s: allowed value >= {need:.4f} (rad)")
        if _worst_excess(a_cap[j], v_cap[j], c, k) <= room:
            out[j] = a_cap[j]
            continue
        lo, hi = 0.0, a_cap[j]  # excess grows with A: bisect on the feasible side
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if _worst_excess(mid, v_cap[j], c, k) <= room else (lo, mid)
        out[j] = lo
    return out * limits.dynamics_factor


def _check(name: str, x, shape: tuple[int, ...]) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name} must be finite, got {x}")
    return x


class JointFollower:
    """Per-cycle, jerk-limited follower of joint targets within the FR3 limits.

    Args:
        dt: s, cycle time (0.01 for the runtime's 100 Hz loop, 0.001 for the streamer).
        limits: scaled limits (dynamics factor, position margin).
        batch: None for one arm (arrays (7,)), or B for B independent arms (arrays (B, 7)).

    Attributes:
        q_lo, q_hi: (7,) rad target clamp range.
        dq_max, ddq_max, dddq_max: (7,) the velocity cap, the (braking-safe) acceleration and
            the jerk the follower uses.
    """

    def __init__(self, dt: float, limits: fr3.ScaledLimits | None = None, batch: int | None = None) -> None:
        dt = float(dt)
        if not math.isfinite(dt) or not 1e-4 <= dt <= 0.1:
            raise ValueError(f"dt must be in [0.0001, 0.1] s, got {dt}")
        if batch is not None and int(batch) < 1:
            raise ValueError(f"batch must be None or >= 1, got {batch}")
        self.dt = dt
        self.limits = limits or fr3.ScaledLimits()
        self.batch = None if batch is None else int(batch)
        self._shape = (7,) if batch is None else (self.batch, 7)
        n = 7 * (1 if batch is None else self.batch)
        self.q_lo, self.q_hi = self.limits.q_min, self.limits.q_max
        self.dq_max = self.limits.dq_max
        self.ddq_max = safe_acceleration(self.limits, dt)
        self.dddq_max = self.limits.dddq_max
        self._otg = ruckig.Ruckig(n, dt)
        self._inp = ruckig.InputParameter(n)
        self._out = ruckig.OutputParameter(n)
        self._inp.synchronization = ruckig.Synchronization.No
        tile = (lambda x: np.broadcast_to(x, self._shape).ravel().tolist())
        self._inp.max_acceleration = tile(self.ddq_max)
        self._inp.min_acceleration = tile(-self.ddq_max)
        self._inp.max_jerk = tile(self.dddq_max)
        self._inp.target_acceleration = [0.0] * n
        self._q = self._dq = self._ddq = None

    # -- state ---------------------------------------------------------------------------
    def reset(self, q: np.ndarray, dq: np.ndarray | None = None, ddq: np.ndarray | None = None) -> None:
        """Start from a measured state (default at rest).

        Args:
            q: (7,) or (B,7) rad, inside the hardware position limits.
            dq: rad/s, inside the position-dependent velocity limits (default 0).
            ddq: rad/s², within the follower's acceleration (default 0).

        Raises:
            ValueError: wrong shape, non-finite, or outside the limits (names the argument).
        """
        q = _check("q", q, self._shape)
        dq = np.zeros(self._shape) if dq is None else _check("dq", dq, self._shape)
        ddq = np.zeros(self._shape) if ddq is None else _check("ddq", ddq, self._shape)
        if np.any(q < fr3.Q_MIN) or np.any(q > fr3.Q_MAX):
            raise ValueError(f"q = {q} is outside the FR3 position limits")
        lower, upper = fr3.velocity_limits(q)
        if np.any(dq < np.maximum(lower, -self.dq_max)) or np.any(dq > np.minimum(upper, self.dq_max)):
            raise ValueError(f"dq = {dq} is outside the velocity limits at q")
        if np.any(np.abs(ddq) > self.ddq_max):
            raise ValueError(f"ddq = {ddq} exceeds the follower acceleration {self.ddq_max}")
        self._q, self._dq, self._ddq = q.copy(), dq.copy(), ddq.copy()
        self._last_q_t = np.full(self._shape, np.nan)
        self._last_dq_t = np.full(self._shape, np.nan)
        self._passed = np.zeros(self._shape, dtype=bool)
        self._inp.current_position = q.ravel().tolist()
        self._inp.current_velocity = dq.ravel().tolist()
        self._inp.current_acceleration = ddq.ravel().tolist()

    @property
    def state(self) -> FollowerSample:
        """The last output (or the reset state)."""
        self._require_reset()
        return FollowerSample(self._q.copy(), self._dq.copy(), self._ddq.copy())

    def at_rest(self, tol: float = 1e-9) -> bool:
        """True if every joint's |dq| and |ddq| are below ``tol``."""
        self._require_reset()
        return bool((np.abs(self._dq) <= tol).all() and (np.abs(self._ddq) <= tol).all())

    def _require_reset(self) -> None:
        if self._q is None:
            raise RuntimeError("JointFollower.reset(q) must be called before use")

    # -- cycles --------------------------------------------------------------------------
    def _velocity_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lower, upper = fr3.velocity_limits(self._q)
        return np.maximum(lower, -self.dq_max), np.minimum(upper, self.dq_max)

    def _stop_speed(self, room: np.ndarray) -> np.ndarray:
        """Largest target speed (rad/s) whose stop fits in ``room`` (rad): a plan may end up to
        one cycle before the sample and continue at the target speed, then a jerk-limited stop
        from zero acceleration follows, so v dt + v²/(2A) + v A/(2J) <= room."""
        A = self.ddq_max
        b = A / (2.0 * self.dddq_max) + self.dt
        return A * (np.sqrt(b * b + 2.0 * np.maximum(room, 0.0) / A) - b)

    def step(self, q_target: np.ndarray, dq_target: np.ndarray | None = None) -> FollowerSample:
        """Advance one cycle toward ``(q_target, dq_target)``.

        Args:
            q_target: (7,) or (B,7) rad; clamped into ``[q_lo, q_hi]``.
            dq_target: rad/s at the target (default 0); clamped to what can still stop inside
                the clamp range and to the velocity limits.

        Returns:
            :class:`FollowerSample` one cycle ahead.

        Raises:
            ValueError: wrong shape or non-finite target (the state is unchanged).
        """
        self._require_reset()
        q_t = np.clip(_check("q_target", q_target, self._shape), self.q_lo, self.q_hi)
        dq_t = np.zeros(self._shape) if dq_target is None else _check("dq_target", dq_target, self._shape)
        v_lo, v_hi = self._velocity_bounds()
        # Passing q_t at speed v needs room for the stop after it and for the run-up before it
        # (which may start from rest on the other side): both on either side of q_t.
        speed = self._stop_speed(np.minimum(q_t - self.q_lo, self.q_hi - q_t))
        dq_t = np.clip(dq_t, np.maximum(v_lo, -speed), np.minimum(v_hi, speed))
        # A joint still inside the margin (only possible after reset) may be next to a zero of its
        # velocity curve, where a run-up reversal toward the target velocity is not allowed.
        dq_t[(self._q < self.q_lo) | (self._q > self.q_hi)] = 0.0
        # Ruckig continues a finished plan at the target velocity forever; so once a joint has
        # reached or passed a target that is held unchanged, its target velocity becomes zero
        # (it settles back onto the target).
        held = (q_t == self._last_q_t) & (dq_t == self._last_dq_t)
        self._passed &= held
        self._last_q_t, self._last_dq_t = q_t, dq_t.copy()
        dq_t[self._passed] = 0.0
        inp = self._inp
        inp.control_interface = ruckig.ControlInterface.Position
        inp.max_velocity = v_hi.ravel().tolist()
        inp.min_velocity = v_lo.ravel().tolist()
        inp.target_position = q_t.ravel().tolist()
        inp.target_velocity = dq_t.ravel().tolist()
        sample = self._update()
        self._passed |= (dq_t != 0.0) & (np.sign(dq_t) * (sample.q - q_t) >= 0.0)
        return sample

    def brake(self) -> FollowerSample:
        """Advance one cycle of a time-optimal, jerk-limited stop; once at rest (|dq|, |ddq| <= 1e-9)
        it holds the position exactly (velocity and acceleration set to zero)."""
        self._require_reset()
        if self.at_rest(1e-9):
            self._dq[...] = 0.0
            self._ddq[...] = 0.0
            self._inp.current_velocity = self._dq.ravel().tolist()
            self._inp.current_acceleration = self._ddq.ravel().tolist()
            return self.state
        v_lo, v_hi = self._velocity_bounds()
        inp = self._inp
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.max_velocity = v_hi.ravel().tolist()
        inp.min_velocity = v_lo.ravel().tolist()
        inp.target_velocity = [0.0] * len(inp.target_velocity)
        return self._update()

    def _update(self) -> FollowerSample:
        try:
            result = self._otg.update(self._inp, self._out)
        except ruckig.RuckigError as exc:
            first_line = str(exc).strip().splitlines()[0][:200]
            raise RuntimeError(f"ruckig failed: {first_line}") from None
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise RuntimeError(f"ruckig failed ({result}) from q={self._q}, dq={self._dq}, ddq={self._ddq}")
        out = self._out
        self._q = np.array(out.new_position).reshape(self._shape)
        self._dq = np.array(out.new_velocity).reshape(self._shape)
        self._ddq = np.array(out.new_acceleration).reshape(self._shape)
        out.pass_to_input(self._inp)
        return FollowerSample(self._q.copy(), self._dq.copy(), self._ddq.copy())
