"""MCAP recorder: ros2 profile, read-back of every topic in order, crash tolerance, corruption."""

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading

import numpy as np
import pytest
from mcap.reader import make_reader

from oralscan.drivers import protocol as p
from oralscan.drivers.config import ConfigError, from_dict
from oralscan.runtime.recorder import (Recorder, RecorderConfig, RecordingError, read_messages,
                                       read_raw)

KEYS = p.Keys()
T0 = 1_700_000_000_000_000_000


def _depth(i):
    d = np.full((120, 144), 0.005 + 1e-4 * i, np.float32)
    d[i % 120, :: 3] = np.nan
    return d


def _write_scan(rec, steps=30):
    """A miniature scan: bus traffic as raw bytes plus the runtime's decisions. Returns what was
    recorded, as (topic, typename, log_time, payload) in recording order."""
    expected = []

    def raw(key, typename, msg, t):
        payload = p.encode(typename, msg)
        rec.record(key, typename, payload, t, p.stamp_ns(msg) if hasattr(msg, "header") else t)
        expected.append((p.Keys.topic(key), typename, t, payload))

    def decision(key, typename, msg, t):
        rec.record_msg(key, typename, msg, t)
        expected.append((p.Keys.topic(key), typename, t, p.encode(typename, msg)))

    K = np.array([[150.0, 0, 72], [0, 150.0, 60], [0, 0, 1]])
    for i in range(steps):
        t = T0 + i * 50_000_000
        raw(KEYS.joint_states, p.JOINT_STATE, p.joint_state(t - 1000, np.full(7, 0.01 * i), np.zeros(7)), t)
        raw(KEYS.depth, p.IMAGE, p.depth_image(t - 2000, _depth(i)), t + 1)
        raw(KEYS.camera_info, p.CAMERA_INFO, p.camera_info(t - 2000, K, 144, 120), t + 2)
        step = p.make(p.POLICY_STEP, header=p.header(t, "world"), step_index=i,
                      raw_action=np.array([np.nan if i == 3 else 0.1, 0, 0, 0, 0, 0], np.float32),
                      target_pose=p.pose_msg(np.eye(4)))
        decision(KEYS.policy_step, p.POLICY_STEP, step, t + 3)
        decision(KEYS.joint_command, p.JOINT_STATE, p.joint_state(t + 4, np.full(7, 0.01 * i), np.zeros(7)), t + 4)
        decision(KEYS.tcp_target, p.POSE_STAMPED, p.pose_stamped(t + 5, np.eye(4)), t + 5)
        decision(KEYS.tf, p.TF_MESSAGE, p.tf_message([(t, "world", "base", np.eye(4))]), t + 6)
        decision(KEYS.status, p.RUNTIME_STATUS, p.make(p.RUNTIME_STATUS, header=p.header(t, ""), state=2,
                                                      step_index=i), t + 7)
        if i % 10 == 9:
            pts = np.random.default_rng(i).uniform(-0.03, 0.03, (500, 3)).astype(np.float32)
            decision(KEYS.cloud, p.POINT_CLOUD2, p.pointcloud2(t, pts), t + 8)
    return expected


def _compare(path, expected, **kwargs):
    got = list(read_raw(path, **kwargs))
    assert [(g.topic, g.typename, g.log_time_ns, g.payload) for g in got] == expected[: len(got)]
    return got


def test_write_and_read_back_every_topic_in_order(tmp_path):
    path = tmp_path / "scan.mcap"
    with Recorder(path, metadata={"jaw_seed": "3"}) as rec:
        expected = _write_scan(rec)
        assert rec.counts()["/oralscan/scanner/depth"] == 30
    got = _compare(path, expected)
    assert len(got) == len(expected)
    decoded = list(read_messages(path))
    assert {m.topic for m in decoded} == {p.Keys.topic(k) for k in (
        KEYS.joint_states, KEYS.depth, KEYS.camera_info, KEYS.policy_step, KEYS.joint_command,
        KEYS.tcp_target, KEYS.tf, KEYS.status, KEYS.cloud)}
    times = [m.log_time_ns for m in decoded]
    assert times == sorted(times)
    depth = [m for m in decoded if m.topic == "/oralscan/scanner/depth"]
    assert np.array_equal(p.depth_array(depth[7].msg)[1], _depth(7), equal_nan=True)
    assert np.isnan(next(m.msg for m in decoded if m.topic == "/oralscan/runtime/policy_step"
                         and m.msg.step_index == 3).raw_action[0])
    only = list(read_messages(path, topics=[KEYS.joint_command]))
    assert len(only) == 30 and all(m.typename == p.JOINT_STATE for m in only)

    # the file is a proper ros2-profile MCAP with a summary
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(expected)
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        schema = next(s for s in summary.schemas.values() if s.name == p.IMAGE)
        assert schema.data.decode() == p.msgdef(p.IMAGE)


def test_close_is_idempotent_and_recording_after_close_fails(tmp_path):
    rec = Recorder(tmp_path / "a.mcap")
    rec.record_msg(KEYS.estop, p.ESTOP, p.make(p.ESTOP, engaged=True), T0)
    rec.close()
    rec.close()
    assert rec.closed
    with pytest.raises(RecordingError, match="closed"):
        rec.record_msg(KEYS.estop, p.ESTOP, p.make(p.ESTOP), T0)
    assert [m.msg.engaged for m in read_messages(tmp_path / "a.mcap")] == [True]
    with pytest.raises(RecordingError, match="already exists"):
        Recorder(tmp_path / "a.mcap")


def test_one_topic_one_type_and_size_limits(tmp_path):
    with Recorder(tmp_path / "b.mcap") as rec:
        rec.record_msg(KEYS.tcp_target, p.POSE_STAMPED, p.pose_stamped(1, np.eye(4)), T0)
        with pytest.raises(RecordingError, match="carries"):
            rec.record_msg(KEYS.tcp_target, p.ESTOP, p.make(p.ESTOP), T0)
        with pytest.raises(RecordingError, match="size limit"):
            rec.record(KEYS.joint_states, p.JOINT_STATE, bytes(5000), T0)
        with pytest.raises(p.ProtocolError):
            rec.record_msg(KEYS.joint_command, p.JOINT_STATE,
                           p.joint_state(1, np.zeros(7), np.zeros(7)).__class__(
                               header=p.header(1, ""), name=[], position=np.zeros(0),
                               velocity=np.zeros(0), effort=np.zeros(0)), T0)


def test_concurrent_recording_from_threads(tmp_path):
    path = tmp_path / "c.mcap"
    per_thread = 300
    with Recorder(path, RecorderConfig(chunk_size=8192)) as rec:
        def work(tid):
            for i in range(per_thread):
                rec.record_msg(f"oralscan/test/t{tid}", p.JOINT_STATE,
                               p.joint_state(i, np.full(7, float(tid)), np.zeros(7)), T0 + i)
        threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    got = list(read_messages(path))
    assert len(got) == 4 * per_thread
    for tid in range(4):
        mine = [m for m in got if m.topic == f"/oralscan/test/t{tid}"]
        assert [p.stamp_ns(m.msg) for m in mine] == list(range(per_thread))
        assert all(m.msg.position[0] == tid for m in mine)


def test_crash_copy_keeps_everything_flushed(tmp_path):
    """Copy the file's bytes while the recorder is still open (as a crash would leave them):
    every message written before the last flush reads back."""
    path = tmp_path / "live.mcap"
    rec = Recorder(path, RecorderConfig(chunk_size=1 << 20, flush_interval_s=10.0))
    expected = _write_scan(rec, steps=20)
    rec.flush()  # what the periodic flusher does every flush_interval_s
    n_flushed = len(expected)
    expected += _write_scan(rec, steps=5)  # still in the open chunk at the "crash"
    crash = tmp_path / "crash.mcap"
    shutil.copyfile(path, crash)
    got = _compare(crash, expected)
    assert len(got) == n_flushed
    with pytest.raises(RecordingError, match="truncated"):
        list(read_raw(crash, allow_truncated=False))
    rec.close()
    assert len(list(read_raw(path))) == len(expected)


def test_periodic_flusher_writes_out_a_quiet_chunk(tmp_path):
    path = tmp_path / "quiet.mcap"
    with Recorder(path, RecorderConfig(chunk_size=1 << 20, flush_interval_s=0.05)) as rec:
        rec.record_msg(KEYS.estop, p.ESTOP, p.make(p.ESTOP, engaged=True), T0)
        deadline = threading.Event()
        for _ in range(200):  # no more messages: the flusher thread must write the chunk
            if len(list(read_raw(path))) == 1:
                break
            deadline.wait(0.02)
        assert [m.topic for m in read_raw(path)] == ["/oralscan/runtime/estop"]


def test_truncated_mid_file_yields_complete_chunks(tmp_path):
    path = tmp_path / "full.mcap"
    with Recorder(path, RecorderConfig(chunk_size=16 * 1024)) as rec:
        expected = _write_scan(rec, steps=30)
    data = path.read_bytes()
    previous = -1
    for fraction in (0.1, 0.3, 0.5, 0.7):  # the tail holds the summary: cut inside the data
        cut = tmp_path / f"cut{fraction}.mcap"
        cut.write_bytes(data[: int(len(data) * fraction)])
        got = _compare(cut, expected)
        assert previous <= len(got) < len(expected)
        previous = len(got)
        with pytest.raises(RecordingError, match="truncated"):
            list(read_raw(cut, allow_truncated=False))
    assert previous > 0


@pytest.mark.parametrize("where", [0.0, 0.3, 0.6])
def test_corrupt_file_raises_a_clear_error(tmp_path, where):
    path = tmp_path / "ok.mcap"
    with Recorder(path, RecorderConfig(chunk_size=16 * 1024)) as rec:
        _write_scan(rec, steps=20)
    data = bytearray(path.read_bytes())
    start = max(0, int(len(data) * where))
    data[start:start + 64] = bytes(64 * [0x5A])
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="bad.mcap"):
        list(read_messages(bad))


def test_not_an_mcap_file(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all" * 10)
    with pytest.raises(RecordingError, match="corrupt"):
        list(read_messages(junk))
    with pytest.raises(RecordingError, match="cannot open"):
        list(read_messages(tmp_path / "missing.mcap"))


def test_config_is_validated():
    assert from_dict(RecorderConfig, {"flush_interval_s": 1.0}).flush_interval_s == 1.0
    with pytest.raises(ConfigError, match="flush_interval_s"):
        from_dict(RecorderConfig, {"flush_interval_s": 100.0})
    with pytest.raises(ConfigError, match="compression"):
        from_dict(RecorderConfig, {"compression": "gzip"})


def test_killed_process_leaves_a_readable_prefix(tmp_path):
    """A recorder process killed with SIGKILL (no close) leaves a file whose complete chunks —
    written by the periodic flusher — read back as a gap-free prefix of what it recorded."""
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import sys, time
        from oralscan.drivers import protocol as p
        from oralscan.runtime.recorder import Recorder, RecorderConfig
        rec = Recorder({str(path)!r}, RecorderConfig(chunk_size=1 << 20, flush_interval_s=0.05))
        i = 0
        while True:
            rec.record_msg("oralscan/runtime/estop", p.ESTOP, p.make(p.ESTOP, header=p.header(i, "")), i)
            i += 1
            if i % 100 == 0:
                print(i, flush=True)
            time.sleep(0.0005)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if int(line) >= 600:
                break
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(30)
    stamps = [m.log_time_ns for m in read_messages(path)]
    assert len(stamps) > 0 and stamps == list(range(len(stamps)))
    with pytest.raises(RecordingError, match="truncated"):
        list(read_raw(path, allow_truncated=False))
