"""Integration: ``oralscan-runtime --robot twin --once`` against the twin over real Zenoh loopback.

One scan (``--horizon 10``) is run per test session (:func:`twin_scan`, shared with
``test_replay.py``; its slow tests also run one with ``[registration] enabled``). The test's own Zenoh session listens on a free loopback port that the
runtime connects to, and records every ``joint_command`` the runtime sends.

Staleness thresholds: the shipped twin.toml's ``joint_state_hold_s = 0.2`` /
``joint_state_fault_s = 0.5`` (this 2-core host is shared and virtualised; the twin's joint states
pause for up to ~130 ms now and then, and the FR3's 30 / 100 ms would end the scan with a correct
but irrelevant stale-joint-state fault); ``test_service_faults.py`` injects that fault.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from oralscan.drivers import bus, protocol
from oralscan.drivers.fr3.limits import DDDQ_MAX, DDQ_MAX, Q_MAX, Q_MIN, velocity_limits
from oralscan.drivers.protocol import Keys
from oralscan.runtime.cli import free_port
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.recorder import read_messages
from oralscan.runtime.runtime_config import CONFIG_DIR, load_runtime_config
from oralscan.runtime.safety import ProposedCommand, Reaction, Supervisor, TickInputs, WorkspaceFrame
from oralscan.runtime.service import _LeashedSetpoint
from oralscan.runtime.state_machine import ScanState
from oralscan.runtime.trajectory import TrajectoryGenerator

HORIZON = 10
DT = 0.01
REGISTRATION_ON = "\n[registration]\nenabled = true            # the integration scan runs the pose corrector\n"


@dataclass(frozen=True)
class TwinScan:
    """What one ``--once`` twin scan left: exit code, output, run folder, commands seen live."""

    returncode: int
    output: str
    run_dir: Path
    live_commands: tuple[tuple[int, np.ndarray, np.ndarray], ...]   # (stamp ns, q, dq)

    @property
    def mcap(self) -> Path:
        return self.run_dir / "scan.mcap"


@functools.lru_cache(maxsize=2)
def twin_scan(registration: bool = False) -> TwinScan:
    """Run the scan once per test process (``test_replay.py`` reuses it); ``registration``: with
    the pose corrector on (``[registration] enabled`` appended to the shipped twin.toml)."""
    root = Path(tempfile.mkdtemp(prefix="oralscan-twin-scan-"))
    cfg = root / "twin.toml"
    cfg.write_text((CONFIG_DIR / "twin.toml").read_text() + (REGISTRATION_ON if registration else ""))
    port = free_port()
    keys = Keys()
    commands: list[tuple[int, np.ndarray, np.ndarray]] = []
    lock = threading.Lock()

    def on_command(r: bus.Received) -> None:
        stamp, q, dq = protocol.joint_state_arrays(r.decode())
        with lock:
            commands.append((stamp, q, dq))

    with bus.open_session(listen=[bus.endpoint(port)]) as session:
        sub = bus.subscribe(session, keys.joint_command, protocol.JOINT_STATE, on_command)
        with subprocess.Popen(
                [sys.executable, "-m", "oralscan.runtime.cli", "--robot", "twin", "--once", "--horizon",
                 str(HORIZON), "--config", str(cfg), "--runs", str(root), "--connect", bus.endpoint(port),
                 "--quiet"],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                env={**os.environ, "PYTHONUNBUFFERED": "1"}) as proc:
            _refused_start_while_scanning(session, keys, proc)
            out, err = proc.communicate(timeout=240)
        time.sleep(0.2)
        sub.undeclare()
    run_dirs = [p for p in root.iterdir() if p.is_dir()]
    assert len(run_dirs) == 1, (proc.stdout, proc.stderr)
    with lock:
        live = tuple(commands)
    return TwinScan(proc.returncode, out + err, run_dirs[0], live)


def _refused_start_while_scanning(session, keys: Keys, proc: subprocess.Popen) -> None:
    """Once the runtime scans, send it a ``scan/start``: it refuses (not idle) and records the
    refusal as a safety event, so the recording holds that topic however smooth the scan was."""
    deadline = time.monotonic() + 180.0
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            replies = bus.request(session, keys.status_query, protocol.RUNTIME_STATUS, timeout_s=1.0)
        except protocol.ProtocolError:
            replies = []
        if replies and int(replies[0].state) == 2:  # SCANNING
            bus.request(session, keys.scan_start, protocol.RUNTIME_STATUS, timeout_s=2.0)
            return
        time.sleep(0.2)


def _within_limits(q: np.ndarray, dq: np.ndarray, vtol: float = 1e-3) -> list[str]:
    bad = []
    if np.any(q < Q_MIN) or np.any(q > Q_MAX):
        bad.append(f"q {q.tolist()} outside the FR3 limits")
    lo, hi = velocity_limits(np.clip(q, Q_MIN, Q_MAX))
    if np.any(dq < lo - vtol) or np.any(dq > hi + vtol):
        bad.append(f"dq {dq.tolist()} outside the position-dependent limits at q {q.tolist()}")
    return bad


def check_command_stream(q: np.ndarray, dq: np.ndarray, dt: float = DT) -> list[str]:
    """Every problem of a command stream (K, 7): positions, position-dependent velocities, and
    accelerations / jerks by finite differences at the control period (tolerance: the
    supervisor's 0.01 rad/s² and 1 rad/s³ slack plus float rounding)."""
    problems = []
    for k in range(len(q)):
        problems += [f"command {k}: {p}" for p in _within_limits(q[k], dq[k])]
    if len(q) > 1:
        acc = np.diff(dq, axis=0) / dt
        k = np.argwhere(np.abs(acc) > DDQ_MAX + 0.02)
        problems += [f"command {i + 1} joint {j + 1}: acceleration {acc[i, j]:.3f} rad/s^2" for i, j in k[:5]]
        vel_from_pos = np.diff(q, axis=0) / dt
        mean_v = 0.5 * (dq[1:] + dq[:-1])
        k = np.argwhere(np.abs(vel_from_pos - mean_v) > DDDQ_MAX * dt ** 2 / 12 + 2e-3)
        problems += [f"command {i + 1} joint {j + 1}: position step inconsistent with velocity" for i, j in k[:5]]
    if len(q) > 2:
        jerk = np.diff(dq, n=2, axis=0) / dt ** 2
        k = np.argwhere(np.abs(jerk) > DDDQ_MAX + 2.0)
        problems += [f"command {i + 2} joint {j + 1}: jerk {jerk[i, j]:.0f} rad/s^3" for i, j in k[:5]]
    return problems


def test_scan_completes_by_horizon():
    scan = twin_scan()
    assert scan.returncode == 0, scan.output
    summary = json.loads((scan.run_dir / "runtime_summary.json").read_text())
    assert summary["termination"] in ("horizon", "far"), summary
    assert summary["faults"] == []
    if summary["termination"] == "horizon":
        assert summary["steps"] == HORIZON
    metrics = json.loads((scan.run_dir / "metrics.json").read_text())
    assert metrics["steps"] == summary["steps"]
    assert (scan.run_dir / "coverage.png").stat().st_size > 0
    assert "nanobind: leaked" not in scan.output


def test_every_live_command_inside_limits():
    scan = twin_scan()
    assert len(scan.live_commands) > 100
    problems = []
    for k, (_, q, dq) in enumerate(scan.live_commands):
        problems += [f"live command {k}: {p}" for p in _within_limits(q, dq)]
    assert not problems, problems[:10]


def test_recorded_command_stream_inside_limits_by_finite_differences():
    """The recording holds every command sent (the live subscription may drop samples): check
    accelerations and jerks between successive commands at 100 Hz."""
    scan = twin_scan()
    cmds = [protocol.joint_state_arrays(m.msg) for m in read_messages(scan.mcap, ["/oralscan/arm/joint_command"])]
    q = np.array([c[1] for c in cmds])
    dq = np.array([c[2] for c in cmds])
    assert len(q) >= len(scan.live_commands) * 0.9
    problems = check_command_stream(q, dq)
    assert not problems, problems[:10]


def test_recording_reads_back_every_topic_decodable_in_log_time_order():
    scan = twin_scan()
    topics: dict[str, int] = {}
    last = -1
    out_of_order = 0
    for m in read_messages(scan.mcap, allow_truncated=False):  # decodes and validates each
        topics[m.topic] = topics.get(m.topic, 0) + 1
        out_of_order += m.log_time_ns < last
        last = max(last, m.log_time_ns)
    expected = {"/oralscan/arm/joint_states", "/oralscan/arm/joint_command", "/oralscan/arm/status",
                "/oralscan/scanner/depth", "/oralscan/scanner/camera_info", "/oralscan/runtime/status",
                "/oralscan/runtime/tcp_target", "/oralscan/runtime/policy_step",
                "/oralscan/runtime/safety_event", "/oralscan/runtime/cloud", "/tf", "/tf_static",
                "/oralscan/runtime/scan/start"}
    assert expected <= set(topics), sorted(expected - set(topics))
    assert topics["/tf_static"] == 1                   # sent once, latched
    assert topics["/oralscan/runtime/policy_step"] == json.loads(
        (scan.run_dir / "runtime_summary.json").read_text())["steps"]
    assert out_of_order == 0


def test_timing_report_present():
    """The timing report of the same run (numbers printed, never asserted: wall-clock)."""
    scan = twin_scan()
    s = json.loads((scan.run_dir / "runtime_summary.json").read_text())
    c = s["control"]
    for key in ("ticks", "overruns", "late_over_2ms", "lateness", "wake", "duration", "cpu", "jitter"):
        assert key in c
    assert c["ticks"] > 100
    for key in ("p50_ms", "p99_ms", "max_ms"):
        assert np.isfinite(c["lateness"][key]) and np.isfinite(c["jitter"][key]) and np.isfinite(c["cpu"][key])
    # every session step is timed: the decisions and the frames it dropped (the corrector's too)
    assert s["perception"]["step"]["n"] == s["steps"] + sum(s["perception"]["drops"].values())
    assert s["counters"]["joint_stamp_lag_max_s"] >= 0.0   # the twin's stamps trail the host clock
    assert s["latency"]["frame_to_command"]["n"] >= 1
    print(f"\ntiming (this host, load {os.getloadavg()[0]:.1f}): ticks {c['ticks']}, overruns "
          f"{c['overruns']}, late>2ms {c['late_over_2ms']}, lateness p50/p99 {c['lateness']['p50_ms']:.3f}/"
          f"{c['lateness']['p99_ms']:.3f} ms, jitter p50/p99 {c['jitter']['p50_ms']:.3f}/"
          f"{c['jitter']['p99_ms']:.3f} ms, perception p95 {s['perception']['step']['p95_ms']:.2f} ms, "
          f"frame-to-command p50 {s['latency']['frame_to_command']['p50_ms']:.1f} ms")


def _states_at(mcap: Path) -> tuple[np.ndarray, np.ndarray]:
    """(log times (K,) ns, scan state codes (K,)) of the recorded runtime status messages."""
    st = [(m.log_time_ns, int(m.msg.state)) for m in read_messages(mcap, ["/oralscan/runtime/status"])]
    return np.array([s[0] for s in st]), np.array([s[1] for s in st])


def test_scan_keeps_the_tcp_caps_and_never_deadlocks_on_the_workspace():
    """Approach (its joint-space move included) and retract move at the setpoint fraction of the
    TCP caps: no TCP-speed hold there, and the recorded command's TCP speed stays under the cap.
    Nothing ends in ``command_rejected_repeatedly``."""
    scan = twin_scan()
    cfg = load_runtime_config(scan.run_dir.parent / "twin.toml")
    t_state, state = _states_at(scan.mcap)
    events = [(m.log_time_ns, m.msg.rule_name, m.msg.reaction)
              for m in read_messages(scan.mcap, ["/oralscan/runtime/safety_event"])]
    assert not [e for e in events if e[1] == "command_rejected_repeatedly"], events
    moving = {1, 5}   # approach, retract

    def state_at(t: int) -> int:
        i = int(np.searchsorted(t_state, t)) - 1
        return int(state[i]) if i >= 0 else 0
    caps = [e for e in events if e[1] in ("tcp_speed", "tcp_angular_speed") and e[2] > 0
            and state_at(e[0]) in moving]
    assert not caps, caps
    kin = Kinematics()
    speeds = [float(np.linalg.norm((kin.jacobian(q, "tcp") @ dq)[:3]))
              for t, (_, q, dq) in ((m.log_time_ns, protocol.joint_state_arrays(m.msg))
                                    for m in read_messages(scan.mcap, ["/oralscan/arm/joint_command"]))
              if state_at(t) in moving]
    assert len(speeds) > 100
    assert max(speeds) <= cfg.safety.tcp.speed_max, max(speeds)


# ----------------------------------------------------------------------------- lockstep

TWIN_CFG = load_runtime_config(CONFIG_DIR / "twin.toml")
READY_Q = np.array([0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398])   # the twin's start


class Lockstep:
    """The service's motion path in lockstep — leashed setpoint, follower, supervisor in
    ``state`` — with perfect tracking (measured = last command sent)."""

    def __init__(self, state: ScanState, workspace: WorkspaceFrame | None = None) -> None:
        self.kin = Kinematics()
        self.traj = TrajectoryGenerator(TWIN_CFG.trajectory)
        self.sup = Supervisor(TWIN_CFG.safety, DT, follower_acceleration=self.traj.follower.ddq_max,
                              tcp_position=lambda q: self.kin.fk(q, "tcp")[:3, 3])
        self.sup.scan.start()
        if state is ScanState.SCANNING:
            self.sup.scan.approached()
            self.sup.set_workspace(workspace)
        self.setpoint = _LeashedSetpoint(self.kin, TWIN_CFG.safety.tcp, DT, TWIN_CFG.control.ik_damping,
                                         TWIN_CFG.control.ik_max_step, TWIN_CFG.trajectory.position_margin)
        self.now, self.q_meas = 0, READY_Q.copy()
        self.decisions: list = []
        self.speeds: list[tuple[float, float]] = []   # proposals' TCP (m/s, rad/s)
        self.tick(None)

    def tick(self, target) -> None:
        """One control tick toward ``target(q_cmd) -> q_target`` (None: seed)."""
        self.now += 10_000_000
        proposed = None
        if target is not None:
            s = self.traj.step(target(self.traj.state.q))
            tw = self.kin.jacobian(s.q, "tcp") @ s.dq
            self.speeds.append((float(np.linalg.norm(tw[:3])), float(np.linalg.norm(tw[3:]))))
            proposed = ProposedCommand(s.q, s.dq, s.ddq, self.kin.fk(s.q, "tcp")[:3, 3], tw)
        d = self.sup.on_tick(TickInputs(self.now, self.now, self.q_meas, np.zeros(7), self.now,
                                        ALIVE, proposed=proposed))
        if d.resync_follower:
            self.traj.follower.reset(d.command.q, d.command.dq, d.command.ddq)
            self.setpoint.reset()
        self.q_meas = d.command.q.copy()
        self.decisions.append(d)

    def held(self) -> list:
        return [d.reasons for d in self.decisions[1:] if d.reaction is not Reaction.PASS]


ALIVE = {"fr3_driver": True, "scanner_driver": True}


def test_approach_joint_move_keeps_the_tcp_caps_in_lockstep():
    """The twin's approach move (ready pose → above the start pose) in joint space: every
    proposal passes the supervisor (TCP caps included) and it arrives."""
    rig = Lockstep(ScanState.APPROACH)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (np.asarray(TWIN_CFG.workspace.centre) + np.asarray(TWIN_CFG.control.start_offset)
                + [0.0, 0.0, TWIN_CFG.control.approach_height])
    res = rig.kin.solve_ik(np.asarray(TWIN_CFG.control.seed_q), T, max_iters=500)
    assert res.ok
    for _ in range(1000):
        rig.tick(lambda q: rig.setpoint.joint(q, res.q))
    assert not rig.held(), rig.held()[:3]
    v = np.array(rig.speeds)
    tcp = TWIN_CFG.safety.tcp
    assert v[:, 0].max() <= tcp.speed_max and v[:, 1].max() <= tcp.angular_speed_max
    assert v[:, 0].max() > 0.5 * tcp.setpoint_speed_fraction * tcp.speed_max   # not crawling
    assert np.abs(rig.traj.state.q - res.q).max() < 2e-3 and rig.traj.follower.at_rest(1e-4)


def test_scan_moves_to_box_corners_without_holds_in_lockstep():
    """Targets on corners of the workspace box, one after another (what the untrained policy
    does): no TCP-speed hold, no workspace rejection, and each corner is reached."""
    T0 = Kinematics().fk(READY_Q, "tcp")
    centre = T0[:3, 3] - np.array([0.0, 0.0, 0.02])
    rig = Lockstep(ScanState.SCANNING, WorkspaceFrame(centre))
    half = np.asarray(TWIN_CFG.safety.workspace.half_extents)
    for corner in ([1, 1, 1], [-1, 1, 1], [-1, -1, -1]):
        T = T0.copy()
        T[:3, 3] = centre + half * np.asarray(corner)
        for _ in range(350):
            rig.tick(lambda q: rig.setpoint.cartesian(q, T))
        assert np.linalg.norm(rig.kin.fk(rig.traj.state.q, "tcp")[:3, 3] - T[:3, 3]) < 1e-3
    assert not rig.held(), rig.held()[:3]
    assert np.array(rig.speeds)[:, 0].max() <= TWIN_CFG.safety.tcp.speed_max


def test_setpoint_waits_for_a_command_that_does_not_follow():
    """Leash: while the command stands still the setpoint stops within the leash of it, so the
    IK target stays near the command instead of running off along the line."""
    kin = Kinematics()
    tcp = TWIN_CFG.safety.tcp
    sp = _LeashedSetpoint(kin, tcp, DT, TWIN_CFG.control.ik_damping, TWIN_CFG.control.ik_max_step,
                          TWIN_CFG.trajectory.position_margin)
    T_goal = kin.fk(READY_Q, "tcp")
    T_goal[:3, 3] += [0.1, 0.0, 0.0]
    leash = tcp.setpoint_leash_ticks * tcp.setpoint_speed_fraction * tcp.speed_max * DT
    p_cmd = kin.fk(READY_Q, "tcp")[:3, 3]
    ahead = [float(np.linalg.norm(kin.fk(sp.cartesian(READY_Q, T_goal), "tcp")[:3, 3] - p_cmd))
             for _ in range(200)]
    assert max(ahead) <= leash + tcp.setpoint_speed_fraction * tcp.speed_max * DT + 1e-4
    assert ahead[-1] == pytest.approx(ahead[-2])   # waiting, not creeping


def test_retract_reaches_its_goal_with_two_wrist_joints_at_their_margins_in_lockstep():
    """The arm the soak left in RETRACT: joints 6 and 7 at the follower's 0.06 rad margin. The
    retract's IK fixes them and moves the TCP up with the others (position first): it arrives,
    inside the TCP caps and without a hold. A plain DLS step stopped 6 mm short of it."""
    rig = Lockstep(ScanState.APPROACH)
    rig.sup.scan.approached()
    rig.sup.scan.finished("horizon")
    rig.sup.scan.retract()
    q0 = np.array([0.43743, 1.22619, -0.60358, -0.47075, -0.05373, 0.6045, -2.9559])  # recorded
    rig.q_meas = q0.copy()
    rig.traj.follower.reset(q0, np.zeros(7), np.zeros(7))
    rig.sup._last = None
    rig.tick(None)
    T = rig.kin.fk(q0, "tcp")
    T[:3, 3] += [0.0, 0.0, 0.02]
    for _ in range(800):
        rig.tick(lambda q: rig.setpoint.cartesian(q, T, retract=True))
    assert np.linalg.norm(rig.kin.fk(rig.traj.state.q, "tcp")[:3, 3] - T[:3, 3]) < TWIN_CFG.control.reach_pos_tol
    assert not rig.held(), rig.held()[:3]
    assert np.array(rig.speeds)[:, 0].max() <= TWIN_CFG.safety.tcp.speed_max
