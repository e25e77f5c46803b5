"""``oralscan-replay``: a recorded twin scan reruns with zero differences; tampering is reported.

The recording is the integration scan of ``test_service_twin.py`` (run once per test process);
the slow tests (``--runslow``) record one more with ``[registration] enabled``: its replay rebuilds
the pose corrector and reproduces the decisions and the memory voxels.
Tolerance: actions are recorded as float32 and compared within 1e-6 + 1e-5·|value|; the replay
of an untampered file reproduces every decision exactly (max deviation ~1e-15, float64 rounding).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from oralscan.drivers import protocol
from oralscan.runtime import replay as replay_mod
from oralscan.runtime.recorder import Recorder, read_messages, read_raw
from oralscan.runtime.replay import ReplayError, replay

from test_service_twin import twin_scan


def _rewrite(src: Path, dst: Path, topic: str, index: int, change) -> None:
    """Copy a recording, passing the ``index``-th message on ``topic`` through ``change(msg)``."""
    seen = 0
    with Recorder(dst) as rec:
        for raw in read_raw(src):
            payload = raw.payload
            if raw.topic == topic:
                if seen == index:
                    msg = change(protocol.decode(raw.typename, payload, raw.typename))
                    payload = protocol.encode(raw.typename, msg)
                seen += 1
            rec.record(raw.topic, raw.typename, payload, raw.log_time_ns, raw.publish_time_ns)


def test_replay_of_recorded_scan_has_no_differences():
    scan = twin_scan()
    assert scan.returncode == 0, scan.output
    report = replay(scan.mcap)
    assert report.scans == 1
    assert report.steps_recorded >= 1
    assert report.steps_replayed == report.steps_recorded
    assert report.memory_checked >= 1        # the memory itself, not only the decisions
    assert report.differences == []
    assert report.max_abs_error < 1e-9


def _scan_start_params(mcap: Path) -> dict:
    return json.loads(next(read_messages(mcap, ["/oralscan/runtime/scan/start"])).msg.data)


def test_replay_builds_the_recorded_corrector():
    """Replay builds its session with the service's function (build_scan_session): a recorded
    ``[registration] enabled`` gives it the pose corrector, as the live worker had."""
    params = _scan_start_params(twin_scan().mcap)
    assert replay_mod._Scan(params, None, None).session.corrector is None
    params["config"]["registration"]["enabled"] = True
    assert replay_mod._Scan(params, None, None).session.corrector is not None


@pytest.mark.slow
def test_replay_of_a_scan_recorded_with_registration_has_no_differences():
    """A twin scan recorded with ``[registration] enabled`` (its own run, ~25 s on an idle host:
    slow) replays with no difference in the decisions or the memory voxels."""
    scan = twin_scan(registration=True)
    assert scan.returncode == 0, scan.output
    assert _scan_start_params(scan.mcap)["config"]["registration"]["enabled"] is True
    report = replay(scan.mcap)
    assert report.steps_recorded >= 1 and report.steps_replayed == report.steps_recorded
    assert report.memory_checked >= 1
    assert report.differences == []
    assert report.max_abs_error < 1e-9


@pytest.mark.slow
def test_replay_without_the_recorded_corrector_differs(tmp_path):
    """The same recording replayed with the corrector switched off in its scan-start record
    (what the replay did before it built its session as the service does) does not reproduce
    the memory: so the faithful replay above really reran the corrector."""
    scan = twin_scan(registration=True)
    stripped = tmp_path / "no-corrector.mcap"

    def change(msg):
        params = json.loads(msg.data)
        params["config"]["registration"]["enabled"] = False
        return dataclasses.replace(msg, data=json.dumps(params))
    _rewrite(scan.mcap, stripped, "/oralscan/runtime/scan/start", 0, change)
    report = replay(stripped)
    assert report.differences
    assert {d.field for d in report.differences} & {"memory occupied voxels", "memory frontier voxels",
                                                    "raw_action", "target_pose"}


def test_cli_exit_codes(capsys, tmp_path):
    scan = twin_scan()
    assert replay_mod.main([str(scan.mcap), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["differences"] == [] and out["steps_replayed"] == out["steps_recorded"]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n garbage")
    assert replay_mod.main([str(bad)]) == 2
    assert str(bad) in capsys.readouterr().err


def test_tampered_action_is_reported(tmp_path):
    scan = twin_scan()
    tampered = tmp_path / "tampered.mcap"

    def change(msg):
        raw = np.array(msg.raw_action, dtype=np.float32)
        raw[0] += 0.25
        return dataclasses.replace(msg, raw_action=raw)
    _rewrite(scan.mcap, tampered, "/oralscan/runtime/policy_step", 2, change)
    report = replay(tampered)
    fields = {(d.step, d.field) for d in report.differences}
    assert fields == {(2, "raw_action")}


def test_tampered_depth_frame_is_reported(tmp_path):
    """A changed depth frame changes the memory, so the decision taken on it (or after it) differs."""
    scan = twin_scan()
    steps = [protocol.stamp_ns(m) for m in
             (protocol.decode(r.typename, r.payload, r.typename)
              for r in read_raw(scan.mcap, ["/oralscan/runtime/policy_step"]))]
    depth_stamps = [protocol.stamp_ns(protocol.decode(r.typename, r.payload, r.typename))
                    for r in read_raw(scan.mcap, ["/oralscan/scanner/depth"])]
    index = depth_stamps.index(steps[0])
    tampered = tmp_path / "tampered.mcap"

    def change(msg):
        stamp, depth = protocol.depth_array(msg)
        return protocol.depth_image(stamp, np.full_like(depth, 0.004), msg.header.frame_id)
    _rewrite(scan.mcap, tampered, "/oralscan/scanner/depth", index, change)
    report = replay(tampered)
    assert report.differences
    assert {d.field for d in report.differences} & {"raw_action", "target_pose", "scaled_action"}


def test_recording_without_scan_start_is_refused(tmp_path):
    scan = twin_scan()
    stripped = tmp_path / "stripped.mcap"
    with Recorder(stripped) as rec:
        for raw in read_raw(scan.mcap):
            if raw.topic != "/oralscan/runtime/scan/start":
                rec.record(raw.topic, raw.typename, raw.payload, raw.log_time_ns, raw.publish_time_ns)
    with pytest.raises(ReplayError, match="no scan-start record"):
        replay(stripped)
