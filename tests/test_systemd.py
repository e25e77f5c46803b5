"""systemd units: required keys, and ``systemd-analyze verify`` where the binary exists.

The units start console scripts installed in /opt/oralscan/.venv/bin, which do not exist on a
test machine, and ``systemd-analyze verify`` rejects a unit whose command is not executable. So
the verification runs on copies in a temporary directory whose ``ExecStart=`` points at
/bin/true (everything else unchanged); the real command lines are checked by parsing instead:
each ``ExecStart=``, with ``%i`` and the example environment files (``systemd/*.env.example``)
expanded as systemd expands them, goes through the program's own argument parser, and the
scanner's example source through the driver's source loader.
"""

from __future__ import annotations

import configparser
import importlib
import re
import shutil
import socket
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest

from oralscan.drivers import bus
from oralscan.drivers.fr3.driver import FR3Driver
from oralscan.drivers.fr3.robot_interface import FakeRobot
from oralscan.drivers.protocol import Keys
from oralscan.drivers.scanner.source import DepthSource, load_source, parse_source_args
from oralscan.drivers.sd_notify import Notifier
from oralscan.runtime.cli import free_port
from oralscan.runtime.runtime_config import CONFIG_DIR, load_runtime_config

ROOT = Path(__file__).resolve().parents[1]
UNITS = ROOT / "systemd"
VENV_BIN = "/opt/oralscan/.venv/bin"
HARDENING = ("ProtectSystem", "ProtectHome", "PrivateTmp", "NoNewPrivileges")


def parse(name: str) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None, empty_lines_in_values=False)
    cp.optionxform = str  # systemd keys are case-sensitive
    cp.read_string((UNITS / name).read_text(encoding="utf-8"), source=name)
    return cp


def exec_start(cp: configparser.ConfigParser) -> list[str]:
    return cp["Service"]["ExecStart"].split()


def test_every_unit_is_present():
    assert sorted(p.name for p in UNITS.iterdir() if p.suffix in (".service", ".target")) == [
        "oralscan-fr3-driver.service", "oralscan-router.service", "oralscan-runtime@.service",
        "oralscan-scanner-driver.service", "oralscan.target"]


def test_runtime_unit():
    cp = parse("oralscan-runtime@.service")
    s = cp["Service"]
    assert s["Type"] == "notify" and s["NotifyAccess"] == "main"
    assert re.fullmatch(r"\d+s", s["WatchdogSec"]) and int(s["WatchdogSec"][:-1]) >= 1
    assert s["Restart"] == "on-failure"
    assert exec_start(cp) == [f"{VENV_BIN}/oralscan-runtime", "--robot", "%i", "--config", "/etc/oralscan/%i.toml"]
    assert s["ProtectSystem"] == "strict"
    assert all(s[k] == "yes" for k in HARDENING[1:])
    assert "/var/lib/oralscan/recordings" in s["ReadWritePaths"].split()
    assert "oralscan/recordings" in s["StateDirectory"].split()
    assert s["CapabilityBoundingSet"] == ""
    assert "%i" in cp["Unit"]["Description"] and cp["Unit"]["PartOf"] == "oralscan.target"
    assert "Requires" not in cp["Unit"] and "BindsTo" not in cp["Unit"]  # twin needs no drivers


def test_fr3_driver_unit_has_realtime_hints_and_waits_for_the_network():
    cp = parse("oralscan-fr3-driver.service")
    s, u = cp["Service"], cp["Unit"]
    assert s["CPUSchedulingPolicy"] == "fifo" and 1 <= int(s["CPUSchedulingPriority"]) <= 99
    assert int(s["LimitRTPRIO"]) >= int(s["CPUSchedulingPriority"])
    assert s["LimitMEMLOCK"] == "infinity"
    assert s["Restart"] == "on-failure"
    assert "network-online.target" in u["After"].split() and "network-online.target" in u["Wants"].split()
    args = exec_start(cp)
    assert args[0] == f"{VENV_BIN}/oralscan-fr3-driver" and args[1:3] == ["--robot-ip", "${ORALSCAN_ROBOT_IP}"]
    assert s["ProtectSystem"] == "strict" and all(s[k] == "yes" for k in HARDENING[1:])
    assert "RestrictRealtime" not in s
    assert s["Type"] == "notify" and s["NotifyAccess"] == "main"
    assert re.fullmatch(r"\d+s", s["WatchdogSec"]) and int(s["WatchdogSec"][:-1]) >= 1


def test_scanner_driver_unit():
    cp = parse("oralscan-scanner-driver.service")
    s, u = cp["Service"], cp["Unit"]
    assert s["Restart"] == "on-failure"
    assert "network-online.target" in u["After"].split()
    args = exec_start(cp)
    assert args[0] == f"{VENV_BIN}/oralscan-scanner-driver" and args[1] == "--source"
    assert s["ProtectSystem"] == "strict" and all(s[k] == "yes" for k in HARDENING[1:])


def test_target_groups_the_units():
    cp = parse("oralscan.target")
    wants = cp["Unit"]["Wants"].split()
    assert set(wants) == {"oralscan-fr3-driver.service", "oralscan-scanner-driver.service",
                          "oralscan-runtime@fr3.service"}
    for name in ("oralscan-fr3-driver.service", "oralscan-scanner-driver.service", "oralscan-runtime@.service"):
        unit = parse(name)
        assert unit["Install"]["WantedBy"] == "oralscan.target"
        assert unit["Unit"]["PartOf"] == "oralscan.target"
    assert cp["Install"]["WantedBy"] == "multi-user.target"


def test_console_scripts_are_declared():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"].get("scripts", {})
    needed = {"oralscan-runtime", "oralscan-fr3-driver", "oralscan-scanner-driver"}
    missing = needed - set(scripts)
    if missing == needed:
        pytest.skip("pyproject.toml declares none of the units' console scripts yet")
    assert not missing, f"units start {sorted(missing)}, which pyproject.toml does not declare"


def _copies(tmp_path: Path) -> Path:
    """The units with every ExecStart= replaced by /bin/true (the real ones are not installed)."""
    out = tmp_path / "units"
    out.mkdir()
    for unit in UNITS.iterdir():
        text = re.sub(r"(?m)^ExecStart=.*$", "ExecStart=/bin/true", unit.read_text(encoding="utf-8"))
        (out / unit.name).write_text(text, encoding="utf-8")
    return out


def _verify(*paths: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["systemd-analyze", "verify", "--man=no", *map(str, paths)],
                          capture_output=True, text=True, timeout=60)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify(tmp_path):
    units = _copies(tmp_path)
    paths = [units / "oralscan-fr3-driver.service", units / "oralscan-scanner-driver.service",
             units / "oralscan.target", units / "oralscan-runtime@fr3.service",
             units / "oralscan-runtime@twin.service"]  # instances of the template in the same folder
    result = _verify(*paths)
    assert result.returncode == 0, result.stderr
    # verify only warns (exit 0) on unknown keys and unparsable values: any line is a failure
    ours = [line for line in (result.stdout + result.stderr).splitlines() if "oralscan" in line]
    assert ours == [], "\n".join(ours)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_catches_a_broken_unit(tmp_path):
    """The check above is live: a misspelt key and a bad value are reported."""
    units = _copies(tmp_path)
    unit = units / "oralscan-runtime@.service"
    unit.write_text(unit.read_text().replace("WatchdogSec=", "WatchdogSecs=").replace(
        "ProtectHome=yes", "ProtectHome=maybe"))
    out = _verify(units / "oralscan-runtime@x.service")
    text = out.stdout + out.stderr
    assert "WatchdogSecs" in text and "maybe" in text


# ----------------------------------------------------------------------------- units that start

def _env_file(name: str) -> dict[str, str]:
    """KEY=VALUE lines of an example environment file (comments and blank lines skipped)."""
    out = {}
    for line in (UNITS / name).read_text(encoding="utf-8").splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            key, _, value = line.partition("=")
            out[key.strip()] = value.strip()
    return out


def _expand(words: list[str], instance: str, env: dict[str, str]) -> list[str]:
    """ExecStart words as systemd runs them: ``%i`` → the instance, ``${VAR}`` → one word,
    a word that is exactly ``$VAR`` → the value split at whitespace."""
    out: list[str] = []
    for word in words:
        word = word.replace("%i", instance)
        bare = re.fullmatch(r"\$(\w+)", word)
        if bare:
            out += env[bare.group(1)].split()
        else:
            out.append(re.sub(r"\$\{(\w+)\}", lambda m: env[m.group(1)], word))
    return out


def _parse_with_the_program(argv: list[str]):
    """Parse ``argv`` (a console script and its arguments) with that program's own parser."""
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert argv[0].startswith(VENV_BIN + "/"), argv[0]
    module, _, _ = scripts[argv[0].rsplit("/", 1)[1]].partition(":")
    return importlib.import_module(module)._parser().parse_args(argv[1:])


@pytest.mark.parametrize("unit,instance,env_file", [
    ("oralscan-runtime@.service", "fr3", None), ("oralscan-runtime@.service", "twin", None),
    ("oralscan-fr3-driver.service", "", "fr3-driver.env.example"),
    ("oralscan-scanner-driver.service", "", "scanner-driver.env.example"),
])
def test_every_exec_start_parses_through_the_programs_own_parser(unit, instance, env_file):
    cp = parse(unit)
    env = _env_file(env_file) if env_file else {}
    if env_file:
        assert cp["Service"]["EnvironmentFile"] == f"/etc/oralscan/{env_file.removesuffix('.example')}"
    args = _parse_with_the_program(_expand(exec_start(cp), instance, env))  # exits 2 on a bad line
    if unit.startswith("oralscan-runtime"):
        assert args.robot == instance and str(args.config) == f"/etc/oralscan/{instance}.toml"
    if unit.startswith("oralscan-scanner"):
        source = load_source(args.source, **parse_source_args(args.source_arg))
        assert isinstance(source, DepthSource)


def test_the_runtime_unit_allows_the_realtime_priority_its_configs_may_ask_for():
    """realtime_priority = N needs SCHED_FIFO up to N: RestrictRealtime= must not forbid it and
    LimitRTPRIO= must reach it (the shipped configs say so beside the key)."""
    s = parse("oralscan-runtime@.service")["Service"]
    assert s.get("RestrictRealtime", "no") == "no"
    limit = int(s["LimitRTPRIO"])
    assert limit < int(parse("oralscan-fr3-driver.service")["Service"]["CPUSchedulingPriority"])
    for name in ("fr3.toml", "twin.toml"):
        assert load_runtime_config(CONFIG_DIR / name).control.realtime_priority <= limit
        assert "LimitRTPRIO" in (CONFIG_DIR / name).read_text()


def test_the_fr3_driver_notifies_ready_then_feeds_the_watchdog(tmp_path):
    """Type=notify: READY=1 once the loop runs, then WATCHDOG=1 at the ArmStatus rate (~10 Hz)."""
    path = tmp_path / "notify"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(5.0)
    session = bus.open_session(listen=[bus.endpoint(free_port())])
    notifier = Notifier({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "1000000"})
    try:
        driver = FR3Driver(session, FakeRobot(np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]), realtime=True),
                           None, Keys("notify_test"))
        driver.notifier = notifier
        driver.start()
        try:
            assert driver.wait_ready()
            first = sock.recv(4096).decode()
            kicks = [sock.recv(4096).decode() for _ in range(5)]  # each within the 5 s timeout
        finally:
            driver.stop()
    finally:
        notifier.close()
        session.close()
        sock.close()
    assert first.splitlines()[0] == "READY=1"
    assert kicks == ["WATCHDOG=1"] * 5
