"""Scanner driver: MCAP replay through a real Zenoh loopback session (ports 7430–7436),
pluggable sources, drop-not-queue, and clear errors for corrupt or truncated recordings."""

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from oralscan.drivers import bus
from oralscan.drivers import protocol as p
from oralscan.drivers.scanner.driver import ScannerDriver, main
from oralscan.drivers.scanner.mcap_reader import RecordingError
from oralscan.drivers.scanner.replay import ReplaySource
from oralscan.drivers.scanner.source import (DepthSource, Intrinsics, SourceError, load_source,
                                             parse_source_args, register_source)
from oralscan.runtime.recorder import Recorder, RecorderConfig

KEYS = p.Keys()
K = np.array([[150.0, 0, 72], [0, 150.0, 60], [0, 0, 1]])
T0 = 1_700_000_000_000_000_000
N_FRAMES = 12


def _frame(i):
    rng = np.random.default_rng(i)
    d = rng.uniform(0.001, 0.022, (120, 144)).astype(np.float32)
    d[rng.random((120, 144)) < 0.2] = np.nan
    return d


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A recording as the runtime makes it: camera_info + depth per frame, plus other traffic.
    Returns (path, [(stamp, info payload, depth payload)])."""
    path = tmp_path_factory.mktemp("rec") / "scan.mcap"
    frames = []
    with Recorder(path, RecorderConfig(chunk_size=64 * 1024)) as rec:
        for i in range(N_FRAMES):
            stamp = T0 + i * 50_000_000
            info = p.encode(p.CAMERA_INFO, p.camera_info(stamp, K, 144, 120, "scanner"))
            depth = p.encode(p.IMAGE, p.depth_image(stamp, _frame(i), "scanner"))
            rec.record(KEYS.joint_states, p.JOINT_STATE,
                       p.encode(p.JOINT_STATE, p.joint_state(stamp, np.zeros(7), np.zeros(7))), stamp)
            rec.record(KEYS.camera_info, p.CAMERA_INFO, info, stamp + 10, stamp)
            rec.record(KEYS.depth, p.IMAGE, depth, stamp + 20, stamp)
            frames.append((stamp, info, depth))
    return path, frames


def _collect(session):
    rings = {KEYS.depth: bus.RingBuffer(1000), KEYS.camera_info: bus.RingBuffer(1000)}
    bus.subscribe(session, KEYS.depth, p.IMAGE, rings[KEYS.depth].put)
    bus.subscribe(session, KEYS.camera_info, p.CAMERA_INFO, rings[KEYS.camera_info].put)
    return rings


def _wait(predicate, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_replay_reproduces_frames_byte_for_byte_over_zenoh(recording):
    path, frames = recording
    port = 7430
    with bus.open_session(listen=[bus.endpoint(port)]) as rx, \
            bus.open_session(connect=[bus.endpoint(port)]) as tx:
        assert bus.wait_for_peers(tx) and bus.wait_for_peers(rx)
        rings = _collect(rx)
        watcher = bus.LivelinessWatcher(rx, KEYS)
        driver = ScannerDriver(tx, ReplaySource(path, speed=10.0), KEYS, drop_when_lagging=False,
                               wait_for_subscriber_s=5.0)
        result = {}
        runner = threading.Thread(target=lambda: result.setdefault("stats", driver.run()))
        runner.start()
        assert watcher.wait("scanner_driver", True, 10.0)
        runner.join(30.0)
        assert not runner.is_alive()
        stats = result["stats"]
        assert (stats.produced, stats.published, stats.dropped, stats.rejected) == (N_FRAMES, N_FRAMES, 0, 0)
        assert _wait(lambda: len(rings[KEYS.depth]) >= N_FRAMES and len(rings[KEYS.camera_info]) >= N_FRAMES)
        depth = rings[KEYS.depth].drain()
        info = rings[KEYS.camera_info].drain()
        assert [r.payload for r in depth] == [f[2] for f in frames]
        assert [r.payload for r in info] == [f[1] for f in frames]
        assert [p.stamp_ns(r.decode()) for r in depth] == [f[0] for f in frames]
        assert all(r.schema == p.IMAGE for r in depth)
        assert watcher.wait("scanner_driver", False, 10.0)  # token gone when the replay ended
        watcher.close()


def test_replay_paces_by_recorded_stamps(recording):
    path, frames = recording
    src = ReplaySource(path, speed=0)
    with src:
        stamps = [s for s, _ in src.frames()]
        intr = src.intrinsics()
    assert stamps == [f[0] for f in frames]
    assert np.array_equal(intr.K, K) and (intr.width, intr.height, intr.frame_id) == (144, 120, "scanner")
    with pytest.raises(ValueError, match="speed"):
        ReplaySource(path, speed=-1)


def _truncated(path, tmp_path, fraction):
    data = path.read_bytes()
    out = tmp_path / f"trunc_{fraction}.mcap"
    out.write_bytes(data[: int(len(data) * fraction)])
    return out


def test_truncated_recording_gives_a_clear_error(recording, tmp_path):
    path, _ = recording
    for fraction in (0.05, 0.5, 0.95):
        with pytest.raises(RecordingError, match="truncated"):
            ReplaySource(_truncated(path, tmp_path, fraction)).open()


def test_corrupt_recording_gives_a_clear_error(recording, tmp_path):
    path, _ = recording
    data = bytearray(path.read_bytes())
    mid = len(data) // 3
    data[mid:mid + 32] = b"\xa5" * 32
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="corrupt"):
        ReplaySource(bad).open()
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00" * 100)
    with pytest.raises(RecordingError, match="junk.mcap"):
        ReplaySource(junk).open()


def test_recording_without_depth_is_refused(tmp_path):
    path = tmp_path / "nodepth.mcap"
    with Recorder(path) as rec:
        rec.record_msg(KEYS.estop, p.ESTOP, p.make(p.ESTOP), T0)
    with pytest.raises(RecordingError, match="no depth frames"):
        ReplaySource(path).open()


def test_cli_reports_a_truncated_recording(recording, tmp_path, capsys):
    path, _ = recording
    code = main(["--source", f"replay:{_truncated(path, tmp_path, 0.5)}", "--listen", bus.endpoint(7431)])
    assert code == 2
    assert "truncated" in capsys.readouterr().err
    assert main(["--source", "no_such_module_xyz:Thing"]) == 2
    assert "cannot import" in capsys.readouterr().err


def test_cli_replays_a_recording_in_a_subprocess(recording):
    path, frames = recording
    port = 7432
    with bus.open_session(listen=[bus.endpoint(port)]) as rx:
        rings = _collect(rx)
        proc = subprocess.run(
            [sys.executable, "-m", "oralscan.drivers.scanner.driver", "--source", f"replay:{path}",
             "--speed", "0", "--no-drop", "--wait-subscriber", "10", "--connect", bus.endpoint(port)],
            capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, proc.stderr
        assert _wait(lambda: len(rings[KEYS.depth]) >= N_FRAMES)
        assert [r.payload for r in rings[KEYS.depth].drain()] == [f[2] for f in frames]


class BurstSource(DepthSource):
    """A test source producing frames back to back as fast as it can (no pacing)."""

    def __init__(self, count=200, bad_every=0):
        self.count = count
        self.bad_every = bad_every
        self._closed = False

    def open(self):
        self._closed = False

    def intrinsics(self):
        return Intrinsics(K, 144, 120, "scanner")

    def frames(self):
        for i in range(self.count):
            if self._closed:
                return
            depth = np.full((120, 144), 0.01, np.float32)
            if self.bad_every and i % self.bad_every == 0:
                depth[0, 0] = np.inf
            yield T0 + i, depth

    def close(self):
        self._closed = True


def test_lagging_publisher_drops_and_counts(tmp_path):
    port = 7433
    with bus.open_session(listen=[bus.endpoint(port)]) as rx, \
            bus.open_session(connect=[bus.endpoint(port)]) as tx:
        bus.wait_for_peers(tx)
        rings = _collect(rx)
        source = load_source("test_scanner_driver:BurstSource", count=300, bad_every=50)
        driver = ScannerDriver(tx, source, KEYS, drop_when_lagging=True, wait_for_subscriber_s=5.0)
        stats = driver.run()
        assert stats.produced == 300
        assert stats.published + stats.dropped + stats.rejected == 300
        assert stats.rejected <= 6
        assert _wait(lambda: len(rings[KEYS.depth]) >= 1)
        stamps = [p.stamp_ns(r.decode()) for r in rings[KEYS.depth].drain()]
        assert stamps == sorted(stamps) and len(stamps) <= stats.published


def test_source_loading():
    assert parse_source_args(["speed=2.5", "serial=A12", "flags=[1,2]"]) == {
        "speed": 2.5, "serial": "A12", "flags": [1, 2]}
    with pytest.raises(SourceError, match="key=value"):
        parse_source_args(["oops"])
    with pytest.raises(SourceError, match="not a DepthSource"):
        load_source("oralscan.drivers.protocol:Keys")
    with pytest.raises(SourceError, match="must be"):
        load_source("replay")
    with pytest.raises(SourceError, match="bad arguments"):
        load_source("test_scanner_driver:BurstSource", nope=1)
    register_source("burst", lambda arg, **kw: BurstSource(int(arg), **kw))
    src = load_source("burst:5")
    with src:
        assert len(list(src.frames())) == 5
        assert src.camera_info(7).header.stamp.nanosec == 7
    assert isinstance(load_source("replay:/nonexistent.mcap"), ReplaySource)
    with pytest.raises(RecordingError, match="cannot open"):
        load_source("replay:/nonexistent.mcap").open()
