"""Timing of the runtime service during a twin scan: the 100 Hz control loop beside perception.

    .venv/bin/python benchmarks/bench_service.py                      # 60 s of scanning
    .venv/bin/python benchmarks/bench_service.py --duration 20 --realtime-priority 0

Runs ``oralscan-runtime --robot twin --once`` (a child process, exactly the shipped command) with
an unbounded horizon, lets it scan for ``--duration`` seconds after the scan started, stops the
scan through the ``scan/stop`` query, and prints the timing report from its
``runtime_summary.json``: control-tick lateness (release → start) and its OS/GIL wake-up share,
period jitter, tick cost, overruns and ticks later than 2 ms, the perception-policy step and the
depth-frame-to-command latency (median, p95, p99). Beside the tick lateness it prints the host's
floor, measured while the scan runs: ``host_jitter.py``, a bare 100 Hz sleeper in its own process
at the same scheduling priority, which no periodic loop on this host can beat. The numbers cover the whole run (approach,
scan, retract). The paper reports none of these (it runs in simulation lockstep), so no figure is
printed beside them. The host's load average is printed too: on a shared machine, compare runs
made at similar load. The joint-state staleness limits are twin.toml's 0.2 / 0.5 s (a shared host
pauses the twin's joint states for over 100 ms at times).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from oralscan.drivers import bus, protocol
from oralscan.drivers.protocol import Keys
from oralscan.runtime.cli import free_port
from oralscan.runtime.runtime_config import CONFIG_DIR


def _config(root: Path, priority: int | None) -> Path:
    text = (CONFIG_DIR / "twin.toml").read_text()
    text = text.replace("horizon = 150", "horizon = 100000\nfar_patience = 10000")
    if priority is not None:
        text = re.sub(r"^realtime_priority = \d+", f"realtime_priority = {priority}", text, flags=re.M)
    path = root / "bench.toml"
    path.write_text(text)
    return path


def _priority(cfg: Path) -> int:
    """The ``[control].realtime_priority`` of the benchmark's config (the probe runs at it too)."""
    m = re.search(r"^realtime_priority\s*=\s*(\d+)", cfg.read_text(), flags=re.M)
    return int(m.group(1)) if m else 0


def _status(session, keys: Keys) -> int | None:
    try:
        replies = bus.request(session, keys.status_query, protocol.RUNTIME_STATUS, timeout_s=2.0)
    except protocol.ProtocolError:
        return None
    return int(replies[0].state) if replies else None


def _drive(proc: subprocess.Popen, port: int, keys: Keys, duration: float, priority: int) -> dict | None:
    """Wait for the scan to start, let it run ``duration`` s beside the host-jitter probe
    (``host_jitter.py`` at ``priority``, a process of its own), then stop it (scan/stop).
    Returns the probe's result (None if the scan never started)."""
    probe = None
    with bus.open_session(connect=[bus.endpoint(port)]) as session:  # peer: retries until it listens
        deadline = time.monotonic() + 180.0
        while _status(session, keys) != 2 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.5)
        if proc.poll() is None:
            probe = subprocess.Popen([sys.executable, str(Path(__file__).with_name("host_jitter.py")),
                                      "--duration", str(duration), "--priority", str(priority), "--json"],
                                     stdout=subprocess.PIPE, text=True)
        started = time.monotonic()
        while proc.poll() is None and time.monotonic() - started < duration:
            time.sleep(0.5)
        if proc.poll() is None:
            bus.request(session, keys.scan_stop, protocol.RUNTIME_STATUS, timeout_s=5.0)
    if probe is None:
        return None
    out, _ = probe.communicate(timeout=duration + 30)
    return json.loads(out) if probe.returncode == 0 else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of scanning (default 60)")
    ap.add_argument("--realtime-priority", type=int, default=None,
                    help="override [control].realtime_priority (default: the shipped twin.toml)")
    args = ap.parse_args(argv)
    root = Path(tempfile.mkdtemp(prefix="oralscan-bench-service-"))
    cfg = _config(root, args.realtime_priority)
    port = free_port()
    keys = Keys()
    load0 = os.getloadavg()
    proc = subprocess.Popen([sys.executable, "-m", "oralscan.runtime.cli", "--robot", "twin", "--once",
                             "--config", str(cfg), "--runs", str(root), "--listen", bus.endpoint(port),
                             "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        host = _drive(proc, port, keys, args.duration, _priority(cfg))
    except BaseException:
        proc.terminate()  # the runtime stops its twin on SIGTERM
        proc.wait(timeout=60)
        raise
    out, _ = proc.communicate(timeout=120)
    load1 = os.getloadavg()
    summaries = list(root.glob("*/runtime_summary.json"))
    if not summaries:
        print(out)
        print("bench_service: the run left no runtime_summary.json", file=sys.stderr)
        return 1
    s = json.loads(summaries[0].read_text())
    c = s["control"]

    def row(name: str, d: dict, unit: str = "ms") -> str:
        return (f"  {name:<28} median {d['p50_ms']:8.3f}  p95 {d['p95_ms']:8.3f}  p99 {d['p99_ms']:8.3f}  "
                f"max {d['max_ms']:8.3f} {unit}")
    print(f"twin scan: {s['termination']} after {s['steps']} decisions, scanning {args.duration:.0f} s "
          f"(exit {proc.returncode}); load average {load0[0]:.1f} -> {load1[0]:.1f} on {os.cpu_count()} CPUs; "
          f"SCHED_FIFO: {'refused: ' + s['priority_error'] if s.get('priority_error') else 'as configured'}")
    print(f"control loop 100 Hz: {c['ticks']} ticks, overruns {c['overruns']}, "
          f"ticks later than 2 ms {c['late_over_2ms']}")
    print(row("tick lateness", c["lateness"]))
    if host is not None:
        print(row("host floor: bare sleeper", host["lateness"]) +
              f"  (later than 2 ms: {host['late_over_2ms']} of {host['wakeups']}; during the scan, own process)")
    print(row("  of which timer wake-up", c["wake"]))
    print(row("period jitter |dT - 10 ms|", c["jitter"]))
    print(row("tick cost", c["duration"]))
    if "cpu" in c:
        print(row("  of which CPU (thread time)", c["cpu"]))
    print(row("perception-policy step", s["perception"]["step"]))
    if "step_cpu" in s["perception"]:
        print(row("  of which CPU (thread time)", s["perception"]["step_cpu"]))
    print(row("depth frame -> command", s["latency"]["frame_to_command"]))
    if s["faults"]:
        print("faults: " + "; ".join(s["faults"]))
    print(f"run folder: {summaries[0].parent}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
