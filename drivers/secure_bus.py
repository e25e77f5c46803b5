"""How each OralScan program opens its bus: open (loopback development) or hardened.

Two modes (``docs/security.md``):

- **hardened**: the program has a ``[security]`` table (``--security FILE``, or ``[security]`` in
  the runtime config) with ``identity = "certificate"`` (mutual TLS) or ``"password"``. It runs as
  a Zenoh *client* that only connects to the router (``security.router`` or ``--connect``), never
  listens, and the router's deny-by-default ACL decides what its identity may do. Its ``role``
  must be one the program plays (the runtime refuses an operator's file).
- **open**: no ``[security]`` (or ``identity = "none"``). Any process that reaches the endpoint
  may publish, subscribe and query anything: it trusts every local process. Allowed for the twin
  on loopback; a program that moves the real arm (``oralscan-runtime --robot fr3``,
  ``oralscan-fr3-driver``, ``oralscan-calibrate collect --robot fr3``) refuses it unless given
  :data:`INSECURE_FLAG`.

:func:`plan_bus` turns the program's wishes (listen/connect/mode) and its security into a
:class:`BusPlan`, refusing what the mode forbids with a :class:`ConfigError` that names the fix.
"""

from __future__ import annotations

import argparse
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import zenoh

from . import bus
from .config import ConfigError
from .security import NodeSecurity, load_node_security

__all__ = ["INSECURE_FLAG", "BusPlan", "add_security_arguments", "load_security_file", "plan_bus"]

INSECURE_FLAG = "--insecure-open-bus"
"""The flag a real-arm program needs to run on an unauthenticated bus."""


def add_security_arguments(parser: argparse.ArgumentParser, *, real_arm: bool = False) -> None:
    """Add ``--security FILE`` (and, for a program that moves the real arm, ``--insecure-open-bus``)."""
    parser.add_argument("--security", type=Path, default=None, metavar="FILE",
                        help="TOML file with a [security] table: mutual TLS certificate, key, CA, "
                             "role and router endpoint (hardened bus, docs/security.md)")
    if real_arm:
        parser.add_argument(INSECURE_FLAG, dest="insecure_open_bus", action="store_true",
                            help="INSECURE: allow the real arm on an unauthenticated bus where any "
                                 "local process may command it (isolated bench only)")


def load_security_file(path: str | Path) -> NodeSecurity:
    """The ``[security]`` table of ``path`` (relative paths resolved against its folder).

    Raises:
        ConfigError: missing or invalid file, no ``[security]`` table, or a bad value (named).
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"security file {path} does not exist") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"security file {path} cannot be read: {exc}") from None
    if not isinstance(data.get("security"), dict):
        raise ConfigError(f"security file {path} has no [security] table")
    return load_node_security(path)


@dataclass(frozen=True)
class BusPlan:
    """The session a program opens.

    Attributes:
        mode: Zenoh mode (``client`` when hardened).
        listen: endpoints to listen on (none when hardened).
        connect: endpoints to connect to (the router when hardened).
        security: the node's security, or None for a plain open bus.
        hardened: whether the node authenticates (``identity`` certificate or password).
    """

    mode: str
    listen: tuple[str, ...]
    connect: tuple[str, ...]
    security: NodeSecurity | None
    hardened: bool

    def open(self) -> zenoh.Session:
        """Open the session (``bus.open_session``); close it (``with``) when done."""
        return bus.open_session(listen=self.listen, connect=self.connect, mode=self.mode,
                                security=self.security)

    def describe(self) -> str:
        """One line for logs: which mode, which identity, which endpoints."""
        if self.hardened:
            who = self.security.user or Path(self.security.certificate).name
            return (f"hardened bus ({self.security.identity} {who}, role {self.security.role}) "
                    f"via router {', '.join(self.connect)}")
        return (f"OPEN bus (no authentication: any process reaching it may command) listen "
                f"{list(self.listen)} connect {list(self.connect)}")


def plan_bus(program: str, security: NodeSecurity | None, roles: Iterable[str], *,
             listen: Iterable[str] = (), connect: Iterable[str] = (), mode: str = "peer",
             real_arm: bool = False, insecure: bool = False) -> BusPlan:
    """Check and settle how ``program`` opens its session.

    Args:
        program: program name for messages (e.g. ``oralscan-runtime``).
        security: its ``[security]``, or None (open bus).
        roles: the ACL roles the program may play (its file's ``role`` must be one).
        listen, connect, mode: what the command line / config asked for.
        real_arm: the program moves the real arm: an open bus is refused unless ``insecure``.
        insecure: the operator passed :data:`INSECURE_FLAG`.

    Raises:
        ConfigError: an open bus for the real arm without the flag; in hardened mode a role the
            program does not play, a listen endpoint, no router endpoint, an endpoint of another
            transport, or a certificate / key file that cannot be used.
    """
    roles = tuple(roles)
    listen, connect = tuple(listen), tuple(connect)
    hardened = security is not None and security.identity != "none"
    if not hardened:
        if real_arm and not insecure:
            raise ConfigError(
                f"refusing to open an unauthenticated bus for the real arm (any local "
                f"process could command it): give --security FILE (mutual TLS + the router's ACL, "
                f"docs/security.md) or, on an isolated bench only, {INSECURE_FLAG}")
        return BusPlan(mode, listen, connect, security, False)
    if security.role not in roles:
        raise ConfigError(f"security.role = {security.role!r}, but {program} plays "
                          f"{' or '.join(repr(r) for r in roles)}")
    if listen:
        raise ConfigError("a secured node only connects to the router; it must not "
                          f"listen on {list(listen)}")
    connect = connect or security.router
    if not connect:
        raise ConfigError(f"no router endpoint: set security.router or give --connect")
    bad = [ep for ep in connect if not ep.startswith(f"{security.transport}/")]
    if bad:
        raise ConfigError(f"endpoint(s) {bad} are not security.transport = "
                          f"{security.transport!r}")
    security.config_entries()  # refuses missing files and readable keys now, with their names
    return BusPlan("client", (), connect, security, True)
