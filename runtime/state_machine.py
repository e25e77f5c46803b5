"""The scan state machine: idle → approach → scanning → done → retract → idle, and fault.

Pure bookkeeping with no I/O and no clock: the service calls a transition method when the event
happens (scan requested, start pose reached, scan finished, arm retracted, operator reset), and a
method that does not fit the current state raises :class:`IllegalTransition` naming the state,
the transition and what is allowed, so a stray ``scan/start`` query can never restart a scan in
the middle of another.

::

    IDLE ──start()──▶ APPROACH ──approached()──▶ SCANNING ──finished(r)──▶ DONE
      ▲                  │ finished(r)                                      │ retract()
      │                  └────────────────────────────▶ DONE                ▼
      └──────────────────────────────retracted()─────────────────────── RETRACT
    any state but FAULT ──fault(r)──▶ FAULT ──reset()──▶ RETRACT  (IDLE if it faulted while idle)

A fault is latched: the state stays FAULT until :meth:`ScanStateMachine.reset`, the operator's
explicit acknowledgement, and later faults while latched are kept in ``fault_history`` without
replacing the first cause. After a reset the arm retracts out of the mouth before the machine is
idle again; a fault raised while idle (nothing was in the mouth) resets straight to IDLE.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = ["ScanState", "IllegalTransition", "FaultRecord", "ScanStateMachine"]


class ScanState(str, enum.Enum):
    """Scan states; the value is the name shown in the status message."""

    IDLE = "idle"
    APPROACH = "approach"
    SCANNING = "scanning"
    DONE = "done"
    RETRACT = "retract"
    FAULT = "fault"


class IllegalTransition(RuntimeError):
    """A transition was requested in a state that does not allow it."""


@dataclass(frozen=True)
class FaultRecord:
    """A fault: ``reason`` (machine-readable rule name or short text), ``detail``, ``stamp_ns``
    (int ns, the caller's monotonic clock) and the state the machine was in when it happened."""

    reason: str
    detail: str
    stamp_ns: int
    from_state: ScanState


class ScanStateMachine:
    """The scan's lifecycle. Not thread-safe: drive it from one thread (the event loop)."""

    def __init__(self) -> None:
        self._state = ScanState.IDLE
        self._fault: FaultRecord | None = None
        self._history: list[FaultRecord] = []
        self._finish_reason: str | None = None

    @property
    def state(self) -> ScanState:
        """The current state."""
        return self._state

    @property
    def latched_fault(self) -> FaultRecord | None:
        """The first fault since the last reset, or None when not faulted."""
        return self._fault

    @property
    def fault_history(self) -> tuple[FaultRecord, ...]:
        """Every fault reported since the last reset, the latched one first."""
        return tuple(self._history)

    @property
    def finish_reason(self) -> str | None:
        """Why the last scan finished (e.g. "success", "horizon", "far", "stopped"), or None."""
        return self._finish_reason

    def _require(self, transition: str, *allowed: ScanState) -> None:
        if self._state not in allowed:
            names = ", ".join(s.value for s in allowed)
            raise IllegalTransition(
                f"scan transition {transition}() is not allowed in state '{self._state.value}'"
                f" (allowed from: {names})")

    def start(self) -> None:
        """IDLE → APPROACH: a scan was requested; the arm moves to the start pose."""
        self._require("start", ScanState.IDLE)
        self._finish_reason = None
        self._state = ScanState.APPROACH

    def approached(self) -> None:
        """APPROACH → SCANNING: the start pose is reached; the policy takes over."""
        self._require("approached", ScanState.APPROACH)
        self._state = ScanState.SCANNING

    def finished(self, reason: str) -> None:
        """APPROACH | SCANNING → DONE, with the termination reason (success, horizon, far, stopped)."""
        self._require("finished", ScanState.APPROACH, ScanState.SCANNING)
        if not reason:
            raise ValueError("finished() needs a non-empty reason")
        self._finish_reason = reason
        self._state = ScanState.DONE

    def retract(self) -> None:
        """DONE → RETRACT: the arm withdraws from the mouth."""
        self._require("retract", ScanState.DONE)
        self._state = ScanState.RETRACT

    def retracted(self) -> None:
        """RETRACT → IDLE: the arm is out of the mouth and ready for the next scan."""
        self._require("retracted", ScanState.RETRACT)
        self._state = ScanState.IDLE

    def fault(self, reason: str, detail: str = "", stamp_ns: int = 0) -> FaultRecord:
        """Any state → FAULT (latched). While already faulted the record is only appended to the
        history; the first cause stays latched. Returns the record made for this call."""
        if not reason:
            raise ValueError("fault() needs a non-empty reason")
        record = FaultRecord(reason, detail, int(stamp_ns), self._state)
        self._history.append(record)
        if self._state is not ScanState.FAULT:
            self._fault = record
            self._state = ScanState.FAULT
        return record

    def reset(self) -> ScanState:
        """FAULT → RETRACT (or IDLE when the fault was raised while idle); clears the latch.

        Returns the new state.
        """
        self._require("reset", ScanState.FAULT)
        assert self._fault is not None
        self._state = ScanState.IDLE if self._fault.from_state is ScanState.IDLE else ScanState.RETRACT
        self._fault = None
        self._history.clear()
        return self._state
