"""MCAP recording of a scan (ros2 profile) and a crash-tolerant reader.

One :class:`Recorder` writes one MCAP file per scan: schema encoding ``ros2msg`` (the message
definition text the rosbags typestore generates, dependencies concatenated), message encoding
``cdr``, schema name = ROS type name, topic = bus key with a leading ``/`` (so recorded and live
topic names match through the Zenoh–ROS 2 bridge). The file opens in Foxglove.

- :meth:`Recorder.record` stores bus payload bytes exactly as received (not re-encoded);
  :meth:`Recorder.record_msg` validates and encodes a decision the runtime made (raw action,
  command after safety, TCP target, TF, status, periodic PointCloud2).
- Crash bound: mcap's writer keeps the open chunk in memory until it is full, so the recorder
  also closes the chunk and flushes it to the OS whenever ``flush_interval_s`` has passed — from
  :meth:`~Recorder.record` and from a background flusher thread, so a quiet period does not hold
  data back. A killed process therefore loses at most about ``flush_interval_s`` of messages
  (``fsync = true`` extends that to power loss). :meth:`~Recorder.close` writes the summary and
  is idempotent; call it on stop and on SIGTERM — from the event loop
  (``loop.add_signal_handler``) or another thread, not from inside a Python signal handler,
  which could interrupt a ``record`` in progress on the same thread.
- Thread-safe: the event loop and worker threads may record concurrently.

:func:`read_messages` / :func:`read_raw` (the latter from
``oralscan.drivers.scanner.mcap_reader``, re-exported here) read a file linearly, in the order
it was written, so a file without summary (the writer crashed) still yields every message of
its complete chunks.
A corrupt file (bad magic, CRC mismatch, undecodable chunk or payload) raises
:class:`RecordingError` naming the file and the byte offset; so does a truncated file when
``allow_truncated=False``.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Iterable, Iterator, NamedTuple

from mcap.writer import CompressionType, Writer

from oralscan.drivers import protocol
from oralscan.drivers.config import param
from oralscan.drivers.protocol import Keys, ProtocolError
from oralscan.drivers.scanner.mcap_reader import (MESSAGE_ENCODING, PROFILE, SCHEMA_ENCODING,
                                                  RawMessage, RecordingError, read_raw)

__all__ = ["RecorderConfig", "Recorder", "RecordingError", "RawMessage", "RecordedMessage",
           "read_raw", "read_messages"]

_LIBRARY = "oralscan-recorder"
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


@dataclass(frozen=True)
class RecorderConfig:
    """How a scan recording is chunked and flushed."""

    chunk_size: int = param(512 * 1024, lo=4096, hi=64 * 1024 * 1024, unit="B",
                            doc="uncompressed chunk size at which mcap closes a chunk")
    flush_interval_s: float = param(0.5, lo=0.01, hi=10.0, unit="s",
                                    doc="the open chunk is written out at least this often: the "
                                        "most a crash can lose")
    compression: str = param("zstd", choices=tuple(_COMPRESSION),
                             doc="chunk compression (zstd, lz4 or none)")
    fsync: bool = param(False, doc="fsync after each flush so data also survives power loss")


class Recorder:
    """Writes one MCAP recording; see the module docstring.

    Args:
        path: the ``.mcap`` file to create (must not exist; parent folders are created).
        config: chunking and flushing.
        metadata: optional ``name → value`` strings stored as an MCAP metadata record
            ``oralscan`` (e.g. jaw seed, config digest).
    """

    def __init__(self, path: str | Path, config: RecorderConfig = RecorderConfig(),
                 metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.config = config
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file: BinaryIO = open(self.path, "xb")
        except FileExistsError:
            raise RecordingError(f"{self.path}: already exists; a recording is never overwritten") from None
        self._writer = Writer(self._file, chunk_size=config.chunk_size,
                              compression=_COMPRESSION[config.compression], enable_crcs=True)
        self._writer.start(profile=PROFILE, library=_LIBRARY)
        if metadata:
            self._writer.add_metadata("oralscan", {str(k): str(v) for k, v in metadata.items()})
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._counts: dict[str, int] = {}
        self._pending = 0
        self._last_flush = time.monotonic()
        self._closed = False
        self._stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_periodically, name="oralscan-recorder-flush",
                                         daemon=True)
        self._flusher.start()

    # -- writing -------------------------------------------------------------------------

    def record(self, topic: str, typename: str, payload: bytes, log_time_ns: int,
               publish_time_ns: int | None = None) -> None:
        """Store one CDR payload as received.

        Args:
            topic: the bus key (``oralscan/arm/joint_states``) or its ROS topic name (leading ``/``).
            typename: its message type; one topic always carries one type.
            payload: the CDR bytes, stored unchanged.
            log_time_ns: when the runtime received it (int ns).
            publish_time_ns: the sender's stamp (int ns); defaults to ``log_time_ns``.
        """
        topic = Keys.topic(topic)
        payload = bytes(payload)
        if len(payload) > protocol.MAX_PAYLOAD_BYTES.get(typename, 0):
            raise RecordingError(f"{self.path}: {typename!r} payload of {len(payload)} bytes on {topic} "
                                 "is not a bus message type or exceeds its size limit")
        log_time_ns = int(log_time_ns)
        publish_time_ns = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        if log_time_ns < 0 or publish_time_ns < 0:
            raise RecordingError(f"{self.path}: negative time stamp on {topic}")
        with self._lock:
            if self._closed:
                raise RecordingError(f"{self.path}: the recorder is closed; {topic} was not recorded")
            channel_id = self._channel(topic, typename)
            self._writer.add_message(channel_id, log_time_ns, payload, publish_time_ns,
                                     sequence=self._counts[topic])
            self._counts[topic] += 1
            self._pending += 1
            if time.monotonic() - self._last_flush >= self.config.flush_interval_s:
                self._flush_locked()

    def record_msg(self, topic: str, typename: str, msg: Any, log_time_ns: int) -> None:
        """Validate, encode and store a message the runtime produced (publish time = its header
        stamp when it has one, else ``log_time_ns``)."""
        payload = protocol.encode(typename, msg)
        stamp = protocol.stamp_ns(msg) if hasattr(msg, "header") else int(log_time_ns)
        self.record(topic, typename, payload, log_time_ns, stamp)

    def _channel(self, topic: str, typename: str) -> int:
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != typename:
                raise RecordingError(f"{self.path}: topic {topic} carries {known[1]}, not {typename}")
            return known[0]
        schema_id = self._schemas.get(typename)
        if schema_id is None:
            schema_id = self._writer.register_schema(typename, SCHEMA_ENCODING,
                                                     protocol.msgdef(typename).encode("utf-8"))
            self._schemas[typename] = schema_id
        channel_id = self._writer.register_channel(topic, MESSAGE_ENCODING, schema_id)
        self._channels[topic] = (channel_id, typename)
        self._counts[topic] = 0
        return channel_id

    def _flush_locked(self) -> None:
        self._writer.flush()
        if self.config.fsync:
            os.fsync(self._file.fileno())
        self._pending = 0
        self._last_flush = time.monotonic()

    def flush(self) -> None:
        """Write out the open chunk now."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _flush_periodically(self) -> None:
        while not self._stop.wait(self.config.flush_interval_s / 2):
            with self._lock:
                due = time.monotonic() - self._last_flush >= self.config.flush_interval_s
                if not self._closed and self._pending and due:
                    self._flush_locked()

    # -- closing -------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._closed

    def counts(self) -> dict[str, int]:
        """Messages recorded so far per topic."""
        with self._lock:
            return dict(self._counts)

    def close(self) -> None:
        """Write the summary and close the file. Safe to call more than once, from any thread."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
                self._file.flush()
                if self.config.fsync:
                    os.fsync(self._file.fileno())
            finally:
                self._file.close()
                self._stop.set()
        if threading.current_thread() is not self._flusher:
            self._flusher.join()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Reading (read_raw and RecordingError come from oralscan.drivers.scanner.mcap_reader)
# --------------------------------------------------------------------------------------------

class RecordedMessage(NamedTuple):
    """A recorded, decoded and validated message."""

    topic: str
    typename: str
    log_time_ns: int
    msg: Any


def read_messages(path: str | Path, topics: Iterable[str] | None = None, *,
                  allow_truncated: bool = True) -> Iterator[RecordedMessage]:
    """Yield ``(topic, typename, log_time_ns, msg)`` for every recorded message, decoded and
    validated by :func:`oralscan.drivers.protocol.decode`, in the order they were written.

    Raises:
        RecordingError: as :func:`read_raw`, or when a payload does not decode (naming the
            topic and log time).
    """
    for raw in read_raw(path, topics, allow_truncated=allow_truncated):
        try:
            msg = protocol.decode(raw.typename, raw.payload, raw.typename)
        except ProtocolError as exc:
            raise RecordingError(f"{path}: {raw.topic} at log time {raw.log_time_ns} ns does not "
                                 f"decode: {exc}") from exc
        yield RecordedMessage(raw.topic, raw.typename, raw.log_time_ns, msg)
