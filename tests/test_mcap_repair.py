"""``oralscan-mcap-repair``: a recording whose writer was killed is made readable by the stock
``mcap`` reader (which seeks to the footer, and so fails on a crashed file).

The crash is real: a child process records with :class:`~oralscan.runtime.recorder.Recorder`
and is killed with SIGKILL while it writes (own session, killed by process group, output to
files). A second case cuts a finished recording in the middle of a chunk.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from oralscan.drivers import protocol
from oralscan.runtime.mcap_repair import main, repair
from oralscan.runtime.recorder import Recorder, RecorderConfig, RecordingError, read_raw

TOPIC = "/oralscan/arm/joint_states"

_CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    from oralscan.drivers import protocol
    from oralscan.runtime.recorder import Recorder, RecorderConfig
    path, ready = sys.argv[1], sys.argv[2]
    rec = Recorder(path, RecorderConfig(chunk_size=16384, flush_interval_s=0.05), metadata={"jaw": "seed:1"})
    i = 0
    while True:
        rec.record_msg("oralscan/arm/joint_states", protocol.JOINT_STATE,
                       protocol.joint_state(1_000_000 + i, np.full(7, i * 1e-3), np.zeros(7)), 1_000_000 + i)
        i += 1
        if i == 500:
            rec.flush()
            open(ready, "w").write("500")
        if i > 500:
            time.sleep(0.0005)
""")


def _stock_messages(path: Path) -> list[tuple[str, int, object]]:
    """(topic, log time, decoded message) of every message, read by the stock mcap reader."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        return [(ch.topic, m.log_time, protocol.decode(sc.name, m.data, sc.name))
                for sc, ch, m in reader.iter_messages(log_time_order=False)]


def _crashed_recording(tmp_path: Path) -> Path:
    path, ready = tmp_path / "scan.mcap", tmp_path / "ready"
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(path), str(ready)], stdin=subprocess.DEVNULL,
                             stdout=open(tmp_path / "child.log", "w"), stderr=subprocess.STDOUT,
                             start_new_session=True)
    try:
        deadline = time.monotonic() + 60.0
        while not ready.exists():
            assert child.poll() is None, (tmp_path / "child.log").read_text()
            assert time.monotonic() < deadline, "the recording child did not get going"
            time.sleep(0.05)
        time.sleep(0.3)  # more messages, some flushed, the last chunk open
    finally:
        os.killpg(child.pid, signal.SIGKILL)
        child.wait(timeout=10.0)
    return path


def test_a_recording_killed_with_sigkill_is_read_by_the_stock_reader_after_repair(tmp_path, capsys):
    crashed = _crashed_recording(tmp_path)
    ours = list(read_raw(crashed))                      # the project's reader copes already
    assert len(ours) >= 500
    with pytest.raises((McapError, RecordingError, ValueError, EOFError)):
        _stock_messages(crashed)                         # the stock reader does not
    size = crashed.stat().st_size

    assert main([str(crashed)]) == 0
    repaired = tmp_path / "scan.repaired.mcap"
    assert "had no footer" in capsys.readouterr().out
    assert crashed.stat().st_size == size               # the input is left alone
    stock = _stock_messages(repaired)
    assert len(stock) == len(ours)
    assert [t for _, t, _ in stock] == [m.log_time_ns for m in ours]
    for k, (topic, log_time, msg) in enumerate(stock):
        stamp, q, _ = protocol.joint_state_arrays(msg)
        assert topic == TOPIC and stamp == log_time == 1_000_000 + k
        np.testing.assert_allclose(q, np.full(7, k * 1e-3))
    with open(repaired, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == len(stock)
        assert reader.get_header().profile == "ros2"
        assert [m.metadata for m in reader.iter_metadata()] == [{"jaw": "seed:1"}]


def test_a_recording_cut_inside_a_chunk_keeps_the_chunks_before_the_cut(tmp_path):
    done = tmp_path / "done.mcap"
    with Recorder(done, RecorderConfig(chunk_size=8192)) as rec:
        for i in range(2000):
            rec.record_msg(TOPIC, protocol.JOINT_STATE, protocol.joint_state(10 + i, np.zeros(7), np.zeros(7)), 10 + i)
    cut = tmp_path / "cut.mcap"
    data = done.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    report = repair(cut, tmp_path / "fixed.mcap")
    assert not report.complete
    stock = _stock_messages(tmp_path / "fixed.mcap")
    assert 0 < len(stock) == report.messages < 2000
    assert [t for _, t, _ in stock] == list(range(10, 10 + len(stock)))   # a prefix, in order
    assert repair(done, tmp_path / "same.mcap").complete                   # a complete file copies whole
    assert len(_stock_messages(tmp_path / "same.mcap")) == 2000


def test_not_a_recording_is_one_line_exit_2_and_leaves_no_output(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"this is not an mcap file at all" * 10)
    assert main([str(bad), str(tmp_path / "out.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("oralscan-mcap-repair: ") and str(bad) in err[0]
    assert not (tmp_path / "out.mcap").exists()
    (tmp_path / "taken.mcap").write_bytes(b"")
    assert main([str(bad), str(tmp_path / "taken.mcap")]) == 2              # never overwrites
    assert "taken.mcap" in capsys.readouterr().err
