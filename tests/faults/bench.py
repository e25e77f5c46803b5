"""The bench every fault test uses: one hub + twin + chaos proxy per pytest session, one runtime
process per scan, and the evaluation of each fault window into a :class:`report.Row`.

A *window* is one injected fault: from its reference time (injection, or the last good sample
before it) to a little after it was cleared. Its verdict is judged from the safety events the
runtime published (their stamps are the control tick that decided), the runtime's commands
(:class:`harness.CommandChecker`) and the recording:

* "within the deadline" is counted in control ticks, not wall time: the reaction must come on
  the first tick (allowing one more) after ``reference + deadline``, i.e. at most
  :data:`LATE_TICKS` commands may carry a stamp between the deadline and the reacting event.
  On this shared machine a tick can itself be late; that is the ticker's business (reported
  in ``runtime_summary.json``), not the supervisor's.
* "recorded": every observed event of the window is in the run's MCAP (rule and stamp).
"""

from __future__ import annotations

import os
import re
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

from oralscan.drivers import bus, protocol
from oralscan.drivers.protocol import Keys
from oralscan.runtime.recorder import RecordingError, read_messages

from chaos import ChaosProxy, Fault
from harness import (HUB_PORT, RUNTIME_NS, TWIN_NS, CommandChecker, Event, Monitor, RuntimeProcess,
                     Twin, runtime_config_file, wait_until)
from report import ROWS, Row

__all__ = ["Bench", "Run", "Window", "LATE_TICKS", "REACTIONS"]

LATE_TICKS = 2
REACTIONS = {0: "PASS", 1: "HOLD", 2: "BRAKE", 3: "FAULT"}
SETTLE_S = 0.4
RT_PRIORITY = 20   # the control tick's SCHED_FIFO priority, as the deployed runtime config would set


@dataclass
class Window:
    """One injected fault, to be judged (see the module docstring)."""

    fault: str
    expected: str              # PASS, HOLD, FAULT, REJECT
    rules: tuple[str, ...]     # the rules that express the expected reaction
    deadline_ms: float | None
    t_ref: int                 # ns: what the deadline counts from
    t_end: int = 0             # ns: end of observation
    t_clear: int | None = None  # ns: when the fault was removed (HOLDs must clear after it)
    clears: bool = False
    test: str = ""
    bug: str | None = None     # known defect: the reason of the strict xfail
    notes: list[str] = field(default_factory=list)


def _realtime_main_thread() -> tuple[int, os.sched_param] | None:
    """Put the test process's main thread (and so every thread and Zenoh worker it starts, the
    hub and the proxy among them) at SCHED_FIFO 10: the proxy is part of the "network" and must
    not add scheduling delay of its own on a loaded machine. Returns what to restore (None when
    not permitted)."""
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except OSError:
        return None
    return before


class Bench:
    """Hub, twin and chaos proxy (see the module docstring). Close with :meth:`close`."""

    def __init__(self, root: Path, port: int = HUB_PORT) -> None:
        self.root = root
        self.endpoint = bus.endpoint(port)
        self._sched = _realtime_main_thread()
        self.hub = bus.open_session(listen=[self.endpoint], mode="router")
        self.twin = Twin(self.endpoint, TWIN_NS, root / "twin.log")
        self.checker = CommandChecker()
        self.proxy = ChaosProxy(self.hub, TWIN_NS, RUNTIME_NS, on_command=self._on_command).start()
        self._watch = bus.LivelinessWatcher(self.hub, Keys(RUNTIME_NS))
        self._runs = 0
        ok = self._watch.wait("fr3_driver", timeout_s=90) and self._watch.wait("scanner_driver", timeout_s=90)
        if not ok:
            self.close()
            raise RuntimeError(f"the twin did not come up; see {root / 'twin.log'}")
        self.steady = self._steady_joint_states()  # best effort: a starved start is retried per run

    def _steady_joint_states(self, window_s: float = 1.0, gap_s: float = 0.04, timeout_s: float = 20.0) -> bool:
        """Wait until the twin's joint states have flowed for ``window_s`` with no gap over
        ``gap_s`` (its first seconds after start-up have long pauses)."""
        stamps: list[int] = []
        sub = bus.subscribe(self.hub, Keys(TWIN_NS).joint_states, protocol.JOINT_STATE,
                            lambda r: stamps.append(r.recv_ns))
        try:
            def steady() -> bool:
                now = time.time_ns()
                recent = [t for t in stamps if t >= now - int(window_s * 1e9)]
                return (bool(stamps) and now - stamps[0] > window_s * 1e9 and len(recent) > 10
                        and max(b - a for a, b in zip(recent, recent[1:])) < gap_s * 1e9)
            return wait_until(steady, timeout_s, poll_s=0.1)
        finally:
            sub.undeclare()

    def _on_command(self, payload: bytes, now: int) -> None:
        self.checker.feed(payload, now)

    def config(self, namespace: str, **tables: dict) -> Path:
        """A runtime config for ``namespace`` on the hub, control tick at SCHED_FIFO."""
        path = runtime_config_file(self.root / f"runtime_{namespace}_{self._runs}.toml", namespace, self.endpoint)
        text = path.read_text()
        if re.search(r"^realtime_priority\s*=", text, flags=re.M):
            text = re.sub(r"^realtime_priority\s*=.*$", f"realtime_priority = {RT_PRIORITY}", text, count=1, flags=re.M)
        else:
            text = text.replace("[control]\n", f"[control]\nrealtime_priority = {RT_PRIORITY}\n", 1)
        for table, values in tables.items():  # each given table replaces the shipped one
            text = re.sub(rf"^\[{re.escape(table)}\]\n(?:(?!\[).*(?:\n|$))*", "", text, flags=re.M)
            body = "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in values.items())
            text += f"\n[{table}]\n{body}"
        path.write_text(text)
        return path

    def scanning_run(self, name: str, *, steps: int = 2, attempts: int = 3, **kw) -> "Run":
        """:meth:`run` and wait until the scan has taken ``steps`` decisions with no fault; a run
        that faults on its own before that (a starved machine) is stopped and started again."""
        for i in range(attempts):
            run = self.run(name if i == 0 else f"{name}_retry{i}", **kw)
            try:
                run.wait_scanning(steps)
                return run
            except AssertionError:
                if i == attempts - 1:
                    raise
        raise AssertionError("unreachable")

    def run(self, name: str, *, direct: bool = False, horizon: int = 400, policy: Path | None = None,
            fault_policy: str | None = None, run_root: Path | None = None, tables: dict | None = None) -> "Run":
        """Start a runtime process (through the proxy, or ``direct`` on the twin's namespace)."""
        self._runs += 1
        return Run(self, name, direct, horizon, policy, fault_policy, run_root, tables or {})

    def close(self) -> None:
        """Close every part, each even if one before it failed (a twin left running would load
        every later test)."""
        try:
            self._watch.close()
            self.proxy.close()
        finally:
            try:
                self.twin.stop()
            finally:
                self.hub.close()
                if self._sched is not None:
                    os.sched_setscheduler(0, *self._sched)


class Run:
    """One runtime process and its observers (made by :meth:`Bench.run`)."""

    def __init__(self, bench: Bench, name: str, direct: bool, horizon: int, policy: Path | None,
                 fault_policy: str | None, run_root: Path | None, tables: dict) -> None:
        self.bench, self.name, self.direct = bench, name, direct
        self.namespace = TWIN_NS if direct else RUNTIME_NS
        self.checker = CommandChecker()
        self._direct_sub = None
        if direct:
            self._direct_sub = bus.subscribe(bench.hub, Keys(TWIN_NS).joint_command, protocol.JOINT_STATE,
                                             lambda r: self.checker.feed(r.payload, r.recv_ns))
        else:
            bench.checker = self.checker
        self.monitor = Monitor(bench.hub, self.namespace)
        self.windows: list[Window] = []
        self.root = run_root or bench.root / f"run_{bench._runs:02d}_{name}"
        cfg = bench.config(self.namespace, **tables)
        self.rt = RuntimeProcess(self.root, cfg, horizon, policy=policy, fault_policy=fault_policy)
        self.exit_code: int | None = None
        self.summary: dict = {}
        self.recorded: list[tuple[str, int]] | None = None
        self.rejected_inputs = 0       # rejected_input notes in the recording (undecodable samples)
        self.recording_error: str | None = None

    # -- driving -------------------------------------------------------------------------
    def wait_state(self, state: str, timeout_s: float = 60.0) -> bool:
        return wait_until(lambda: self.monitor.state == state or self.rt.proc.poll() is not None, timeout_s) \
            and self.monitor.state == state

    def wait_scanning(self, steps: int = 2, timeout_s: float = 90.0) -> None:
        """Block until the scan runs and has taken ``steps`` decisions; fail loudly otherwise."""
        ok = wait_until(lambda: len(self.monitor.steps) >= steps or self.rt.proc.poll() is not None
                        or bool(self.monitor.faults()), timeout_s)
        if not ok or len(self.monitor.steps) < steps:
            self.abort()
            raise AssertionError(
                f"{self.name}: the scan did not get going before any fault was injected (state "
                f"{self.monitor.state}, faults {[(e.rule, e.detail) for e in self.monitor.faults()]}, "
                f"runtime log tail: {self.rt.log_text()[-800:]!r})")

    def inject(self, fault_name: str, fault: Fault, streams: tuple[str, ...], duration_s: float, *,
               expected: str, rules: tuple[str, ...] = (), deadline_ms: float | None = None,
               clears: bool = False, ref: str = "inject", test: str = "", bug: str | None = None) -> Window:
        """Apply ``fault`` on ``streams`` for ``duration_s``, then clear it and let things settle.

        ``ref`` = "inject": the deadline counts from the injection; "last:<stream>": from the
        last sample of that stream forwarded before it.
        """
        t_inject = self.bench.proxy.inject(fault, *streams)
        t_ref = t_inject
        if ref.startswith("last:"):
            t_ref = self.bench.proxy.last_forward_ns(ref[5:]) or t_inject
        time.sleep(duration_s)
        t_clear = self.bench.proxy.clear(*streams)
        time.sleep(SETTLE_S)
        w = Window(fault_name, expected, rules, deadline_ms, t_ref, time.time_ns(), t_clear, clears, test, bug)
        self.windows.append(w)
        return w

    def observe(self, fault_name: str, t_ref: int, duration_s: float, *, expected: str,
                rules: tuple[str, ...] = (), deadline_ms: float | None = None, test: str = "",
                bug: str | None = None, until_exit: bool = False) -> Window:
        """A window for a fault injected by other means (policy, signal, intruder …)."""
        if until_exit:
            wait_until(lambda: self.rt.proc.poll() is not None, duration_s)
        else:
            time.sleep(duration_s)
        w = Window(fault_name, expected, rules, deadline_ms, t_ref, time.time_ns(), None, False, test, bug)
        self.windows.append(w)
        return w

    def abort(self) -> None:
        """SIGTERM the runtime and wait (used when a precondition failed)."""
        if self.rt.proc.poll() is None:
            self.rt.signal(signal.SIGTERM)
        self.finish(timeout_s=30)

    def finish(self, timeout_s: float = 60.0) -> int:
        """Wait for the runtime to exit; read its summary and recording."""
        if self.exit_code is None:
            self.exit_code = self.rt.wait(timeout_s)
            self.summary = self.rt.summary()
            self._read_recording()
            self.monitor.close()
            if self._direct_sub is not None:
                self._direct_sub.undeclare()
            self.bench.proxy.clear()
        return self.exit_code

    def _read_recording(self) -> None:
        d = self.rt.run_dir
        if d is None or not (d / "scan.mcap").exists():
            self.recording_error = "no recording"
            return
        keys = Keys(self.namespace)
        events, rejected = Keys.topic(keys.safety_event), Keys.topic(keys.rejected_input)
        try:  # every message of the file must decode, not only the safety events
            messages = list(read_messages(d / "scan.mcap"))
        except RecordingError as exc:
            self.recording_error = str(exc)
            return
        self.recorded = [(m.msg.rule_name, protocol.stamp_ns(m.msg)) for m in messages if m.topic == events]
        self.rejected_inputs = sum(m.topic == rejected for m in messages)

    # -- judging -------------------------------------------------------------------------
    def evaluate(self, w: Window) -> Row:
        """Judge ``w`` into a row (also appended to :data:`report.ROWS`)."""
        mon = self.monitor
        events = [e for e in mon.events_since(w.t_ref) if e.stamp_ns <= w.t_end]
        matching = [e for e in events if e.rule in w.rules]
        active = [e for e in matching if e.reaction > 0]
        others = sorted({(e.rule, REACTIONS.get(e.reaction, str(e.reaction))) for e in events
                         if e.reaction >= 2 and e.rule not in w.rules})
        background = sorted({e.rule for e in events if e.reaction == 1 and e.rule not in w.rules})
        if active:
            strongest = max(active, key=lambda e: e.reaction)
            observed = f"{REACTIONS.get(strongest.reaction, strongest.reaction)} ({strongest.rule})"
            if w.expected.startswith("REJECT") and all(e.rule.startswith("action_") for e in active):
                observed = f"REJECT ({', '.join(sorted({e.rule for e in active}))}; {len(active)} events)"
        else:
            observed = "PASS"
        if others:
            observed += " + " + ", ".join(f"{r} {x}" for r, x in others)
        first = min(active, key=lambda e: e.stamp_ns) if active else None
        latency = None if first is None else (first.stamp_ns - w.t_ref) * 1e-6
        late_ticks = None
        if first is not None and w.deadline_ms is not None:
            late_ticks = self.checker.stamps_between(w.t_ref + int(w.deadline_ms * 1e6), first.stamp_ns)
        violations = len(self.checker.violations_between(w.t_ref, w.t_end))
        recorded = "—"
        if active:
            if self.recorded is None:
                recorded = f"no ({self.recording_error})"
            else:
                have = set(self.recorded)
                recorded = "yes" if all((e.rule, e.stamp_ns) in have for e in active) else "no"
        cleared = None
        if w.clears and first is not None:
            cleared = any(e.rule == first.rule and e.reaction == 0 and e.stamp_ns >= (w.t_clear or 0)
                          for e in events)
        problems = self._problems(w, active, others, late_ticks, violations, cleared, recorded)
        notes = list(w.notes)
        if background:
            notes.append(f"background HOLDs: {', '.join(background)}")
        if late_ticks is not None:
            notes.append(f"{late_ticks} tick(s) after the deadline before the reaction")
        if cleared is not None:
            notes.append("cleared after the fault" if cleared else "did NOT clear")
        verdict = "ok" if not problems else "; ".join(problems)
        if w.bug:
            verdict = f"BUG: {w.bug}" if problems else f"unexpectedly ok (was: {w.bug})"
        row = Row(w.fault, w.expected, observed, w.deadline_ms, latency, violations, recorded, verdict,
                  w.test, notes)
        row.problems = problems  # type: ignore[attr-defined]
        ROWS.append(row)
        return row

    def _problems(self, w: Window, active: list[Event], others: list, late_ticks: int | None,
                  violations: int, cleared: bool | None, recorded: str) -> list[str]:
        out = []
        exp = w.expected.split()[0]
        if violations:
            out.append(f"{violations} commands outside the limits")
        if exp == "PASS":
            if active or others:
                out.append("a reaction where none was expected")
            return out
        if not active:
            out.append(f"no {exp} from {', '.join(w.rules)}")
            return out
        strongest = REACTIONS.get(max(e.reaction for e in active))
        if exp in ("HOLD", "FAULT") and strongest != exp and not (exp == "FAULT" and strongest == "BRAKE"):
            out.append(f"{strongest} instead of {exp}")
        if exp == "HOLD" and others:
            out.append("escalated to a fault")
        if late_ticks is not None and late_ticks > LATE_TICKS:
            out.append(f"late: {late_ticks} ticks after the deadline")
        if cleared is False:
            out.append("the hold did not clear")
        if recorded.startswith("no"):
            out.append("not in the recording")
        return out
