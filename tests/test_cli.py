"""``oralscan-runtime`` exit codes: bad files → 2 naming the file; drivers that never come up → 1.

The successful ``--once`` twin scan (exit 0) is exercised in ``test_service_twin.py``.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from oralscan.drivers import bus
from oralscan.runtime import cli
from oralscan.runtime.runtime_config import CONFIG_DIR


def _config(tmp_path: Path, extra: str = "", base: str = "twin.toml") -> Path:
    path = tmp_path / "runtime.toml"
    path.write_text((CONFIG_DIR / base).read_text() + "\n" + extra)
    return path


def _run(argv: list[str], capsys) -> tuple[int, str]:
    rc = cli.main(argv)
    return rc, capsys.readouterr().err


def test_bad_config_value_exits_2_naming_file_and_key(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text((CONFIG_DIR / "twin.toml").read_text().replace("rate_hz = 100.0", "rate_hz = -5.0"))
    rc, err = _run(["--robot", "twin", "--once", "--config", str(cfg), "--runs", str(tmp_path)], capsys)
    assert rc == 2
    assert "rate_hz" in err


def test_unknown_config_key_exits_2(tmp_path, capsys):
    cfg = _config(tmp_path, "[control2]\nx = 1\n")
    rc, err = _run(["--robot", "twin", "--once", "--config", str(cfg), "--runs", str(tmp_path)], capsys)
    assert rc == 2
    assert "control2" in err


def test_missing_config_file_exits_2_naming_it(tmp_path, capsys):
    missing = tmp_path / "nope.toml"
    rc, err = _run(["--robot", "twin", "--once", "--config", str(missing), "--runs", str(tmp_path)], capsys)
    assert rc == 2
    assert str(missing) in err


def test_missing_policy_exits_2_naming_it(tmp_path, capsys):
    missing = tmp_path / "policy.onnx"
    rc, err = _run(["--robot", "twin", "--once", "--policy", str(missing), "--runs", str(tmp_path)], capsys)
    assert rc == 2
    assert str(missing) in err


def test_corrupt_policy_exits_2_naming_it(tmp_path, capsys):
    bad = tmp_path / "policy.onnx"
    bad.write_bytes(b"not an onnx model")
    rc, err = _run(["--robot", "twin", "--once", "--policy", str(bad), "--runs", str(tmp_path)], capsys)
    assert rc == 2
    assert str(bad) in err


@pytest.mark.parametrize("content", ["format_version = 1\n[T_flange_scanner\n", "format_version = 1\n"])
def test_corrupt_calibration_exits_2_naming_it(tmp_path, capsys, content):
    cal = tmp_path / "handeye.toml"
    cal.write_text(content)
    cfg = _config(tmp_path)
    cfg.write_text(cfg.read_text().replace('calibration = ""', f'calibration = "{cal}"'))
    rc, err = _run(["--robot", "twin", "--once", "--config", str(cfg), "--runs", str(tmp_path)], capsys)
    assert rc == 2
    assert str(cal) in err


def test_once_without_drivers_exits_1(tmp_path, capsys):
    """``--robot fr3`` with no driver on the bus: the liveliness grace runs out, exit 1."""
    port = cli.free_port()
    cfg = _config(tmp_path, "[safety.staleness]\nliveliness_grace_s = 0.3\n", base="fr3.toml")
    rc, err = _run(["--robot", "fr3", "--once", "--config", str(cfg), "--runs", str(tmp_path),
                    "--listen", bus.endpoint(port), "--quiet", "--insecure-open-bus"], capsys)
    assert rc == 1
    assert "did not come up" in err
    runs = list(tmp_path.glob("*/runtime_summary.json"))
    assert len(runs) == 1  # the summary is written even when the scan never started
