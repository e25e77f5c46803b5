"""Recordings survive the runtime's death: SIGKILL, SIGTERM and a full disk, mid-scan.

The runtime is the real ``oralscan-runtime`` process, here directly on the twin's namespace (no
proxy): what the driver receives is exactly what the runtime sent.

* SIGKILL: the MCAP has no footer; the reader's linear scan yields every message but those of
  about the last second (the recorder flushes its open chunk every 0.5 s), and the twin's FR3
  driver brakes the arm on its setpoint timeout.
* SIGTERM: the runtime brakes, the recording is finalized (summary and footer present).
* Disk full (a 16 MiB tmpfs filled up mid-scan): the write error is reported on the bus as a
  fault and the arm brakes; the file keeps what was written before.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from oralscan.drivers.protocol import Keys
from oralscan.runtime.recorder import RecordingError, read_messages, read_raw

from harness import TWIN_NS, wait_until
from report import ROWS, Row

pytestmark = pytest.mark.timeout(300)
FLUSH_S = 0.5            # [recording.mcap].flush_interval_s


def _node(name: str) -> str:
    return f"tests/faults/test_crash_recordings.py::{name}"


def _mcap(run) -> Path:
    return run.rt.run_dir / "scan.mcap"


def _stop_row(run, fault: str, expected: str, t_sig: int, test: str) -> tuple[Row, float | None]:
    """The row of a signal: how long until the arm was at rest (ms), from the measured states."""
    wait_until(lambda: run.monitor.settled_at(t_sig) is not None, 10.0, poll_s=0.2)
    settled = run.monitor.settled_at(t_sig)
    at_rest_ms = None if settled is None else (settled - t_sig) * 1e-6
    row = Row(fault, expected, deadline_ms=None, latency_ms=at_rest_ms,
              violations=len(run.checker.violations), test=test)
    row.notes.append("latency column = signal → the arm holds within 2 mrad for 0.5 s (0: it stood still "
                     "between targets at the signal)")
    return row, at_rest_ms


def test_sigkill_mid_scan_leaves_a_readable_recording(bench):
    T = _node("test_sigkill_mid_scan_leaves_a_readable_recording")
    run = bench.scanning_run("sigkill", direct=True, steps=4)
    time.sleep(1.0)
    t_kill = run.rt.signal(signal.SIGKILL)
    code = run.rt.wait(30)
    row, at_rest_ms = _stop_row(run, "runtime SIGKILL mid-scan",
                                "driver brakes (setpoint timeout 50 ms); MCAP readable but for the last ≤ 1 s",
                                t_kill, T)
    run.finish()
    path = _mcap(run)
    with pytest.raises(RecordingError, match="truncated"):
        list(read_raw(path, allow_truncated=False))
    msgs = list(read_messages(path))
    last = max(m.log_time_ns for m in msgs)
    lost_ms = (t_kill - last) * 1e-6
    topics = {m.topic for m in msgs}
    row.recorded = f"yes, all but the last {lost_ms:.0f} ms"
    row.observed = (f"exit {code}; arm at rest {at_rest_ms:.0f} ms after the kill" if at_rest_ms is not None
                    else f"exit {code}; arm still moving")
    ok = code == -signal.SIGKILL and lost_ms <= 1000.0 and at_rest_ms is not None and not row.violations
    row.verdict = "ok" if ok else "FAILED"
    row.notes.append(f"{len(msgs)} messages readable")
    ROWS.append(row)
    assert code == -signal.SIGKILL
    k = Keys(TWIN_NS)
    assert {Keys.topic(k.joint_states), Keys.topic(k.depth), Keys.topic(k.joint_command)} <= topics, topics
    assert lost_ms <= 1000.0, f"the recording ends {lost_ms:.0f} ms before the kill"
    after = sum(1 for t in run.monitor.driver_command_recv if t > t_kill + int(0.1e9))
    assert at_rest_ms is not None, (f"the arm did not come to rest after the runtime died ({len(run.monitor.arm)} "
                                    f"states seen, {after} joint_command samples reached the driver after the kill)")
    assert not run.checker.violations, run.checker.violations[:5]


def test_sigterm_mid_scan_finalizes_the_recording(bench):
    T = _node("test_sigterm_mid_scan_finalizes_the_recording")
    run = bench.scanning_run("sigterm", direct=True, steps=4)
    time.sleep(0.5)
    t_term = run.rt.signal(signal.SIGTERM)
    code = run.rt.wait(60)
    row, at_rest_ms = _stop_row(run, "runtime SIGTERM mid-scan",
                                "brake (external_fault: shutdown), finalized MCAP, exit 0 (service stopped)",
                                t_term, T)
    run.finish()
    path = _mcap(run)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    msgs = list(read_raw(path, allow_truncated=False))   # raises if not finalized
    shutdown = [r for r, _ in (run.recorded or []) if r == "external_fault"]
    row.recorded = "yes (finalized, summary present)" if summary is not None and shutdown else "no"
    row.observed = f"exit {code}; shutdown fault recorded: {bool(shutdown)}; arm at rest: {at_rest_ms is not None}"
    row.verdict = "ok" if summary is not None and shutdown and at_rest_ms is not None else "FAILED"
    ROWS.append(row)
    assert summary is not None and summary.statistics is not None and summary.statistics.message_count == len(msgs)
    assert shutdown, "the shutdown brake is not in the recording"
    assert at_rest_ms is not None, "the arm did not come to rest"
    assert not run.checker.violations, run.checker.violations[:5]
    assert code == 0, run.rt.log_text()[-800:]


@pytest.mark.slow
def test_sigterm_exit_status_is_zero(bench):
    run = bench.scanning_run("sigterm_exit", direct=True, steps=2)
    run.rt.signal(signal.SIGTERM)
    code = run.finish()
    assert code == 0, f"exit status {code}"


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def _fill(path: Path) -> int:
    """Write zeros into ``path`` until the file system is full; returns when it is (ns)."""
    block = b"\0" * (256 * 1024)
    with open(path, "wb", buffering=0) as f:
        try:
            while True:
                f.write(block)
        except OSError:
            pass
        try:
            while True:
                f.write(b"\0" * 512)
        except OSError:
            pass
    return time.time_ns()


def test_disk_full_is_reported_and_the_scan_stops_safely(bench, tmp_path):
    T = _node("test_disk_full_is_reported_and_the_scan_stops_safely")
    mnt = tmp_path / "small_disk"
    if not _mount_tmpfs(mnt, "16m"):
        pytest.skip("cannot mount a tmpfs here (not root)")
    try:
        run = bench.scanning_run("disk_full", direct=True, steps=3, run_root=mnt / "runs")
        t_full = _fill(mnt / "filler.bin")
        run.observe("recorder's disk full mid-scan", t_full, 30.0,
                    expected="FAULT (external_fault: recording failed), arm brakes",
                    rules=("external_fault",), deadline_ms=FLUSH_S * 1000, test=T, until_exit=True)
        run.finish()
        row = run.evaluate(run.windows[-1])
        faults = [e.detail for e in run.monitor.faults()]
        row.notes.append(f"exit {run.exit_code}; faults on the bus: {faults[:2]}")
        path = _mcap(run)
        n = sum(1 for _ in read_raw(path))           # what was written before is readable
        row.notes.append(f"{n} messages readable from the file")
        if row.recorded.startswith("no"):   # the disk is full: the fault can only be on the bus
            row.recorded = "no (disk full): on the bus and in status"
            row.problems = [p for p in row.problems if p != "not in the recording"]
        row.verdict = "ok" if not row.problems else "; ".join(row.problems)
        assert not row.problems, (row.verdict, row.observed, row.notes)
        assert any("recording failed" in d for d in faults), faults
        assert n > 0
        assert not run.checker.violations, run.checker.violations[:5]
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
        shutil.rmtree(mnt, ignore_errors=True)
