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

import numpy as np
import pytest

from oralscan.drivers import protocol
from oralscan.runtime.recorder import read_messages, read_raw
from oralscan.runtime.report import (SECTIONS, SIDES, load_coverage_map, load_run, main, render_report,
                                     state_of, write_report)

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
    # pictures: the tooth map, coverage curve, per-tooth bars, the reconstruction from three
    # sides — real PNGs; the twin's own two pictures embedded byte for byte
    for sid in ("tooth-map", "coverage-over-steps", "per-tooth-coverage", "reconstruction"):
        pngs = _inline_pngs(sections[sid])
        assert len(pngs) == 1 and pngs[0].startswith(b"\x89PNG\r\n\x1a\n"), sid
    assert _inline_pngs(sections["twin-images"]) == [(run_dir / n).read_bytes()
                                                     for n in ("reconstruction.png", "coverage.png")]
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
    page = render_report(run)
    for row in run.safety:
        assert row.activations >= 1 and row.first_s <= row.last_s
        assert row.rule in page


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


def _chips(section: str) -> dict[int, dict[str, str]]:
    return {int(t): dict(re.findall(r'data-([a-z]+)="([a-z]+)"', attrs))
            for t, attrs in re.findall(r'<span class="tooth [a-z]+" data-tooth="(\d+)"([^>]*)>', section)}


def test_tooth_map_shows_each_tooth_and_side_against_the_reference(run_dir: Path):
    """The per-tooth map: one chip per reference tooth with its state and each side's state, and
    a region table, all agreeing with the twin's metrics (computed from the same reference)."""
    metrics = json.loads((run_dir / "metrics.json").read_text())
    sections = _sections(write_report(run_dir).read_text())
    chips = _chips(sections["tooth-map"])
    assert set(chips) == {int(t) for t in metrics["per_tooth"]}
    for t, cov in metrics["per_tooth"].items():
        chip = chips[int(t)]
        assert chip["state"] == state_of(cov), t
        for side in SIDES:
            c = metrics["region_coverage"][t][side]
            assert chip[side] == state_of(float("nan") if c is None else c), (t, side)
    table = dict(re.findall(r'<tr data-tooth="(\d+)">(.*?)</tr>', sections["region-coverage"], flags=re.S))
    assert set(map(int, table)) == set(chips)
    for t, row in table.items():
        cells = re.findall(r'<td class="num[^"]*">([^<]*)</td>', row)
        want = [metrics["per_tooth"][t]] + [metrics["region_coverage"][t][s] for s in SIDES]
        assert cells == ["—" if w is None else f"{w:.2f}" for w in want]
    for state in ("covered", "thin", "missed"):
        assert state in sections["tooth-map"]


def test_a_tooth_left_unscanned_reads_missed_on_every_side(run_dir: Path):
    cmap = load_coverage_map(run_dir / "coverage_map.npz")
    teeth = cmap.teeth
    with np.load(run_dir / "coverage_map.npz") as z:
        arrays = dict(z)
    best = max(teeth, key=cmap.coverage)
    other = next(t for t in teeth if t != best)
    arrays["covered"] = arrays["covered"] & (arrays["tooth"] != best)      # the best tooth: nothing covered
    arrays["covered"] |= arrays["tooth"] == other                          # another: all of it
    np.savez_compressed(run_dir / "coverage_map.npz", **arrays)
    chips = _chips(_sections(write_report(run_dir).read_text())["tooth-map"])
    assert chips[best] == {"state": "missed", **{s: "missed" for s in SIDES}}
    assert chips[other]["state"] == "covered"
    assert all(chips[other][s] == "covered" for s in SIDES if np.isfinite(cmap.coverage(other, s)))


def test_times_count_from_the_recording_start_and_tf_is_on_the_bridge_keys(run_dir: Path):
    mcap = run_dir / "scan.mcap"
    t0 = next(iter(read_raw(mcap))).log_time_ns
    first: dict[str, int] = {}
    for rec in read_messages(mcap, ["/oralscan/runtime/safety_event"]):
        if rec.msg.reaction:
            first.setdefault(rec.msg.rule_name, rec.log_time_ns)
    run = load_run(run_dir)
    assert {r.rule for r in run.safety} == set(first)
    for row in run.safety:
        assert row.first_s == pytest.approx((first[row.rule] - t0) / 1e9, abs=1e-6)
    # TF: /tf_static once (world → base, flange → scanner → tcp), /tf the moving part only
    static = list(read_messages(mcap, ["/tf_static"]))
    assert len(static) == 1
    assert [(p, c) for _, p, c, _ in protocol.tf_transforms(static[0].msg)] == [
        ("world", "base"), ("flange", "scanner"), ("scanner", "tcp")]
    moving = list(read_messages(mcap, ["/tf"]))
    assert moving and all({(p, c) for _, p, c, _ in protocol.tf_transforms(m.msg)} <= {
        ("base", "flange"), ("base", "tcp_target")} for m in moving)
    assert not list(read_raw(mcap, ["/oralscan/tf"]))


def test_a_fault_is_listed_once(run_dir: Path):
    summary = json.loads((run_dir / "runtime_summary.json").read_text())
    summary.update(termination="fault", faults=["contact: scanner touched the jaw (2.1 N)"] * 2
                   + ["estop: engaged by ctl"])
    (run_dir / "runtime_summary.json").write_text(json.dumps(summary))
    run = load_run(run_dir)
    assert [f.rule for f in run.faults] == ["contact", "estop"]
    section = _sections(render_report(run))["faults"]
    assert section.count("scanner touched the jaw") == 1 and section.count("engaged by ctl") == 1
