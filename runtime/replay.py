"""``oralscan-replay FILE``: rerun perception and policy from a recording and report differences.

::

    oralscan-replay runs/20261213T060116Z/scan.mcap            # exit 0: the recording reproduces
    oralscan-replay scan.mcap --policy other.onnx --json       # what another policy would decide

The runtime records, at each scan start, what a rerun needs (topic ``<ns>/runtime/scan/start``,
``std_msgs/String`` JSON: the effective runtime configuration, the policy file, the hand-eye and
TCP transforms in use). The replay reads the file once, in log-time order, and drives the same
objects the live perception worker drives, built by the same function
(:func:`~oralscan.runtime.runtime_config.build_scan_session`: the pose corrector of a scan
recorded with ``[registration] enabled``, and the clearance shield, are rebuilt too):

* every recorded ``joint_states`` message is pushed into a :class:`JointStateHistory` when its
  log (receive) time comes, so at a decision the history holds exactly what the live worker held
  (the worker takes its decision time first and pushes only states received by then), and one
  stamped outside ``safety.staleness.stamp_*_s`` of its log time is skipped, as the worker skips it;
* at each recorded ``policy_step`` — logged at its decision time — the :class:`DecisionGate` is
  asked with that time, then :meth:`ScanSession.step` runs on the recorded depth frame the step
  names (its header stamp) with the newest camera info received by then;
* the supervisor's action and target checks are repeated to recompute ``action_rejected``;
* at each recorded ``step_dropped`` note (a live session step that dropped its frame — the pose
  corrector refused it, or its stamp could not be bracketed — but still advanced the session,
  the corrector's state) the step is rerun on that frame too and must drop it for the same reason;
* at each recorded ``memory_voxels`` message (the memory's occupied and frontier voxels, published
  right after the step it names) the replayed memory's voxels after that step are compared with
  it: the grid and both voxel sets must be equal (so the memory — registration's corrected
  poses included — is reproduced, not only the decisions).

Each replayed decision is compared with the recorded one: step index, raw and scaled action,
target pose, termination, rejection; values agree within ``atol`` + ``rtol`` · |recorded|
(defaults 1e-6 and 1e-5: the recording stores actions as float32), non-finite values must match
exactly. A recorded decision the replay cannot take (gate closed, frame dropped or missing) is a
difference too.

Exit status: 0 no difference, 1 differences (listed), 2 the file or the policy cannot be read.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from oralscan.drivers import protocol
from oralscan.drivers.config import ConfigError, from_dict
from oralscan.drivers.protocol import Keys, ProtocolError
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.observation import DepthError, DepthFrame
from oralscan.runtime.policy import OnnxPolicy, PolicyError
from oralscan.runtime.pose_history import JointStateHistory, StampError
from oralscan.runtime.recorder import RecordingError, read_messages
from oralscan.runtime.runtime_config import RuntimeConfig, build_scan_session, pose_matrix_from_config
from oralscan.runtime.safety import Supervisor, WorkspaceFrame, stamp_violation
from oralscan.runtime.service import JOINT_RING_CAPACITY
from oralscan.runtime.view_scene import memory_voxel_indices
from oralscan.runtime.session import DecisionGate
from oralscan.drivers.cli_common import finish_parser

__all__ = ["Difference", "ReplayReport", "ReplayError", "replay", "main"]

_TERMINATION_CODES = {None: 0, "success": 1, "horizon": 2, "far": 3, "stopped": 4, "fault": 5}


class ReplayError(RuntimeError):
    """The recording cannot be replayed (no scan-start record, unreadable policy or config)."""


@dataclass(frozen=True)
class Difference:
    """One disagreement: recorded decision ``step`` (index), which ``field``, both values."""

    step: int
    field: str
    recorded: Any
    replayed: Any

    def __str__(self) -> str:
        return f"step {self.step}: {self.field}: recorded {self.recorded}, replayed {self.replayed}"


@dataclass
class ReplayReport:
    """What a replay found. ``max_abs_error`` is the largest numeric deviation seen (all fields)."""

    path: str
    scans: int = 0
    steps_recorded: int = 0
    steps_replayed: int = 0
    memory_checked: int = 0        # recorded memory_voxels messages compared with the replayed memory
    drops_replayed: int = 0        # recorded dropped steps rerun (and dropped again)
    max_abs_error: float = 0.0
    differences: list[Difference] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.differences

    def as_dict(self) -> dict[str, Any]:
        return {"path": self.path, "scans": self.scans, "steps_recorded": self.steps_recorded,
                "steps_replayed": self.steps_replayed, "memory_checked": self.memory_checked,
                "drops_replayed": self.drops_replayed,
                "max_abs_error": self.max_abs_error,
                "differences": [dict(step=d.step, field=d.field, recorded=_jsonable(d.recorded),
                                     replayed=_jsonable(d.replayed)) for d in self.differences]}


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return [None if not np.isfinite(x) else float(x) for x in v.ravel()]
    return v


class _Scan:
    """The objects one recorded scan is replayed with (built from its scan-start record)."""

    def __init__(self, params: dict[str, Any], policy_override: Path | None,
                 history: JointStateHistory | None) -> None:
        try:
            self.cfg = from_dict(RuntimeConfig, params["config"], prefix="")
        except (ConfigError, KeyError, TypeError, ValueError) as exc:
            raise ReplayError(f"the recorded runtime configuration is not valid: {exc}") from exc
        policy_path = policy_override or Path(params.get("policy") or "")
        if not str(policy_path):
            raise ReplayError("the recording names no policy file; pass --policy")
        try:
            self.policy = OnnxPolicy(policy_path, self.cfg.policy.onnx)
        except PolicyError as exc:
            raise ReplayError(str(exc)) from exc
        kin = Kinematics(T_flange_scanner=np.asarray(params["T_flange_scanner"]),
                         T_scanner_tcp=np.asarray(params["T_scanner_tcp"]),
                         joint_offsets=np.asarray(params.get("joint_offsets", np.zeros(7))))
        cfg = self.cfg
        self.T_world_base = pose_matrix_from_config(cfg.robot.base_position, cfg.robot.base_quaternion)
        T_base_world = np.linalg.inv(self.T_world_base)
        self.T_base_world = T_base_world
        # built as the service builds it (pose corrector and clearance shield as configured)
        self.session = build_scan_session(cfg, self.policy, kin)
        self.session.reset(cfg.workspace)
        self.gate = DecisionGate(cfg.gate)
        # the live history is one for the whole run: keep the previous scan's
        self.history = history if history is not None else JointStateHistory(cfg.history)
        self.supervisor = Supervisor(cfg.safety, 1.0 / cfg.control.rate_hz)
        self.workspace = WorkspaceFrame((T_base_world @ np.r_[cfg.workspace.centre_array, 1.0])[:3],
                                        T_base_world[:3, :3])
        self.last_step: int | None = None   # index of the last decision replayed


class _Comparer:
    def __init__(self, report: ReplayReport, atol: float, rtol: float) -> None:
        self.report, self.atol, self.rtol = report, atol, rtol

    def values(self, step: int, name: str, recorded: np.ndarray, replayed: np.ndarray) -> None:
        a = np.asarray(recorded, dtype=np.float64).ravel()
        b = np.asarray(replayed, dtype=np.float64).ravel()
        if a.shape != b.shape:
            self.report.differences.append(Difference(step, name, a, b))
            return
        fa, fb = np.isfinite(a), np.isfinite(b)
        same_nonfinite = np.array_equal(fa, fb) and np.array_equal(
            np.where(fa, 0.0, np.nan_to_num(a, nan=1.0, posinf=2.0, neginf=3.0)),
            np.where(fb, 0.0, np.nan_to_num(b, nan=1.0, posinf=2.0, neginf=3.0)))
        if not same_nonfinite:
            self.report.differences.append(Difference(step, name, a, b))
            return
        if fa.any():
            err = np.abs(a[fa] - b[fa])
            self.report.max_abs_error = max(self.report.max_abs_error, float(err.max()))
            if np.any(err > self.atol + self.rtol * np.abs(a[fa])):
                self.report.differences.append(Difference(step, name, a, b))

    def equal(self, step: int, name: str, recorded: Any, replayed: Any) -> None:
        if recorded != replayed:
            self.report.differences.append(Difference(step, name, recorded, replayed))


def _messages(path: Path) -> Iterator[Any]:
    try:
        yield from read_messages(path)
    except RecordingError as exc:
        raise ReplayError(str(exc)) from exc


def replay(path: str | Path, policy: str | Path | None = None, atol: float = 1e-6,
           rtol: float = 1e-5, namespace: str | None = None) -> ReplayReport:
    """Rerun every recorded decision of ``path`` (see the module docstring).

    Args:
        path: the MCAP recording.
        policy: an ONNX file to use instead of the recorded one.
        atol, rtol: tolerance of numeric comparisons.
        namespace: the bus namespace; default: taken from the scan-start topic found.

    Raises:
        ReplayError: unreadable or corrupt file, no scan-start record, policy or config unusable.
    """
    path = Path(path)
    report = ReplayReport(str(path))
    cmp = _Comparer(report, atol, rtol)
    override = Path(policy) if policy is not None else None
    scan: _Scan | None = None
    history: JointStateHistory | None = None
    frames: dict[int, tuple[int, Any]] = {}      # depth header stamp -> (log time, message)
    info: Any = None
    early: deque[Any] = deque(maxlen=JOINT_RING_CAPACITY)
    suffixes = {"start": "/runtime/scan/start", "joint": "/arm/joint_states", "depth": "/scanner/depth",
                "info": "/scanner/camera_info", "step": "/runtime/policy_step",
                "voxels": "/runtime/memory_voxels", "dropped": "/runtime/step_dropped"}
    prefix = None if namespace is None else Keys.topic(Keys(namespace).namespace)

    def kind_of(topic: str) -> str | None:
        for kind, suffix in suffixes.items():
            if topic.endswith(suffix) and (prefix is None or topic == prefix + suffix):
                return kind
        return None

    for m in _messages(path):
        kind = kind_of(m.topic)
        if kind == "joint" and history is not None:
            _push_joint(history, m.msg, m.log_time_ns, scan.cfg)
        elif kind == "joint":
            early.append(m)  # before the first scan: only what the live joint ring kept
        elif kind == "depth":
            frames[protocol.stamp_ns(m.msg)] = (m.log_time_ns, m.msg)
            if len(frames) > 400:
                frames.pop(next(iter(frames)))
        elif kind == "info":
            info = m.msg
        elif kind == "start":
            try:
                params = json.loads(m.msg.data)
            except json.JSONDecodeError as exc:
                raise ReplayError(f"{path}: scan-start record at {m.log_time_ns} ns is not JSON: {exc}") from exc
            scan = _Scan(params, override, history)
            if history is None:
                history = scan.history
                for e in early:
                    _push_joint(history, e.msg, e.log_time_ns, scan.cfg)
                early.clear()
            report.scans += 1
        elif kind == "step":
            report.steps_recorded += 1
            _replay_step(scan, m, frames, info, cmp, report)
        elif kind == "voxels" and scan is not None:
            _compare_memory(scan, m.msg, cmp, report)
        elif kind == "dropped" and scan is not None:
            _replay_dropped(scan, m, frames, info, cmp, report)
    if report.scans == 0:
        raise ReplayError(f"{path}: no scan-start record ({suffixes['start']}); was it recorded by "
                          "oralscan-runtime?")
    return report


def _push_joint(history: JointStateHistory, msg: Any, log_time_ns: int, cfg: RuntimeConfig) -> None:
    """Push a recorded joint state as the live worker did: one that does not decode, or stamped
    outside ``safety.staleness.stamp_*_s`` of its receipt (``log_time_ns``), is skipped."""
    try:
        stamp, q, dq = protocol.joint_state_arrays(msg)
        if stamp_violation(stamp, log_time_ns, cfg.safety.staleness) is None:
            history.push(stamp, q, dq)
    except (ProtocolError, ValueError):
        pass  # the live worker rejected (counted) it too


def _replay_step(scan: _Scan | None, m: Any, frames: dict, info: Any, cmp: _Comparer,
                 report: ReplayReport) -> None:
    msg = m.msg
    index = int(msg.step_index)
    if scan is None:
        report.differences.append(Difference(index, "decision", "taken", "no scan started before it"))
        return
    now = m.log_time_ns
    frame_stamp = protocol.stamp_ns(msg)
    got = frames.get(frame_stamp)
    if got is None or info is None:
        report.differences.append(Difference(index, "depth frame", frame_stamp, "not in the recording"))
        return
    try:
        newest = scan.history.latest()
    except StampError:
        report.differences.append(Difference(index, "joint state", "present", "none received before"))
        return
    session = scan.session
    if not scan.gate.ready(now, session.tcp_pose(newest.q), session.target):
        report.differences.append(Difference(index, "decision gate", "open",
                                             scan.gate.check(now, session.tcp_pose(newest.q),
                                                             session.target).value))
        return
    try:
        _, depth = protocol.depth_array(got[1])
        K = protocol.camera_info_arrays(info)[1]
        record = session.step(DepthFrame(frame_stamp, depth, K), scan.history)
    except (DepthError, ProtocolError, ValueError, RuntimeError) as exc:
        report.differences.append(Difference(index, "step", "taken", f"{type(exc).__name__}: {exc}"))
        return
    if record is None:
        report.differences.append(Difference(index, "step", "taken",
                                             f"frame dropped ({session.drops.as_dict()})"))
        return
    scan.gate.mark(now)
    scan.last_step = record.step
    report.steps_replayed += 1
    raw = np.full(6, np.nan, np.float32)
    a = np.asarray(record.action_raw, dtype=np.float64).reshape(-1)
    raw[:min(6, a.size)] = a[:6]
    cmp.equal(index, "step_index", index, record.step)
    cmp.values(index, "raw_action", np.asarray(msg.raw_action, np.float32), raw)
    cmp.values(index, "scaled_action", np.asarray(msg.scaled_action, np.float32),
               np.asarray(record.action_scaled, np.float32))
    cmp.values(index, "target_pose", protocol.pose_matrix(msg.target_pose), record.T_target)
    cmp.equal(index, "termination", int(msg.termination), _TERMINATION_CODES.get(record.termination, 0))
    T_base_target = scan.T_base_world @ record.T_target
    rejected = not (scan.supervisor.check_action(record.action_raw, now).ok
                    and scan.supervisor.check_target(T_base_target, scan.workspace, now).ok
                    and record.action_valid)
    cmp.equal(index, "action_rejected", bool(msg.action_rejected), rejected)


def _replay_dropped(scan: _Scan, m: Any, frames: dict, info: Any, cmp: _Comparer, report: ReplayReport) -> None:
    """Rerun a live session step that dropped its frame (a ``step_dropped`` note): it must drop
    it again, for the same reason. ``Difference.step`` is the number of decisions before it."""
    where = report.steps_recorded
    try:
        note = json.loads(m.msg.data)
        stamp, reason = int(note["frame_stamp_ns"]), str(note["reason"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
        report.differences.append(Difference(where, "dropped step", "a readable note", m.msg.data[:200]))
        return
    got = frames.get(stamp)
    if got is None or info is None:
        report.differences.append(Difference(where, "depth frame", stamp, "not in the recording"))
        return
    session = scan.session
    before = session.drops.as_dict()
    try:
        _, depth = protocol.depth_array(got[1])
        record = session.step(DepthFrame(stamp, depth, protocol.camera_info_arrays(info)[1]), scan.history)
    except (DepthError, ProtocolError, ValueError, RuntimeError) as exc:
        report.differences.append(Difference(where, "dropped step", reason, f"{type(exc).__name__}: {exc}"))
        return
    if record is not None:
        report.differences.append(Difference(where, "dropped step", reason, f"taken (step {record.step})"))
        return
    after = session.drops.as_dict()
    replayed = next((k for k, n in after.items() if n > before.get(k, 0)), "unknown")
    report.drops_replayed += 1
    cmp.equal(where, "drop reason", reason, replayed)


def _compare_memory(scan: _Scan, msg: Any, cmp: _Comparer, report: ReplayReport) -> None:
    """Compare a recorded ``memory_voxels`` message with the replayed memory after the step it
    names (skipped when that step was not the last one replayed: its difference is listed)."""
    try:
        mv = protocol.memory_voxels_arrays(msg)
    except ProtocolError:
        return  # the recorder kept only what decodes; nothing to compare
    memory = scan.session.memory
    if memory is None or scan.last_step != mv.step_index:
        return
    report.memory_checked += 1
    ws = memory.workspace
    occupied, frontier = memory_voxel_indices(memory.states())
    cmp.equal(mv.step_index, "memory grid", (mv.shape, tuple(np.round(mv.origin, 9)), round(mv.voxel_size, 12)),
              (tuple(memory.shape), tuple(np.round(ws.grid_origin, 9)), round(float(ws.voxel_size), 12)))
    for name, recorded, replayed in (("memory occupied voxels", mv.occupied, occupied),
                                     ("memory frontier voxels", mv.frontier, frontier)):
        if not np.array_equal(np.asarray(recorded, np.int64), np.asarray(replayed, np.int64)):
            n_diff = int(np.setxor1d(recorded, replayed).size)
            cmp.equal(mv.step_index, name, f"{len(recorded)} voxels",
                      f"{len(replayed)} voxels ({n_diff} differ)")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="oralscan-replay", description=__doc__.split("\n\n")[0])
    p.add_argument("file", type=Path, help="the scan's MCAP recording")
    p.add_argument("--policy", type=Path, default=None, help="ONNX policy instead of the recorded one")
    p.add_argument("--atol", type=float, default=1e-6, help="absolute tolerance (default 1e-6)")
    p.add_argument("--rtol", type=float, default=1e-5, help="relative tolerance (default 1e-5)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    return finish_parser(p)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        report = replay(args.file, args.policy, args.atol, args.rtol)
    except ReplayError as exc:
        print(f"oralscan-replay: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report.as_dict(), indent=2))
    else:
        print(f"{report.path}: {report.scans} scan(s), {report.steps_recorded} recorded decisions, "
              f"{report.steps_replayed} replayed, {report.drops_replayed} dropped steps rerun, "
              f"{report.memory_checked} memory snapshots compared, "
              f"max deviation {report.max_abs_error:.3g}")
        for d in report.differences[:50]:
            print(f"  DIFFERENCE {d}")
        if len(report.differences) > 50:
            print(f"  ... and {len(report.differences) - 50} more")
        print("no differences" if report.ok else f"{len(report.differences)} difference(s)")
    return 0 if report.ok else 1


if __name__ == "__main__":
    sys.exit(main())
