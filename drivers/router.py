"""``oralscan-router``: the Zenoh router at the hub of the robot PC, enforcing the bus ACL.

::

    oralscan-router --config /etc/oralscan/router.toml
    oralscan-router --config router.toml --write-zenohd router.json5   # the same for zenohd

The router is the only node of a hardened bus that listens; every other program is a client
that connects to it (``docs/security.md``). It runs the eclipse-zenoh package in router mode with
mutual TLS (or user/password) and the deny-by-default access-control list built from
``[access_control]`` (:func:`oralscan.drivers.security.access_control`). The ACL is read once at
start; change it by restarting the router (the clients reconnect on their own).

The config file (TOML; relative paths are relative to its folder)::

    [router]
    listen = ["tls/0.0.0.0:7447"]   # endpoints the nodes connect to

    [security]                      # the router's own certificate (its CN is no ACL subject)
    identity = "certificate"
    root_ca_certificate = "ca.pem"
    certificate = "router.pem"
    private_key = "router.key"

    [access_control]                # who holds which role (certificate CNs)
    runtime = ["runtime"]
    operator = ["operator"]

Under systemd (``systemd/oralscan-router.service``, ``Type=notify``) it reports ready once it
listens. Exit status: 0 on SIGTERM/SIGINT, 2 on a bad configuration or an endpoint that cannot
be opened (the message names it).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import zenoh

from oralscan.drivers import bus
from oralscan.drivers.cli_common import finish_parser
from oralscan.drivers.config import ConfigError, load_toml, param
from oralscan.drivers.sd_notify import Notifier
from oralscan.drivers.security import (ROLES, RouterSecurity, load_access_control,
                                       load_node_security, write_router_config)

__all__ = ["RouterConfig", "load_router", "main"]


@dataclass(frozen=True)
class RouterConfig:
    """Section ``[router]`` of the router's file."""

    listen: tuple[str, ...] = param(("tls/0.0.0.0:7447",),
                                    doc="endpoints the router listens on; every one must use "
                                        "security.transport (e.g. tls/<host>:<port>)")

    def __post_init__(self) -> None:
        if not self.listen:
            raise ValueError("router.listen must name at least one endpoint")


def load_router(path: str | Path) -> tuple[RouterConfig, RouterSecurity]:
    """``[router]``, ``[security]`` and ``[access_control]`` of ``path``, cross-checked.

    Raises:
        ConfigError: a missing file, a bad value (named), or listen endpoints of another
            transport than ``security.transport``.
    """
    path = Path(path)
    router = load_toml(RouterConfig, path, section="router")
    node = load_node_security(path)
    if node.identity == "none":
        raise ConfigError(f"{path}: security.identity = 'none': the router must authenticate "
                          "its clients (certificate or password)")
    security = RouterSecurity(node, load_access_control(path))
    bad = [ep for ep in router.listen if not ep.startswith(f"{node.transport}/")]
    if bad:
        raise ConfigError(f"{path}: router.listen {bad} must use security.transport = "
                          f"{node.transport!r}")
    security.config_entries()  # missing files, readable keys: refused now, by name
    return router, security


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="oralscan-router", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", type=Path, required=True,
                    help="router TOML with [router], [security] and [access_control]")
    ap.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                    help="endpoint to listen on (repeatable; overrides [router].listen)")
    ap.add_argument("--write-zenohd", type=Path, default=None, metavar="FILE",
                    help="write the same settings as a zenohd JSON5 config to FILE and exit")
    return finish_parser(ap)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``oralscan-router``."""
    args = _parser().parse_args(argv)
    try:
        router, security = load_router(args.config)
        listen = tuple(args.listen or router.listen)
        if args.write_zenohd is not None:
            write_router_config(args.write_zenohd, listen, security)
            print(f"oralscan-router: wrote {args.write_zenohd}")
            return 0
    except (ConfigError, ValueError, OSError) as exc:
        print(f"oralscan-router: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    notifier = Notifier()
    try:
        try:
            session = bus.open_session(listen=listen, mode="router", security=security)
        except zenoh.ZError as exc:
            print(f"oralscan-router: error: cannot listen on {list(listen)}: {exc}", file=sys.stderr)
            return 2
        try:
            subjects = ", ".join(f"{r}={list(security.access.identities(r))}"
                                 for r in ROLES if security.access.identities(r))
            print(f"oralscan-router: listening on {list(listen)}, ACL deny by default; {subjects}",
                  flush=True)
            notifier.ready(f"listening on {', '.join(listen)}")
            while not stop.wait(1.0):
                notifier.watchdog()
        finally:
            notifier.stopping()
            session.close()
    finally:
        notifier.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


if __name__ == "__main__":
    sys.exit(main())
