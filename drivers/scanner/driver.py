"""The scanner driver: publishes a depth source on the bus (``oralscan-scanner-driver``).

::

    oralscan-scanner-driver --source replay:scan.mcap --speed 4 --connect tcp/127.0.0.1:7447
    oralscan-scanner-driver --source oralscan.sim_twin.scanner:SimScanner --source-arg seed=3
    oralscan-scanner-driver --source acme_scanner.oralscan_source:AcmeSource   # a vendor SDK

The source is any :class:`~oralscan.drivers.scanner.source.DepthSource`, named by a registered
short name (``replay:FILE``) or a ``module:Class`` entry string; the module docstring of
:mod:`oralscan.drivers.scanner.source` describes how a vendor SDK source plugs in.

For each frame the driver publishes ``<ns>/scanner/camera_info`` then ``<ns>/scanner/depth``
(``sensor_msgs/Image`` 32FC1 metres, NaN = no return), both stamped with the capture time, and
holds the liveliness token ``<ns>/alive/<node>`` while it runs. A source thread reads frames
and hands them to the publishing thread through a one-frame slot: when publishing lags, the
older frame is dropped and counted (``--no-drop`` makes the source wait instead and publishes
with blocking congestion control, for offline replay that must lose nothing). A frame that
fails validation (e.g. an infinite depth) is counted as rejected and skipped.

Exit status: 0 when the source ends or on SIGINT/SIGTERM, 2 when the source cannot be loaded
or opened (a corrupt or truncated recording, a missing device).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import zenoh

from oralscan.drivers import bus, protocol
from oralscan.drivers.protocol import Keys, ProtocolError
from oralscan.drivers.secure_bus import add_security_arguments, load_security_file, plan_bus

from .mcap_reader import RecordingError
from .source import DepthSource, SourceError, load_source, parse_source_args
from oralscan.drivers.cli_common import finish_parser

__all__ = ["DriverStats", "ScannerDriver", "main"]

_log = logging.getLogger("oralscan.scanner_driver")


@dataclass
class DriverStats:
    """Frame counters of one driver run."""

    produced: int = 0    # frames the source yielded
    published: int = 0   # frames sent (CameraInfo + depth)
    dropped: int = 0     # overwritten in the slot before the publisher took them
    rejected: int = 0    # failed validation (e.g. non-finite depth), not sent


class _FrameSlot:
    """One-frame hand-over from the source thread to the publisher thread."""

    def __init__(self, drop_when_lagging: bool) -> None:
        self._cond = threading.Condition()
        self._frame: tuple[int, np.ndarray, Any] | None = None
        self._ended = False
        self._drop = drop_when_lagging

    def put(self, frame: tuple[int, np.ndarray, Any], stop: threading.Event) -> bool:
        """Hand over ``frame``; returns True when it replaced a frame nobody had taken."""
        with self._cond:
            if not self._drop:
                while self._frame is not None and not stop.is_set():
                    self._cond.wait(0.1)
            replaced = self._frame is not None
            self._frame = frame
            self._cond.notify_all()
            return replaced

    def end(self) -> None:
        """No more frames will come."""
        with self._cond:
            self._ended = True
            self._cond.notify_all()

    def take(self, timeout_s: float) -> tuple[int, np.ndarray, Any] | None:
        """The pending frame, waiting up to ``timeout_s``; None if none came."""
        with self._cond:
            if self._frame is None and not self._ended:
                self._cond.wait(timeout_s)
            frame, self._frame = self._frame, None
            self._cond.notify_all()
            return frame

    @property
    def finished(self) -> bool:
        """The source ended and its last frame was taken."""
        with self._cond:
            return self._ended and self._frame is None


class ScannerDriver:
    """Publishes one depth source on a Zenoh session (see the module docstring).

    Args:
        session: an open Zenoh session (the caller closes it).
        source: the depth source; :meth:`run` opens and closes it.
        keys: key expressions of the namespace.
        node: liveliness node name.
        drop_when_lagging: drop (and count) frames the publisher has not taken yet; False makes
            the source wait and publishes with blocking congestion control.
        wait_for_subscriber_s: before streaming, wait up to this long for a depth subscriber.
    """

    def __init__(self, session: zenoh.Session, source: DepthSource, keys: Keys = Keys(),
                 node: str = "scanner_driver", *, drop_when_lagging: bool = True,
                 wait_for_subscriber_s: float = 0.0) -> None:
        self.session = session
        self.source = source
        self.keys = keys
        self.node = node
        self.drop_when_lagging = drop_when_lagging
        self.wait_for_subscriber_s = wait_for_subscriber_s
        self.stats = DriverStats()
        self._stop = threading.Event()
        self._slot = _FrameSlot(drop_when_lagging)
        self._source_error: BaseException | None = None
        keys.alive(node)  # validates the node name early

    def stop(self) -> None:
        """Ask :meth:`run` to return (from any thread or a signal handler)."""
        self._stop.set()
        self.source.close()

    def _read_source(self) -> None:
        try:
            for stamp, depth in self.source.frames():
                if self._stop.is_set():
                    break
                self.stats.produced += 1
                info = self.source.camera_info(stamp)
                if self._slot.put((stamp, depth, info), self._stop):
                    self.stats.dropped += 1
        except (SourceError, RecordingError, ProtocolError, OSError) as exc:
            self._source_error = exc
        finally:
            self._slot.end()

    def _publish(self, frame: tuple[int, np.ndarray, Any], depth_pub: bus.Publisher,
                 info_pub: bus.Publisher, frame_id: str) -> None:
        stamp, depth, info = frame
        try:
            image = protocol.depth_image(stamp, depth, frame_id)
            info_pub.put(info)
            depth_pub.put(image)
        except ProtocolError as exc:
            self.stats.rejected += 1
            _log.warning("frame stamped %d ns rejected (%d so far): %s", stamp, self.stats.rejected, exc)
            return
        self.stats.published += 1

    def run(self) -> DriverStats:
        """Open the source, stream until it ends or :meth:`stop`, then close it.

        Raises:
            SourceError / RecordingError: the source failed to open or failed while streaming.
        """
        self.source.open()
        token = None
        try:
            frame_id = self.source.intrinsics().frame_id
            block = not self.drop_when_lagging
            depth_pub = bus.Publisher(self.session, self.keys.depth, protocol.IMAGE, block=block)
            info_pub = bus.Publisher(self.session, self.keys.camera_info, protocol.CAMERA_INFO, block=block)
            token = bus.declare_alive(self.session, self.keys, self.node)
            deadline = time.monotonic() + self.wait_for_subscriber_s
            while not depth_pub.matched and time.monotonic() < deadline and not self._stop.is_set():
                time.sleep(0.01)
            reader = threading.Thread(target=self._read_source, name="oralscan-scanner-source", daemon=True)
            reader.start()
            while not self._slot.finished and not self._stop.is_set():
                frame = self._slot.take(0.1)
                if frame is not None:
                    self._publish(frame, depth_pub, info_pub, frame_id)
            self._stop.set()
            self.source.close()
            reader.join(5.0)
            depth_pub.close()
            info_pub.close()
        finally:
            if token is not None:
                token.undeclare()
            self.source.close()
        if self._source_error is not None:
            raise self._source_error
        return self.stats


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="oralscan-scanner-driver",
                                 description="Publish a depth source (replay, twin, vendor SDK) on the OralScan bus.")
    ap.add_argument("--source", required=True,
                    help="replay:FILE.mcap, or module:Class of a DepthSource")
    ap.add_argument("--source-arg", action="append", default=[], metavar="KEY=VALUE",
                    help="keyword argument for the source (JSON values parsed); repeatable")
    ap.add_argument("--speed", type=float, default=None,
                    help="replay rate relative to the recording (0 = as fast as possible)")
    ap.add_argument("--namespace", default="oralscan", help="bus namespace (default oralscan)")
    ap.add_argument("--node", default="scanner_driver", help="liveliness node name")
    ap.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447; repeatable")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to connect to; repeatable")
    ap.add_argument("--mode", default="peer", choices=("peer", "client"), help="Zenoh mode")
    ap.add_argument("--no-drop", action="store_true",
                    help="never drop frames: the source waits for the publisher")
    ap.add_argument("--wait-subscriber", type=float, default=0.0, metavar="SECONDS",
                    help="wait up to SECONDS for a depth subscriber before streaming")
    add_security_arguments(ap)
    return finish_parser(ap)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``oralscan-scanner-driver``; returns the exit status."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        keys = Keys(args.namespace)
        kwargs = parse_source_args(args.source_arg)
        if args.speed is not None:
            kwargs["speed"] = args.speed
        if args.source.startswith("replay:"):
            kwargs.setdefault("namespace", args.namespace)
        plan = plan_bus("oralscan-scanner-driver",
                        load_security_file(args.security) if args.security else None,
                        ("scanner_driver",), listen=args.listen, connect=args.connect, mode=args.mode)
        source = load_source(args.source, **kwargs)
    except (SourceError, ProtocolError, ValueError) as exc:
        print(f"oralscan-scanner-driver: error: {exc}", file=sys.stderr)
        return 2
    with plan.open() as session:
        driver = ScannerDriver(session, source, keys, args.node, drop_when_lagging=not args.no_drop,
                               wait_for_subscriber_s=args.wait_subscriber)
        previous = {sig: signal.signal(sig, lambda *_: driver.stop())
                    for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            stats = driver.run()
        except (SourceError, RecordingError, ProtocolError, OSError) as exc:
            print(f"oralscan-scanner-driver: error: {exc}", file=sys.stderr)
            return 2
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    _log.info("done: %d frames produced, %d published, %d dropped, %d rejected",
              stats.produced, stats.published, stats.dropped, stats.rejected)
    return 0


if __name__ == "__main__":
    sys.exit(main())
