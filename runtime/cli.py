"""``oralscan-runtime``: run the scanning runtime against the real FR3 or the MuJoCo twin.

    oralscan-runtime --robot twin --once            # scan a generated jaw in the twin, then exit
    oralscan-runtime --robot fr3 --config /etc/oralscan/lab.toml   # serve (systemd)

``--robot fr3`` needs a hardened bus (``[security]`` in the config or ``--security FILE``:
mutual TLS through ``oralscan-router``, docs/security.md) and refuses an open one unless given
``--insecure-open-bus``. ``--robot twin`` may run open on its private loopback port.

``--robot twin`` starts the twin (``oralscan-twin``: MuJoCo arm + simulated scanner behind the
same drivers and messages as the hardware) as a child process on a private loopback endpoint,
so the main job needs no other setup. Each run writes ``<recording.dir>/<UTC time>/``: the MCAP
recording, ``runtime_summary.json`` (timing, counters, faults) and, in twin mode, the twin's
``metrics.json`` and pictures.

Exit status: 0 when the scan ended (success, horizon, far or stopped) or the service was stopped,
1 when it ended in a fault (or the drivers never came up), 2 on bad configuration, policy or
calibration files (the message names the file) or a bus that cannot be opened (a ``--listen``
port already taken: one line naming the endpoint; the twin child is stopped). The twin child
ends with the runtime however the runtime ends, SIGKILL included (``--parent-pid``).

Real-time: with ``[control] realtime_priority = N`` every thread of the runtime runs under
SCHED_FIFO — the event loop, the tick's timer thread and Zenoh's threads at N, the perception worker
and the recorder at N − 1 (all of them hold the GIL at times, so none may be preempted by other
programs while it does) — and so does the twin's 1 kHz arm thread; onnxruntime's own threads
(created with the policy, before) stay normal. Where the OS refuses, the run goes on with normal
scheduling and ``runtime_summary.json`` says why.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

from oralscan.drivers import bus
from oralscan.drivers.allocator import bound_heap
from oralscan.drivers.config import ConfigError
from oralscan.drivers.protocol import Keys
from oralscan.drivers.secure_bus import BusPlan, add_security_arguments, load_security_file, plan_bus
from oralscan.drivers.fr3.description import T_flange_scanner as nominal_T_flange_scanner
from oralscan.runtime.handeye_file import CalibrationError, load_checked_calibration
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.policy import OnnxPolicy, PolicyError
from oralscan.runtime.runtime_config import CONFIG_DIR, RuntimeConfig, default_policy_path, load_runtime_config
from oralscan.drivers.sd_notify import Notifier
from oralscan.runtime.service import RuntimeService, RunSummary
from oralscan.runtime.state_machine import ScanState
from oralscan.runtime.ticker import set_realtime_priority
from oralscan.drivers.cli_common import finish_parser

__all__ = ["main", "free_port"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now (for the twin's private endpoint)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="oralscan-runtime", description=__doc__.split("\n\n")[0])
    p.add_argument("--robot", choices=("twin", "fr3"), required=True,
                   help="twin: start the MuJoCo twin as a child process; fr3: use the real drivers")
    p.add_argument("--config", type=Path, default=None,
                   help="runtime TOML (default: the shipped configs/<robot>.toml)")
    p.add_argument("--once", action="store_true", help="run one scan, then exit")
    p.add_argument("--policy", type=Path, default=None, help="ONNX policy file (overrides [policy].path)")
    p.add_argument("--jaw", default="held-out:0",
                   help="twin only: the jaw to scan: held-out:N, train:N, seed:N or a Teeth3DS .obj file")
    p.add_argument("--arch", choices=("lower", "upper"), default="lower", help="twin only: which arch")
    p.add_argument("--runs", type=Path, default=None, help="run folders go here (overrides [recording].dir)")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable; overrides [bus].listen, and the private "
                        "free port of twin mode)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable; overrides [bus].connect)")
    p.add_argument("--horizon", type=int, default=None, help="override [session].horizon (decisions)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    add_security_arguments(p, real_arm=True)
    p.add_argument("--twin-security", type=Path, default=None, metavar="FILE",
                   help="twin only, hardened bus: the twin child's own [security] file (role twin)")
    return finish_parser(p)


def _load(args: argparse.Namespace) -> tuple[RuntimeConfig, OnnxPolicy, Kinematics]:
    """Config, policy and kinematics (with the hand-eye in use), each refused with a clear error."""
    path = args.config or CONFIG_DIR / f"{args.robot}.toml"
    cfg = load_runtime_config(path)
    if args.horizon is not None:
        from dataclasses import replace
        from oralscan.drivers.config import from_dict, to_dict
        from oralscan.runtime.session import SessionConfig
        session = from_dict(SessionConfig, {**to_dict(cfg.session), "horizon": args.horizon}, prefix="session")
        cfg = replace(cfg, session=session)
    policy_path = args.policy or (Path(cfg.policy.path) if cfg.policy.path else default_policy_path())
    policy = OnnxPolicy(policy_path, cfg.policy.onnx)
    if cfg.robot.calibration:
        cal = load_checked_calibration(cfg.robot.calibration, nominal_T_flange_scanner())
        kin = cal.kinematics()
    else:
        kin = Kinematics()
    return cfg, policy, kin


def _run_dir(cfg: RuntimeConfig, override: Path | None) -> Path:
    root = override or Path(cfg.recording.dir)
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S_%fZ")
    path = root / stamp
    path.mkdir(parents=True, exist_ok=False)
    return path


def _bus_plan(args: argparse.Namespace, cfg: RuntimeConfig) -> BusPlan:
    """How the runtime opens its bus: hardened (``--security`` or ``[security]``: a client of the
    router, ``[bus]`` endpoints unused) or open (``[bus]``; twin mode on a private free loopback
    port). ``--robot fr3`` refuses an open bus without ``--insecure-open-bus``.

    Raises:
        ConfigError: see :func:`~oralscan.drivers.secure_bus.plan_bus`; twin mode on a hardened
            bus without ``--twin-security``.
    """
    security = load_security_file(args.security) if args.security else cfg.security
    hardened = security is not None and security.identity != "none"
    if hardened:
        listen, connect, mode = list(args.listen or ()), list(args.connect or ()), "client"
        if args.robot == "twin" and args.twin_security is None:
            raise ConfigError("twin mode on a hardened bus needs --twin-security FILE (the twin's "
                              "own certificate, role twin)")
    else:
        listen, connect, mode = list(args.listen or cfg.bus.listen), list(args.connect or cfg.bus.connect), cfg.bus.mode
        if args.robot == "twin" and not args.listen:
            listen = [bus.endpoint(free_port())]
    return plan_bus("oralscan-runtime", security, ("runtime",), listen=listen, connect=connect,
                    mode=mode, real_arm=args.robot == "fr3", insecure=args.insecure_open_bus)


def _start_twin(args: argparse.Namespace, cfg: RuntimeConfig, endpoint: str, run_dir: Path) -> subprocess.Popen:
    """The twin node as a child process, connected to the runtime's private endpoint (or, on a
    hardened bus, to the router with ``--twin-security``)."""
    security = ["--security", str(args.twin_security)] if args.twin_security else []
    cmd = [sys.executable, "-m", "oralscan.sim_twin.node", "--connect", endpoint, *security,
           "--parent-pid", str(os.getpid()),
           "--namespace", cfg.bus.namespace, "--jaw", args.jaw, "--arch", args.arch,
           "--run-dir", str(run_dir), "--centre", *(str(c) for c in cfg.workspace.centre),
           "--realtime-priority", str(cfg.control.realtime_priority)]
    log = open(run_dir / "twin.log", "w")
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


def _progress(service: RuntimeService, stop: threading.Event) -> None:
    """One status line on stderr, refreshed while the scan runs."""
    horizon = service.cfg.session.horizon
    while not stop.wait(0.5):
        st = service.supervisor.status()
        mem = service.session.memory
        occ = mem.n_occupied if mem is not None else 0
        steps = service.session.steps
        bar = "#" * int(30 * min(steps, horizon) / horizon)
        fault = f"  FAULT {st.latched.rule.value}" if st.latched else ""
        sys.stderr.write(f"\r[{bar:<30}] {steps:4d}/{horizon} steps  state {st.scan_state.value:<9} "
                         f"occupied voxels {occ:6d}{fault}   ")
        sys.stderr.flush()
    sys.stderr.write("\n")


def _print_summary(summary: RunSummary, run_dir: Path, metrics: dict | None) -> None:
    c = summary.control.get("lateness", {})
    d = summary.control.get("duration", {})
    p = summary.perception.get("step", {})
    lat = summary.latency.get("frame_to_command", {})
    lines = [
        f"scan ended: {summary.termination} after {summary.steps} decisions",
        f"run folder: {run_dir}",
        f"control 100 Hz: {summary.control.get('ticks', 0)} ticks, overruns {summary.control.get('overruns', 0)}, "
        f"late > 2 ms: {summary.control.get('late_over_2ms', 0)}, lateness p50/p99 "
        f"{c.get('p50_ms', float('nan')):.3f}/{c.get('p99_ms', float('nan')):.3f} ms, tick cost p99 "
        f"{d.get('p99_ms', float('nan')):.3f} ms",
        f"perception step p50/p95: {p.get('p50_ms', float('nan')):.2f}/{p.get('p95_ms', float('nan')):.2f} ms; "
        f"frame-to-command p50/p95: {lat.get('p50_ms', float('nan')):.1f}/{lat.get('p95_ms', float('nan')):.1f} ms",
    ]
    if metrics:
        lines.append("metrics: " + ", ".join(
            f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in metrics.items()
            if k in ("chamfer_distance", "avg_coverage", "q10", "auc", "success", "steps")))
    if summary.faults:
        lines.append("faults: " + "; ".join(summary.faults))
    print("\n".join(lines))


async def _serve(args: argparse.Namespace, cfg: RuntimeConfig, policy: OnnxPolicy, kin: Kinematics,
                 run_dir: Path, plan: BusPlan) -> int:
    twin = None
    if args.robot == "twin":
        # started before this thread is raised to SCHED_FIFO (a child inherits the policy)
        twin = _start_twin(args, cfg, plan.connect[0] if plan.hardened else plan.listen[0], run_dir)
    # Zenoh's threads inherit the policy of the thread that opens the session
    sched = os.sched_getscheduler(0), os.sched_getparam(0)
    priority_error = set_realtime_priority(cfg.control.realtime_priority)
    try:
        session = plan.open()
    except bus.BusError:
        if twin is not None:
            _stop_twin(twin)
        raise
    notifier = Notifier()
    service = RuntimeService(cfg, session, policy, kin, run_dir, policy_path=policy.path)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, service.request_stop)
    stop_progress = threading.Event()
    progress = None
    failure: TimeoutError | None = None
    try:
        if twin is not None:
            _wait_for_twin(session, cfg, twin)
        if not args.quiet and sys.stderr.isatty() or (not args.quiet and os.environ.get("ORALSCAN_PROGRESS")):
            progress = threading.Thread(target=_progress, args=(service, stop_progress), daemon=True)
            progress.start()
        try:
            summary = await service.run(once=args.once, notifier=notifier)
        except TimeoutError as exc:  # the drivers never came up: still leave the summary
            failure, summary = exc, service.summary
    finally:
        stop_progress.set()
        if progress is not None:
            progress.join(timeout=1.0)
        notifier.stopping()
        session.close()
        if cfg.control.realtime_priority:
            os.sched_setscheduler(0, *sched)
        metrics = None
        if twin is not None:
            metrics = _finish_twin(twin, run_dir, wait_for_metrics=service.scanned)
        notifier.close()
    summary.priority_error = priority_error or service.priority_error
    (run_dir / "runtime_summary.json").write_text(json.dumps(summary.as_dict(), indent=2, default=str))
    if failure is not None:
        raise failure
    _print_summary(summary, run_dir, metrics)
    # A stop on request (SIGTERM from systemd, SIGINT) brakes through a 'shutdown' fault; that
    # is a clean stop (exit 0) unless a real fault had ended the scan before it.
    real_faults = [f for f in summary.faults if not f.startswith("external_fault: shutdown")]
    faulted = bool(real_faults) or (summary.termination == "fault" and not service.stop_requested)
    return 1 if faulted else 0


def _wait_for_twin(session, cfg: RuntimeConfig, twin: subprocess.Popen, timeout_s: float = 120.0) -> None:
    """Block until the twin's drivers hold their liveliness tokens, so that its start-up (MuJoCo,
    the jaw, the renderer: seconds on a busy host) is not counted in the supervisor's grace.

    Raises:
        TimeoutError: the twin exited or did not come up within ``timeout_s``.
    """
    watcher = bus.LivelinessWatcher(session, Keys(cfg.bus.namespace))
    try:
        deadline = time.monotonic() + timeout_s
        for node in cfg.safety.staleness.required_drivers:
            while not watcher.wait(node, True, timeout_s=0.2):
                if twin.poll() is not None:
                    raise TimeoutError(f"the twin exited with status {twin.returncode} before "
                                       f"'{node}' came up (see twin.log in the run folder)")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"the twin's '{node}' did not come up within {timeout_s} s")
    finally:
        watcher.close()


def _finish_twin(twin: subprocess.Popen, run_dir: Path, wait_for_metrics: bool,
                 timeout_s: float = 30.0) -> dict | None:
    """Let the twin write its metrics (it does so once a scan that scanned has ended), then stop it."""
    metrics_path = run_dir / "metrics.json"
    deadline = time.monotonic() + timeout_s
    while wait_for_metrics and time.monotonic() < deadline and twin.poll() is None \
            and not metrics_path.exists():
        time.sleep(0.1)
    _stop_twin(twin)
    if metrics_path.exists():
        try:
            return json.loads(metrics_path.read_text())
        except json.JSONDecodeError:
            return None
    return None


def _stop_twin(twin: subprocess.Popen, timeout_s: float = 15.0) -> None:
    """SIGTERM the twin child, SIGKILL after ``timeout_s``, and reap it."""
    if twin.poll() is None:
        twin.send_signal(signal.SIGTERM)
        try:
            twin.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            twin.kill()
            twin.wait()


def main(argv: list[str] | None = None) -> int:
    bound_heap()
    args = _parser().parse_args(argv)
    try:
        cfg, policy, kin = _load(args)
        plan = _bus_plan(args, cfg)
        run_dir = _run_dir(cfg, args.runs)
    except (ConfigError, PolicyError, CalibrationError) as exc:
        print(f"oralscan-runtime: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"oralscan-runtime: cannot create the run folder: {exc}", file=sys.stderr)
        return 2
    try:
        if not args.quiet or not plan.hardened:
            print(f"oralscan-runtime: {plan.describe()}", file=sys.stderr)
        return asyncio.run(_serve(args, cfg, policy, kin, run_dir, plan))
    except bus.BusError as exc:  # e.g. the --listen port is taken
        print(f"oralscan-runtime: {exc}", file=sys.stderr)
        return 2
    except (TimeoutError, ValueError) as exc:
        print(f"oralscan-runtime: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
