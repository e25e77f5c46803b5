"""``oralscan-report``: the per-scan HTML page holds every section and needs no network.

The run folder is the integration scan of ``test_service_twin.py`` (one ``--once`` twin scan per
test process, shared), copied so the report is written beside a copy.
"""

from __future__ import annotations

import base64
import json
import re
import shutil
from pathlib import Path

import pytest

from oralscan.runtime.report import SECTIONS, load_run, main, render_report, write_report

from test_service_twin import twin_scan


@pytest.fixture()
def run_dir(tmp_path: Path) -> Path:
    dst = tmp_path / twin_scan().run_dir.name
    shutil.copytree(twin_scan().run_dir, dst)
    return dst


def _sections(page: str) -> dict[str, str]:
    found = dict(re.findall(r'<section id="([a-z\-]+)">(.*?)</section>', page, flags=re.S))
    return found


def _inline_pngs(text: str) -> list[bytes]:
    return [base64.b64decode(b) for b in re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)]


def test_report_of_a_twin_scan_holds_every_section(run_dir: Path, capsys):
    assert main([str(run_dir)]) == 0
    out = Path(capsys.readouterr().out.strip())
    assert out == run_dir / "report.html"
    page = out.read_text(encoding="utf-8")
    sections = _sections(page)
    assert list(sections) == list(SECTIONS)
    summary = json.loads((run_dir / "runtime_summary.json").read_text())
    metrics = json.loads((run_dir / "metrics.json").read_text())
    # pictures: coverage curve, per-tooth bars, the reconstruction from three sides — real PNGs
    for sid in ("coverage-over-steps", "per-tooth-coverage", "reconstruction"):
        pngs = _inline_pngs(sections[sid])
        assert len(pngs) == 1 and pngs[0].startswith(b"\x89PNG\r\n\x1a\n"), sid
    assert summary["termination"] in sections["termination"]
    assert f"{summary['steps']} decisions" in sections["termination"]
    assert f"{summary['control']['ticks']:,}" in sections["timing"]
    assert "perception-policy step" in sections["timing"] and "frame to command" in sections["timing"]
    for fault in summary["faults"]:
        assert fault in sections["faults"]
    if not summary["faults"]:
        assert "no fault" in sections["faults"]
    assert f"{metrics['avg_coverage']:.3f}" in sections["summary"]
    # self-contained: no script, no external resource
    assert "<script" not in page.lower()
    assert not re.search(r'(src|href)="(?!data:)', page)
    assert "http://" not in page and "https://" not in page


def test_safety_events_and_cloud_come_from_the_recording(run_dir: Path):
    run = load_run(run_dir)
    assert run.recording_error is None
    assert run.cloud is not None and run.cloud.shape[1] == 3 and len(run.cloud) > 0
    for row in run.safety:
        assert row.activations >= 1 and row.first_s <= row.last_s
        assert row.rule in render_report(run)


def test_hardware_run_without_metrics_still_has_every_section(run_dir: Path):
    (run_dir / "metrics.json").unlink()
    summary = json.loads((run_dir / "runtime_summary.json").read_text())
    summary.update(termination="fault", faults=["joint_state_lost: joint state 332.9 ms old <b>"])
    (run_dir / "runtime_summary.json").write_text(json.dumps(summary))
    sections = _sections(write_report(run_dir).read_text())
    assert list(sections) == list(SECTIONS)
    assert "hardware run" in sections["coverage-over-steps"] and "hardware run" in sections["per-tooth-coverage"]
    assert "joint_state_lost: joint state 332.9 ms old &lt;b&gt;" in sections["faults"]   # escaped
    assert "safety fault" in sections["termination"]


def test_not_a_run_folder_exits_2(tmp_path: Path, capsys):
    assert main([str(tmp_path / "missing")]) == 2
    assert "no such run folder" in capsys.readouterr().err
    assert main([str(tmp_path)]) == 2
    assert "runtime_summary.json" in capsys.readouterr().err
    (tmp_path / "runtime_summary.json").write_text("{not json")
    assert main([str(tmp_path)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
