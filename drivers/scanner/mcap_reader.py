"""Linear, crash-tolerant reading of OralScan MCAP recordings (ros2 profile: ros2msg + cdr).

It lives in ``drivers`` because the scanner driver's replay source reads recordings and
``drivers`` imports nothing of ours; ``oralscan.runtime.recorder`` (the writer) re-exports it.

:func:`read_raw` reads the file front to back in the order it was written, so a file without
summary (the writer crashed) still yields every message of its complete chunks. Chunk CRCs are
checked. A corrupt file (bad magic, CRC mismatch, undecodable chunk, a record overrunning a
finalized file, a schema other than ros2msg / a channel other than cdr) raises
:class:`RecordingError` naming the file and the byte offset; a truncated file (no footer) does
too when ``allow_truncated=False``.
"""

from __future__ import annotations

import logging
import os
import struct
from pathlib import Path
from typing import BinaryIO, Iterable, Iterator, NamedTuple

import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import MAGIC_SIZE, StreamReader
from mcap.writer import MCAP0_MAGIC

from oralscan.drivers.protocol import Keys

__all__ = ["RecordingError", "RawMessage", "read_raw", "TrackedFile", "CORRUPT_ERRORS", "PROFILE",
           "SCHEMA_ENCODING", "MESSAGE_ENCODING"]

_log = logging.getLogger(__name__)

PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
_RECORD_SIZE_LIMIT = 512 * 1024 * 1024


class RecordingError(Exception):
    """A recording cannot be written (closed recorder, existing file, type clash) or read
    (not an MCAP file, corrupt, truncated, wrong encodings). The message names the file."""


class RawMessage(NamedTuple):
    """A recorded payload: ``topic`` (``/oralscan/...``), ``typename``, times in int ns, CDR bytes."""

    topic: str
    typename: str
    log_time_ns: int
    publish_time_ns: int
    payload: bytes


class TrackedFile:
    """A regular file that remembers how far it has been read (for error offsets) and raises
    EndOfFile on a short read (mcap's own stream only notices a read of zero bytes)."""

    def __init__(self, f: BinaryIO) -> None:
        self._f = f
        self.offset = 0

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self.offset += len(data)
        if n > 0 and len(data) < n:
            raise EndOfFile()
        return data


CORRUPT_ERRORS = (McapError, ValueError, struct.error, UnicodeDecodeError, zstandard.ZstdError,
                  RuntimeError, OverflowError, KeyError, IndexError, MemoryError)
"""What mcap's stream reader raises on corrupt bytes (besides EndOfFile for a short file)."""


def _ends_with_magic(f: BinaryIO) -> bool:
    size = f.seek(0, os.SEEK_END)
    if size < 2 * MAGIC_SIZE:
        return False
    f.seek(size - MAGIC_SIZE)
    ends = f.read(MAGIC_SIZE) == MCAP0_MAGIC
    f.seek(0)
    return ends


def read_raw(path: str | Path, topics: Iterable[str] | None = None, *,
             allow_truncated: bool = True) -> Iterator[RawMessage]:
    """Yield the recorded payloads of ``path`` in the order they were written.

    Args:
        topics: topic names or bus keys to keep (all when None).
        allow_truncated: a file that ends early (no footer: the writer crashed) yields its
            complete chunks and stops with a logged warning; with False it raises.
    Raises:
        RecordingError: not an MCAP file, corrupt, not ros2msg/cdr, or truncated when not allowed.
    """
    path = Path(path)
    wanted = None if topics is None else {Keys.topic(t) for t in topics}
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open recording: {exc}") from exc
    with f:
        finalized = _ends_with_magic(f)
        tracked = TrackedFile(f)
        schemas: dict[int, Schema] = {}
        channels: dict[int, tuple[str, str]] = {}
        records = StreamReader(tracked, validate_crcs=True, record_size_limit=_RECORD_SIZE_LIMIT).records  # type: ignore[arg-type]
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except EndOfFile:
                if finalized:
                    raise RecordingError(f"{path}: corrupt: a record overruns the end of the file "
                                         f"(read up to byte {tracked.offset})") from None
                if not allow_truncated:
                    raise RecordingError(f"{path}: truncated at byte {tracked.offset}: the file has "
                                         "no footer (the recorder did not finish)") from None
                _log.warning("%s: truncated at byte %d (no footer); read the complete chunks before it",
                             path, tracked.offset)
                return
            except CORRUPT_ERRORS as exc:
                raise RecordingError(f"{path}: corrupt MCAP near byte {tracked.offset}: "
                                     f"{type(exc).__name__}: {exc}") from exc
            if isinstance(record, Schema):
                if record.encoding != SCHEMA_ENCODING:
                    raise RecordingError(f"{path}: schema {record.name!r} has encoding "
                                         f"{record.encoding!r}, expected {SCHEMA_ENCODING!r}")
                schemas[record.id] = record
            elif isinstance(record, Channel):
                if record.message_encoding != MESSAGE_ENCODING or record.schema_id not in schemas:
                    raise RecordingError(f"{path}: channel {record.topic!r} is not {MESSAGE_ENCODING} "
                                         "with a known ros2msg schema")
                channels[record.id] = (record.topic, schemas[record.schema_id].name)
            elif isinstance(record, Message):
                if record.channel_id not in channels:
                    raise RecordingError(f"{path}: message on unknown channel {record.channel_id} "
                                         f"near byte {tracked.offset}")
                topic, typename = channels[record.channel_id]
                if wanted is None or topic in wanted:
                    yield RawMessage(topic, typename, record.log_time, record.publish_time,
                                     bytes(record.data))
