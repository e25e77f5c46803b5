"""``oralscan-view``: a live 3D view of a scan for Foxglove, as its own process beside the runtime.

    oralscan-view --connect tcp/127.0.0.1:7447            # then open ws://127.0.0.1:8765 in Foxglove

The view can never cost the control loop: it is a separate process that only *listens* to the
bus (a Zenoh client of the runtime's session, so samples reach it through the runtime's peer
without the runtime doing anything for it), and it is off unless started. Each Zenoh callback only
drops the sample into a latest-value slot (:class:`~oralscan.drivers.bus.LatestSlot`; safety
events into a bounded drop-oldest ring so a burst of hold → fault is not lost); one publisher
thread wakes at ``rate_hz``, takes the newest value of each topic, validates it
(:func:`oralscan.drivers.protocol.decode`) and logs it to the Foxglove WebSocket server; values
that arrived in between are superseded (counted, never queued). The accumulated cloud and the
memory voxels are kept until a client watches them and sent at most at ``cloud_rate_hz``. The server (``foxglove-sdk``) keeps at
most ``message_backlog`` messages per client and drops the oldest when a client lags. Nothing is
decoded or built for a channel that no client subscribes to. The server binds to 127.0.0.1 unless
``host`` is configured (it has no authentication).

Channels (the bus topics keep their recording names, so ``docs/foxglove_layout.json`` opens a live
session and a recording alike):

- the bus topics as they are (:data:`RAW_TOPICS`), ros2msg schema + CDR, topic = key with a
  leading ``/``: the TF tree on ``/tf`` (base → flange, base → tcp_target) and ``/tf_static``
  (world → base, flange → scanner → tcp; latched: fetched however late the view starts), the depth image ``/<ns>/scanner/depth`` (sensor_msgs/Image 32FC1),
  ``camera_info``, ``runtime/status``, ``runtime/tcp_target``, ``runtime/policy_step``,
  ``runtime/safety_event``, ``runtime/cloud``, ``runtime/memory_voxels`` (the memory's occupied
  and frontier voxels, ``oralscan_msgs/msg/MemoryVoxels``), ``arm/joint_states``,
  ``arm/status``, ``twin/contact`` and the twin's per-tooth coverage ``twin/coverage``
  (``oralscan_msgs/msg/ToothCoverage``; both types in ``drivers/msg`` and
  :mod:`oralscan.drivers.protocol`);
- derived, under ``/<ns>/view/``: ``frustum`` (foxglove.SceneUpdate line list in the ``scanner``
  frame, from camera_info), ``cloud`` (foxglove.PointCloud with red/green/blue/alpha fields:
  coloured by per-tooth coverage while the twin publishes it, else by observation density, plus
  float fields ``density`` and ``coverage``), ``voxels`` (foxglove.SceneUpdate cubes from the
  newest ``MemoryVoxels``: ``occupied`` grey, ``frontier`` orange — unknown voxels with a free
  6-neighbour, :func:`oralscan.runtime.memory.frontier_mask`; at most ``max_voxels`` cubes of
  each kind, evenly subsampled beyond; nothing is drawn before the first MemoryVoxels arrives),
  ``status`` (JSON: state, termination, fault and the last safety event as text) and ``coverage``
  (JSON: per-tooth coverage as numbers that plot).

The cloud and the voxel cubes are rebuilt at most ``cloud_rate_hz`` each; every other derived
channel follows its bus topic at most ``rate_hz``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import foxglove
import numpy as np
import zenoh
from foxglove.channels import PointCloudChannel, SceneUpdateChannel
from foxglove.messages import (Color, CubePrimitive, LinePrimitive, LinePrimitiveLineType,
                               PackedElementField, PackedElementFieldNumericType, Point3,
                               PointCloud, Pose, Quaternion, SceneEntity, SceneUpdate, Timestamp,
                               Vector3)
from oralscan.drivers import bus, protocol
from oralscan.drivers.config import ConfigError, from_dict, load_toml, param, to_dict
from oralscan.drivers.protocol import Keys, ProtocolError, ToothCoverage
from oralscan.drivers.secure_bus import add_security_arguments, load_security_file, plan_bus
from oralscan.drivers.security import NodeSecurity
from oralscan.runtime.observation import DEPTH_MAX, DEPTH_MIN
from oralscan.runtime.runtime_config import CONFIG_DIR, load_runtime_config
from oralscan.runtime.view_scene import (colour_ramp, evenly, frustum_segments, nearest_tooth_coverage,
                                         point_density)
from oralscan.runtime.workspace import WorkspaceConfig
from oralscan.drivers.cli_common import finish_parser

__all__ = ["LiveViewConfig", "LiveView", "RAW_TOPICS", "view_topics", "enum_names", "frustum_update",
           "cloud_message", "voxel_update", "open_bus", "main"]

RAW_TOPICS: tuple[str, ...] = ("tf", "tf_static", "depth", "camera_info", "status", "tcp_target", "policy_step",
                               "safety_event", "cloud", "memory_voxels", "joint_states", "arm_status",
                               "contact", "tooth_coverage")
"""``Keys`` attributes of the bus topics the view republishes unchanged."""


def view_topics(namespace: str) -> dict[str, str]:
    """Derived channel name → Foxglove topic, e.g. ``frustum`` → ``/oralscan/view/frustum``."""
    return {name: f"/{namespace}/view/{name}" for name in ("frustum", "cloud", "voxels", "status", "coverage")}


def enum_names(typename: str, prefix: str) -> dict[int, str]:
    """Value → name (without ``prefix``, lower case) of the ``prefix*`` constants of a .msg type."""
    return {value: name[len(prefix):].lower()
            for name, _, value in protocol.typestore().fielddefs[typename][0] if name.startswith(prefix)}


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LiveViewConfig:
    """The live view server (``oralscan-view``); every rate is an upper bound."""

    host: str = param("127.0.0.1", doc="address the WebSocket server binds to; 127.0.0.1 keeps it on "
                                       "this machine (the server has no authentication)")
    port: int = param(8765, lo=0, hi=65535, doc="WebSocket port (0: any free port, printed at start)")
    rate_hz: float = param(10.0, lo=0.2, hi=50.0, unit="Hz",
                           doc="most often each topic is republished; newer values supersede older ones")
    cloud_rate_hz: float = param(1.0, lo=0.05, hi=10.0, unit="Hz",
                                 doc="most often the view cloud, and apart from it the voxel cubes, are rebuilt and sent")
    message_backlog: int = param(64, lo=1, hi=4096,
                                 doc="messages held per client; the oldest is dropped when a client lags")
    frustum_near: float = param(DEPTH_MIN, lo=0.0, lo_open=True, hi=0.1, unit="m",
                                doc="near z-depth of the drawn frustum (the scanner's valid range)")
    frustum_far: float = param(DEPTH_MAX, lo=0.0, lo_open=True, hi=0.2, unit="m",
                               doc="far z-depth of the drawn frustum")
    tooth_radius: float = param(0.008, lo=0.0005, hi=0.05, unit="m",
                                doc="cloud points farther than this from every tooth centroid get no coverage colour")
    coverage_timeout_s: float = param(10.0, lo=0.1, hi=3600.0, unit="s",
                                      doc="after this long without ToothCoverage the cloud is coloured by density")
    density_full: float = param(64.0, lo=1.0, hi=1e6,
                                doc="cloud points per voxel drawn as full density (a flat 2 mm voxel holds 64 "
                                    "cells of 0.25 mm)")
    max_cloud_points: int = param(300_000, lo=1000, hi=50_000_000,
                                  doc="the view cloud is subsampled evenly beyond this many points")
    max_voxels: int = param(10_000, lo=100, hi=1_000_000,
                            doc="most cubes drawn per kind (occupied, frontier); beyond it every k-th voxel "
                                "is drawn, k = ceil(count / max_voxels)")

    def __post_init__(self) -> None:
        if not self.frustum_near < self.frustum_far:
            raise ConfigError(f"frustum_near = {self.frustum_near} m must be below frustum_far = {self.frustum_far} m")


# --------------------------------------------------------------------------------------------
# Foxglove message builders
# --------------------------------------------------------------------------------------------

def _ts(stamp_ns: int) -> Timestamp:
    return Timestamp(int(stamp_ns) // 1_000_000_000, int(stamp_ns) % 1_000_000_000)


_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
_U8, _F32 = PackedElementFieldNumericType.Uint8, PackedElementFieldNumericType.Float32
_CLOUD_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                         ("blue", "u1"), ("alpha", "u1"), ("density", "<f4"), ("coverage", "<f4")])
_CLOUD_FIELDS = [PackedElementField(name=name, offset=_CLOUD_DTYPE.fields[name][1],
                                    type=_U8 if _CLOUD_DTYPE.fields[name][0] == np.uint8 else _F32)
                 for name in _CLOUD_DTYPE.names]


def frustum_update(stamp_ns: int, K: np.ndarray, width: int, height: int, near: float, far: float,
                   frame_id: str = "scanner") -> SceneUpdate:
    """SceneUpdate with one frame-locked line list: the frustum of :func:`frustum_segments`."""
    segs = frustum_segments(K, width, height, near, far).reshape(-1, 3)
    line = LinePrimitive(type=LinePrimitiveLineType.LineList, thickness=2.0, scale_invariant=True,
                         points=[Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in segs],
                         color=Color(r=0.1, g=0.8, b=1.0, a=1.0), pose=Pose(position=Vector3(), orientation=_IDENTITY))
    return SceneUpdate(entities=[SceneEntity(timestamp=_ts(stamp_ns), frame_id=frame_id, id="frustum",
                                             frame_locked=True, lines=[line])])


def cloud_message(stamp_ns: int, points: np.ndarray, rgba: np.ndarray, density: np.ndarray,
                  coverage: np.ndarray, frame_id: str = "world") -> PointCloud:
    """foxglove.PointCloud of points (N, 3) m with RGBA (N, 4) uint8, density (N,) and coverage (N,)."""
    table = np.zeros(len(points), dtype=_CLOUD_DTYPE)
    for i, axis in enumerate("xyz"):
        table[axis] = points[:, i]
    for i, channel in enumerate(("red", "green", "blue", "alpha")):
        table[channel] = rgba[:, i]
    table["density"], table["coverage"] = density, coverage
    return PointCloud(timestamp=_ts(stamp_ns), frame_id=frame_id,
                      pose=Pose(position=Vector3(), orientation=_IDENTITY),
                      point_stride=_CLOUD_DTYPE.itemsize, fields=_CLOUD_FIELDS, data=table.tobytes())


def voxel_update(stamp_ns: int, occupied: np.ndarray, frontier: np.ndarray, voxel_size: float,
                 frame_id: str = "world") -> SceneUpdate:
    """SceneUpdate of two entities of cubes: ``occupied`` (grey, translucent) and ``frontier``
    (orange) voxels at world centres ``occupied`` (n, 3) m and ``frontier`` (m, 3) m."""
    size = Vector3(x=0.9 * voxel_size, y=0.9 * voxel_size, z=0.9 * voxel_size)
    entities = []
    for name, centres, colour in (("occupied", occupied, Color(r=0.75, g=0.75, b=0.8, a=0.35)),
                                  ("frontier", frontier, Color(r=1.0, g=0.55, b=0.0, a=0.6))):
        cubes = [CubePrimitive(pose=Pose(position=Vector3(x=float(c[0]), y=float(c[1]), z=float(c[2])),
                                         orientation=_IDENTITY), size=size, color=colour)
                 for c in np.asarray(centres, dtype=np.float64).reshape(-1, 3)]
        entities.append(SceneEntity(timestamp=_ts(stamp_ns), frame_id=frame_id, id=name, cubes=cubes))
    return SceneUpdate(entities=entities)


# --------------------------------------------------------------------------------------------
# The view node
# --------------------------------------------------------------------------------------------

_STATUS_SCHEMA = {
    "type": "object", "title": "oralscan.view.Status",
    "properties": {
        "state": {"type": "string"}, "step": {"type": "integer"}, "termination": {"type": "string"},
        "fault_latched": {"type": "boolean"}, "fault_code": {"type": "integer"}, "fault_text": {"type": "string"},
        "last_event": {"type": "string"}, "text": {"type": "string"},
        "control_overruns": {"type": "integer"}, "depth_frames_dropped": {"type": "integer"},
    },
}
_COVERAGE_SCHEMA = {
    "type": "object", "title": "oralscan.view.ToothCoverage",
    "properties": {
        "step": {"type": "integer"}, "avg_coverage": {"type": "number"}, "c_teeth": {"type": "number"},
        "c_adj_gum": {"type": "number"}, "q10": {"type": "number"}, "min_tooth": {"type": "number"},
        "teeth": {"type": "object", "additionalProperties": {"type": "number"}},
        "per_tooth": {"type": "array", "items": {"type": "object", "properties": {
            "tooth": {"type": "integer"}, "coverage": {"type": "number"}}}},
    },
}


class LiveView:
    """Subscribes to one namespace of the bus and serves it to Foxglove (module docstring).

    Args:
        session: an open Zenoh session (closed by the caller).
        cfg: the server's settings.
        keys: the bus namespace.
        workspace: the memory grid (for the cloud's observation density), as the runtime's config has it.
    """

    def __init__(self, session: zenoh.Session, cfg: LiveViewConfig, keys: Keys,
                 workspace: WorkspaceConfig) -> None:
        self.cfg, self.keys, self.workspace = cfg, keys, workspace
        self._session = session
        self._ctx = foxglove.Context()
        self._slots: dict[str, bus.LatestSlot[bus.Received]] = {
            name: bus.LatestSlot() for name in RAW_TOPICS if name != "safety_event"}
        self._events: bus.RingBuffer[bus.Received] = bus.RingBuffer(32)
        self._seen: dict[str, int] = {name: 0 for name in self._slots}
        self._raw: dict[str, foxglove.Channel] = {}
        for name in RAW_TOPICS:
            key = getattr(keys, name)
            self._raw[name] = self._cdr_channel(Keys.topic(key), keys.typename(key))
        topics = view_topics(keys.namespace)
        self._frustum = SceneUpdateChannel(topics["frustum"], context=self._ctx)
        self._cloud = PointCloudChannel(topics["cloud"], context=self._ctx)
        self._voxels = SceneUpdateChannel(topics["voxels"], context=self._ctx)
        self._status = self._json_channel(topics["status"], _STATUS_SCHEMA)
        self._coverage = self._json_channel(topics["coverage"], _COVERAGE_SCHEMA)
        self._states = enum_names(protocol.RUNTIME_STATUS, "STATE_")
        self._terminations = enum_names(protocol.POLICY_STEP, "TERMINATION_")
        self._reactions = enum_names(protocol.SAFETY_EVENT, "REACTION_")
        self._last_status: Any = None
        self._last_event = ""
        self._tooth: ToothCoverage | None = None
        self._tooth_recv_ns = 0
        self._cloud_pending: bus.Received | None = None
        self._cloud_dirty = False
        self._next_cloud = 0.0
        self._voxels_pending: bus.Received | None = None
        self._next_voxels = 0.0
        self.published: dict[str, int] = {}
        self.superseded: dict[str, int] = {name: 0 for name in self._slots}
        self.rejected = 0
        self._server: Any = None
        self._subs: list[Any] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="oralscan-view", daemon=True)

    def _cdr_channel(self, topic: str, typename: str) -> foxglove.Channel:
        text, _ = protocol.typestore().generate_msgdef(typename, ros_version=2)
        schema = foxglove.Schema(name=typename, encoding="ros2msg", data=text.encode("utf-8"))
        return foxglove.Channel(topic, schema=schema, message_encoding="cdr", context=self._ctx)

    def _json_channel(self, topic: str, schema: dict) -> foxglove.Channel:
        fschema = foxglove.Schema(name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode())
        return foxglove.Channel(topic, schema=fschema, message_encoding="json", context=self._ctx)

    # -- lifecycle -----------------------------------------------------------------------

    def start(self) -> int:
        """Start the WebSocket server, the subscriptions and the publisher thread; returns the port."""
        self._server = foxglove.start_server(
            name="oralscan-view", host=self.cfg.host, port=self.cfg.port, context=self._ctx,
            message_backlog_size=self.cfg.message_backlog)
        k = self.keys
        for name in RAW_TOPICS:
            key = getattr(k, name)
            sink = self._events.put if name == "safety_event" else self._slots[name].put
            # /tf_static is published once, latched: a view that comes later fetches it
            subscribe = bus.subscribe_latched if name == "tf_static" else bus.subscribe
            self._subs.append(subscribe(self._session, key, k.typename(key), sink))
        self._thread.start()
        return self.port

    @property
    def port(self) -> int:
        """The WebSocket server's port (after :meth:`start`)."""
        return int(self._server.port)

    def close(self) -> None:
        """Stop the publisher, undeclare the subscriptions and stop the server (idempotent)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        for sub in self._subs:
            sub.undeclare()
        self._subs = []
        if self._server is not None:
            self._server.stop()
            self._server = None

    # -- publisher thread ----------------------------------------------------------------

    def _run(self) -> None:
        period = 1.0 / self.cfg.rate_hz
        while not self._stop.wait(period):
            self.publish_once()

    def _take(self, name: str) -> bus.Received | None:
        newer = self._slots[name].get_newer(self._seen[name])
        if newer is None:
            return None
        seq, rec = newer
        self.superseded[name] += seq - self._seen[name] - 1
        self._seen[name] = seq
        return rec

    def _forward(self, name: str, rec: bus.Received) -> Any | None:
        """Validate ``rec`` and log its bytes unchanged; the decoded message, or None if refused."""
        try:
            msg = rec.decode()
        except ProtocolError:
            self.rejected += 1
            return None
        self._raw[name].log(rec.payload, log_time=rec.recv_ns)
        self.published[name] = self.published.get(name, 0) + 1
        return msg

    def publish_once(self, now_s: float | None = None) -> None:
        """One publisher pass: newest value of every topic out, derived channels refreshed."""
        now_s = time.monotonic() if now_s is None else now_s
        for name in self._slots:
            rec = self._take(name)
            if rec is None or name in ("cloud", "memory_voxels"):
                if rec is not None and name == "cloud":
                    self._cloud_pending, self._cloud_dirty = rec, True
                elif rec is not None:
                    self._voxels_pending = rec
                continue
            if not (self._raw[name].has_sinks() or self._derived_sinks(name)):
                continue
            msg = self._forward(name, rec)
            if msg is not None:
                self._derive(name, msg, rec.recv_ns)
        events = self._events.drain()
        if not (self._raw["safety_event"].has_sinks() or self._status.has_sinks()):
            events = []
        for rec in events:
            msg = self._forward("safety_event", rec)
            if msg is not None:
                reaction = self._reactions.get(int(msg.reaction), str(msg.reaction))
                self._last_event = f"{msg.rule_name} ({reaction}): {msg.detail}"
        if events and self._last_status is not None:
            self._publish_status(self._last_status, events[-1].recv_ns)
        if self._cloud_dirty and now_s >= self._next_cloud and self._cloud_watched():
            self._next_cloud = now_s + 1.0 / self.cfg.cloud_rate_hz
            self._cloud_dirty = False
            self._publish_cloud(self._cloud_pending)
        if (self._voxels_pending is not None and now_s >= self._next_voxels
                and (self._raw["memory_voxels"].has_sinks() or self._voxels.has_sinks())):
            self._next_voxels = now_s + 1.0 / self.cfg.cloud_rate_hz
            rec, self._voxels_pending = self._voxels_pending, None
            self._publish_voxels(rec)

    def _derived_sinks(self, name: str) -> bool:
        channel = {"camera_info": self._frustum, "status": self._status, "tooth_coverage": self._coverage}.get(name)
        if channel is not None and channel.has_sinks():
            return True
        return name == "tooth_coverage" and self._cloud.has_sinks()

    def _derive(self, name: str, msg: Any, recv_ns: int) -> None:
        if name == "camera_info":
            _, K, width, height = protocol.camera_info_arrays(msg)
            self._frustum.log(frustum_update(protocol.stamp_ns(msg), K, width, height, self.cfg.frustum_near,
                                             self.cfg.frustum_far, msg.header.frame_id or "scanner"),
                              log_time=recv_ns)
        elif name == "status":
            self._last_status = msg
            self._publish_status(msg, recv_ns)
        elif name == "tooth_coverage":
            tc = protocol.tooth_coverage_arrays(msg)
            self._tooth, self._tooth_recv_ns = tc, recv_ns
            if self._coverage.has_sinks():
                self._publish_coverage(tc, recv_ns)
            self._cloud_dirty = self._cloud_pending is not None

    def _publish_status(self, st: Any, recv_ns: int) -> None:
        state = self._states.get(int(st.state), str(st.state))
        termination = self._terminations.get(int(st.termination), str(st.termination))
        text = f"{state.upper()} step {st.step_index}"
        if termination != "none":
            text += f", ended: {termination}"
        if st.fault_latched:
            text += f", FAULT {st.fault_text}"
        self._status.log({
            "state": state, "step": int(st.step_index), "termination": termination,
            "fault_latched": bool(st.fault_latched), "fault_code": int(st.fault_code),
            "fault_text": st.fault_text, "last_event": self._last_event, "text": text,
            "control_overruns": int(st.control_overruns), "depth_frames_dropped": int(st.depth_frames_dropped),
        }, log_time=recv_ns)

    def _publish_coverage(self, tc: ToothCoverage, recv_ns: int) -> None:
        cov = tc.coverage
        self._coverage.log({
            "step": tc.step_index, "avg_coverage": tc.avg_coverage, "c_teeth": tc.c_teeth,
            "c_adj_gum": tc.c_adj_gum,
            "q10": float(np.quantile(cov, 0.1)) if len(cov) else 0.0,
            "min_tooth": float(cov.min()) if len(cov) else 0.0,
            "teeth": {f"t{int(t)}": float(c) for t, c in zip(tc.tooth_ids, cov)},
            "per_tooth": [{"tooth": int(t), "coverage": float(c)} for t, c in zip(tc.tooth_ids, cov)],
        }, log_time=recv_ns)

    def _cloud_watched(self) -> bool:
        return self._raw["cloud"].has_sinks() or self._cloud.has_sinks()

    def _publish_cloud(self, rec: bus.Received | None) -> None:
        """Forward the newest cloud (kept until a client watches) and the coloured view cloud."""
        if rec is None:
            return
        msg = self._forward("cloud", rec)
        if msg is None:
            return
        stamp, points, _ = protocol.pointcloud2_arrays(msg)
        frame = msg.header.frame_id or "world"
        if self._cloud.has_sinks():
            self._cloud.log(self._view_cloud(stamp, points, frame, rec.recv_ns), log_time=rec.recv_ns)

    def _publish_voxels(self, rec: bus.Received) -> None:
        """Forward the newest MemoryVoxels and draw its voxels as cubes, at most ``max_voxels``
        of each kind (every k-th beyond)."""
        msg = self._forward("memory_voxels", rec)
        if msg is None or not self._voxels.has_sinks():
            return
        mv = protocol.memory_voxels_arrays(msg)
        drawn = replace(mv, occupied=evenly(mv.occupied, self.cfg.max_voxels),
                        frontier=evenly(mv.frontier, self.cfg.max_voxels))
        self._voxels.log(voxel_update(mv.stamp_ns, drawn.centres("occupied"), drawn.centres("frontier"),
                                      mv.voxel_size, msg.header.frame_id or "world"), log_time=rec.recv_ns)

    def _view_cloud(self, stamp: int, points: np.ndarray, frame: str, recv_ns: int) -> PointCloud:
        if len(points) > self.cfg.max_cloud_points:
            points = points[::int(np.ceil(len(points) / self.cfg.max_cloud_points))]
        density = point_density(points, self.workspace)
        tc = self._tooth
        fresh = tc is not None and recv_ns - self._tooth_recv_ns <= self.cfg.coverage_timeout_s * 1e9
        if fresh:
            coverage = nearest_tooth_coverage(points, tc.centroids, tc.coverage, self.cfg.tooth_radius)
            rgba = colour_ramp(coverage)
        else:
            coverage = np.full(len(points), np.nan, dtype=np.float32)
            rgba = colour_ramp(np.log1p(density) / np.log1p(self.cfg.density_full))
        return cloud_message(stamp, points, rgba, density, coverage, frame)


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------

def open_bus(connect: list[str], listen: list[str], wait_s: float,
             sleep: Callable[[float], None] = time.sleep,
             security: NodeSecurity | None = None) -> zenoh.Session:
    """A Zenoh session for the view: a client of ``connect`` (retried until it answers, at most
    ``wait_s``), or a peer listening on ``listen`` that the runtime connects to. With
    ``security`` (a ``monitor`` or ``operator`` identity) it is a client of the router.

    Raises:
        TimeoutError: nothing answered on ``connect`` within ``wait_s``.
    """
    if listen:
        return bus.open_session(listen=listen, connect=connect, mode="peer", security=security)
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return bus.open_session(connect=connect, mode="client", security=security)
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline:
                raise TimeoutError(f"no Zenoh peer answered on {connect} within {wait_s} s: {exc}") from exc
            sleep(0.2)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="oralscan-view", description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint of the runtime (repeatable), e.g. tcp/127.0.0.1:7447")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="listen here instead, as a peer the runtime connects to (repeatable)")
    p.add_argument("--config", type=Path, default=None,
                   help="the runtime's TOML, for [bus].namespace and [workspace] (default: shipped twin.toml)")
    p.add_argument("--view-config", type=Path, default=None, help="TOML of LiveViewConfig keys")
    p.add_argument("--namespace", default=None, help="bus namespace (overrides the runtime config's)")
    p.add_argument("--host", default=None, help="WebSocket bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="WebSocket port (default 8765; 0 = any free port)")
    p.add_argument("--wait-s", type=float, default=120.0, help="how long to retry --connect at start, s")
    add_security_arguments(p)
    return finish_parser(p)


def _load(args: argparse.Namespace) -> tuple[LiveViewConfig, Keys, WorkspaceConfig]:
    runtime = load_runtime_config(args.config or CONFIG_DIR / "twin.toml")
    cfg = load_toml(LiveViewConfig, args.view_config) if args.view_config else LiveViewConfig()
    overrides = {k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None}
    cfg = from_dict(LiveViewConfig, {**to_dict(cfg), **overrides})
    keys = Keys(args.namespace or runtime.bus.namespace)
    return cfg, keys, runtime.workspace


def main(argv: list[str] | None = None) -> int:
    """Run the view until SIGTERM / SIGINT. Exit 0; 1 when the bus never answered; 2 on bad config."""
    args = _parser().parse_args(argv)
    try:
        plan = plan_bus("oralscan-view", load_security_file(args.security) if args.security else None,
                        ("monitor", "operator"), listen=args.listen or (), connect=args.connect or ())
    except ConfigError as exc:
        print(f"oralscan-view: {exc}", file=sys.stderr)
        return 2
    if not plan.connect and not plan.listen:
        print("oralscan-view: give --connect ENDPOINT (the runtime) or --listen ENDPOINT", file=sys.stderr)
        return 2
    try:
        cfg, keys, workspace = _load(args)
    except (ConfigError, ProtocolError) as exc:
        print(f"oralscan-view: {exc}", file=sys.stderr)
        return 2
    try:
        session = open_bus(list(plan.connect), list(plan.listen), args.wait_s, security=plan.security)
    except (TimeoutError, ValueError) as exc:
        print(f"oralscan-view: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with session:
        view = LiveView(session, cfg, keys, workspace)
        try:
            port = view.start()
            if cfg.host not in ("127.0.0.1", "localhost", "::1"):
                print(f"oralscan-view: warning: serving on {cfg.host}, reachable from other machines "
                      "without authentication", file=sys.stderr)
            print(f"oralscan-view: serving ws://{cfg.host}:{port} for namespace '{keys.namespace}'", flush=True)
            while not stop.wait(0.5):
                pass
        finally:
            view.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
