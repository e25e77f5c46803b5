"""A chaos proxy between the drivers' namespace and the runtime's, and the fault kinds it applies.

The twin runs on namespace ``twin``, the runtime under test on ``oralscan``; nothing connects
them except :class:`ChaosProxy`, which subscribes to every topic of one side and republishes the
raw bytes (encoding unchanged) on the other, and mirrors the drivers' liveliness tokens onto the
runtime's side. While a :class:`Fault` is injected on a stream, every sample of that stream goes
through it first: the fault decides what is forwarded, when, and with what bytes.

Streams (the topic attribute names of :class:`oralscan.drivers.protocol.Keys`):

* drivers → runtime: ``joint_states``, ``arm_status``, ``depth``, ``camera_info``, ``contact``;
* runtime → drivers: ``joint_command``, ``status``, ``tcp_target``, ``policy_step``,
  ``safety_event``, ``cloud``, ``tf`` (the twin's evaluator follows the last ones).

Timing: immediate forwards are published from the Zenoh callback; delayed ones by one dispatcher
thread from a time-ordered heap. All stamps are ``time.time_ns()`` (the bus's host clock).
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import zenoh

from oralscan.drivers import protocol
from oralscan.drivers.protocol import Keys

__all__ = ["DRIVER_TO_RUNTIME", "RUNTIME_TO_DRIVER", "Fault", "Drop", "Stall", "Delay",
           "Duplicate", "Reorder", "Freeze", "Garbage", "AllNanDepth", "DropEvery", "ChaosProxy"]

DRIVER_TO_RUNTIME = ("joint_states", "arm_status", "depth", "camera_info", "contact")
# Not "tf" / "tf_static": their keys are global (the ROS 2 bridge's /tf), the same on both sides, so
# a route would feed the proxy its own output.
RUNTIME_TO_DRIVER = ("joint_command", "status", "tcp_target", "policy_step", "safety_event",
                     "cloud")

Out = list[tuple[float, bytes]]
"""What a fault forwards for one sample: (delay s, payload bytes) pairs, possibly none."""


class Fault:
    """Decides what happens to each sample of a stream while injected (default: pass through)."""

    name = "forward"

    def apply(self, payload: bytes) -> Out:
        """The (delay s, payload) pairs to forward for ``payload``."""
        return [(0.0, payload)]


class Drop(Fault):
    """Forward nothing (a dead link, a killed driver's topic)."""

    name = "drop"

    def apply(self, payload: bytes) -> Out:
        return []


class DropEvery(Fault):
    """Drop every ``n``-th sample (``n`` = 2: every other depth frame)."""

    name = "drop_every"

    def __init__(self, n: int) -> None:
        if n < 2:
            raise ValueError(f"n = {n} must be >= 2")
        self.n, self._i = n, 0

    def apply(self, payload: bytes) -> Out:
        self._i += 1
        return [] if self._i % self.n == 0 else [(0.0, payload)]


class Stall(Drop):
    """Forward nothing while injected (a stalled link or driver loop); the samples of the gap
    are lost, the stream resumes when the fault is cleared."""

    name = "stall"


class Delay(Fault):
    """Forward every sample ``delay_s`` late (a constant transport delay)."""

    name = "delay"

    def __init__(self, delay_s: float) -> None:
        self.delay_s = float(delay_s)

    def apply(self, payload: bytes) -> Out:
        return [(self.delay_s, payload)]


class Duplicate(Fault):
    """Forward every sample twice."""

    name = "duplicate"

    def apply(self, payload: bytes) -> Out:
        return [(0.0, payload), (0.0, payload)]


class Reorder(Fault):
    """Swap consecutive pairs: hold one sample back and send it after the next."""

    name = "reorder"

    def __init__(self) -> None:
        self._held: bytes | None = None

    def apply(self, payload: bytes) -> Out:
        if self._held is None:
            self._held = payload
            return []
        held, self._held = self._held, None
        return [(0.0, payload), (0.0, held)]


class Freeze(Fault):
    """Keep sending the sample that was current at injection (stuck driver re-publishing its
    cached state): same bytes, same stamp, at the stream's own rate."""

    name = "freeze"

    def __init__(self) -> None:
        self._frozen: bytes | None = None

    def apply(self, payload: bytes) -> Out:
        if self._frozen is None:
            self._frozen = payload
        return [(0.0, self._frozen)]


class Garbage(Fault):
    """Replace every sample by random bytes of ``size`` bytes (default: the sample's size);
    ``extra`` more garbage samples follow each one (a burst at ``1 + extra`` × the rate)."""

    name = "garbage"

    def __init__(self, size: int | None = None, extra: int = 0, seed: int = 0) -> None:
        self.size, self.extra = size, int(extra)
        self._rng = np.random.default_rng(seed)

    def apply(self, payload: bytes) -> Out:
        n = len(payload) if self.size is None else self.size
        return [(0.0, self._rng.integers(0, 256, n, dtype=np.uint8).tobytes())
                for _ in range(1 + self.extra)]


class AllNanDepth(Fault):
    """Valid depth images (same stamp, size and intrinsics) whose every pixel is NaN (no return)."""

    name = "all_nan"

    def apply(self, payload: bytes) -> Out:
        msg = protocol.decode(protocol.IMAGE, payload)
        stamp, depth = protocol.depth_array(msg)
        nan = np.full_like(depth, np.nan)
        return [(0.0, protocol.encode(protocol.IMAGE, protocol.depth_image(stamp, nan, msg.header.frame_id)))]


@dataclass
class _Route:
    stream: str
    publisher: zenoh.Publisher
    typename: str
    last_forward_ns: int | None = None


def _undeclare_when_free(publisher: zenoh.Publisher, timeout_s: float = 2.0) -> None:
    """Undeclare ``publisher``; a subscriber callback that began before its subscriber was
    undeclared may still be in ``put`` on a Zenoh thread, and zenoh-python then refuses with
    "Already borrowed": wait for it to finish."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            publisher.undeclare()
            return
        except RuntimeError as exc:
            if "Already borrowed" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.01)


class ChaosProxy:
    """Forwards ``driver_ns`` ↔ ``runtime_ns`` on ``session`` and applies injected faults.

    Args:
        session: an open Zenoh session that reaches both sides (closed by the caller).
        driver_ns: the drivers' (twin's) namespace.
        runtime_ns: the runtime's namespace.
        on_command: called with each ``joint_command`` payload the runtime sent, as it is
            forwarded (the limit checker); runs on a Zenoh thread, must not block.
    """

    def __init__(self, session: zenoh.Session, driver_ns: str = "twin", runtime_ns: str = "oralscan",
                 on_command: Callable[[bytes, int], None] | None = None) -> None:
        self._z = session
        self.driver_keys, self.runtime_keys = Keys(driver_ns), Keys(runtime_ns)
        self._on_command = on_command
        self._faults: dict[str, Fault] = {}
        self._lock = threading.Lock()
        self._heap: list[tuple[int, int, str, bytes, zenoh.Encoding]] = []
        self._seq = itertools.count()
        self._wake = threading.Condition()
        self._stop = threading.Event()
        self._routes: dict[str, _Route] = {}
        self._subs: list = []
        self._tokens: dict[str, zenoh.LivelinessToken] = {}
        self._killed: set[str] = set()
        self._live_sub = None
        self._thread = threading.Thread(target=self._dispatch, name="chaos-dispatch", daemon=True)

    # -- lifecycle -----------------------------------------------------------------------
    def start(self) -> "ChaosProxy":
        """Declare every route and the liveliness mirror; returns self."""
        for stream in DRIVER_TO_RUNTIME + RUNTIME_TO_DRIVER:
            src, dst = ((self.driver_keys, self.runtime_keys) if stream in DRIVER_TO_RUNTIME
                        else (self.runtime_keys, self.driver_keys))
            typename = protocol.TOPIC_TYPES[stream]
            pub = self._z.declare_publisher(getattr(dst, stream), express=True,
                                            congestion_control=zenoh.CongestionControl.DROP)
            self._routes[stream] = _Route(stream, pub, typename)
            self._subs.append(self._z.declare_subscriber(getattr(src, stream), self._callback(stream)))
        self._live_sub = self._z.liveliness().declare_subscriber(self.driver_keys.alive_all, self._on_alive,
                                                                 history=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Undeclare everything and stop the dispatcher."""
        self._stop.set()
        with self._wake:
            self._wake.notify_all()
        self._thread.join(timeout=2.0)
        if self._live_sub is not None:
            self._live_sub.undeclare()
        for s in self._subs:
            s.undeclare()
        with self._lock:
            tokens, self._tokens = list(self._tokens.values()), {}
        for t in tokens:
            t.undeclare()
        for r in self._routes.values():
            _undeclare_when_free(r.publisher)

    def __enter__(self) -> "ChaosProxy":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- faults --------------------------------------------------------------------------
    def inject(self, fault: Fault, *streams: str) -> int:
        """Apply ``fault`` to ``streams`` (all when none named); returns the injection time (ns)."""
        streams = streams or tuple(self._routes)
        for s in streams:
            if s not in self._routes:
                raise ValueError(f"unknown stream {s!r}; streams: {sorted(self._routes)}")
        with self._lock:
            for s in streams:
                self._faults[s] = fault
        return time.time_ns()

    def clear(self, *streams: str) -> int:
        """Stop faulting ``streams`` (all when none named); returns the time (ns)."""
        with self._lock:
            for s in streams or tuple(self._faults):
                self._faults.pop(s, None)
        return time.time_ns()

    def last_forward_ns(self, stream: str) -> int | None:
        """When the newest sample of ``stream`` was forwarded (ns), None before the first."""
        return self._routes[stream].last_forward_ns

    def kill_driver(self, node: str, *streams: str) -> int:
        """Simulate a killed driver: its token vanishes on the runtime side and ``streams`` go
        silent. Returns the time (ns) the token was undeclared."""
        for s in streams:
            self.inject(Drop(), s)
        with self._lock:
            self._killed.add(node)
            token = self._tokens.pop(node, None)
        if token is not None:
            token.undeclare()
        return time.time_ns()

    def revive_driver(self, node: str, *streams: str) -> None:
        """Undo :meth:`kill_driver` (the token is mirrored again if the driver still holds it)."""
        self.clear(*streams)
        with self._lock:
            self._killed.discard(node)
        self._push(0, "__alive__", node.encode(), (zenoh.Encoding.ZENOH_BYTES, None))

    # -- internals -----------------------------------------------------------------------
    def _callback(self, stream: str):
        route_pub = self._routes[stream].publisher

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            payload = sample.payload.to_bytes()
            with self._lock:
                fault = self._faults.get(stream)
            now = time.time_ns()
            out = [(0.0, payload)] if fault is None else _safe_apply(fault, payload)
            for delay, data in out:
                if delay <= 0.0:
                    self._forward(stream, route_pub, data, (sample.encoding, sample.source_info), now)
                else:
                    self._push(now + int(delay * 1e9), stream, data, (sample.encoding, sample.source_info))
        return on_sample

    def _forward(self, stream: str, pub: zenoh.Publisher, data: bytes, meta: _Meta, now: int) -> None:
        enc, source = meta  # the sender's source info travels on: the proxy is transparent
        pub.put(data, encoding=enc, source_info=source)
        route = self._routes[stream]
        route.last_forward_ns = now
        if stream == "joint_command" and self._on_command is not None:
            self._on_command(data, now)

    def _push(self, due_ns: int, stream: str, data: bytes, meta: _Meta) -> None:
        with self._wake:
            heapq.heappush(self._heap, (due_ns, next(self._seq), stream, data, meta))
            self._wake.notify()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            node = self.driver_keys.node_of(str(sample.key_expr))
        except protocol.ProtocolError:
            return
        kind = "__alive__" if sample.kind == zenoh.SampleKind.PUT else "__gone__"
        self._push(0, kind, node.encode(), (zenoh.Encoding.ZENOH_BYTES, None))

    def _liveliness(self, kind: str, node: str) -> None:
        """Declare/undeclare the mirrored token (dispatcher thread, never a Zenoh callback)."""
        with self._lock:
            if kind == "__alive__" and node not in self._killed and node not in self._tokens:
                self._tokens[node] = self._z.liveliness().declare_token(self.runtime_keys.alive(node))
                return
            token = self._tokens.pop(node, None) if kind == "__gone__" else None
        if token is not None:
            token.undeclare()

    def _dispatch(self) -> None:
        while not self._stop.is_set():
            with self._wake:
                if not self._heap:
                    self._wake.wait(0.05)
                    continue
                due = self._heap[0][0]
                now = time.time_ns()
                if due > now:
                    self._wake.wait((due - now) * 1e-9)
                    continue
                _, _, stream, data, meta = heapq.heappop(self._heap)
            if stream in ("__alive__", "__gone__"):
                self._liveliness(stream, data.decode())
            else:
                self._forward(stream, self._routes[stream].publisher, data, meta, time.time_ns())


_Meta = tuple[zenoh.Encoding, "zenoh.SourceInfo | None"]
"""A sample's encoding and source info, kept with it while it waits in the proxy."""


def _safe_apply(fault: Fault, payload: bytes) -> Out:
    """A fault that cannot parse the sample (e.g. AllNanDepth on garbage) forwards it unchanged."""
    try:
        return fault.apply(payload)
    except protocol.ProtocolError:
        return [(0.0, payload)]
