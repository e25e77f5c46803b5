"""``oralscan-ctl``: call the runtime's control queries and send e-stops over Zenoh.

Examples::

    oralscan-ctl --connect tcp/127.0.0.1:7447 status     # options before or after the subcommand
    oralscan-ctl status --connect tcp/127.0.0.1:7447
    oralscan-ctl --security /etc/oralscan/pki/operator.toml estop   # hardened bus (via the router)
    oralscan-ctl start --params '{"jaw": "held-out:0"}'
    oralscan-ctl stop
    oralscan-ctl reset
    oralscan-ctl estop            # brake at once and latch a fault
    oralscan-ctl recover          # ask the FR3 driver for automatic error recovery

Every query answers with a ``RuntimeStatus`` (or ``ArmStatus`` for ``recover``) that is printed as
JSON. Exit status: 0 on a reply, 2 when no runtime answered within the timeout, the reply was an
error, or the bus could not be reached (nothing listens at the endpoint, or it is malformed): one
line on stderr that names the endpoint, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from oralscan.drivers import bus, protocol
from oralscan.drivers.config import ConfigError
from oralscan.drivers.protocol import Keys, ProtocolError
from oralscan.drivers.cli_common import finish_parser, shared_options
from oralscan.drivers.secure_bus import add_security_arguments, load_security_file, plan_bus

__all__ = ["main", "status_to_dict", "STATE_NAMES"]

STATE_NAMES = {0: "idle", 1: "approach", 2: "scanning", 3: "done", 4: "fault", 5: "retract"}
TERMINATION_NAMES = {0: "none", 1: "success", 2: "horizon", 3: "far", 4: "stopped", 5: "fault"}


def status_to_dict(msg: Any) -> dict[str, Any]:
    """A ``RuntimeStatus`` or ``ArmStatus`` message as a JSON-friendly dict."""
    out: dict[str, Any] = {}
    for name in msg.__dataclass_fields__:
        value = getattr(msg, name)
        if name == "header":
            out["stamp_ns"] = protocol.stamp_ns(msg)
        elif name == "state":
            out[name] = STATE_NAMES.get(int(value), int(value))
        elif name == "termination":
            out[name] = TERMINATION_NAMES.get(int(value), int(value))
        elif hasattr(value, "tolist"):
            out[name] = value.tolist()
        else:
            out[name] = value
    return out


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="oralscan-ctl", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    start = sub.add_parser("start", help="start a scan")
    start.add_argument("--params", default="{}",
                       help="JSON object of scan parameters (jaw, workspace overrides)")
    sub.add_parser("stop", help="stop the current scan (controlled brake, then done)")
    sub.add_parser("status", help="print the runtime status")
    sub.add_parser("reset", help="clear a latched fault after it has been understood")
    estop = sub.add_parser("estop", help="engage the e-stop (brake at once, latch a fault)")
    estop.add_argument("--release", action="store_true", help="release the e-stop input")
    estop.add_argument("--reason", default="operator", help="reason recorded with the e-stop")
    sub.add_parser("recover", help="FR3 driver: automatic error recovery")

    def bus_options(ap: argparse.ArgumentParser) -> None:
        ap.add_argument("--connect", action="append", default=None,
                        help="Zenoh endpoint of the runtime (repeatable; default tcp/127.0.0.1:7447)")
        ap.add_argument("--namespace", default="oralscan", help="bus namespace (default oralscan)")
        ap.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for a reply")
        add_security_arguments(ap)
    shared_options(p, list(sub.choices.values()), bus_options)   # before or after the subcommand
    return finish_parser(p)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    keys = Keys(args.namespace)
    try:
        plan = plan_bus("oralscan-ctl", load_security_file(args.security) if args.security else None,
                        ("operator", "monitor"), connect=args.connect or (), mode="client")
    except ConfigError as exc:
        print(f"oralscan-ctl: {exc}", file=sys.stderr)
        return 2
    connect = list(plan.connect) or [bus.endpoint(7447)]
    try:
        session = bus.open_session(connect=connect, mode="client", security=plan.security)
    except (bus.BusError, ValueError) as exc:  # nothing listens there, or a malformed endpoint
        print(f"oralscan-ctl: cannot reach the runtime at {', '.join(connect)}: {exc}", file=sys.stderr)
        return 2
    with session:
        if args.command == "estop":
            pub = bus.Publisher(session, keys.estop, protocol.ESTOP)
            pub.put(protocol.make(protocol.ESTOP, header=protocol.header(time.time_ns(), "world"),
                                  engaged=not args.release, source="ctl", reason=args.reason))
            time.sleep(0.2)  # let the express sample leave before the session closes
            print(json.dumps({"estop": "released" if args.release else "engaged"}))
            return 0
        key, reply_type = {
            "start": (keys.scan_start, protocol.RUNTIME_STATUS),
            "stop": (keys.scan_stop, protocol.RUNTIME_STATUS),
            "status": (keys.status_query, protocol.RUNTIME_STATUS),
            "reset": (keys.reset, protocol.RUNTIME_STATUS),
            "recover": (keys.arm_recover, protocol.ARM_STATUS),
        }[args.command]
        request = None
        if args.command == "start":
            try:
                params = json.loads(args.params)
            except json.JSONDecodeError as exc:
                print(f"oralscan-ctl: --params is not valid JSON: {exc}", file=sys.stderr)
                return 2
            if not isinstance(params, dict):
                print("oralscan-ctl: --params must be a JSON object", file=sys.stderr)
                return 2
            request = protocol.make(protocol.STRING, data=json.dumps(params))
        try:
            replies = bus.request(session, key, reply_type, request, timeout_s=args.timeout)
        except ProtocolError as exc:
            print(f"oralscan-ctl: {exc}", file=sys.stderr)
            return 2
        if not replies:
            print(f"oralscan-ctl: no reply on {key} within {args.timeout} s "
                  f"(is the runtime running and reachable at {connect}?)", file=sys.stderr)
            return 2
        for msg in replies:
            print(json.dumps(status_to_dict(msg), indent=2))
        return 0


if __name__ == "__main__":
    sys.exit(main())
