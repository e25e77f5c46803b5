"""The calibration collect recording (MCAP): what ``oralscan-calibrate collect`` writes and ``solve``
and ``verify`` read again offline.

One MCAP file (the runtime's :class:`~oralscan.runtime.recorder.Recorder`: ros2 profile, CDR,
crash-tolerant chunks) holds, in the order written:

- ``/oralscan/calibration/session`` — one ``std_msgs/String``, JSON: format name and version,
  namespace, robot and scanner ids, the nominal ``T_flange_scanner`` the collector planned with
  (row-major 16 numbers, m) and the plan's views (TCP targets);
- for every view, the bus messages received while the arm stood still at it, exactly as
  received: ``<ns>/arm/joint_states`` (``sensor_msgs/JointState``), ``<ns>/scanner/camera_info``
  and ``<ns>/scanner/depth`` (``sensor_msgs/Image`` 32FC1, m);
- after each view, ``<ns>/calibration/view`` — a ``std_msgs/String``, JSON ``{"view": i,
  "start_ns": …, "end_ns": …}``: the receive-time window (int ns, the log times) that belongs
  to view ``i``.

:func:`load_views` turns a file back into :class:`CollectedView` s: per view the mean measured
joint position over its window, the largest measured joint speed and spread (the arm must have
been still), and the scanner-frame points of its depth frames (back-projected with the recorded
intrinsics, several frames of one pose concatenated).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from oralscan.drivers import protocol
from oralscan.drivers.protocol import Keys
from oralscan.runtime.recorder import Recorder, RecorderConfig, RecordingError, read_messages

__all__ = ["FORMAT", "FORMAT_VERSION", "SESSION_TOPIC", "view_key", "CollectRecording",
           "CollectedView", "CollectedData", "load_views", "depth_points"]

FORMAT = "oralscan-calibration-collect"
FORMAT_VERSION = 1
SESSION_TOPIC = "/oralscan/calibration/session"


def view_key(keys: Keys) -> str:
    """Bus-style key of the view markers: ``<ns>/calibration/view``."""
    return f"{keys.namespace}/calibration/view"


def depth_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Back-project the finite pixels of a z-depth image.

    Args:
        depth: (H, W) float m, NaN = no return. K: (3, 3) intrinsics (px).

    Returns:
        (P, 3) float64 m in the scanner (optical) frame, row-major pixel order.
    """
    rows, cols = np.nonzero(np.isfinite(depth))
    z = np.asarray(depth, dtype=np.float64)[rows, cols]
    return np.stack([(cols - K[0, 2]) / K[0, 0] * z, (rows - K[1, 2]) / K[1, 1] * z, z], axis=-1)


class CollectRecording:
    """Writes a collect recording (see the module docstring). Thread-safe like the Recorder.

    Args:
        path: the ``.mcap`` to create (never overwritten).
        keys: the bus namespace's keys.
        info: JSON-serializable session description (robot/scanner ids, nominal X, plan …).
        config: MCAP chunking.
    """

    def __init__(self, path: str | Path, keys: Keys, info: dict[str, Any],
                 config: RecorderConfig = RecorderConfig()) -> None:
        self.path = Path(path)
        self.keys = keys
        self._recorder = Recorder(self.path, config, metadata={"format": FORMAT,
                                                                "namespace": keys.namespace})
        self.views = 0
        body = {"format": FORMAT, "version": FORMAT_VERSION, "namespace": keys.namespace, **info}
        self._recorder.record_msg(SESSION_TOPIC, protocol.STRING,
                                  protocol.make(protocol.STRING, data=json.dumps(body)), 0)

    def record(self, key: str, typename: str, payload: bytes, recv_ns: int) -> None:
        """Store one received bus payload unchanged (log time = receive time, int ns)."""
        self._recorder.record(key, typename, payload, recv_ns)

    def record_msg(self, key: str, typename: str, msg: Any, recv_ns: int) -> None:
        """Encode and store a message (for producers that hold messages, not payloads)."""
        self._recorder.record_msg(key, typename, msg, recv_ns)

    def mark_view(self, index: int, start_ns: int, end_ns: int) -> None:
        """Close view ``index``: its messages are those logged in ``[start_ns, end_ns]``."""
        text = json.dumps({"view": int(index), "start_ns": int(start_ns), "end_ns": int(end_ns)})
        self._recorder.record_msg(view_key(self.keys), protocol.STRING,
                                  protocol.make(protocol.STRING, data=text), int(end_ns))
        self.views += 1

    def close(self) -> None:
        """Finalize the file (idempotent)."""
        self._recorder.close()


@dataclass(frozen=True, eq=False)
class CollectedView:
    """One view read back.

    Attributes:
        index: view number in the plan.
        q: (7,) rad, mean measured joints over the window.
        max_speed: rad/s, largest measured |dq| in the window.
        q_spread: rad, largest (max − min) of a joint's measured position in the window.
        points: (P, 3) m, scanner-frame points of the view's depth frames.
        n_frames: depth frames used.
        K: (3, 3) px intrinsics of the frames.
    """

    index: int
    q: np.ndarray
    max_speed: float
    q_spread: float
    points: np.ndarray
    n_frames: int
    K: np.ndarray


@dataclass(frozen=True, eq=False)
class CollectedData:
    """A whole collect recording: the session description and the views in order."""

    info: dict[str, Any]
    views: list[CollectedView]

    @property
    def T_flange_scanner_nominal(self) -> np.ndarray:
        """(4, 4) the nominal hand-eye transform the collector planned with."""
        return np.asarray(self.info["T_flange_scanner_nominal"], dtype=float).reshape(4, 4)


def load_views(path: str | Path, max_frames_per_view: int = 3) -> CollectedData:
    """Read a collect recording back into views (see the module docstring).

    Args:
        path: the recording.
        max_frames_per_view: use at most this many depth frames of each view (the latest).

    Raises:
        RecordingError: not a collect recording (no session record, other format or version),
            a view without joint states or depth frames, or a corrupt file.
    """
    info: dict[str, Any] | None = None
    joints: list[tuple[int, np.ndarray, np.ndarray]] = []
    depths: list[tuple[int, np.ndarray]] = []
    K: np.ndarray | None = None
    views: list[CollectedView] = []
    for rec in read_messages(path):
        if rec.topic == SESSION_TOPIC:
            info = json.loads(rec.msg.data)
            if info.get("format") != FORMAT or info.get("version") != FORMAT_VERSION:
                raise RecordingError(f"{path}: not a {FORMAT} v{FORMAT_VERSION} recording "
                                     f"(format {info.get('format')!r} v{info.get('version')!r})")
            continue
        if info is None:
            raise RecordingError(f"{path}: no {SESSION_TOPIC} record first: not a calibration "
                                 f"collect recording")
        keys = Keys(info["namespace"])
        if rec.topic == Keys.topic(keys.joint_states):
            _, q, dq = protocol.joint_state_arrays(rec.msg)
            joints.append((rec.log_time_ns, q, dq))
        elif rec.topic == Keys.topic(keys.camera_info):
            K = protocol.camera_info_arrays(rec.msg)[1]
        elif rec.topic == Keys.topic(keys.depth):
            depths.append((rec.log_time_ns, protocol.depth_array(rec.msg)[1]))
        elif rec.topic == Keys.topic(view_key(keys)):
            views.append(_view(path, json.loads(rec.msg.data), joints, depths, K, max_frames_per_view))
            joints, depths = [], []
    if info is None:
        raise RecordingError(f"{path}: empty: no {SESSION_TOPIC} record")
    return CollectedData(info, views)


def _view(path, mark: dict[str, int], joints, depths, K, max_frames: int) -> CollectedView:
    lo, hi, i = int(mark["start_ns"]), int(mark["end_ns"]), int(mark["view"])
    js = [(q, dq) for t, q, dq in joints if lo <= t <= hi]
    # a frame stamped at the window's opening was already counted then (the sequencer waits for
    # frames_per_view frames newer than it), so the window's frames are those after its start
    ds = [d for t, d in depths if lo < t <= hi][-max_frames:]
    if not js or not ds or K is None:
        raise RecordingError(f"{path}: view {i} has {len(js)} joint states and {len(ds)} depth "
                             f"frames{'' if K is not None else ' and no camera_info'} in its "
                             f"window: the recording is incomplete")
    Q = np.array([q for q, _ in js])
    speed = float(np.abs(np.array([dq for _, dq in js])).max())
    points = np.concatenate([depth_points(d, K) for d in ds])
    return CollectedView(i, Q.mean(axis=0), speed, float((Q.max(0) - Q.min(0)).max()), points,
                         len(ds), K.copy())
