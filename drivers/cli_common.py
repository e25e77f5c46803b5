"""What every ``oralscan-*`` command line shares: ``--version``, plain help text, options
accepted before or after a subcommand, and the robot address check.

    p = argparse.ArgumentParser(prog="oralscan-x", description=__doc__.split("\\n\\n")[0])
    ...
    finish_parser(p)          # --version; reST markup stripped from every help text
"""

from __future__ import annotations

import argparse
import ipaddress
import re
from importlib import metadata
from typing import Callable

__all__ = ["version", "plain", "finish_parser", "shared_options", "robot_address"]

_LITERAL = re.compile(r"``([^`]+)``")
_ROLE = re.compile(r":[a-z]+:`~?([^`<]*?)(?:\s*<[^>]*>)?`")
_HOSTNAME = re.compile(r"^(?=.{1,253}$)(?!-)[A-Za-z0-9-]{1,63}(?<!-)(\.(?!-)[A-Za-z0-9-]{1,63}(?<!-))*\.?$")


def version() -> str:
    """The installed ``oralscan`` distribution's version ("unknown" when not installed)."""
    try:
        return metadata.version("oralscan")
    except metadata.PackageNotFoundError:
        return "unknown"


def plain(text: str | None) -> str | None:
    """Help text without reStructuredText markup: ``x`` → x, :func:`a.b` → a.b (~ keeps the last part)."""
    if text is None:
        return None

    def role(m: re.Match) -> str:
        target = m.group(1)
        return target.rsplit(".", 1)[-1] if m.group(0).split("`", 1)[1].startswith("~") else target
    return _LITERAL.sub(r"\1", _ROLE.sub(role, text))


def finish_parser(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--version`` and strip reST markup from the description, epilog and every option's
    help, in ``parser`` and its subcommands; returns ``parser``."""
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")

    def clean(p: argparse.ArgumentParser) -> None:
        p.description, p.epilog = plain(p.description), plain(p.epilog)
        for action in p._actions:
            if isinstance(action.help, str):
                action.help = plain(action.help)
            if isinstance(action, argparse._SubParsersAction):
                for choice in action._choices_actions:
                    choice.help = plain(choice.help)
                for sub in action.choices.values():
                    clean(sub)
    clean(parser)
    return parser


def shared_options(parser: argparse.ArgumentParser, subparsers: list[argparse.ArgumentParser],
                   add: Callable[[argparse.ArgumentParser], None]) -> None:
    """Declare options (``add(p)`` declares them on ``p``) on ``parser`` and on each subcommand's
    parser, so they may come before or after the subcommand. The subcommands' copies default to
    "not given", so a value before the subcommand is kept unless repeated after it (which wins)."""
    add(parser)
    for sub in subparsers:
        before = len(sub._actions)
        add(sub)
        for action in sub._actions[before:]:
            action.default = argparse.SUPPRESS


def robot_address(text: str) -> str:
    """argparse type of a robot's address: an IPv4/IPv6 address or a host name (RFC 1123).

    Raises:
        argparse.ArgumentTypeError: naming the value.
    """
    value = text.strip()
    try:
        ipaddress.ip_address(value)
        return value
    except ValueError:
        pass
    if re.fullmatch(r"[0-9.]+", value) or not _HOSTNAME.match(value):
        raise argparse.ArgumentTypeError(
            f"{text!r} is neither an IP address (e.g. 172.16.0.2) nor a host name (e.g. fr3-control.local)")
    return value
