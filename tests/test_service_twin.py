"""Integration: ``oralscan-runtime --robot twin --once`` against the twin over real Zenoh loopback.

One scan (``--horizon 10``) is run per test session (:func:`twin_scan`, shared with
``test_replay.py``). The test's own Zenoh session listens on a free loopback port that the
runtime connects to, and records every ``joint_command`` the runtime sends.

Staleness thresholds: this 2-core host is shared and overloaded (load 6–10 while these tests were
written); the twin's joint states then pause for up to ~130 ms now and then. The scan here uses
``joint_state_hold_s = 0.2`` / ``joint_state_fault_s = 0.5`` so that an overloaded host does not
end it with a (correct) stale-joint-state fault; ``test_service_faults.py`` injects that fault.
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

from oralscan.drivers import bus, protocol
from oralscan.drivers.fr3.limits import DDDQ_MAX, DDQ_MAX, Q_MAX, Q_MIN, velocity_limits
from oralscan.drivers.protocol import Keys
from oralscan.runtime.cli import free_port
from oralscan.runtime.recorder import read_messages
from oralscan.runtime.runtime_config import CONFIG_DIR

HORIZON = 10
DT = 0.01
RELAXED_STALENESS = "[safety.staleness]\njoint_state_hold_s = 0.2\njoint_state_fault_s = 0.5\n"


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


@functools.lru_cache(maxsize=1)
def twin_scan() -> TwinScan:
    """Run the scan once per test process (``test_replay.py`` reuses it)."""
    root = Path(tempfile.mkdtemp(prefix="oralscan-twin-scan-"))
    cfg = root / "twin.toml"
    cfg.write_text((CONFIG_DIR / "twin.toml").read_text() + "\n" + RELAXED_STALENESS)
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
        proc = subprocess.run(
            [sys.executable, "-m", "oralscan.runtime.cli", "--robot", "twin", "--once", "--horizon",
             str(HORIZON), "--config", str(cfg), "--runs", str(root), "--connect", bus.endpoint(port),
             "--quiet"],
            capture_output=True, text=True, timeout=240, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        time.sleep(0.2)
        sub.undeclare()
    run_dirs = [p for p in root.iterdir() if p.is_dir()]
    assert len(run_dirs) == 1, (proc.stdout, proc.stderr)
    with lock:
        live = tuple(commands)
    return TwinScan(proc.returncode, proc.stdout + proc.stderr, run_dirs[0], live)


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
                "/oralscan/runtime/safety_event", "/oralscan/runtime/cloud", "/oralscan/tf",
                "/oralscan/runtime/scan/start"}
    assert expected <= set(topics), sorted(expected - set(topics))
    assert topics["/oralscan/runtime/policy_step"] == json.loads(
        (scan.run_dir / "runtime_summary.json").read_text())["steps"]
    assert out_of_order == 0


def test_timing_report_present():
    """The timing report of the same run (numbers printed, never asserted: wall-clock)."""
    scan = twin_scan()
    s = json.loads((scan.run_dir / "runtime_summary.json").read_text())
    c = s["control"]
    for key in ("ticks", "overruns", "late_over_2ms", "lateness", "wake", "duration", "jitter"):
        assert key in c
    assert c["ticks"] > 100
    for key in ("p50_ms", "p99_ms", "max_ms"):
        assert np.isfinite(c["lateness"][key]) and np.isfinite(c["jitter"][key])
    assert s["perception"]["step"]["n"] == s["steps"]
    assert s["latency"]["frame_to_command"]["n"] >= 1
    print(f"\ntiming (this host, load {os.getloadavg()[0]:.1f}): ticks {c['ticks']}, overruns "
          f"{c['overruns']}, late>2ms {c['late_over_2ms']}, lateness p50/p99 {c['lateness']['p50_ms']:.3f}/"
          f"{c['lateness']['p99_ms']:.3f} ms, jitter p50/p99 {c['jitter']['p50_ms']:.3f}/"
          f"{c['jitter']['p99_ms']:.3f} ms, perception p95 {s['perception']['step']['p95_ms']:.2f} ms, "
          f"frame-to-command p50 {s['latency']['frame_to_command']['p50_ms']:.1f} ms")
