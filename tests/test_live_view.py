"""``oralscan-view``: the live Foxglove view, seen through a real WebSocket client.

The client here speaks the Foxglove WebSocket protocol itself (serverInfo → advertise → subscribe →
binary message frames: opcode 1, uint32 subscription id, uint64 log time, payload) and decodes
every frame by its channel's schema: ros2msg/CDR with the project's typestore, protobuf from the
advertised FileDescriptorSet, JSON. foxglove-sdk 0.30 speaks the subprotocol ``foxglove.sdk.v1``
(the Foxglove app offers it beside the older ``foxglove.websocket.v1``); the client offers both.

- ``test_view_serves_every_channel_of_a_replayed_scan``: the view runs as its own process
  (``python -m oralscan.runtime.live_view``), a Zenoh client of the test's session; the test
  replays the integration scan's recording (``test_service_twin.twin_scan``, a short real twin
  scan shared with the other integration tests; it holds the runtime's MemoryVoxels) onto the
  bus, plus the per-tooth coverage the twin's evaluator publishes, and every channel must arrive
  with decodable messages; the voxel cubes must be the memory voxels the runtime published.
- ``test_view_during_live_twin_scan`` (slow): the same during a real ``oralscan-runtime --robot
  twin --once`` scan, the view connected to the runtime's endpoint.
"""

from __future__ import annotations

import base64
import json
import os
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.sync.client import connect

from oralscan.drivers import bus, protocol
from oralscan.drivers.protocol import TOOTH_COVERAGE, Keys, ToothCoverage, encode_tooth_coverage
from oralscan.runtime.cli import free_port
from oralscan.runtime.live_view import RAW_TOPICS, LiveView, LiveViewConfig, open_bus, view_topics
from oralscan.runtime.recorder import read_raw
from oralscan.runtime.runtime_config import CONFIG_DIR, load_runtime_config
from oralscan.runtime.view_scene import (NO_VALUE_RGBA, colour_ramp, evenly, frustum_segments,
                                         nearest_tooth_coverage, point_density)

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
WORKSPACE = load_runtime_config(CONFIG_DIR / "twin.toml").workspace
K = np.array([[103.5, 0.0, 72.0], [0.0, 103.5, 60.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------------------------
# A minimal Foxglove WebSocket client
# --------------------------------------------------------------------------------------------

class FoxgloveClient:
    """Connects, collects the advertised channels, subscribes to all and decodes what arrives."""

    def __init__(self, port: int) -> None:
        self.ws = connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, proxy=None,
                          max_size=None, open_timeout=10, legacy=True)
        self.server_info = json.loads(self.ws.recv(timeout=10))
        assert self.server_info["op"] == "serverInfo", self.server_info
        self.channels: dict[int, dict] = {}
        self.messages: dict[str, list] = {}
        self._subs: dict[int, dict] = {}
        self._proto: dict[str, type] = {}

    def read_advertise(self, want: int, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while len(self.channels) < want and time.monotonic() < deadline:
            frame = self.ws.recv(timeout=max(0.01, deadline - time.monotonic()))
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    self.channels.update({c["id"]: c for c in msg["channels"]})

    def subscribe_all(self) -> None:
        subs = [{"id": i, "channelId": cid} for i, cid in enumerate(sorted(self.channels))]
        self._subs = {s["id"]: self.channels[s["channelId"]] for s in subs}
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def _decode(self, channel: dict, payload: bytes):
        enc, name = channel["encoding"], channel["schemaName"]
        if enc == "cdr":
            assert channel["schemaEncoding"] == "ros2msg"
            return protocol.decode(name, payload, name)
        if enc == "json":
            return json.loads(payload)
        assert enc == "protobuf" and channel["schemaEncoding"] == "protobuf", channel
        if name not in self._proto:
            fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
            pool = descriptor_pool.DescriptorPool()
            for f in fds.file:
                pool.Add(f)
            self._proto[name] = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
        return self._proto[name].FromString(payload)

    def collect(self, until, timeout_s: float) -> None:
        """Receive and decode frames until ``until(self)`` or the timeout."""
        deadline = time.monotonic() + timeout_s
        while not until(self) and time.monotonic() < deadline:
            try:
                frame = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    self.channels.update({c["id"]: c for c in msg["channels"]})
                continue
            opcode, sub_id, log_time = struct.unpack_from("<BIQ", frame, 0)
            assert opcode == 1, opcode
            channel = self._subs[sub_id]
            payload = bytes(frame[13:])
            self.messages.setdefault(channel["topic"], []).append(
                (log_time, payload, self._decode(channel, payload)))

    def close(self) -> None:
        self.ws.close()


def _expected_topics(ns: str = "oralscan") -> set[str]:
    keys = Keys(ns)
    raw = {Keys.topic(getattr(keys, name)) for name in RAW_TOPICS}
    return raw | set(view_topics(ns).values())


def _start_view(connect_endpoint: str) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen([sys.executable, "-m", "oralscan.runtime.live_view", "--connect", connect_endpoint,
                             "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    line = proc.stdout.readline()
    assert "serving ws://127.0.0.1:" in line, line + proc.stdout.read() if proc.poll() is not None else line
    return proc, int(line.split("ws://127.0.0.1:")[1].split()[0])


def _stop(proc: subprocess.Popen) -> str:
    proc.terminate()
    out, _ = proc.communicate(timeout=20)
    return out


def _jaw_tooth_coverage(stamp_ns: int, step: int, per_tooth: dict[int, float]) -> ToothCoverage:
    """What the twin's evaluator publishes: coverage of the scanned jaw's teeth, with the
    centroids of the teeth's reference samples in world (jaw at the workspace centre)."""
    from oralscan.sim_twin.jaws import ReferenceSurfaces
    from oralscan.sim_twin.node import resolve_jaw
    ref = ReferenceSurfaces.from_jaw(resolve_jaw("held-out:0", "lower"))
    ids = np.asarray(ref.tooth_ids)
    centroids = np.array([ref.points[(ref.tooth == t) & ~ref.is_gum].mean(axis=0) for t in ids])
    centroids = centroids + np.asarray(WORKSPACE.centre)
    cov = np.array([per_tooth.get(int(t), 0.0) for t in ids])
    return ToothCoverage(stamp_ns, step, ids, cov, centroids, float(cov.mean()), 0.5 * float(cov.mean()),
                         0.75 * float(cov.mean()), 0.0003)


def _check_every_channel(client: FoxgloveClient) -> None:
    got = set(client.messages)
    advertised = {c["topic"] for c in client.channels.values()}
    assert advertised == _expected_topics(), advertised ^ _expected_topics()
    assert got == advertised, f"no message on {sorted(advertised - got)}"


def _check_scene(client: FoxgloveClient) -> None:
    """The derived channels carry the scene: frustum in the scanner frame, the memory's voxels as
    cubes (exactly the published MemoryVoxels, up to the cap), coloured cloud."""
    topics = view_topics("oralscan")
    frustum = client.messages[topics["frustum"]][-1][2]
    assert frustum.entities[0].frame_id == "scanner" and len(frustum.entities[0].lines[0].points) == 32
    cap = LiveViewConfig().max_voxels
    published = {protocol.stamp_ns(m[2]): protocol.memory_voxels_arrays(m[2])
                 for m in client.messages["/oralscan/runtime/memory_voxels"]}
    for _, _, update in client.messages[topics["voxels"]]:
        cubes = {e.id: np.array([[c.pose.position.x, c.pose.position.y, c.pose.position.z] for c in e.cubes])
                 for e in update.entities}
        assert set(cubes) == {"occupied", "frontier"}
        stamp = update.entities[0].timestamp.seconds * 1_000_000_000 + update.entities[0].timestamp.nanos
        mv = published[stamp]                         # drawn from a MemoryVoxels the client also got
        assert len(mv.occupied) > 0 and len(mv.frontier) > 0
        for kind, flat in (("occupied", mv.occupied), ("frontier", mv.frontier)):
            want = mv.origin + (np.stack(np.unravel_index(evenly(flat, cap), mv.shape), axis=1) + 0.5) * mv.voxel_size
            np.testing.assert_allclose(cubes[kind].reshape(-1, 3), want, atol=1e-9)
    cloud = client.messages[topics["cloud"]][-1][2]
    assert cloud.frame_id == "world" and cloud.point_stride == 24
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "red", "green", "blue", "alpha", "density", "coverage"]
    assert len(cloud.data) // cloud.point_stride > 0
    status = client.messages[topics["status"]][-1][2]
    assert status["state"] in ("idle", "approach", "scanning", "done", "fault", "retract"), status
    assert status["text"]


# --------------------------------------------------------------------------------------------
# Geometry (no bus)
# --------------------------------------------------------------------------------------------

def test_frustum_far_corners_project_to_image_corners():
    segs = frustum_segments(K, 144, 120, 0.001, 0.022)
    assert segs.shape == (16, 2, 3)
    far = segs[4:8, 0]
    assert np.allclose(far[:, 2], 0.022)
    px = far @ K.T
    assert np.allclose(px[:, :2] / px[:, 2:], [[0, 0], [144, 0], [144, 120], [0, 120]])
    with pytest.raises(ValueError):
        frustum_segments(K, 144, 120, 0.02, 0.01)


def test_point_density_counts_points_per_voxel():
    pts = WORKSPACE.grid_origin + np.array([[0.0005, 0.0005, 0.0005], [0.0015, 0.0005, 0.0005],
                                            [0.0025, 0.0005, 0.0005], [-0.001, 0.0, 0.0]])
    assert point_density(pts, WORKSPACE).tolist() == [2.0, 2.0, 1.0, 0.0]   # last one outside the grid


def test_voxel_cap_draws_every_kth_voxel():
    flat = np.arange(25)
    assert evenly(flat, 30) is flat
    assert evenly(flat, 10).tolist() == list(range(0, 25, 3)) and len(evenly(flat, 10)) <= 10


def test_points_take_the_coverage_of_the_nearest_tooth_and_colours_ramp():
    centroids = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
    pts = np.array([[0.001, 0, 0], [0.009, 0, 0], [0.5, 0, 0]])
    cov = nearest_tooth_coverage(pts, centroids, np.array([0.2, 0.9]), max_distance=0.005)
    assert cov[0] == pytest.approx(0.2) and cov[1] == pytest.approx(0.9) and np.isnan(cov[2])
    rgba = colour_ramp(np.array([0.0, 1.0, np.nan]))
    assert rgba[0, 0] > rgba[0, 1] and rgba[1, 1] > rgba[1, 0] and tuple(rgba[2]) == NO_VALUE_RGBA


def test_view_config_refuses_bad_values():
    from oralscan.drivers.config import ConfigError, from_dict
    with pytest.raises(ConfigError, match="rate_hz"):
        from_dict(LiveViewConfig, {"rate_hz": 500.0})
    with pytest.raises(ConfigError, match="frustum_near"):
        LiveViewConfig(frustum_near=0.03, frustum_far=0.02)
    assert LiveViewConfig().host == "127.0.0.1"


def test_cli_without_endpoint_or_bus_exits_nonzero(capsys):
    from oralscan.runtime.live_view import main
    assert main([]) == 2
    assert main(["--connect", bus.endpoint(free_port()), "--wait-s", "0.3", "--port", "0"]) == 1
    assert "no Zenoh peer answered" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# In-process: the rate bound (newest value wins) and "nothing built for nobody"
# --------------------------------------------------------------------------------------------

def test_depth_burst_is_superseded_not_queued():
    port = free_port()
    keys = Keys("lvrate")
    with bus.open_session(listen=[bus.endpoint(port)]) as hub, open_bus([bus.endpoint(port)], [], 10.0) as s:
        view = LiveView(s, LiveViewConfig(port=0, rate_hz=5.0), keys, WORKSPACE)
        view.start()
        client = FoxgloveClient(view.port)
        try:
            client.read_advertise(len(_expected_topics("lvrate")))
            client.subscribe_all()
            pub = bus.Publisher(hub, keys.depth, protocol.IMAGE)
            deadline = time.monotonic() + 10
            while not pub.matched and time.monotonic() < deadline:
                time.sleep(0.02)
            frames = [protocol.depth_image(1000 + i, np.full((120, 144), 0.01 + 1e-4 * i, np.float32))
                      for i in range(100)]
            for msg in frames:                      # far faster than 5 Hz
                pub.put(msg)
            # the publisher's DROP congestion control may shed the burst's tail on the sending
            # side (that is Zenoh, not the view); the newest frame, sent again once the link is
            # idle, must then reach the client
            time.sleep(0.3)
            pub.put(frames[-1])
            topic = Keys.topic(keys.depth)
            client.collect(lambda c: any(m[2].header.stamp.nanosec == 1099 for m in c.messages.get(topic, [])), 20)
        finally:
            client.close()
            view.close()
    got = client.messages[topic]
    stamps = [protocol.stamp_ns(m[2]) for m in got]
    assert stamps[-1] == 1099                       # the newest frame always gets through
    assert len(got) < len(frames) / 2               # the burst was superseded, not queued
    assert stamps == sorted(stamps)
    assert view.published["depth"] == len(got)
    assert view.superseded["depth"] + view.published["depth"] <= len(frames)


# --------------------------------------------------------------------------------------------
# The view process during a replayed scan (integration)
# --------------------------------------------------------------------------------------------

def _replay(hub, mcap: Path, duration_s: float) -> dict[str, list[bytes]]:
    """Publish every recorded message on its key, paced to last about ``duration_s``."""
    msgs = list(read_raw(mcap))
    pubs = {m.topic.lstrip("/"): bus.Publisher(hub, m.topic.lstrip("/"), m.typename) for m in msgs}
    sent: dict[str, list[bytes]] = {}
    t0 = msgs[0].log_time_ns
    scale = duration_s / max(1e-9, (msgs[-1].log_time_ns - t0) / 1e9)
    start = time.monotonic()
    for m in msgs:
        key = m.topic.lstrip("/")
        lag = start + (m.log_time_ns - t0) / 1e9 * scale - time.monotonic()
        if lag > 0:
            time.sleep(lag)
        pubs[key].put_payload(m.payload)
        sent.setdefault(m.topic, []).append(m.payload)
    return sent


def test_view_serves_every_channel_of_a_replayed_scan():
    from test_service_twin import twin_scan
    scan = twin_scan()
    metrics = json.loads((scan.run_dir / "metrics.json").read_text())
    per_tooth = {int(k): float(v) for k, v in metrics.get("per_tooth", {}).items()}
    port = free_port()
    with bus.open_session(listen=[bus.endpoint(port)]) as hub:
        proc, ws_port = _start_view(bus.endpoint(port))
        client = None
        try:
            client = FoxgloveClient(ws_port)
            client.read_advertise(len(_expected_topics()))
            client.subscribe_all()
            probe = bus.Publisher(hub, Keys().status, protocol.RUNTIME_STATUS)
            deadline = time.monotonic() + 20
            while not probe.matched and time.monotonic() < deadline:
                time.sleep(0.05)
            assert probe.matched, "the view never subscribed to the bus"
            sent = _replay(hub, scan.mcap, duration_s=3.0)
            contact = protocol.make(protocol.CONTACT_EVENT, header=protocol.header(time.time_ns(), "world"),
                                    body_a="scanner", body_b="jaw", penetration=0.0002, force=1.5)
            # a contact and a safety event (a short scan need not have either), as the twin and the
            # supervisor would publish them
            event = protocol.make(protocol.SAFETY_EVENT, header=protocol.header(time.time_ns(), "world"),
                                  rule=3, rule_name="tcp_speed", reaction=1,
                                  detail="tcp speed 0.06 m/s > 0.05 m/s", value=0.06, limit=0.05)
            for topic, key, typename, msg in (("/oralscan/twin/contact", Keys().contact, protocol.CONTACT_EVENT, contact),
                                              ("/oralscan/runtime/safety_event", Keys().safety_event,
                                               protocol.SAFETY_EVENT, event)):
                sent.setdefault(topic, []).append(bus.Publisher(hub, key, typename).put(msg))
            coverage = _jaw_tooth_coverage(time.time_ns(), metrics.get("steps", 0), per_tooth)
            payload = encode_tooth_coverage(coverage)
            hub.put(Keys().tooth_coverage, payload, encoding=bus.encoding_for(TOOTH_COVERAGE))
            sent.setdefault("/oralscan/twin/coverage", []).append(payload)
            # the recording's last cloud again, so the view colours it by the coverage just sent
            bus.Publisher(hub, Keys().cloud, protocol.POINT_CLOUD2).put_payload(sent["/oralscan/runtime/cloud"][-1])
            want = _expected_topics()
            cloud_topic = view_topics("oralscan")["cloud"]
            # the recording holds the twin's own coverage too: wait for the view to show ours
            ours = {f"t{t}": float(np.float32(c)) for t, c in zip(coverage.tooth_ids, coverage.coverage)}
            ours_values = set(np.round(coverage.coverage.astype(np.float32), 5))

            def coloured_by_ours(cloud) -> bool:
                v = _cloud_field(cloud, "coverage")
                return np.isfinite(v).any() and set(np.round(v[np.isfinite(v)], 5)) <= ours_values

            def done(c: FoxgloveClient) -> bool:
                shown = [m[2]["teeth"] for m in c.messages.get("/oralscan/view/coverage", [])]
                return (set(c.messages) >= want and bool(shown) and shown[-1] == pytest.approx(ours)
                        and any(coloured_by_ours(m[2]) for m in c.messages.get(cloud_topic, [])))
            client.collect(done, timeout_s=30)
        finally:
            if client is not None:
                client.close()
            out = _stop(proc)
    assert proc.returncode == 0, out
    _check_every_channel(client)
    _check_scene(client)
    # bus topics are forwarded byte for byte, at most one per publisher pass
    for topic, items in client.messages.items():
        if topic in sent:
            assert all(payload in sent[topic] for _, payload, _ in items), topic
    assert len(client.messages["/oralscan/arm/joint_states"]) < len(sent["/oralscan/arm/joint_states"])
    assert client.messages["/oralscan/view/coverage"][-1][2]["teeth"] == pytest.approx(ours)
    assert any(coloured_by_ours(m[2]) for m in client.messages[cloud_topic])


def _cloud_field(cloud, name: str) -> np.ndarray:
    field = next(f for f in cloud.fields if f.name == name)
    n = len(cloud.data) // cloud.point_stride
    table = np.frombuffer(cloud.data, dtype=np.uint8).reshape(n, cloud.point_stride)
    return table[:, field.offset:field.offset + 4].copy().view("<f4").reshape(-1)


@pytest.mark.slow
def test_view_during_live_twin_scan():
    """A real twin scan with the view attached to the runtime's endpoint; the test plays the
    twin evaluator's coverage publisher (that side is not wired yet)."""
    root = Path(tempfile.mkdtemp(prefix="oralscan-view-scan-"))
    cfg = root / "twin.toml"
    cfg.write_text((CONFIG_DIR / "twin.toml").read_text())
    port = free_port()
    runtime = subprocess.Popen(
        [sys.executable, "-m", "oralscan.runtime.cli", "--robot", "twin", "--once", "--horizon", "12",
         "--config", str(cfg), "--runs", str(root), "--listen", bus.endpoint(port), "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    proc, ws_port = _start_view(bus.endpoint(port))
    client = None
    try:
        client = FoxgloveClient(ws_port)
        client.read_advertise(len(_expected_topics()))
        client.subscribe_all()
        with bus.open_session(connect=[bus.endpoint(port)], mode="client") as s:
            tc = _jaw_tooth_coverage(time.time_ns(), 1, {31: 0.5, 41: 0.25})
            want = _expected_topics() - {"/oralscan/twin/contact"}   # only if the scanner touched the jaw
            deadline = time.monotonic() + 240
            while time.monotonic() < deadline and not set(client.messages) >= want and runtime.poll() is None:
                s.put(Keys().tooth_coverage, encode_tooth_coverage(tc),
                      encoding=bus.encoding_for(TOOTH_COVERAGE))
                client.collect(lambda c: set(c.messages) >= want, timeout_s=1.0)
        out, _ = runtime.communicate(timeout=240)
    finally:
        if client is not None:
            client.close()
        view_out = _stop(proc)
        if runtime.poll() is None:
            runtime.kill()
    assert proc.returncode == 0, view_out
    assert {c["topic"] for c in client.channels.values()} == _expected_topics()
    assert set(client.messages) >= want, f"no message on {sorted(want - set(client.messages))}\n{out[-2000:]}"
    _check_scene(client)


# --------------------------------------------------------------------------------------------
# The shipped layout
# --------------------------------------------------------------------------------------------

LAYOUT = Path(__file__).resolve().parents[1] / "docs" / "foxglove_layout.json"


def _panel_ids(node, config_by_id) -> list[str]:
    if isinstance(node, str):
        tabs = config_by_id.get(node, {}).get("tabs", []) if node.startswith("Tab!") else []
        return [node] + [p for t in tabs for p in _panel_ids(t["layout"], config_by_id)]
    return _panel_ids(node["first"], config_by_id) + _panel_ids(node["second"], config_by_id)


def _referenced_topics(config) -> set[str]:
    found: set[str] = set()
    if isinstance(config, dict):
        for key, value in config.items():
            if key == "topics":
                found |= set(value)
            if key in ("topicPath", "value", "imageTopic", "calibrationTopic") and isinstance(value, str):
                found.add(value.split(".")[0])
            found |= _referenced_topics(value)
    elif isinstance(config, list):
        for item in config:
            found |= _referenced_topics(item)
    return found


def _recorded_topics(ns: str = "oralscan") -> set[str]:
    """Every topic a recording can hold: the runtime records every bus topic of ``protocol.Keys``."""
    return {Keys.topic(key) for key in Keys(ns).topics()}


def test_shipped_layout_opens_the_panels_on_served_topics():
    """The layout cannot go stale silently: every topic a panel names is one the live server
    advertises or one a recording holds, and the panels the issue asks for are there."""
    layout = json.loads(LAYOUT.read_text())
    by_id = layout["configById"]
    ids = _panel_ids(layout["layout"], by_id)
    assert len(ids) == len(set(ids)) and set(ids) == set(by_id)
    kinds = {i.split("!")[0] for i in ids}
    assert {"3D", "Image", "Plot", "StateTransitions", "RawMessages"} <= kinds
    topics = _referenced_topics(by_id)
    known = _expected_topics() | _recorded_topics()
    assert topics <= known, f"layout topics neither served nor recorded: {sorted(topics - known)}"
    assert {"/tf", "/tf_static", "/oralscan/scanner/depth", "/oralscan/runtime/cloud", "/oralscan/runtime/status",
            "/oralscan/runtime/memory_voxels", "/oralscan/view/voxels", "/oralscan/twin/coverage"} <= topics
    # what the live view derives is live only; everything else the layout uses is also recorded
    assert topics - set(view_topics("oralscan").values()) <= _recorded_topics()
    # the plots, state transitions and text tabs read recorded topics only: they work on a
    # recording as well as live (only the 3D view's derived layers are live-only extras)
    for pid in ids:
        if not pid.startswith(("3D!", "Tab!")):
            used = _referenced_topics(by_id[pid])
            assert used <= _recorded_topics(), f"{pid} reads live-only {sorted(used - _recorded_topics())}"


def test_layout_check_catches_a_stale_topic():
    layout = json.loads(LAYOUT.read_text())
    layout["configById"]["RawMessages!status"]["topicPath"] = "/oralscan/runtime/old_status.state"
    topics = _referenced_topics(layout["configById"])
    assert "/oralscan/runtime/old_status" in topics - (_expected_topics() | _recorded_topics())
