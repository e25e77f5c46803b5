"""``oralscan-runtime``: run the scanning runtime against the real FR3 or the MuJoCo twin.

    oralscan-runtime --robot twin --once            # scan a generated jaw in the twin, then exit
    oralscan-runtime --robot fr3 --config /etc/oralscan/lab.toml   # serve (systemd)

``--robot twin`` starts the twin (``oralscan-twin``: MuJoCo arm + simulated scanner behind the
same drivers and messages as the hardware) as a child process on a private loopback endpoint,
so the main job needs no other setup. Each run writes ``<recording.dir>/<UTC time>/``: the MCAP
recording, ``runtime_summary.json`` (timing, counters, faults) and, in twin mode, the twin's
``metrics.json`` and pictures.

Exit status: 0 when the scan ended (success, horizon, far or stopped) or the service was stopped,
1 when it ended in a fault, 2 on bad configuration, policy or calibration files.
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
from oralscan.drivers.config import ConfigError
from oralscan.drivers.fr3.description import T_flange_scanner as nominal_T_flange_scanner
from oralscan.runtime.handeye_file import CalibrationError, load_checked_calibration
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.policy import OnnxPolicy, PolicyError
from oralscan.runtime.runtime_config import CONFIG_DIR, RuntimeConfig, default_policy_path, load_runtime_config
from oralscan.runtime.sd_notify import Notifier
from oralscan.runtime.service import RuntimeService, RunSummary
from oralscan.runtime.state_machine import ScanState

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
    p.add_argument("--horizon", type=int, default=None, help="override [session].horizon (decisions)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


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
        kin = Kinematics(T_flange_scanner=cal.matrix())
    else:
        kin = Kinematics()
    return cfg, policy, kin


def _run_dir(cfg: RuntimeConfig, override: Path | None) -> Path:
    root = override or Path(cfg.recording.dir)
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S_%fZ")
    path = root / stamp
    path.mkdir(parents=True, exist_ok=False)
    return path


def _start_twin(args: argparse.Namespace, cfg: RuntimeConfig, port: int, run_dir: Path) -> subprocess.Popen:
    """The twin node as a child process, connected to the runtime's private endpoint."""
    cmd = [sys.executable, "-m", "oralscan.sim_twin.node", "--connect", bus.endpoint(port),
           "--namespace", cfg.bus.namespace, "--jaw", args.jaw, "--arch", args.arch,
           "--run-dir", str(run_dir), "--centre", *(str(c) for c in cfg.workspace.centre)]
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


async def _serve(args: argparse.Namespace, cfg: RuntimeConfig, policy: OnnxPolicy, kin: Kinematics) -> int:
    run_dir = _run_dir(cfg, args.runs)
    twin = None
    listen = list(cfg.bus.listen)
    if args.robot == "twin":
        listen = [bus.endpoint(free_port())]
    session = bus.open_session(listen=listen, connect=cfg.bus.connect, mode=cfg.bus.mode)
    notifier = Notifier()
    service = RuntimeService(cfg, session, policy, kin, run_dir)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, service.request_stop)
    stop_progress = threading.Event()
    progress = None
    try:
        if args.robot == "twin":
            port = int(listen[0].rsplit(":", 1)[1])
            twin = _start_twin(args, cfg, port, run_dir)
        if not args.quiet and sys.stderr.isatty() or (not args.quiet and os.environ.get("ORALSCAN_PROGRESS")):
            progress = threading.Thread(target=_progress, args=(service, stop_progress), daemon=True)
            progress.start()
        summary = await service.run(once=args.once, notifier=notifier)
    finally:
        stop_progress.set()
        if progress is not None:
            progress.join(timeout=1.0)
        notifier.stopping()
        metrics = None
        if twin is not None:
            metrics = _finish_twin(twin, run_dir)
        session.close()
        notifier.close()
    (run_dir / "runtime_summary.json").write_text(json.dumps(summary.as_dict(), indent=2, default=str))
    _print_summary(summary, run_dir, metrics)
    faulted = summary.termination == "fault" or service.supervisor.scan.state is ScanState.FAULT
    return 1 if faulted else 0


def _finish_twin(twin: subprocess.Popen, run_dir: Path, timeout_s: float = 60.0) -> dict | None:
    """Let the twin write its metrics (it does so when the scan ends), then stop it."""
    metrics_path = run_dir / "metrics.json"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and twin.poll() is None and not metrics_path.exists():
        time.sleep(0.1)
    if twin.poll() is None:
        twin.send_signal(signal.SIGTERM)
        try:
            twin.wait(timeout=15.0)
        except subprocess.TimeoutExpired:
            twin.kill()
            twin.wait()
    if metrics_path.exists():
        try:
            return json.loads(metrics_path.read_text())
        except json.JSONDecodeError:
            return None
    return None


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        cfg, policy, kin = _load(args)
    except (ConfigError, PolicyError, CalibrationError) as exc:
        print(f"oralscan-runtime: {exc}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_serve(args, cfg, policy, kin))
    except (TimeoutError, ValueError) as exc:
        print(f"oralscan-runtime: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
