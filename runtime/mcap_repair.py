"""``oralscan-mcap-repair``: make a crashed recording readable by any MCAP reader.

    oralscan-mcap-repair runs/20261222T040031Z/scan.mcap              # → scan.repaired.mcap
    oralscan-mcap-repair crashed.mcap fixed.mcap

A runtime killed with SIGKILL (or a power cut) leaves ``scan.mcap`` without its summary and
footer, and possibly with a half-written last chunk. The project's own reader
(:func:`oralscan.runtime.recorder.read_raw`) reads such a file linearly, but the stock ``mcap``
reader seeks to the footer first and fails (``RecordLengthLimitExceeded`` and the like), and so
do tools built on it. This command reads the file front to back exactly as the project's reader
does (chunk CRCs checked) and writes a new, finalized MCAP (same profile, schemas, channels,
metadata and messages with their sequence numbers and times) that every reader opens. What the
crash cut off — the open chunk, at most about ``recording.mcap.flush_interval_s`` of messages —
is not recovered. The input is never modified; the output must not exist.

Exit status: 0 when the output was written (also for an input that was already complete), 2 when
the input is not an MCAP recording or corrupt before its end (the message names the byte offset),
or the output cannot be written.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from mcap.exceptions import EndOfFile
from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from oralscan.drivers.cli_common import finish_parser
from oralscan.drivers.scanner.mcap_reader import CORRUPT_ERRORS, RecordingError, TrackedFile
from oralscan.runtime.recorder import RecorderConfig

__all__ = ["RepairReport", "repair", "main"]

_RECORD_SIZE_LIMIT = 512 * 1024 * 1024


@dataclass
class RepairReport:
    """What :func:`repair` found and wrote."""

    messages: int = 0          # messages copied
    schemas: int = 0
    channels: int = 0
    metadata: int = 0
    complete: bool = False     # the input already had its footer (nothing was lost)
    read_to_byte: int = 0      # how far the input could be read (its length when complete)


def repair(src: str | Path, dst: str | Path) -> RepairReport:
    """Copy every record the crashed MCAP ``src`` still holds into a finalized MCAP ``dst``.

    Raises:
        RecordingError: ``src`` is missing, not an MCAP file or corrupt before its end (a CRC
            mismatch, an undecodable chunk: naming the byte offset); ``dst`` exists or cannot
            be written.
    """
    src, dst = Path(src), Path(dst)
    report = RepairReport()
    try:
        f = open(src, "rb")
    except OSError as exc:
        raise RecordingError(f"{src}: cannot open recording: {exc}") from exc
    try:
        out = open(dst, "xb")
    except OSError as exc:
        f.close()
        raise RecordingError(f"{dst}: cannot create the repaired file: {exc}") from exc
    try:
        with f, out:
            _copy(src, TrackedFile(f), out, report)
    except RecordingError:
        dst.unlink(missing_ok=True)  # never leave a half-written "repaired" file behind
        raise
    return report


def _copy(src: Path, tracked: TrackedFile, out: BinaryIO, report: RepairReport) -> None:
    """Read ``tracked`` record by record and write what it holds to ``out`` (see :func:`repair`)."""
    records = StreamReader(tracked, validate_crcs=True, record_size_limit=_RECORD_SIZE_LIMIT).records  # type: ignore[arg-type]
    writer = Writer(out, chunk_size=RecorderConfig().chunk_size, compression=CompressionType.ZSTD,
                    enable_crcs=True)
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    started = False
    while True:
        try:
            record = next(records)
        except (StopIteration, EndOfFile):
            break  # the end of the file, or where the crash cut the last record short
        except CORRUPT_ERRORS as exc:
            raise RecordingError(f"{src}: corrupt MCAP near byte {tracked.offset}: "
                                 f"{type(exc).__name__}: {exc}") from exc
        if isinstance(record, Header):
            writer.start(profile=record.profile, library=record.library or "oralscan-mcap-repair")
            started = True
        elif not started:
            raise RecordingError(f"{src}: not an MCAP recording (no header record)")
        elif isinstance(record, Schema) and record.id not in schema_ids:
            schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            report.schemas += 1
        elif isinstance(record, Channel) and record.id not in channel_ids:
            if record.schema_id not in schema_ids:
                raise RecordingError(f"{src}: channel {record.topic!r} names unknown schema "
                                     f"{record.schema_id} near byte {tracked.offset}")
            channel_ids[record.id] = writer.register_channel(
                record.topic, record.message_encoding, schema_ids[record.schema_id], dict(record.metadata))
            report.channels += 1
        elif isinstance(record, Message):
            if record.channel_id not in channel_ids:
                raise RecordingError(f"{src}: message on unknown channel {record.channel_id} "
                                     f"near byte {tracked.offset}")
            writer.add_message(channel_ids[record.channel_id], record.log_time, record.data,
                               record.publish_time, sequence=record.sequence)
            report.messages += 1
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, dict(record.metadata))
            report.metadata += 1
        elif isinstance(record, Footer):
            report.complete = True
        # summary records (indexes, statistics, offsets) are rebuilt by the writer
    if not started:
        raise RecordingError(f"{src}: not an MCAP recording (empty or no header)")
    writer.finish()
    report.read_to_byte = tracked.offset


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="oralscan-mcap-repair", description=__doc__.split("\n\n")[0])
    p.add_argument("input", type=Path, help="the crashed recording (.mcap); left unchanged")
    p.add_argument("output", type=Path, nargs="?", default=None,
                   help="the repaired recording (default: INPUT with .repaired.mcap; must not exist)")
    args = finish_parser(p).parse_args(argv)
    output = args.output or args.input.with_suffix(".repaired.mcap")
    try:
        report = repair(args.input, output)
    except RecordingError as exc:
        print(f"oralscan-mcap-repair: {exc}", file=sys.stderr)
        return 2
    state = "was complete" if report.complete else f"had no footer (read to byte {report.read_to_byte})"
    print(f"{output}: {report.messages} messages on {report.channels} channels; {args.input} {state}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
