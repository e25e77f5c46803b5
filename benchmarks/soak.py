"""Soak run: the runtime scanning the twin continuously, with memory, CPU, jitter and faults over time.

    .venv/bin/python benchmarks/soak.py --minutes 30            # the full soak (issue 9, item 5)
    .venv/bin/python benchmarks/soak.py --minutes 3 --out soak.json

Processes (loopback, multicast scouting off): a Zenoh router in this process (port ``--port``);
the twin (``python -m oralscan.sim_twin.node``, a peer connected to it, at SCHED_FIFO 10 when
allowed, as the FR3 driver unit runs); the runtime (``oralscan-runtime --robot fr3`` in serve
mode, a client of the router; control tick at SCHED_FIFO 20). This script starts a scan with the
``scan/start`` query, waits for it to end (done → retract → idle), resets after a fault
(``reset`` query) and starts the next, until the time is up; then SIGTERM. A fault whose reset
stays refused for ``UNSTICK_S`` (the scanner left in contact with the jaw: the runtime rightly
refuses to move while contact persists, and an operator would guide it off by hand) asks the
twin to ``mute_contacts`` for a few seconds, so the next reset is accepted and the runtime
retracts; those are counted (``contact_releases``), and one twin process lives the whole run.
Only if the fault still stays for ``STUCK_S`` is the twin restarted at its ready pose (counted;
the twin's RSS slope then spans its processes, see :func:`_verdict`).

Every ``--every`` seconds it prints one line: scans finished, faults (by rule), RSS (at the report
and the window's floor) and CPU of
the runtime and the twin, the jitter of the runtime's ``joint_command`` stream as it arrives on the
bus (inter-arrival time minus the 10 ms period: median, p99, max), and the runtime's own counters
from its status (control overruns, rejected messages, dropped depth frames). At the end: the RSS
slopes over the run after warm-up (MB per hour) of the RSS at each report and of its floor (the
lowest RSS in the report's window); "no growth" when the floor slope is at most 5 MB/h (a
restarted twin's processes share one slope, see :func:`_verdict`) and the
runtime's final ``runtime_summary.json`` control timing.

The joint-state staleness limits are twin.toml's 0.2 / 0.5 s (on a shared or virtualised host
the twin's joint states pause for over 100 ms at times, and every such pause would fault the
scan); ``--shipped-staleness`` uses the FR3's 30 / 100 ms instead.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from oralscan.drivers import bus, protocol
from oralscan.drivers.protocol import Keys, ProtocolError
from oralscan.runtime.runtime_config import CONFIG_DIR
from oralscan.sim_twin.node import inject_key

STATES = {0: "idle", 1: "approach", 2: "scanning", 3: "done", 4: "fault", 5: "retract"}
NS = "oralscan"
PERIOD_S = 0.01
GROWTH_LIMIT_MB_PER_H = 5.0   # the soak goal (issue 21): RSS floor slope after warm-up
UNSTICK_S = 10.0        # s in FAULT with every reset refused before the twin mutes its contacts
STUCK_S = 60.0          # s in FAULT with every reset refused before the twin is restarted
PROCESS_WARMUP_S = 120.0  # s of a restarted twin's samples left out of its RSS slope


def _proc_sample(pid: int) -> tuple[float, float]:
    """(RSS MB, CPU seconds so far) of a process from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    cpu = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    with open(f"/proc/{pid}/status") as f:
        rss = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024.0
    return rss, cpu


class Observer:
    """Status, safety events and command arrivals of the runtime (Zenoh callbacks only append)."""

    def __init__(self, session, keys: Keys) -> None:
        self.lock = threading.Lock()
        self.status = None
        self.faults: collections.Counter[str] = collections.Counter()
        self.arrivals: list[int] = []
        self._subs = [
            bus.subscribe(session, keys.status, protocol.RUNTIME_STATUS, self._on_status),
            bus.subscribe(session, keys.safety_event, protocol.SAFETY_EVENT, self._on_event),
            bus.subscribe(session, keys.joint_command, protocol.JOINT_STATE, self._on_command),
        ]

    def _on_status(self, r: bus.Received) -> None:
        try:
            m = r.decode()
        except ProtocolError:
            return
        with self.lock:
            self.status = m

    def _on_event(self, r: bus.Received) -> None:
        try:
            m = r.decode()
        except ProtocolError:
            return
        if int(m.reaction) >= 2:
            with self.lock:
                self.faults[m.rule_name] += 1

    def _on_command(self, r: bus.Received) -> None:
        with self.lock:
            self.arrivals.append(r.recv_ns)

    def take_arrivals(self) -> list[int]:
        with self.lock:
            out, self.arrivals = self.arrivals, self.arrivals[-1:]
        return out

    def state(self) -> str | None:
        with self.lock:
            return None if self.status is None else STATES.get(int(self.status.state))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def _terminate(proc: subprocess.Popen, timeout_s: float) -> None:
    """SIGTERM (a clean stop: the runtime finalizes its recording), SIGKILL after ``timeout_s``."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _die_with_parent() -> None:
    """In a child before exec: SIGTERM when this script dies, so no twin or runtime is orphaned
    on the router's port (Linux PR_SET_PDEATHSIG)."""
    import ctypes
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)


def _config(path: Path, endpoint: str, horizon: int, shipped_staleness: bool) -> Path:
    text = (CONFIG_DIR / "twin.toml").read_text()
    start = text.index("[bus]")
    end = text.index("\n[", start + 1)
    text = (text[:start] + f'[bus]\nnamespace = "{NS}"\nmode = "client"\nlisten = []\nconnect = ["{endpoint}"]\n'
            + text[end:])
    if re.search(r"^realtime_priority\s*=", text, flags=re.M):
        text = re.sub(r"^realtime_priority\s*=.*$", "realtime_priority = 20", text, count=1, flags=re.M)
    else:
        text = text.replace("[control]\n", "[control]\nrealtime_priority = 20\n", 1)
    text = text.replace("[session]\nhorizon = 150", f"[session]\nhorizon = {horizon}")
    if shipped_staleness:  # the FR3's limits instead of twin.toml's 0.2 / 0.5 s
        text = re.sub(r"^joint_state_hold_s\s*=.*$", "joint_state_hold_s = 0.03", text, flags=re.M)
        text = re.sub(r"^joint_state_fault_s\s*=.*$", "joint_state_fault_s = 0.1", text, flags=re.M)
    path.write_text(text)
    return path


def _query(session, key: str) -> str:
    try:
        replies = bus.request(session, key, protocol.RUNTIME_STATUS, protocol.make(protocol.STRING, data="{}"),
                              timeout_s=3.0)
    except ProtocolError as exc:
        return f"error: {exc}"
    return STATES.get(int(replies[0].state), "?") if replies else "no reply"


def _jitter_ms(arrivals: list[int]) -> tuple[float, float, float]:
    if len(arrivals) < 3:
        return float("nan"), float("nan"), float("nan")
    d = np.abs(np.diff(np.asarray(arrivals, dtype=np.int64)) * 1e-9 - PERIOD_S) * 1e3
    return float(np.median(d)), float(np.percentile(d, 99)), float(d.max())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=30.0, help="how long to scan (default 30)")
    p.add_argument("--every", type=float, default=10.0, help="seconds between report lines")
    p.add_argument("--port", type=int, default=7590, help="router port on 127.0.0.1")
    p.add_argument("--horizon", type=int, default=150, help="decisions per scan")
    p.add_argument("--runs", type=Path, default=None, help="run folders (default: a temporary folder)")
    p.add_argument("--out", type=Path, default=None, help="write the samples and the verdict as JSON")
    p.add_argument("--shipped-staleness", action="store_true",
                   help="the FR3's joint-state limits (30 / 100 ms) instead of twin.toml's 0.2 / 0.5 s")
    args = p.parse_args()

    work = Path(tempfile.mkdtemp(prefix="oralscan_soak_"))
    runs = args.runs or work / "runs"
    endpoint = bus.endpoint(args.port)
    keys = Keys(NS)
    hub = bus.open_session(listen=[endpoint], mode="router")
    twin_cmd = [sys.executable, "-m", "oralscan.sim_twin.node", "--connect", endpoint, "--namespace", NS]
    if os.geteuid() == 0:
        twin_cmd = ["chrt", "-f", "10", *twin_cmd]
    logs = [open(work / "twin.log", "w"), open(work / "runtime.log", "w")]
    watcher = bus.LivelinessWatcher(hub, keys)

    def start_twin() -> subprocess.Popen | None:
        proc = subprocess.Popen(twin_cmd, stdout=logs[0], stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                preexec_fn=_die_with_parent)
        if watcher.wait("fr3_driver", timeout_s=90) and watcher.wait("scanner_driver", timeout_s=90):
            return proc
        print("the twin did not come up", file=sys.stderr)
        proc.kill()
        return None

    twin = start_twin()
    if twin is None:
        return 2
    time.sleep(3.0)  # the twin's first seconds have long pauses
    runtime = subprocess.Popen(
        [str(Path(sys.executable).parent / "oralscan-runtime"), "--robot", "fr3", "--config",
         str(_config(work / "runtime.toml", endpoint, args.horizon, args.shipped_staleness)), "--runs", str(runs), "--quiet",
         "--insecure-open-bus"],  # the twin on loopback: an open bus
        stdout=logs[1], stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent)
    obs = Observer(hub, keys)
    watcher.wait("runtime", timeout_s=60)
    time.sleep(1.0)

    samples = []
    scans = 0      # scans that ended (finished or faulted and reset)
    resets = 0
    twin_restarts = 0
    contact_releases = 0  # mute_contacts asked of the twin (a stuck contact fault)
    t_unstick = 0.0
    t_start = time.monotonic()
    t_end = t_start + args.minutes * 60.0
    next_report = t_start + args.every
    cpu0 = {"runtime": _proc_sample(runtime.pid)[1], "twin": _proc_sample(twin.pid)[1]}
    last_cpu, last_t = dict(cpu0), time.monotonic()
    phase, t_phase, t_reset, t_fault = "start", time.monotonic(), 0.0, None
    print(f"soak: {args.minutes} min, runs in {runs}, logs in {work}")
    print(" t_s      state scans faults  rt_RSS_MB twin_RSS_MB rt_floor twin_floor rt_CPU% twin_CPU%  jit_p50 jit_p99 "
          "jit_max_ms  overruns rejected depth_dropped")
    floor = {"runtime": math.inf, "twin": math.inf}   # MB, lowest RSS seen since the last report
    try:
        while time.monotonic() < t_end and runtime.poll() is None:
            state = obs.state()
            if phase == "start":
                if state in (None, "idle") and _query(hub, keys.scan_start) == "idle":
                    phase, t_phase = "wait_busy", time.monotonic()
            elif phase == "wait_busy":
                if state not in (None, "idle"):
                    phase = "busy"
                elif time.monotonic() - t_phase > 10.0:
                    phase = "start"          # the start was refused or lost: ask again
            t_fault = (t_fault or time.monotonic()) if state == "fault" else None
            if t_fault is not None and time.monotonic() - max(t_fault, t_unstick) > UNSTICK_S:
                # resets refused all along: the scanner stays in contact with the jaw. An operator
                # would guide it off by hand; the twin stops reporting the contact for a moment,
                # the next reset is accepted and the runtime retracts
                t_unstick = time.monotonic()
                try:
                    bus.request(hub, inject_key(NS), protocol.STRING,
                                protocol.make(protocol.STRING, data="mute_contacts"), timeout_s=3.0)
                    contact_releases += 1
                except ProtocolError as exc:
                    print(f"mute_contacts failed: {exc}", file=sys.stderr)
            if t_fault is not None and time.monotonic() - t_fault > STUCK_S:
                # resets refused all along (the scanner stays in contact with the jaw): the
                # operator would free it by hand; here a fresh twin starts at the ready pose
                _terminate(twin, 30.0)
                twin = start_twin()
                if twin is None:
                    break
                twin_restarts += 1
                last_cpu["twin"] = 0.0  # a new process: its CPU time counts from zero
                floor["twin"] = math.inf
                t_fault = time.monotonic()
            if state == "fault" and time.monotonic() - t_reset > 2.0:
                time.sleep(1.0)                   # let the brake finish, then acknowledge
                t_reset = time.monotonic()
                if not _query(hub, keys.reset).startswith(("error", "no reply")):
                    resets += 1
                    phase = "recovering"
            elif state == "idle" and phase in ("busy", "recovering"):
                scans += 1
                phase = "start"
            for name, proc in (("runtime", runtime), ("twin", twin)):
                floor[name] = min(floor[name], _proc_sample(proc.pid)[0])
            now = time.monotonic()
            if now >= next_report:
                next_report += args.every
                rss = {"runtime": _proc_sample(runtime.pid)[0], "twin": _proc_sample(twin.pid)[0]}
                low = {k: min(v, rss[k]) for k, v in floor.items()}
                floor = {"runtime": math.inf, "twin": math.inf}
                cpu = {"runtime": _proc_sample(runtime.pid)[1], "twin": _proc_sample(twin.pid)[1]}
                pct = {k: 100.0 * (cpu[k] - last_cpu[k]) / (now - last_t) for k in cpu}
                last_cpu, last_t = cpu, now
                j = _jitter_ms(obs.take_arrivals())
                st = obs.status
                with obs.lock:
                    faults = dict(obs.faults)
                s = {"t_s": now - t_start, "state": state, "scans": scans, "resets": resets,
                     "twin_restarts": twin_restarts, "contact_releases": contact_releases, "faults": faults,
                     "rss_mb": rss, "rss_floor_mb": low, "cpu_pct": pct, "jitter_ms": {"p50": j[0], "p99": j[1], "max": j[2]},
                     "overruns": int(st.control_overruns) if st else None,
                     "messages_rejected": int(st.messages_rejected) if st else None,
                     "depth_frames_dropped": int(st.depth_frames_dropped) if st else None}
                samples.append(s)
                print(f"{s['t_s']:5.0f} {str(state):>9} {scans:5d} {sum(faults.values()):6d}  {rss['runtime']:9.1f} "
                      f"{rss['twin']:11.1f} {low['runtime']:8.1f} {low['twin']:10.1f} {pct['runtime']:7.1f} {pct['twin']:9.1f}  {j[0]:7.2f} {j[1]:7.2f} "
                      f"{j[2]:10.2f}  {s['overruns']} {s['messages_rejected']} {s['depth_frames_dropped']}",
                      flush=True)
            time.sleep(0.2)
    finally:
        _terminate(runtime, 30.0)
        obs.close()
        watcher.close()
        if twin is not None:
            _terminate(twin, 15.0)
        hub.close()
        for f in logs:
            f.close()

    verdict = _verdict(samples)
    summaries = sorted(runs.glob("*/runtime_summary.json"))
    control = json.loads(summaries[-1].read_text().replace("NaN", "null")).get("control", {}) if summaries else {}
    print(f"\nscans finished {scans}, resets {resets}, contact releases {contact_releases}, "
          f"twin restarts {twin_restarts}, "
          f"faults by rule {samples[-1]['faults'] if samples else {}}")
    for name, v in verdict.items():
        print(f"{name}: RSS {v['first_mb']:.1f} → {v['last_mb']:.1f} MB, slope {v['slope_mb_per_h']:+.1f} MB/h, "
              f"floor slope {v['floor_slope_mb_per_h']:+.1f} MB/h over {v['processes']} process(es) → {v['growth']} "
              f"(goal: floor ≤ {GROWTH_LIMIT_MB_PER_H:g} MB/h)")
    if control:
        lat = control.get("lateness", {})
        print(f"runtime control: {control.get('ticks')} ticks, overruns {control.get('overruns')}, lateness "
              f"p50/p99/max {lat.get('p50_ms')}/{lat.get('p99_ms')}/{lat.get('max_ms')} ms")
    if args.out is not None:
        args.out.write_text(json.dumps({"samples": samples, "verdict": verdict, "control": control,
                                        "scans": scans, "resets": resets, "twin_restarts": twin_restarts,
                                        "contact_releases": contact_releases},
                                       indent=2))
    return 0


def _slope(groups: list[list[dict]], name: str, key: str) -> float:
    """MB/h: the one least-squares slope of ``key`` (``rss_mb`` / ``rss_floor_mb``) over the
    groups (each with its own level: time and RSS centred per group)."""
    dt, dr = [], []
    for g in groups:
        t = np.array([s["t_s"] for s in g]) / 3600.0
        rss = np.array([s[key][name] for s in g])
        dt.append(t - t.mean())
        dr.append(rss - rss.mean())
    dt, dr = np.concatenate(dt), np.concatenate(dr)
    return float(dt @ dr / (dt @ dt))


def _verdict(samples: list[dict]) -> dict[str, dict]:
    """RSS slopes per process after the first 20 % of the run (warm-up).

    Two slopes: of the RSS sampled at each report, and of its floor (the lowest RSS of the
    report's window, read every loop pass, ~5 Hz). A process whose transient working set swings
    by tens of MB (the twin: depth frames, coverage, the renderer; freed memory handed back by
    its periodic trim) has a report-time RSS that scatters by that much, while what it *retains*
    shows in the floor; the verdict ("no growth" when the floor slope ≤ GROWTH_LIMIT_MB_PER_H)
    is on the floor.

    A restarted twin is a new process, which warms up again (MuJoCo, the renderer, the jaw):
    its slope is the one common slope of every twin process (each with its own level), each
    without its first :data:`PROCESS_WARMUP_S`, over the processes with at least 4 samples left."""
    out = {}
    if len(samples) < 4:
        return out
    keep = samples[len(samples) // 5:]
    for name in ("runtime", "twin"):
        groups: dict[int, list[dict]] = collections.defaultdict(list)
        for s in keep:
            groups[s["twin_restarts"] if name == "twin" else 0].append(s)
        if name == "twin":
            starts = {}
            for s in samples:
                starts.setdefault(s["twin_restarts"], s["t_s"])
            groups = {k: [s for s in g if s["t_s"] >= starts[k] + PROCESS_WARMUP_S] for k, g in groups.items()}
        used = [g for g in groups.values() if len(g) >= 4]
        if not used:
            continue
        floor = _slope(used, name, "rss_floor_mb")
        out[name] = {"first_mb": float(samples[0]["rss_mb"][name]), "last_mb": float(samples[-1]["rss_mb"][name]),
                     "slope_mb_per_h": _slope(used, name, "rss_mb"), "floor_slope_mb_per_h": floor,
                     "processes": len(used),
                     "growth": "no growth" if floor <= GROWTH_LIMIT_MB_PER_H else "GROWS"}
    return out


if __name__ == "__main__":
    sys.exit(main())
