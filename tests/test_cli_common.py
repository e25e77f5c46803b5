"""Every console script: ``--version``, plain ``--help`` (no reST markup), global options before
or after a subcommand, the robot address validated, and the ``fr3`` extra declared."""

from __future__ import annotations

import argparse
import importlib
import re
import tomllib
from pathlib import Path

import pytest

from oralscan.drivers.cli_common import plain, robot_address, version

PYPROJECT = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
SCRIPTS = PYPROJECT["project"]["scripts"]


def _main(target: str):
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)


def _parsers(parser: argparse.ArgumentParser):
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _parsers(sub)


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_every_command_has_version_and_plain_help(name, capsys):
    main = _main(SCRIPTS[name])
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"{name} {version()}"
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: {name}")
    parser_of = getattr(importlib.import_module(SCRIPTS[name].split(":")[0]), "_parser", None)
    helps = [text]
    if parser_of is not None:
        helps += [p.format_help() for p in _parsers(parser_of())]
    for h in helps:
        assert "``" not in h and not re.search(r":[a-z]+:`", h), h


def test_plain_strips_literals_and_roles():
    assert plain("run ``oralscan-x`` via :func:`oralscan.a.b` or :class:`~oralscan.c.D`") == \
        "run oralscan-x via oralscan.a.b or D"


def test_ctl_global_options_before_or_after_the_subcommand():
    from oralscan.runtime.ctl import _parser
    p = _parser()
    before = p.parse_args(["--namespace", "lab", "--timeout", "1.5", "--connect", "tcp/10.0.0.2:7447",
                           "--security", "op.toml", "status"])
    after = p.parse_args(["status", "--namespace", "lab", "--timeout", "1.5", "--connect", "tcp/10.0.0.2:7447",
                          "--security", "op.toml"])
    assert vars(before) == vars(after) == {"command": "status", "namespace": "lab", "timeout": 1.5,
                                           "connect": ["tcp/10.0.0.2:7447"], "security": Path("op.toml")}
    plain_status = p.parse_args(["status"])
    assert (plain_status.namespace, plain_status.timeout, plain_status.connect) == ("oralscan", 3.0, None)
    mixed = p.parse_args(["--namespace", "a", "estop", "--reason", "test", "--namespace", "b"])
    assert mixed.namespace == "b" and mixed.reason == "test"      # after the subcommand wins


def test_calibrate_common_options_before_or_after_the_subcommand():
    from oralscan.calibration.cli import _parser
    p = _parser()
    tail = ["solve", "rec.mcap", "--out", "cal.toml"]
    before = p.parse_args(["--config", "c.toml", "--quiet", *tail])
    after = p.parse_args([*tail, "--config", "c.toml", "--quiet"])
    assert vars(before) == vars(after)
    assert before.config == Path("c.toml") and before.quiet is True and before.phantom is None


@pytest.mark.parametrize("good", ["172.16.0.2", "::1", "fe80::1", "fr3-control", "fr3.lab.example.org"])
def test_robot_address_accepts_ips_and_host_names(good):
    assert robot_address(good) == good


@pytest.mark.parametrize("bad", ["", "172.16.0.300", "1.2.3", "fr3 box", "-fr3", "fr3_box!", "a" * 64])
def test_robot_address_refuses_the_rest_naming_the_value(bad):
    with pytest.raises(argparse.ArgumentTypeError, match=re.escape(repr(bad))):
        robot_address(bad)


def test_fr3_driver_names_a_bad_robot_ip(capsys):
    from oralscan.drivers.fr3 import driver
    with pytest.raises(SystemExit) as exc:
        driver.main(["--robot-ip", "172.16.0.300"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--robot-ip" in err and "'172.16.0.300'" in err and "pylibfranka" not in err


def test_fr3_extra_installs_pylibfranka():
    extra = PYPROJECT["project"]["optional-dependencies"]["fr3"]
    assert len(extra) == 1 and re.match(r"^pylibfranka>=0\.\d+", extra[0])
