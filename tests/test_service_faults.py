"""Fault injection through the running service: one test per supervisor rule.

One fixture for the module: the twin node as a child process (real MuJoCo arm behind the FR3
driver, simulated scanner behind the scanner driver) and a :class:`RuntimeService` in this
process on its own asyncio loop (a thread), over real Zenoh loopback; a client session of the
test sends the control queries, e-stops and contacts and keeps every ``joint_command`` and
``safety_event``. Each test asserts the reaction (status and events), that no command left the
FR3 limits, and that the MCAP's ``safety_event`` topic names the rule (the file is read while it
is being written: its chunks are flushed every 0.5 s).

The policy is in-process: it stands still (zero action) so that a scan stays put, and returns NaN
when told to. Staleness thresholds are relaxed (joint state hold 0.2 s / fault 0.5 s) because
this shared 2-core host pauses the twin's joint states for up to ~130 ms under load; the rules
themselves are unit-tested at the shipped 30 / 100 ms in ``test_safety.py``.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from oralscan.drivers import bus, protocol
from oralscan.drivers.config import from_dict, to_dict
from oralscan.drivers.protocol import Keys
from oralscan.runtime.cli import free_port
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.policy import OnnxPolicy, Policy
from oralscan.runtime.recorder import RecordingError, read_messages
from oralscan.runtime.runtime_config import RuntimeConfig, default_policy_path, load_runtime_config
from oralscan.runtime.service import RuntimeService
from oralscan.sim_twin.node import inject_key

from test_service_twin import check_command_stream

KEYS = Keys()
STATES = {0: "idle", 1: "approach", 2: "scanning", 3: "done", 4: "fault", 5: "retract"}


class StillPolicy(Policy):
    """Zero action (stand still) — or NaN while :attr:`nan` is set. Runs the real ONNX policy too,
    so a step costs what it costs in production."""

    def __init__(self) -> None:
        self.onnx = OnnxPolicy(default_policy_path())
        self.nan = threading.Event()

    def reset(self) -> None:
        self.onnx.reset()

    def act(self, memory: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        self.onnx.act(memory, proprio)
        return np.full(6, np.nan) if self.nan.is_set() else np.zeros(6)


class Rig:
    """The running twin + runtime and the test's client session."""

    def __init__(self, tmp: Path) -> None:
        self.port = free_port()
        self.tmp = tmp
        base = load_runtime_config()
        d = to_dict(base)
        d["bus"]["listen"] = [bus.endpoint(self.port)]
        d["session"]["horizon"] = 100_000
        d["session"]["far_patience"] = 10_000
        d["safety"]["staleness"].update(joint_state_hold_s=0.2, joint_state_fault_s=0.5)
        d["control"]["waypoint_timeout_s"] = 60.0
        self.cfg: RuntimeConfig = from_dict(RuntimeConfig, d)
        self.thread: threading.Thread | None = None
        self._subs: list = []
        self.session = self.client = self.twin = None

    def start(self) -> None:
        """Start the twin, open both sessions, start the service; :meth:`close` undoes any part."""
        tmp = self.tmp
        self.twin = subprocess.Popen(
            [sys.executable, "-m", "oralscan.sim_twin.node", "--connect", bus.endpoint(self.port),
             "--no-noise", "--realtime-priority", str(self.cfg.control.realtime_priority)],
            stdout=open(tmp / "twin.log", "w"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self.session = bus.open_session(listen=[bus.endpoint(self.port)])
        self.client = bus.open_session(connect=[bus.endpoint(self.port)])
        self.policy = StillPolicy()
        self.run_dir = tmp / "run"
        self.service = RuntimeService(self.cfg, self.session, self.policy, Kinematics(), self.run_dir,
                                      policy_path=default_policy_path())
        self.commands: list[tuple[int, np.ndarray, np.ndarray]] = []
        self.events: list[tuple[int, str, int, str]] = []   # (stamp ns, rule, reaction, detail)
        self._lock = threading.Lock()
        self._subs += [bus.subscribe(self.client, KEYS.joint_command, protocol.JOINT_STATE, self._on_command),
                      bus.subscribe(self.client, KEYS.safety_event, protocol.SAFETY_EVENT, self._on_event)]
        self.estop_pub = bus.Publisher(self.client, KEYS.estop, protocol.ESTOP)
        self.contact_pub = bus.Publisher(self.client, KEYS.contact, protocol.CONTACT_EVENT)
        watcher = bus.LivelinessWatcher(self.session, KEYS)  # the runtime's session sees the twin
        try:
            for node in ("fr3_driver", "scanner_driver"):
                assert watcher.wait(node, True, timeout_s=120.0), f"twin's {node} did not come up"
        finally:
            watcher.close()
        self.thread = threading.Thread(target=lambda: asyncio.run(self.service.run()), daemon=True)
        self.thread.start()
        wait_for(lambda: self.service.supervisor.last_command is not None, 30.0, "first command")

    def _on_command(self, r: bus.Received) -> None:
        if r.source != self.service._pubs["command"].source_id:
            return  # the test's own stranger on the key (test_second_publisher_...)
        stamp, q, dq = protocol.joint_state_arrays(r.decode())
        with self._lock:
            self.commands.append((stamp, q, dq))

    def _on_event(self, r: bus.Received) -> None:
        m = r.decode()
        with self._lock:
            self.events.append((protocol.stamp_ns(m), m.rule_name, int(m.reaction), m.detail))

    def close(self) -> None:
        if self.thread is not None:
            self.service.request_stop()
            self.thread.join(timeout=20.0)
        for s in self._subs:
            s.undeclare()
        if self.twin is not None:
            self.twin.send_signal(signal.SIGTERM)
            try:
                self.twin.wait(timeout=15.0)
            except subprocess.TimeoutExpired:
                self.twin.kill()
                self.twin.wait()
        for z in (self.client, self.session):
            if z is not None:
                z.close()

    # -- control surface, through the real queries --------------------------------------------
    def query(self, key: str, data: str = "") -> dict:
        reply = bus.request(self.client, key, protocol.RUNTIME_STATUS,
                            protocol.make(protocol.STRING, data=data), timeout_s=5.0)
        assert reply, f"no reply on {key}"
        m = reply[0]
        return {"state": STATES[int(m.state)], "latched": bool(m.fault_latched), "text": m.fault_text}

    def status(self) -> dict:
        return self.query(KEYS.status_query)

    def inject(self, what: str) -> str:
        # the twin only connects to the runtime's session (peers do not route for each other)
        reply = bus.request(self.session, inject_key("oralscan"), protocol.STRING,
                            protocol.make(protocol.STRING, data=what), timeout_s=10.0)
        return reply[0].data

    def mark(self) -> tuple[int, int, int]:
        with self._lock:
            return time.time_ns(), len(self.commands), len(self.events)

    def events_since(self, mark) -> list[tuple[int, str, int, str]]:
        with self._lock:
            return self.events[mark[2]:]

    def commands_since(self, mark) -> list[tuple[int, np.ndarray, np.ndarray]]:
        with self._lock:
            return self.commands[mark[1]:]

    # -- helpers ---------------------------------------------------------------------------
    def to_idle(self) -> None:
        """Clear whatever is latched and wait until the runtime is idle and at rest."""
        self.estop(False)
        deadline = time.monotonic() + 40.0
        while time.monotonic() < deadline:
            st = self.status()
            if st["state"] == "idle" and not st["latched"]:
                return
            if st["state"] in ("scanning", "approach"):
                self.query(KEYS.scan_stop)
            elif st["latched"]:
                self.query(KEYS.reset)
            time.sleep(0.3)
        raise AssertionError(f"runtime did not return to idle: {self.status()}")

    def to_scanning(self) -> None:
        st = self.status()
        if st["state"] == "scanning" and not st["latched"]:
            return
        self.to_idle()
        self.query(KEYS.scan_start, "{}")
        wait_for(lambda: self.status()["state"] == "scanning", 60.0,
                 lambda: f"scanning (status {self.status()}, events {self.events[-5:]})")
        wait_for(lambda: self.service.session.steps >= 3, 20.0, "first decisions")

    def estop(self, engaged: bool) -> None:
        self.estop_pub.put(protocol.make(protocol.ESTOP, header=protocol.header(time.time_ns(), "world"),
                                         engaged=engaged, source="test", reason="fault test"))

    def contact(self) -> None:
        point = protocol.msg_class("geometry_msgs/msg/Point")(x=0.5, y=0.0, z=0.2)
        self.contact_pub.put(protocol.make(
            protocol.CONTACT_EVENT, header=protocol.header(time.time_ns(), "world"), body_a="scanner",
            body_b="jaw", position=point, penetration=0.0005))

    def recordings(self) -> list[Path]:
        """The run's MCAP files, one per scan, in the order they were started."""
        return sorted(self.run_dir.glob("scan*.mcap"), key=lambda p: (p.name != "scan.mcap", p.name))

    def recorded_rules(self, since_ns: int) -> set[str]:
        """Rule names on the safety_event topic of the run's recordings logged after ``since_ns``."""
        rules: set[str] = set()
        for path in self.recordings():
            try:
                rules |= {m.msg.rule_name for m in read_messages(path, ["/oralscan/runtime/safety_event"])
                          if m.log_time_ns >= since_ns}
            except RecordingError:  # the last chunk is being written
                pass
        return rules

    def assert_recorded(self, rule: str, since_ns: int) -> None:
        wait_for(lambda: rule in self.recorded_rules(since_ns), 10.0, f"{rule} in the recording")

    def assert_commands_inside_limits(self, mark) -> None:
        cmds = self.commands_since(mark)
        assert cmds, "no command was sent"
        q = np.array([c[1] for c in cmds])
        dq = np.array([c[2] for c in cmds])
        # the live stream may drop samples (DROP congestion control): check positions and
        # velocities of every command, finite differences only between gap-free neighbours
        stamps = np.array([c[0] for c in cmds])
        problems = check_command_stream(q[:1], dq[:1])
        start = 0
        for k in range(1, len(cmds) + 1):
            if k == len(cmds) or stamps[k] - stamps[k - 1] > 15_000_000:
                problems += check_command_stream(q[start:k], dq[start:k])
                start = k
        assert not problems, problems[:10]


def wait_for(pred, timeout_s: float, what) -> None:
    """Poll ``pred`` until true; ``what`` (text, or a callable giving it) explains a timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what() if callable(what) else what}")


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    r = Rig(tmp_path_factory.mktemp("faults"))
    try:
        r.start()
        yield r
    finally:
        r.close()


def _rules(events, reaction: int | None = None) -> set[str]:
    return {e[1] for e in events if reaction is None or e[2] == reaction}


# ----------------------------------------------------------------------- while scanning

def test_nonfinite_action_is_rejected_and_the_pose_held(rig):
    rig.to_scanning()
    mark = rig.mark()
    steps = rig.service.session.steps
    rig.policy.nan.set()
    try:
        wait_for(lambda: rig.service.session.steps >= steps + 3, 20.0, "NaN decisions")
    finally:
        rig.policy.nan.clear()
    ev = rig.events_since(mark)
    assert "action_nonfinite" in _rules(ev, reaction=1)          # HOLD: rejected, target kept
    st = rig.status()
    assert st["state"] == "scanning" and not st["latched"]        # a rejection is not a fault
    cmds = rig.commands_since(mark)
    assert max(float(np.max(np.abs(c[2]))) for c in cmds[-20:]) < 0.05  # standing still
    rig.assert_commands_inside_limits(mark)
    rig.assert_recorded("action_nonfinite", mark[0])


def test_stale_depth_holds_the_pose(rig):
    rig.to_scanning()
    mark = rig.mark()
    assert rig.inject("pause_depth") == "depth paused"
    try:
        wait_for(lambda: "depth_stale" in _rules(rig.events_since(mark), reaction=1), 5.0, "depth_stale")
        time.sleep(0.3)
        st = rig.status()
        assert st["state"] == "scanning" and not st["latched"]    # HOLD, not a fault
    finally:
        rig.inject("resume_depth")
    wait_for(lambda: any(e[1] == "depth_stale" and e[2] == 0 for e in rig.events_since(mark)), 5.0,
             "depth_stale cleared")
    rig.assert_commands_inside_limits(mark)
    rig.assert_recorded("depth_stale", mark[0])


# ----------------------------------------------------------------------- in any state

def test_stale_joint_state_holds_then_faults(rig):
    rig.to_idle()
    mark = rig.mark()
    os.kill(rig.twin.pid, signal.SIGSTOP)      # the whole twin freezes: no joint state arrives
    try:
        wait_for(lambda: "joint_state_lost" in _rules(rig.events_since(mark)), 5.0, "joint_state_lost")
    finally:
        os.kill(rig.twin.pid, signal.SIGCONT)
    ev = rig.events_since(mark)
    stale = [e for e in ev if e[1] == "joint_state_stale" and e[2] == 1]
    lost = [e for e in ev if e[1] == "joint_state_lost" and e[2] == 3]
    assert stale and lost and stale[0][0] <= lost[0][0]            # hold first, then fault
    st = rig.status()
    assert st["state"] == "fault" and st["latched"] and "joint_state_lost" in st["text"]
    rig.assert_commands_inside_limits(mark)
    rig.assert_recorded("joint_state_lost", mark[0])
    rig.to_idle()


def test_one_state_stamped_an_hour_ahead_is_rejected_and_latches_nothing(rig):
    """A joint state stamped host time + 1 h (and one stamped at the epoch) on joint_states: both
    are refused as malformed and counted; the twin's real states keep being used (no
    joint_state_lost fault), and a fault latched afterwards (an e-stop) resets at once."""
    rig.to_idle()
    mark = rig.mark()
    svc = rig.service
    before = dict(svc._stamps_rejected)
    rejected = svc._rejected
    q = np.array(svc._q_meas)
    liar = bus.Publisher(rig.client, KEYS.joint_states, protocol.JOINT_STATE)
    try:
        liar.put(protocol.joint_state(time.time_ns() + 3600 * 10**9, q, np.zeros(7)))
        liar.put(protocol.joint_state(1, q, np.zeros(7)))
    finally:
        liar.close()
    wait_for(lambda: svc._stamps_rejected["joint_states"] >= before["joint_states"] + 1, 5.0,
             "the out-of-tolerance stamps counted")
    used = svc._joint_stamp
    time.sleep(1.0)                                   # twice joint_state_fault_s of twin.toml
    assert svc._rejected > rejected
    assert used < svc._joint_stamp < time.time_ns() + 10**9  # real states still taken, the liar never
    # (a loaded host may pause the twin into a short joint_state_stale HOLD; never a fault)
    assert "joint_state_lost" not in _rules(rig.events_since(mark))
    assert rig.status() == {"state": "idle", "latched": False, "text": ""}
    rig.estop(True)
    wait_for(lambda: rig.status()["latched"], 5.0, "e-stop latched")
    rig.estop(False)
    wait_for(lambda: rig.query(KEYS.reset) and time.sleep(0.2) is None and not rig.status()["latched"], 10.0,
             "reset accepted")
    assert "joint_state_lost" not in _rules(rig.events_since(mark))


def test_lost_driver_liveliness_faults(rig):
    rig.to_idle()
    mark = rig.mark()
    assert rig.inject("scanner_off") == "scanner driver stopped"
    try:
        wait_for(lambda: "liveliness_lost" in _rules(rig.events_since(mark), reaction=3), 5.0,
                 "liveliness_lost")
        st = rig.status()
        assert st["latched"] and "scanner_driver" in st["text"]
    finally:
        rig.inject("scanner_on")
    wait_for(lambda: rig.service._watcher.alive("scanner_driver"), 10.0, "scanner back")
    rig.assert_commands_inside_limits(mark)
    rig.assert_recorded("liveliness_lost", mark[0])
    rig.to_idle()


def test_contact_faults(rig):
    rig.to_idle()
    mark = rig.mark()
    rig.contact()
    wait_for(lambda: "contact" in _rules(rig.events_since(mark), reaction=3), 5.0, "contact fault")
    st = rig.status()
    assert st["state"] == "fault" and st["latched"] and "contact" in st["text"]
    rig.assert_commands_inside_limits(mark)
    rig.assert_recorded("contact", mark[0])
    rig.to_idle()


def test_second_publisher_on_joint_command_faults(rig):
    """A stranger streams in-limit commands on joint_command (from the test's client session,
    which reaches the runtime's session; the twin's arm driver is a peer behind it): the runtime
    sees commands on its own key that it did not send and faults (foreign_command). The driver's
    side (it refuses a second publisher and reports it) is tested in test_fr3_driver.py and with
    the chaos proxy in tests/faults."""
    rig.to_idle()
    mark = rig.mark()
    stranger = bus.Publisher(rig.client, KEYS.joint_command, protocol.JOINT_STATE)
    q = rig.service.supervisor.last_command.q + np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.05])
    try:
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and "foreign_command" not in _rules(rig.events_since(mark), 3):
            stranger.put(protocol.joint_state(time.time_ns(), q, np.zeros(7)))
            time.sleep(0.01)
    finally:
        stranger.close()
    wait_for(lambda: "foreign_command" in _rules(rig.events_since(mark), reaction=3), 5.0, "foreign_command")
    st = rig.status()
    assert st["state"] == "fault" and st["latched"] and "another publisher" in st["text"]
    rig.assert_commands_inside_limits(mark)
    rig.assert_recorded("foreign_command", mark[0])
    rig.to_idle()


def test_estop_brakes_at_once_while_moving(rig):
    rig.to_idle()
    rig.query(KEYS.scan_start, "{}")
    # wait until the approach moves the arm fast enough that a brake is visible
    wait_for(lambda: rig.commands and float(np.max(np.abs(rig.commands[-1][2]))) > 0.05, 30.0, "motion")
    mark = rig.mark()
    rig.estop(True)
    wait_for(lambda: "estop" in _rules(rig.events_since(mark), reaction=2), 5.0, "estop brake")
    onset = next(e[0] for e in rig.events_since(mark) if e[1] == "estop")  # the tick that braked
    wait_for(lambda: rig.commands and not np.any(rig.commands[-1][2]), 5.0, "standstill")
    cmds = [c for c in rig.commands_since(mark) if c[0] >= onset]
    speeds = np.array([float(np.max(np.abs(c[2]))) for c in cmds])
    stop = int(np.argmax(speeds == 0.0))
    assert stop > 0 and stop * 0.01 < 1.0                             # at rest well within a second
    assert np.all(speeds[:stop] <= speeds[0] + 0.05)                  # no speed-up while braking
    st = rig.status()
    assert st["state"] == "fault" and st["latched"] and "estop" in st["text"]
    rig.assert_commands_inside_limits(mark)
    rig.assert_recorded("estop", mark[0])
    rig.to_idle()


def _estop_while_retracting(rig, rise_m: float) -> np.ndarray:
    """Stop a scan, let the retract carry the TCP ``rise_m`` up, e-stop it, release the e-stop and
    wait for the brake to end. Returns the retract goal (4, 4) planned when the retract began."""
    rig.to_scanning()
    rig.query(KEYS.scan_stop)
    wait_for(lambda: rig.status()["state"] == "retract", 10.0, "retract")
    svc = rig.service
    goal = svc._retract_goal.copy()
    start_z = goal[2, 3] - svc.cfg.control.retract_height  # base z; the twin's base is level
    wait_for(lambda: svc.kin.fk(svc._q_meas, "tcp")[2, 3] > start_z + rise_m, 20.0, "rising")
    rig.estop(True)
    wait_for(lambda: rig.status()["latched"], 5.0, "latched")
    rig.estop(False)
    wait_for(lambda: not svc.supervisor.last_command.dq.any(), 5.0, "braked to rest")
    return goal


def _reset_until_accepted(rig) -> None:
    """Reset, again every 0.3 s while it is refused (the brake's last ticks), for up to 10 s."""
    def accepted() -> bool:
        if rig.status()["latched"]:
            rig.query(KEYS.reset)
            time.sleep(0.3)
        return not rig.status()["latched"]
    wait_for(accepted, 10.0, "reset accepted")


def test_retract_resumes_toward_its_goal_after_a_fault_and_reset(rig):
    """A fault while retracting and the reset that follows do not plan a new retract from where
    the arm stopped: the goal stays retract_height above where the retract began."""
    goal = _estop_while_retracting(rig, rise_m=0.02)
    _reset_until_accepted(rig)
    if rig.status()["state"] == "retract":
        np.testing.assert_allclose(rig.service._waypoints[0].T_base_tcp, goal, atol=1e-12)
    wait_for(lambda: rig.status()["state"] == "idle", 40.0, "retract finished")
    T_end = rig.service.kin.fk(rig.service._q_meas, "tcp")
    assert np.linalg.norm(T_end[:3, 3] - goal[:3, 3]) < 2e-3  # it ended at the first goal, not above it


def test_retract_never_moves_back_down_toward_the_jaw(rig):
    """An arm already above its retract goal when the reset comes (moved away while faulted;
    here the goal is put 5 cm below it) finishes the retract where it is."""
    _estop_while_retracting(rig, rise_m=0.0)
    svc = rig.service
    z0 = svc.kin.fk(svc._q_meas, "tcp")[2, 3]
    svc._retract_goal = svc.kin.fk(svc._q_meas, "tcp")
    svc._retract_goal[2, 3] -= 0.05
    _reset_until_accepted(rig)
    wait_for(lambda: rig.status()["state"] == "idle", 20.0, "retract finished")
    assert svc.kin.fk(svc._q_meas, "tcp")[2, 3] > z0 - 2e-3


def test_latched_fault_is_cleared_only_by_reset(rig):
    rig.to_idle()
    mark = rig.mark()
    rig.estop(True)
    wait_for(lambda: rig.status()["latched"], 5.0, "latched")
    rig.query(KEYS.reset)                                  # refused: the e-stop is still engaged
    time.sleep(0.3)
    assert rig.status()["latched"]
    rig.estop(False)
    time.sleep(1.0)                                        # the cause is gone, the latch stays
    st = rig.status()
    assert st["state"] == "fault" and st["latched"]
    rig.query(KEYS.scan_start, "{}")                       # refused while latched
    time.sleep(0.3)
    assert rig.status()["state"] == "fault"
    rig.query(KEYS.reset)
    wait_for(lambda: not rig.status()["latched"], 5.0, "cleared by reset")
    assert rig.status()["state"] == "idle"                 # it faulted while idle: back to idle
    # the events are their own messages: the "cleared" one may land after the status that shows it
    wait_for(lambda: any(e[1] == "reset" and e[3].startswith("cleared estop") for e in rig.events_since(mark)),
             10.0, "the reset's cleared event")
    ev = rig.events_since(mark)
    assert any(e[1] == "reset" and e[3].startswith("reset refused") for e in ev)
    rig.assert_commands_inside_limits(mark)
    rig.assert_recorded("reset", mark[0])


def test_a_start_is_refused_while_the_last_reconstruction_is_published(rig, monkeypatch):
    """start_scan runs on the control loop and must never wait: while the last scan's
    reconstruction thread still runs (held here on an event), a start is refused and said so,
    and the runtime stays idle; once the reconstruction is published, a start goes through."""
    session = rig.service.session
    real = session.reconstruction
    release = threading.Event()

    def held():
        release.wait(30.0)
        return real()
    monkeypatch.setattr(session, "reconstruction", held)
    try:
        rig.to_scanning()
        rig.query(KEYS.scan_stop)
        wait_for(lambda: rig.status()["state"] == "idle", 30.0, "retracted to idle")
        assert rig.service._final_cloud.is_alive()
        mark = rig.mark()
        rig.query(KEYS.scan_start, "{}")
        wait_for(lambda: any("still being published" in e[3] for e in rig.events_since(mark)), 5.0,
                 lambda: f"the refusal (events {rig.events_since(mark)})")
        assert rig.status()["state"] == "idle"
    finally:
        release.set()
    wait_for(lambda: not rig.service._final_cloud.is_alive(), 10.0, "the reconstruction published")
    rig.query(KEYS.scan_start, "{}")
    wait_for(lambda: rig.status()["state"] in ("approach", "scanning"), 10.0, "started after it")
    rig.to_idle()


def test_each_scan_is_recorded_in_a_file_of_its_own(rig):
    """Serve mode: the first scan is in scan.mcap, each later one in scan-NNNN.mcap, which
    begins with that scan's scan/start; the file before it is finalized (summary written)."""
    rig.to_scanning()
    rig.to_idle()
    rig.query(KEYS.scan_start, "{}")
    wait_for(lambda: rig.status()["state"] == "scanning", 60.0, "scanning")
    n = rig.service._scans_started
    newest = rig.run_dir / f"scan-{n:04d}.mcap"
    wait_for(lambda: newest.exists(), 10.0, f"{newest.name} opened")
    assert rig.service.summary.recording == str(newest)
    previous = rig.recordings()[-2]
    before = list(read_messages(previous, allow_truncated=False))  # complete, with its summary
    assert any(m.topic == "/oralscan/runtime/scan/start" for m in before), previous.name
    wait_for(lambda: any(m.topic != "/tf_static" for m in _safe_read(newest)), 10.0, f"{newest.name} written")
    # each file opens with the latched /tf_static (so it stands on its own), then that scan's start
    written = list(_safe_read(newest))
    assert written[0].topic == "/tf_static", written[0].topic
    first = next(m for m in written if m.topic != "/tf_static")
    assert first.topic == "/oralscan/runtime/scan/start", first.topic
    assert max(m.log_time_ns for m in before) <= first.log_time_ns
    rig.to_idle()


def _safe_read(path: Path):
    """The messages readable so far from a file that is being written."""
    try:
        return list(read_messages(path))
    except RecordingError:
        return []


def test_malformed_and_oversized_inputs_leave_the_recording_readable(rig):
    """Garbage on subscribed keys (a broken driver, a stranger) is not written on their topics:
    the recording stays decodable from end to end, each refused sample is noted on the
    ``rejected_input`` topic (key, size, reason), and the recorder keeps recording after it."""
    rig.to_idle()
    mark = rig.mark()
    oversized = b"\x00" * (protocol.MAX_PAYLOAD_BYTES[protocol.ESTOP] + 1)
    for key, payload in ((KEYS.estop, oversized), (KEYS.estop, b"\x01\x02\x03"), (KEYS.tooth_coverage, b"junk")):
        rig.client.put(key, payload)
    time.sleep(0.5)
    rig.query(KEYS.reset)                              # an event recorded after the garbage
    rig.assert_recorded("reset", mark[0])
    path = rig.recordings()[-1]
    messages = list(read_messages(path))               # every message decodes
    notes = [json.loads(m.msg.data) for m in messages
             if m.topic == Keys.topic(KEYS.rejected_input) and m.log_time_ns >= mark[0]]
    assert sorted((n["key"], n["bytes"]) for n in notes) == sorted([  # three keys: any order
        (KEYS.estop, len(oversized)), (KEYS.estop, 3), (KEYS.tooth_coverage, 4)]), notes
    assert all(n["reason"] for n in notes)


def test_scan_end_publishes_the_sessions_reconstruction(rig, monkeypatch):
    """The scan's last cloud is ScanSession.reconstruction() (re-anchored when the pose corrector
    can tell where the model sits), not the raw memory cloud: here a reconstruction shifted by
    1 m stands in for an anchor, so the test can tell the two apart."""
    session = rig.service.session
    real = session.reconstruction

    def shifted():
        cloud, _ = real()
        return cloud + np.float32([1.0, 0.0, 0.0]), None
    monkeypatch.setattr(session, "reconstruction", shifted)
    rig.to_scanning()
    mark = rig.mark()
    rig.query(KEYS.scan_stop)
    wait_for(lambda: rig.status()["state"] in ("retract", "idle"), 10.0, "scan stopped")

    def last_cloud():
        clouds = [m for m in _safe_read(rig.recordings()[-1])
                  if m.topic == "/oralscan/runtime/cloud" and m.log_time_ns >= mark[0]]
        return clouds[-1] if clouds else None
    def shows_the_reconstruction() -> bool:  # a periodic cloud of the last step may come first
        m = last_cloud()
        if m is None or rig.service._worker_busy_since is not None:
            return False
        points = protocol.pointcloud2_arrays(m.msg)[1]
        expected = real()[0] + np.float32([1.0, 0.0, 0.0])
        return points.shape == expected.shape and np.allclose(points, expected, atol=1e-6)
    wait_for(shows_the_reconstruction, 10.0, "the scan-end cloud (the reconstruction) in the recording")
    assert rig.service.summary.anchored is False
    rig.to_idle()
