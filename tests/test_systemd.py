"""systemd units: required keys, and ``systemd-analyze verify`` where the binary exists.

The units start console scripts installed in /opt/oralscan/.venv/bin, which do not exist on a
test machine, and ``systemd-analyze verify`` rejects a unit whose command is not executable. So
the verification runs on copies in a temporary directory whose ``ExecStart=`` points at
/bin/true (everything else unchanged); the real command lines are checked by parsing instead.
"""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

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
    assert exec_start(cp) == [f"{VENV_BIN}/oralscan-runtime", "--config", "/etc/oralscan/%i.toml"]
    assert s["ProtectSystem"] == "strict"
    assert all(s[k] == "yes" for k in HARDENING[1:])
    assert "/var/lib/oralscan/recordings" in s["ReadWritePaths"].split()
    assert "oralscan/recordings" in s["StateDirectory"].split()
    assert s["CapabilityBoundingSet"] == "" and s["RestrictRealtime"] == "yes"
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
