"""The runtime service as a process with a Python fault policy (the fault suite's launcher).

    python tests/faults/runtime_proc.py --config rt.toml --runs DIR --horizon N --fault-policy raise_type:3

It does what ``oralscan-runtime --robot fr3 --once`` does (the same RuntimeService, the same
SIGTERM/SIGINT handling, ``runtime_summary.json`` in the run folder) with the shipped ONNX policy
wrapped in :class:`fault_policies.FaultyPolicy` (``MODE:AFTER``). Exit status as the CLI's.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

from fault_policies import FaultyPolicy

from oralscan.drivers import bus
from oralscan.drivers.config import from_dict, to_dict
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.policy import OnnxPolicy
from oralscan.runtime.runtime_config import default_policy_path, load_runtime_config
from oralscan.runtime.service import RuntimeService
from oralscan.runtime.session import SessionConfig
from oralscan.runtime.state_machine import ScanState


async def _serve(args: argparse.Namespace) -> int:
    cfg = load_runtime_config(args.config)
    cfg = replace(cfg, session=from_dict(SessionConfig, {**to_dict(cfg.session), "horizon": args.horizon},
                                         prefix="session"))
    mode, _, after = args.fault_policy.partition(":")
    policy = FaultyPolicy(OnnxPolicy(default_policy_path(), cfg.policy.onnx), mode, int(after or 3))
    run_dir = args.runs / datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S_%fZ")
    run_dir.mkdir(parents=True)
    session = bus.open_session(listen=cfg.bus.listen, connect=cfg.bus.connect, mode=cfg.bus.mode)
    service = RuntimeService(cfg, session, policy, Kinematics(), run_dir)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, service.request_stop)
    try:
        summary = await service.run(once=True)
    finally:
        policy.release()
        session.close()
    (run_dir / "runtime_summary.json").write_text(json.dumps(summary.as_dict(), indent=2, default=str))
    return 1 if summary.termination == "fault" or service.supervisor.scan.state is ScanState.FAULT else 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, required=True)
    p.add_argument("--runs", type=Path, required=True)
    p.add_argument("--horizon", type=int, required=True)
    p.add_argument("--fault-policy", required=True, help="MODE:AFTER, MODE in fault_policies.MODES")
    return asyncio.run(_serve(p.parse_args()))


if __name__ == "__main__":
    sys.exit(main())
