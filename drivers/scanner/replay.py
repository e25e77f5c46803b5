"""Replay of the depth topic (and its CameraInfo) from an OralScan MCAP recording.

``replay:FILE`` as a scanner-driver source. :meth:`ReplaySource.open` reads the whole file once
(chunk CRCs checked, every depth payload decoded and validated), so a corrupt or truncated
recording fails there with a :class:`RecordingError` naming the file and the byte offset —
before anything is published. :meth:`~ReplaySource.frames` then streams the frames with their
recorded capture stamps, paced by the stamp differences divided by ``speed`` (1 = recorded rate,
4 = four times faster, 0 = as fast as possible). Each frame's CameraInfo is the one recorded
last before it, stamped with the frame's stamp.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from oralscan.drivers import protocol
from oralscan.drivers.protocol import Keys, ProtocolError

from .mcap_reader import RecordingError, read_raw
from .source import DepthSource, Intrinsics

__all__ = ["ReplaySource"]


class ReplaySource(DepthSource):
    """Depth frames from a recording.

    Args:
        path: the ``.mcap`` file.
        speed: replay rate relative to the recording (> 0), or 0 for as fast as possible.
        namespace: bus namespace the recording was made under (selects the topics).
    """

    def __init__(self, path: str | Path, speed: float = 1.0, namespace: str = "oralscan") -> None:
        if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed >= 0):
            raise ValueError(f"speed {speed!r} must be a finite number >= 0 (0 = unpaced)")
        self.path = Path(path)
        self.speed = float(speed)
        keys = Keys(namespace)
        self._depth_topic = Keys.topic(keys.depth)
        self._info_topic = Keys.topic(keys.camera_info)
        self._intrinsics: Intrinsics | None = None
        self._frame_info: Any = None
        self._stop = threading.Event()
        self.frame_count = 0

    def _raw(self) -> Iterator[Any]:
        return read_raw(self.path, topics=[self._depth_topic, self._info_topic], allow_truncated=False)

    def _decode(self, raw: Any) -> Any:
        try:
            return protocol.decode(raw.typename, raw.payload, raw.typename)
        except ProtocolError as exc:
            raise RecordingError(f"{self.path}: {raw.topic} at log time {raw.log_time_ns} ns does "
                                 f"not decode: {exc}") from exc

    def open(self) -> None:
        """Validate the whole recording and load its intrinsics.

        Raises:
            RecordingError: the file is missing, corrupt or truncated, a payload does not
                decode, or it holds no depth frames or no CameraInfo before the first frame.
        """
        count, info = 0, None
        for raw in self._raw():
            if raw.topic == self._info_topic:
                if raw.typename != protocol.CAMERA_INFO:
                    raise RecordingError(f"{self.path}: {raw.topic} carries {raw.typename}")
                info = self._decode(raw)
                continue
            if raw.typename != protocol.IMAGE:
                raise RecordingError(f"{self.path}: {raw.topic} carries {raw.typename}")
            if info is None:
                raise RecordingError(f"{self.path}: depth frame at log time {raw.log_time_ns} ns "
                                     f"has no {self._info_topic} recorded before it")
            msg = self._decode(raw)
            if msg.encoding != "32FC1" or (msg.width, msg.height) != (info.width, info.height):
                raise RecordingError(f"{self.path}: depth frame {count} is {msg.encoding} "
                                     f"{msg.width}×{msg.height}, CameraInfo says {info.width}×{info.height}")
            if self._intrinsics is None:
                _, K, width, height = protocol.camera_info_arrays(info)
                self._intrinsics = Intrinsics(K, width, height, info.header.frame_id or "scanner")
            count += 1
        if count == 0:
            raise RecordingError(f"{self.path}: no depth frames on {self._depth_topic}")
        self.frame_count = count
        self._stop.clear()

    def intrinsics(self) -> Intrinsics:
        """Intrinsics of the first CameraInfo before the first frame (after :meth:`open`)."""
        if self._intrinsics is None:
            raise RecordingError(f"{self.path}: the replay source is not open")
        return self._intrinsics

    def camera_info(self, stamp_ns: int) -> Any:
        """The CameraInfo recorded last before the frame :meth:`frames` yielded last, stamped
        ``stamp_ns`` (the driver asks right after each frame, from the thread iterating)."""
        info = self._frame_info
        if info is None:
            return super().camera_info(stamp_ns)
        return dataclasses.replace(info, header=protocol.header(stamp_ns, info.header.frame_id))

    def frames(self) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(stamp_ns, depth (H, W) float32 m)`` in recorded order, paced by ``speed``."""
        t_wall0 = stamp0 = None
        info = None
        for raw in self._raw():
            if self._stop.is_set():
                return
            if raw.topic == self._info_topic:
                info = self._decode(raw)
                continue
            stamp, depth = protocol.depth_array(self._decode(raw))
            if self.speed > 0:
                if t_wall0 is None:
                    t_wall0, stamp0 = time.monotonic(), stamp
                delay = t_wall0 + (stamp - stamp0) * 1e-9 / self.speed - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    return
            self._frame_info = info
            yield stamp, depth

    def close(self) -> None:
        """Stop :meth:`frames` (also from another thread)."""
        self._stop.set()
