"""Zenoh plumbing for the OralScan bus: sessions, typed publishers, hand-over buffers, liveliness.

eclipse-zenoh 1.x has no asyncio API: subscriber callbacks run on Zenoh's threads. The rule here
is that a callback only hands data over — it never decodes, blocks, waits or calls Zenoh:

- :func:`subscribe` wraps each sample as a :class:`Received` (raw CDR bytes, declared schema,
  receive time) and passes it to a sink: a :class:`LatestSlot` (keep only the newest), a
  :class:`RingBuffer` (bounded, drops the oldest and counts it) or any non-blocking callable
  such as ``lambda r: loop.call_soon_threadsafe(handle, r)``. The consumer decodes
  (:meth:`Received.decode`), so the bytes stay available to the recorder exactly as received.
- :class:`Publisher` validates and encodes a message and publishes it with the encoding
  ``application/cdr;<typename>`` that :func:`oralscan.drivers.protocol.decode` checks.
- :func:`declare_alive` / :class:`LivelinessWatcher` track which nodes are up.

Sessions come from :func:`open_session`: multicast scouting off and explicit endpoints (tests and
the twin use ``tcp/127.0.0.1:<port>``). Always close a session (``with open_session(...)``), or
the process may hang at exit.
"""

from __future__ import annotations

import collections
import json
import re
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Generic, Iterable, Mapping, Protocol, TypeVar

import zenoh

from . import protocol
from .protocol import Keys, ProtocolError

__all__ = [
    "endpoint", "open_session", "wait_for_peers", "encoding_for", "Publisher", "LatchedPublisher", "Received",
    "subscribe", "subscribe_latched", "fetch_latched", "LatestSlot", "RingBuffer", "declare_alive", "LivelinessWatcher", "request",
    "reply", "SecuritySource", "source_text", "BusError",
]

T = TypeVar("T")

_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream)/\S+$")
_ZENOH_SOURCE_RE = re.compile(r"\s+at /\S+\.rs:\d+\.?")


class BusError(zenoh.ZError):
    """A Zenoh session could not be opened (nothing listens at a ``connect`` endpoint, a
    ``listen`` port is taken, ...): one line naming the endpoints and Zenoh's reason. A
    ``zenoh.ZError``, so code that catches Zenoh's own error still catches it."""


def _zenoh_reason(exc: Exception) -> str:
    """Zenoh's error text on one line, without its Rust source locations."""
    text = _ZENOH_SOURCE_RE.sub("", " ".join(str(exc).split()))
    return text.strip(" .[]") or type(exc).__name__
_MODES = ("peer", "client", "router")


def endpoint(port: int, host: str = "127.0.0.1") -> str:
    """A TCP endpoint string, e.g. ``tcp/127.0.0.1:7420``."""
    if not isinstance(port, int) or not 1 <= port <= 65535:
        raise ValueError(f"port {port!r} must be an integer in 1..65535")
    return f"tcp/{host}:{port}"


class SecuritySource(Protocol):
    """Anything that yields Zenoh config entries for authentication and access control, e.g.
    ``oralscan.drivers.security.NodeSecurity`` or ``RouterSecurity``."""

    def config_entries(self) -> Mapping[str, Any]:
        """Dotted config path → JSON-serializable value."""
        ...


def open_session(listen: Iterable[str] = (), connect: Iterable[str] = (), mode: str = "peer",
                 extra: dict[str, Any] | None = None,
                 security: SecuritySource | None = None) -> zenoh.Session:
    """Open a Zenoh session with multicast scouting off and explicit endpoints.

    Zenoh's shared-memory transport is off: with it on (Zenoh's default) every process keeps a
    16 MiB pool in /dev/shm and maps its peers' pools, and a peer that restarts leaves its old
    pool mapped in the others — the soak measured the runtime's RSS growing ~16 MB per twin
    restart. Loopback TCP carries the 70 kB depth frames at 20 Hz with room to spare.

    Args:
        listen: endpoints to listen on, e.g. ``(endpoint(7420),)``.
        connect: endpoints to connect to.
        mode: ``peer`` (default), ``client`` or ``router``.
        extra: further config entries, dotted path → value (JSON-serializable), e.g.
            ``{"transport/auth/usrpwd/user": "runtime"}``; applied last.
        security: TLS / user-password / ACL entries (``NodeSecurity`` for a node,
            ``RouterSecurity`` for the router; see ``docs/security.md``), applied before ``extra``.

    Raises:
        ValueError: an endpoint that is not ``<proto>/<address>``, or an unknown mode.
        BusError: Zenoh refused the configuration or could not open the session (in client
            mode: nothing listens at any ``connect`` endpoint; a ``listen`` port is taken).
    """
    listen, connect = tuple(listen), tuple(connect)
    if mode not in _MODES:
        raise ValueError(f"mode {mode!r} must be one of {_MODES}")
    for ep in listen + connect:
        if not isinstance(ep, str) or not _ENDPOINT_RE.match(ep):
            raise ValueError(f"endpoint {ep!r} is not '<proto>/<address>' (e.g. tcp/127.0.0.1:7420)")
    config = zenoh.Config()
    entries: dict[str, Any] = {
        "mode": mode,
        "scouting/multicast/enabled": False,
        "transport/shared_memory/enabled": False,
        "listen/endpoints": list(listen),
        "connect/endpoints": list(connect),
    }
    if security is not None:
        entries.update(security.config_entries())
    entries.update(extra or {})
    try:
        for key, value in entries.items():
            config.insert_json5(key, json.dumps(value))
        return zenoh.open(config)
    except zenoh.ZError as exc:
        where = ", ".join([f"listen {list(listen)}"] * bool(listen) + [f"connect {list(connect)}"] * bool(connect))
        raise BusError(f"cannot open the Zenoh session ({where or 'no endpoints'}): {_zenoh_reason(exc)}") from None


def wait_for_peers(session: zenoh.Session, count: int = 1, timeout_s: float = 5.0) -> bool:
    """Poll until ``session`` has at least ``count`` connected peers or routers; True if so."""
    deadline = time.monotonic() + timeout_s
    while True:
        info = session.info
        if len(info.peers_zid()) + len(info.routers_zid()) >= count:
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)


def encoding_for(typename: str) -> zenoh.Encoding:
    """The Zenoh encoding of a bus message type: ``application/cdr;<typename>``."""
    return zenoh.Encoding.APPLICATION_CDR.with_schema(typename)


class Publisher:
    """A typed publisher: validates, CDR-encodes and puts messages of one type on one key.

    Congestion control is DROP by default (a slow network drops samples rather than blocking
    the caller); ``block=True`` makes ``put`` wait instead (offline replay that must lose
    nothing). ``express`` sends each sample at once instead of batching.

    Every sample carries Zenoh source info (this publisher's entity id and a sequence number),
    so a receiver can tell publishers on the same key apart (:attr:`Received.source`): the FR3
    driver follows one ``joint_command`` publisher at a time. It identifies, it does not
    authenticate (anyone can forge it); access control (drivers/security.py) is what keeps
    strangers out.
    """

    def __init__(self, session: zenoh.Session, key: str, typename: str, *, express: bool = True,
                 priority: zenoh.Priority = zenoh.Priority.DATA, block: bool = False) -> None:
        protocol.msg_class(typename)
        self.key = key
        self.typename = typename
        self.sent = 0
        self._pub = session.declare_publisher(
            key, encoding=encoding_for(typename),
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            priority=priority, express=express)
        self.source_id = source_text(self._pub.id)
        """This publisher's identity as receivers see it in :attr:`Received.source`."""

    def _put(self, payload: bytes) -> None:
        self._pub.put(payload, source_info=zenoh.SourceInfo(self._pub.id, self.sent))
        self.sent += 1

    def put(self, msg: Any) -> bytes:
        """Encode (validating) and publish ``msg``; returns the payload bytes sent."""
        payload = protocol.encode(self.typename, msg)
        self._put(payload)
        return payload

    def put_payload(self, payload: bytes) -> None:
        """Publish already-encoded bytes (e.g. replayed ones) after checking they decode."""
        protocol.decode(self.typename, payload)
        self._put(payload)

    @property
    def matched(self) -> bool:
        """Whether a subscriber matching this publisher's key is known."""
        return self._pub.matching_status

    def close(self) -> None:
        """Undeclare the publisher (the session's close does this too)."""
        self._pub.undeclare()


class LatchedPublisher:
    """A typed publisher whose last message stays available to late joiners ("latched", ROS 2's
    transient-local durability, as ``/tf_static`` wants it).

    Two ways to fetch it late, so both kinds of zenoh–ROS 2 bridge and plain Zenoh clients work:
    a Zenoh *advanced publisher* with a one-sample cache (a late advanced subscriber with history,
    e.g. zenoh-bridge-ros2dds serving a transient-local ROS reader, gets it), and a queryable on
    the same key that replies with the last payload (``session.get(key)``; bridges that query
    for history). Publish rarely (on change): every put is delivered to current subscribers too.
    """

    def __init__(self, session: zenoh.Session, key: str, typename: str) -> None:
        import zenoh.ext
        protocol.msg_class(typename)
        self.key = key
        self.typename = typename
        self.sent = 0
        self._last: bytes | None = None
        self._lock = threading.Lock()
        # sample-miss detection sequences by number: no session timestamping needed for the cache
        self._pub = zenoh.ext.declare_advanced_publisher(
            session, key, encoding=encoding_for(typename), cache=zenoh.ext.CacheConfig(max_samples=1),
            sample_miss_detection=zenoh.ext.MissDetectionConfig(), publisher_detection=True)
        self._queryable = session.declare_queryable(key, self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        with self._lock:
            last = self._last
        if last is not None:
            query.reply(self.key, last, encoding=encoding_for(self.typename))

    def put(self, msg: Any) -> bytes:
        """Encode (validating), publish and latch ``msg``; returns the payload bytes sent."""
        payload = protocol.encode(self.typename, msg)
        with self._lock:
            self._last = payload
        self._pub.put(payload)
        self.sent += 1
        return payload

    def close(self) -> None:
        """Undeclare the queryable and the publisher."""
        self._queryable.undeclare()
        self._pub.undeclare()


@dataclass(frozen=True)
class Received:
    """One sample as it arrived: raw payload bytes plus what is needed to decode them.

    Attributes:
        key: the sample's key expression.
        typename: the type the subscriber expects.
        payload: the CDR bytes exactly as received.
        schema: the schema the sender declared (parsed from the encoding, or the raw encoding
            text when it is not ``application/cdr;<type>``, so :meth:`decode` refuses it).
        recv_ns: ``time.time_ns()`` when the callback ran (host wall clock: compared with the
            sender's header stamp, and the recording's log time).
        source: the publishing entity (``"<zid>/<eid>"``, :func:`source_text`) when the sender
            attached Zenoh source info (every :class:`Publisher` does), else None.
        recv_mono_ns: ``time.monotonic_ns()`` when the callback ran: the clock for every age,
            timeout and staleness rule (a wall-clock step, NTP or by hand, does not move it).
    """

    key: str
    typename: str
    payload: bytes
    schema: str
    recv_ns: int
    source: str | None = None
    recv_mono_ns: int = field(kw_only=True)

    def decode(self) -> Any:
        """The validated message; raises ProtocolError if the payload is malformed."""
        return protocol.decode(self.typename, self.payload, self.schema)


def source_text(entity: zenoh.EntityGlobalId) -> str:
    """A publisher's identity as text: ``"<session zid>/<entity id>"``."""
    return f"{entity.zid}/{entity.eid}"


def _schema_text(encoding: zenoh.Encoding) -> str:
    try:
        return protocol.schema_from_encoding(encoding)
    except ProtocolError:
        return str(encoding)


def subscribe(session: zenoh.Session, key: str, typename: str,
              sink: Callable[[Received], None]) -> zenoh.Subscriber:
    """Subscribe to ``key``; each PUT sample goes to ``sink`` as a :class:`Received`.

    ``sink`` runs on a Zenoh thread and must not block (``LatestSlot.put``, ``RingBuffer.put``,
    ``loop.call_soon_threadsafe`` …). DELETE samples are ignored.
    """
    protocol.msg_class(typename)

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        info = sample.source_info
        sink(Received(str(sample.key_expr), typename, sample.payload.to_bytes(),
                      _schema_text(sample.encoding), time.time_ns(),
                      source_text(info.source_id) if info is not None and info.source_id is not None else None,
                      recv_mono_ns=time.monotonic_ns()))

    return session.declare_subscriber(key, on_sample)


def subscribe_latched(session: zenoh.Session, key: str, typename: str, sink: Callable[[Received], None]):
    """Like :func:`subscribe`, and also fetch the cached last sample of every
    :class:`LatchedPublisher` on ``key`` — those already there and those that appear later
    (a Zenoh advanced subscriber with history and late-publisher detection, as
    zenoh-bridge-ros2dds serves a transient-local ROS reader). Returns the subscriber
    (``undeclare()`` it)."""
    import zenoh.ext
    protocol.msg_class(typename)

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        sink(Received(str(sample.key_expr), typename, sample.payload.to_bytes(), _schema_text(sample.encoding),
                      time.time_ns(), recv_mono_ns=time.monotonic_ns()))

    return zenoh.ext.declare_advanced_subscriber(
        session, key, on_sample, history=zenoh.ext.HistoryConfig(detect_late_publishers=True))

def fetch_latched(session: zenoh.Session, key: str, typename: str, sink: Callable[[Received], None],
                  timeout_s: float = 1.0) -> int:
    """Ask for the latched value of ``key`` (a :class:`LatchedPublisher`'s queryable) and hand each
    reply to ``sink`` as a :class:`Received`, as if it had just been published; returns how many
    arrived (0 when nobody latches it). Blocking (at most ``timeout_s``); not from a callback."""
    protocol.msg_class(typename)
    n = 0
    for rep in session.get(key, timeout=timeout_s):
        if rep.ok is None:
            continue
        sample = rep.ok
        sink(Received(str(sample.key_expr), typename, sample.payload.to_bytes(), _schema_text(sample.encoding),
                      time.time_ns(), recv_mono_ns=time.monotonic_ns()))
        n += 1
    return n

class LatestSlot(Generic[T]):
    """Thread-safe holder of the newest value (e.g. the latest joint state).

    ``put`` never blocks beyond a short lock hold; ``seq`` counts puts so a consumer can tell a
    new value from the one it already used.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._value: T | None = None
        self._seq = 0

    def put(self, value: T) -> None:
        """Replace the held value."""
        with self._lock:
            self._value = value
            self._seq += 1

    def get(self) -> tuple[int, T | None]:
        """``(seq, value)``; ``(0, None)`` before the first put."""
        with self._lock:
            return self._seq, self._value

    def get_newer(self, seen_seq: int) -> tuple[int, T] | None:
        """``(seq, value)`` if a value newer than ``seen_seq`` arrived, else None."""
        with self._lock:
            if self._seq > seen_seq:
                return self._seq, self._value  # type: ignore[return-value]
            return None

    @property
    def seq(self) -> int:
        """Number of values put so far."""
        with self._lock:
            return self._seq


class RingBuffer(Generic[T]):
    """Bounded thread-safe FIFO that drops the oldest item when full and counts the drops.

    Args:
        capacity: maximum number of held items (>= 1).
        notify: optional non-blocking callable run after each put, outside the lock (e.g.
            ``lambda: loop.call_soon_threadsafe(event.set)``).
    """

    def __init__(self, capacity: int, notify: Callable[[], None] | None = None) -> None:
        if not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity {capacity!r} must be an integer >= 1")
        self.capacity = capacity
        self._items: collections.deque[T] = collections.deque()
        self._lock = threading.Lock()
        self._notify = notify
        self.received = 0
        self.dropped = 0

    def put(self, item: T) -> None:
        """Append ``item``; if full, the oldest item is dropped (and counted)."""
        with self._lock:
            if len(self._items) >= self.capacity:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self.received += 1
        if self._notify is not None:
            self._notify()

    def pop(self) -> T | None:
        """The oldest item, or None when empty."""
        with self._lock:
            return self._items.popleft() if self._items else None

    def drain(self) -> list[T]:
        """All held items, oldest first; the buffer is empty afterwards."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
            return items

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)


def declare_alive(session: zenoh.Session, keys: Keys, node: str) -> zenoh.LivelinessToken:
    """Declare the liveliness token ``<ns>/alive/<node>``.

    Keep the returned token referenced: it vanishes when it is undeclared or garbage-collected,
    or when the session closes or dies.
    """
    return session.liveliness().declare_token(keys.alive(node))


class LivelinessWatcher:
    """Tracks which nodes of a namespace hold a liveliness token.

    Existing tokens are reported at declaration (``history=True``). ``on_change(node, alive)``,
    if given, runs on a Zenoh thread and must not block.
    """

    def __init__(self, session: zenoh.Session, keys: Keys,
                 on_change: Callable[[str, bool], None] | None = None) -> None:
        self._keys = keys
        self._cond = threading.Condition()
        self._alive: set[str] = set()
        self._lost: collections.Counter[str] = collections.Counter()
        self._on_change = on_change
        self._sub = session.liveliness().declare_subscriber(keys.alive_all, self._on_sample,
                                                            history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            node = self._keys.node_of(str(sample.key_expr))
        except ProtocolError:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            if alive:
                self._alive.add(node)
            elif node in self._alive:
                self._alive.discard(node)
                self._lost[node] += 1
            self._cond.notify_all()
        if self._on_change is not None:
            self._on_change(node, alive)

    def alive(self, node: str) -> bool:
        """Whether ``node`` currently holds its token."""
        with self._cond:
            return node in self._alive

    def nodes(self) -> frozenset[str]:
        """Every node currently alive."""
        with self._cond:
            return frozenset(self._alive)

    def lost_count(self, node: str) -> int:
        """How many times ``node``'s token disappeared."""
        with self._cond:
            return self._lost[node]

    def wait(self, node: str, alive: bool = True, timeout_s: float = 5.0) -> bool:
        """Block (not from a Zenoh callback) until ``node`` is alive (or gone); True if so."""
        with self._cond:
            return self._cond.wait_for(lambda: (node in self._alive) == alive, timeout=timeout_s)

    def close(self) -> None:
        """Undeclare the liveliness subscriber."""
        self._sub.undeclare()


def request(session: zenoh.Session, key: str, reply_typename: str, msg: Any | None = None,
            request_typename: str = protocol.STRING, timeout_s: float = 2.0) -> list[Any]:
    """Send a query on ``key`` and return the decoded replies (blocking; not from a callback).

    Args:
        msg: optional request message of ``request_typename`` (default ``std_msgs/String``).
    Raises:
        ProtocolError: a reply is malformed or is an error reply (its text is in the message).
    """
    kwargs: dict[str, Any] = {"timeout": timeout_s}
    if msg is not None:
        kwargs["payload"] = protocol.encode(request_typename, msg)
        kwargs["encoding"] = encoding_for(request_typename)
    replies = []
    for rep in session.get(key, **kwargs):
        if rep.ok is None:
            raise ProtocolError(f"{key}: error reply: {rep.err.payload.to_bytes().decode(errors='replace')}")
        sample = rep.ok
        replies.append(protocol.decode(reply_typename, sample.payload.to_bytes(),
                                       _schema_text(sample.encoding)))
    return replies


def reply(query: zenoh.Query, key: str, typename: str, msg: Any) -> None:
    """Answer ``query`` with ``msg`` (validated, CDR, typed encoding) on ``key``."""
    query.reply(key, protocol.encode(typename, msg), encoding=encoding_for(typename))
