"""The fault suite's test bench: a Zenoh hub, the twin, the runtime as a process, observers.

Topology (all on loopback, multicast scouting off)::

    twin process (namespace "twin")  ──connect──▶  hub: a router session in the test process
    runtime process (namespace "oralscan" behind the chaos proxy, or "twin" directly) ──connect──▶ hub

The hub session also carries the :class:`~chaos.ChaosProxy`, the :class:`Monitor` (safety
events, status, the arm's measured joint states) and the :class:`CommandChecker`, which checks
every ``joint_command`` the runtime sent against the FR3 limits independently of the supervisor:
finite, inside ``[Q_MIN, Q_MAX]``, inside libfranka's position-dependent velocity limits, and —
from finite differences over the command period — acceleration, jerk and position steps
consistent with the velocities.

The runtime runs as ``oralscan-runtime --robot fr3 --config <file>`` (the real CLI: "fr3" means
"use the drivers already on the bus", here the twin's), or as ``runtime_proc.py`` when the test
needs a policy object that only exists in Python (one that raises or hangs).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from oralscan.drivers import bus, protocol
from oralscan.drivers.fr3 import limits as fr3
from oralscan.drivers.protocol import Keys, ProtocolError
from oralscan.runtime.runtime_config import CONFIG_DIR

__all__ = ["HUB_PORT", "TWIN_NS", "RUNTIME_NS", "Twin", "runtime_config_file", "RuntimeProcess",
           "CommandChecker", "Monitor", "Event", "wait_until"]

HUB_PORT = 7580
TWIN_NS = "twin"
RUNTIME_NS = "oralscan"
VENV_BIN = Path(sys.executable).parent
HERE = Path(__file__).resolve().parent

_STATE = {0: "idle", 1: "approach", 2: "scanning", 3: "done", 4: "fault", 5: "retract"}


def wait_until(pred, timeout_s: float, poll_s: float = 0.02) -> bool:
    """Poll ``pred()`` until true or ``timeout_s`` passed; returns the last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        if pred():
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(poll_s)


def _normal_scheduling() -> None:
    """In the child before exec: back to SCHED_OTHER (the test process may run at SCHED_FIFO);
    the runtime raises its own control tick as its config says."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    _die_with_parent()


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the test process dies (no orphaned twin)."""
    import ctypes
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


class Twin:
    """The twin node (``python -m oralscan.sim_twin.node``) connected to the hub.

    Args:
        hub: the endpoint it connects to.
        namespace: its bus namespace.
        log: file for its output.
    """

    def __init__(self, hub: str, namespace: str, log: Path) -> None:
        self._log = open(log, "w")
        self.proc = subprocess.Popen(
            ["chrt", "-f", "10", sys.executable, "-m", "oralscan.sim_twin.node", "--connect", hub, "--namespace", namespace,
             "--jaw", "held-out:0"], stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            preexec_fn=_die_with_parent)

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after 15 s."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()


def runtime_config_file(path: Path, namespace: str, connect: str, mode: str = "client") -> Path:
    """The shipped twin config with the ``[bus]`` table replaced: ``namespace``, a ``mode``
    session connected to the hub, listening nowhere. Returns ``path``.

    A client, because the hub is a router: it forwards between its clients and the twin (a peer),
    whereas two peers behind a router are expected to reach each other directly."""
    text = (CONFIG_DIR / "twin.toml").read_text()
    start = text.index("[bus]")
    end = text.index("\n[", start + 1)
    bus_table = (f'[bus]\nnamespace = "{namespace}"\nmode = "{mode}"\nlisten = []\n'
                 f'connect = ["{connect}"]\n')
    path.write_text(text[:start] + bus_table + text[end:])
    return path


class RuntimeProcess:
    """The runtime under test as a child process.

    Args:
        run_root: ``--runs`` folder (one run folder appears inside).
        config: the runtime TOML.
        horizon: ``--horizon``.
        policy: an ONNX file for the CLI, or None for the shipped policy.
        fault_policy: run ``runtime_proc.py`` with this Python policy mode instead of the CLI
            (see ``fault_policies.py``), e.g. ``"raise_type:3"``.
    """

    def __init__(self, run_root: Path, config: Path, horizon: int, policy: Path | None = None,
                 fault_policy: str | None = None) -> None:
        self.run_root = run_root
        run_root.mkdir(parents=True, exist_ok=True)
        if fault_policy is None:
            cmd = [str(VENV_BIN / "oralscan-runtime"), "--robot", "fr3", "--config", str(config), "--once",
                   "--runs", str(run_root), "--horizon", str(horizon), "--quiet",
                   "--insecure-open-bus"]  # the twin on a loopback bench: an open bus
            if policy is not None:
                cmd += ["--policy", str(policy)]
        else:
            cmd = [sys.executable, str(HERE / "runtime_proc.py"), "--config", str(config), "--runs",
                   str(run_root), "--horizon", str(horizon), "--fault-policy", fault_policy]
        self._log = open(run_root / "runtime.log", "w")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     preexec_fn=_normal_scheduling)

    @property
    def run_dir(self) -> Path | None:
        """The run folder the runtime created (None until it exists)."""
        dirs = [d for d in self.run_root.iterdir() if d.is_dir()]
        return dirs[0] if dirs else None

    def signal(self, sig: int) -> int:
        """Send ``sig``; returns the time (ns)."""
        t = time.time_ns()
        self.proc.send_signal(sig)
        return t

    def wait(self, timeout_s: float = 60.0) -> int:
        """Wait for the exit (SIGKILL after ``timeout_s``); the exit status."""
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()
        finally:
            self._log.close()

    def summary(self) -> dict[str, Any]:
        """``runtime_summary.json`` of the run ({} when it was not written)."""
        d = self.run_dir
        p = None if d is None else d / "runtime_summary.json"
        if p is None or not p.exists():
            return {}
        try:
            return json.loads(p.read_text().replace("NaN", "null"))
        except json.JSONDecodeError:
            return {}  # cut short (e.g. written to a full disk)

    def log_text(self) -> str:
        p = self.run_root / "runtime.log"
        return p.read_text() if p.exists() else ""


@dataclass
class Event:
    """A safety event as observed on the bus."""

    recv_ns: int
    stamp_ns: int
    rule: str
    reaction: int
    detail: str


class CommandChecker:
    """Independent FR3 limit check of a stream of ``joint_command`` payloads (see the module
    docstring). Thread-safe; :meth:`feed` runs on a Zenoh thread.

    Args:
        dt: the command period, s (the runtime's control tick).
        q_tol: rad, v_tol: rad/s, a_tol: rad/s², j_tol: rad/s³: rounding slack.
    """

    def __init__(self, dt: float = 0.01, q_tol: float = 1e-6, v_tol: float = 2e-3, a_tol: float = 0.05,
                 j_tol: float = 5.0) -> None:
        self.dt, self.q_tol, self.v_tol, self.a_tol, self.j_tol = dt, q_tol, v_tol, a_tol, j_tol
        self._lock = threading.Lock()
        self.count = 0
        self.undecodable = 0
        self.violations: list[tuple[int, str]] = []
        self._prev: tuple[int, np.ndarray, np.ndarray] | None = None
        self._prev_ddq: np.ndarray | None = None
        self.last_recv_ns: int | None = None
        self._stamps: list[int] = []

    def feed(self, payload: bytes, recv_ns: int) -> None:
        """Check one command (CDR JointState payload) received at ``recv_ns``."""
        try:
            stamp, q, dq = protocol.joint_state_arrays(protocol.decode(protocol.JOINT_STATE, payload))
        except ProtocolError as exc:
            with self._lock:
                self.undecodable += 1
                self.violations.append((recv_ns, f"undecodable command: {exc}"))
            return
        with self._lock:
            self.count += 1
            self.last_recv_ns = recv_ns
            self._stamps.append(stamp)
            self._check(stamp, q, dq)

    def _bad(self, stamp: int, what: str) -> None:
        self.violations.append((stamp, what))

    def stamps_between(self, t0_ns: int, t1_ns: int) -> int:
        """How many checked commands have a stamp strictly between ``t0_ns`` and ``t1_ns``."""
        with self._lock:
            return sum(1 for t in self._stamps if t0_ns < t < t1_ns)

    def violations_between(self, t0_ns: int, t1_ns: int) -> list[str]:
        """Violations whose command stamp lies in [t0_ns, t1_ns]."""
        with self._lock:
            return [v for t, v in self.violations if t0_ns <= t <= t1_ns]

    def _check(self, stamp: int, q: np.ndarray, dq: np.ndarray) -> None:
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            self._bad(stamp, "non-finite command")
            return
        if np.any(q < fr3.Q_MIN - self.q_tol) or np.any(q > fr3.Q_MAX + self.q_tol):
            self._bad(stamp, f"position outside the FR3 limits: {np.round(q, 4).tolist()}")
        lo, hi = fr3.velocity_limits(np.clip(q, fr3.Q_MIN, fr3.Q_MAX))
        if np.any(dq < lo - self.v_tol) or np.any(dq > hi + self.v_tol):
            self._bad(stamp, f"velocity outside the position-dependent limits: {np.round(dq, 4).tolist()}")
        prev = self._prev
        self._prev = (stamp, q, dq)
        if prev is None:
            return
        t0, q0, dq0 = prev
        if stamp <= t0:
            self._bad(stamp, f"command stamp not after the previous one ({t0})")
            return
        # Consecutive commands are one control period apart in the follower's time, whatever the
        # wall clock did; a sample lost on the bus (congestion control DROP) makes it k periods,
        # and with tick jitter the stamps only bound k: a step is a violation only if it fits no
        # k from 1 to one more than the periods its stamps span.
        k_stamps = max(1, int(round((stamp - t0) * 1e-9 / self.dt)))
        problems = None
        for k in range(1, k_stamps + 2):
            problems = self._step_problems(q0, dq0, q, dq, k)
            if not problems:
                break
        for p in problems:
            self._bad(stamp, p)
        ddq = (dq - dq0) / self.dt
        if not problems and self._prev_ddq is not None and k_stamps == 1:
            jerk = (ddq - self._prev_ddq) / self.dt
            if np.any(np.abs(jerk) > fr3.DDDQ_MAX + self.j_tol):
                self._bad(stamp, f"jerk {np.abs(jerk).max():.0f} rad/s³")
        self._prev_ddq = ddq if k_stamps == 1 else None

    def _step_problems(self, q0, dq0, q, dq, k: int) -> list[str]:
        T = k * self.dt
        out = []
        ddq = (dq - dq0) / T
        if np.any(np.abs(ddq) > fr3.DDQ_MAX + self.a_tol):
            out.append(f"acceleration {np.abs(ddq).max():.2f} rad/s² over {k} period(s)")
        # |q1 - q0 - (v0 + v1) T / 2| <= a_max T² / 4 for any motion with |a| <= a_max
        gap = np.abs(q - q0 - 0.5 * (dq + dq0) * T)
        if np.any(gap > fr3.DDQ_MAX * T * T / 4 + 1e-6):
            out.append(f"position step off the velocities by {gap.max():.2e} rad over {k} period(s)")
        return out


class Monitor:
    """Observes one runtime namespace and the arm (driver namespace) on the hub session.

    Records every safety event, the runtime status stream and the arm's measured joint states.
    """

    def __init__(self, session: zenoh.Session, runtime_ns: str, driver_ns: str = TWIN_NS) -> None:
        rk, dk = Keys(runtime_ns), Keys(driver_ns)
        self._lock = threading.Lock()
        self.events: list[Event] = []
        self.states: list[tuple[int, str, str]] = []     # (recv ns, state, fault text)
        self.arm: list[tuple[int, np.ndarray, np.ndarray]] = []  # (stamp, q, dq)
        self.driver_commands = 0
        self.driver_command_recv: list[int] = []
        self.steps: list[tuple[int, int, bool]] = []   # (recv ns, step index, action rejected)
        self._subs = [
            bus.subscribe(session, rk.policy_step, protocol.POLICY_STEP, self._on_step),
            bus.subscribe(session, rk.safety_event, protocol.SAFETY_EVENT, self._on_event),
            bus.subscribe(session, rk.status, protocol.RUNTIME_STATUS, self._on_status),
            bus.subscribe(session, dk.joint_states, protocol.JOINT_STATE, self._on_arm),
            bus.subscribe(session, dk.joint_command, protocol.JOINT_STATE, self._on_driver_command),
        ]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()

    def _on_event(self, r: bus.Received) -> None:
        try:
            m = r.decode()
        except ProtocolError:
            return
        with self._lock:
            self.events.append(Event(r.recv_ns, protocol.stamp_ns(m), m.rule_name, int(m.reaction), m.detail))

    def _on_step(self, r: bus.Received) -> None:
        try:
            m = r.decode()
        except ProtocolError:
            return
        with self._lock:
            self.steps.append((r.recv_ns, int(m.step_index), bool(m.action_rejected)))

    def steps_between(self, t0_ns: int, t1_ns: int) -> list[tuple[int, int, bool]]:
        with self._lock:
            return [s for s in self.steps if t0_ns <= s[0] <= t1_ns]

    def _on_status(self, r: bus.Received) -> None:
        try:
            m = r.decode()
        except ProtocolError:
            return
        with self._lock:
            self.states.append((r.recv_ns, _STATE.get(int(m.state), str(m.state)), m.fault_text))

    def _on_arm(self, r: bus.Received) -> None:
        try:
            stamp, q, dq = protocol.joint_state_arrays(r.decode())
        except ProtocolError:
            return
        with self._lock:
            self.arm.append((stamp, q, dq))
            if len(self.arm) > 20000:
                del self.arm[:10000]

    def _on_driver_command(self, r: bus.Received) -> None:
        with self._lock:
            self.driver_commands += 1
            self.driver_command_recv.append(r.recv_ns)
            if len(self.driver_command_recv) > 20000:
                del self.driver_command_recv[:10000]

    # -- queries -------------------------------------------------------------------------
    @property
    def state(self) -> str | None:
        with self._lock:
            return self.states[-1][1] if self.states else None

    def last_seen(self, state: str) -> int | None:
        """Receive time (ns) of the newest status that showed ``state``, or None."""
        with self._lock:
            return next((t for t, s, _ in reversed(self.states) if s == state), None)

    def events_since(self, since_ns: int, rules: tuple[str, ...] | None = None) -> list[Event]:
        with self._lock:
            return [e for e in self.events if e.stamp_ns >= since_ns and (rules is None or e.rule in rules)]

    def faults(self) -> list[Event]:
        """Every active FAULT/BRAKE event so far."""
        with self._lock:
            return [e for e in self.events if e.reaction >= 2]

    def settled_at(self, since_ns: int, window_s: float = 0.5, tol: float = 2e-3) -> int | None:
        """The first measured-state stamp after ``since_ns`` from which the arm stays within
        ``tol`` rad (every joint) for ``window_s``: the arm stands still (the PD-held twin arm's
        velocity jitters, its position does not drift). None if not (yet) seen."""
        with self._lock:
            arm = [(t, q) for t, q, _ in self.arm if t >= since_ns]
        w = int(window_s * 1e9)
        for i, (t0, q0) in enumerate(arm):
            if arm[-1][0] - t0 < w:
                return None            # not enough states after t0 yet
            inside = (float(np.max(np.abs(q - q0))) <= tol for t, q in arm[i:] if t - t0 <= w)
            if all(inside):
                return t0
        return None

    def arm_violations(self) -> list[str]:
        """Measured arm states outside the FR3 position / position-dependent velocity limits."""
        out = []
        with self._lock:
            arm = list(self.arm)
        for stamp, q, dq in arm:
            lo, hi = fr3.velocity_limits(np.clip(q, fr3.Q_MIN, fr3.Q_MAX))
            if np.any(q < fr3.Q_MIN) or np.any(q > fr3.Q_MAX) or np.any(dq < lo - 0.05) or np.any(dq > hi + 0.05):
                out.append(f"measured state at {stamp} outside the FR3 limits")
        return out
