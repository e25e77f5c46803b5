"""``oralscan-twin``: the digital twin behind the same bus messages as the real drivers.

The twin runs the production drivers on simulated hardware:

* the FR3 driver (:class:`~oralscan.drivers.fr3.driver.FR3Driver`, with its 1 kHz ruckig streamer)
  on :class:`TwinArm`, the MuJoCo world as a pylibfranka robot, paced to the wall clock —
  ``joint_states`` ≥ 100 Hz, ``arm/status``, liveliness ``fr3_driver``, consuming ``joint_command``;
* the scanner driver (:class:`~oralscan.drivers.scanner.driver.ScannerDriver`) on
  :class:`TwinDepthSource`, the simulated scanner looking from the arm's current scanner pose at
  20 Hz — ``scanner/depth`` + ``camera_info``, liveliness ``scanner_driver``;
* scanner–jaw contacts from MuJoCo on ``twin/contact``;
* an evaluator: it follows the runtime's ``policy_step`` messages, feeds the coverage tracker with
  exactly the frames the runtime decided on (seen from their true poses), and when the scan is
  over scores the runtime's final reconstruction (``runtime/cloud``) with the paper's metrics —
  ``metrics.json`` (with per-tooth ``region_coverage``: occlusal / buccal / lingual),
  ``coverage.png`` (coverage over steps), ``reconstruction.png`` (the cloud coloured by per-tooth
  coverage, grey outside the reference) and ``coverage_map.npz`` (which reference samples are
  covered, :class:`~oralscan.sim_twin.metrics.CoverageMap`, drawn by ``oralscan-report``) in
  ``--run-dir``.

Clock (:class:`SimClock`): the driver and the depth source stamp with ``t0 + simulation time``,
where ``t0`` is fixed at the first physics step, so joint-state stamps and depth capture stamps are
exactly consistent (both are ``t0 +`` the simulation time of the state they show). The arm is paced
to the wall clock 1 ms per read, but a read that comes late is not made up for (the robot's
:class:`~oralscan.drivers.fr3.robot_interface.Pacer` restarts its schedule), so on an overloaded
host simulation time — and with it every twin stamp — falls behind the host clock (6–72 s over a
scan measured on the loaded 2-core VM). The runtime judges every age by its own monotonic receive
times (never by a stamp), looks capture poses up by stamps only, and compares a stamp with its
wall-clock receipt only for the stamp tolerance (``twin.toml`` allows ``stamp_past_s`` = a day),
so the lag changes nothing but the header stamps and the recorded publish times. The runtime
reports the largest lag it saw (``joint_stamp_lag_max_s`` in ``runtime_summary.json``'s counters).

Why the twin does not stamp in host wall time at publish: the capture-pose lookup needs the
joint-state stamps and the depth stamps to be *one* function of simulation time (a frame rendered
from the state at simulation time ``s`` must carry the stamp of that state). The joint states are
stamped by the production FR3 driver, whose :class:`~oralscan.drivers.fr3.driver.BusClock` maps
robot time to the bus with an offset that may rise only by ``clock_drift`` (at most 1 %) per second
of robot time — right for the real arm, whose clock runs at real rate, and the reason successive
stamps stay exactly 1 ms apart. A twin that re-anchored its stamps to the host clock whenever it
fell behind would jump that offset by the lag (tens of ms per stall); the driver would not follow,
and the two stamp streams would part. Doing it right means giving the driver a second, jump-
following clock mapping for simulated robots, or making the twin's robot time host-anchored (its
streamer's setpoint ages would then count host stalls) — a driver change left for its owner.

Fault injection (tests, demonstrations): the query ``<ns>/twin/inject`` with a ``std_msgs/String``
payload ``pause_depth`` / ``resume_depth`` (the scanner keeps its liveliness but sends no frames)
or ``scanner_off`` / ``scanner_on`` (the scanner driver stops and drops its liveliness token, or
starts again) or ``mute_contacts`` (no ``twin/contact`` for :data:`CONTACT_MUTE_S`: the stand-in
for an operator who guides a scanner stuck on a tooth off it by hand, after which the runtime
accepts a reset and retracts; the soak uses it instead of restarting the twin) answers with a
``std_msgs/String`` naming what it did. On a hardened bus (``--security FILE`` with the ``twin``
role) the ACL grants that query to nobody: no stranger can inject faults. The twin's driver
subscribes to ``runtime/estop`` and brakes on its own. ``--realtime-priority N`` runs the arm's
1 kHz driver thread under SCHED_FIFO, so the simulated robot keeps its rate on a busy host.
``--parent-pid PID`` (what ``oralscan-runtime --robot twin`` passes) ends the twin when that
process ends, SIGKILL included (:func:`die_with_parent`): no orphaned twin keeps following a
commander or joins the next runtime on the same port. A SIGTERM or SIGINT starts a clean shutdown
bounded by :data:`SHUTDOWN_GRACE_S`: past it the twin prints every thread's stack to stderr and
exits (a shutdown stuck behind a vanished peer must not leave it running).
"""

from __future__ import annotations

import argparse
import ctypes
import faulthandler
import json
import os
import signal
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from oralscan.drivers import bus, protocol
from oralscan.drivers.allocator import trim_heap
from oralscan.drivers.fr3.driver import FR3Driver
from oralscan.drivers.fr3.driver_config import DriverConfig
from oralscan.drivers.config import ConfigError
from oralscan.drivers.protocol import Keys, ProtocolError, ToothCoverage
from oralscan.drivers.secure_bus import add_security_arguments, load_security_file, plan_bus
from oralscan.drivers.scanner.driver import ScannerDriver
from oralscan.drivers.scanner.source import DepthSource, Intrinsics
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.workspace import WorkspaceConfig
from oralscan.sim_twin.coverage import CoverageConfig, CoverageTracker
from oralscan.sim_twin.jaws import JawModel, ReferenceSurfaces, generate_jaw, load_teeth3ds
from oralscan.sim_twin.jaws.splits import HELD_OUT_SEEDS, TRAIN_SEEDS
from oralscan.sim_twin.metrics import coverage_map, episode_metrics
from oralscan.sim_twin.mujoco_robot import MujocoRobot
from oralscan.sim_twin.scanner import SimScanner, SimScannerConfig, depth_to_points
from oralscan.sim_twin.world import World
from oralscan.drivers.cli_common import finish_parser

__all__ = ["SimClock", "TwinArm", "TwinDepthSource", "Evaluator", "resolve_jaw", "inject_key",
           "die_with_parent", "main"]

# The runtime's RuntimeStatus states that mean "the scan is over".
_STATE_DONE, _STATE_FAULT, _STATE_RETRACT, _STATE_SCANNING = 3, 4, 5, 2


def resolve_jaw(spec: str, arch: str = "lower") -> JawModel:
    """A jaw from ``held-out:N``, ``train:N``, ``seed:N`` or a Teeth3DS ``.obj`` path.

    Raises:
        ValueError: an unknown form or an index outside the split.
    """
    if spec.endswith(".obj"):
        return load_teeth3ds(spec)
    kind, _, num = spec.partition(":")
    try:
        n = int(num)
    except ValueError:
        raise ValueError(f"jaw {spec!r}: expected held-out:N, train:N, seed:N or a .obj file") from None
    seeds = {"held-out": HELD_OUT_SEEDS, "train": TRAIN_SEEDS}.get(kind)
    if kind == "seed":
        return generate_jaw(n, arch)
    if seeds is None:
        raise ValueError(f"jaw {spec!r}: unknown kind {kind!r} (held-out, train, seed or a .obj file)")
    if not 0 <= n < len(seeds):
        raise ValueError(f"jaw {spec!r}: index {n} outside the {kind} split (0..{len(seeds) - 1})")
    return generate_jaw(int(seeds[n]), arch)


_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
CONTACT_MUTE_S = 5.0
"""How long ``mute_contacts`` keeps the twin from publishing contacts (s)."""
SHUTDOWN_GRACE_S = 10.0
"""How long the twin's clean shutdown may take after SIGTERM / SIGINT before it exits anyway (s);
below the 15 s the runtime waits before it SIGKILLs its twin child."""
HEAP_TRIM_PERIOD_S = 10.0
"""How often the twin's main loop hands freed heap memory back to the OS (:func:`trim_heap`)."""


def die_with_parent(parent_pid: int) -> bool:
    """Ask Linux to send this process SIGTERM when its parent dies (``prctl(PR_SET_PDEATHSIG)``,
    which also fires on the parent's SIGKILL), then check the parent is still ``parent_pid``:
    a parent that died before the request leaves this process already adopted by another.

    The signal follows the parent *thread* that started this process: the runtime starts the
    twin from its main thread, which lives as long as the runtime.

    Returns:
        False when the parent is already gone (the caller should exit); True otherwise.

    Raises:
        OSError: prctl failed (not Linux, or refused), with the errno's message.
    """
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"prctl(PR_SET_PDEATHSIG): {os.strerror(err)}")
    return os.getppid() == int(parent_pid)


def inject_key(namespace: str) -> str:
    """Key of the twin's fault-injection query (see the module docstring)."""
    return f"{namespace}/twin/inject"


class SimClock:
    """Bus time of the twin: ``t0 + simulation time``, ``t0`` fixed at the first call.

    It falls behind the host clock whenever the simulation runs slower than real time; see the
    module docstring for why the twin keeps it (one stamp function for joint states and frames).

    Args:
        world: the world whose ``time_ns`` (int ns of simulation time) is mapped.
    """

    def __init__(self, world: World) -> None:
        self.world = world
        self._t0: int | None = None
        self._lock = threading.Lock()

    def stamp(self, sim_ns: int) -> int:
        """Bus stamp (int ns) of the simulation instant ``sim_ns``."""
        with self._lock:
            if self._t0 is None:
                self._t0 = time.time_ns() - int(self.world.time_ns)
            return self._t0 + int(sim_ns)

    def now(self) -> int:
        """Bus stamp of the world's current simulation time."""
        return self.stamp(self.world.time_ns)


class TwinArm(MujocoRobot):
    """:class:`MujocoRobot` that also keeps the latest (time, q) and the world's contacts for the
    other twin threads (the world itself is stepped only by the driver's thread)."""

    def __init__(self, world: World, realtime: bool = True) -> None:
        super().__init__(world, realtime=realtime)
        self._snap_lock = threading.Lock()
        self._snapshot: tuple[int, np.ndarray] = (world.time_ns, world.q.copy())
        self.contacts: deque = deque(maxlen=1000)

    def _advance(self) -> None:
        super()._advance()
        events = self.world.contacts()
        q = self.world.q.copy()
        with self._snap_lock:
            self._snapshot = (self.world.time_ns, q)
            self.contacts.extend(events)

    def snapshot(self) -> tuple[int, np.ndarray]:
        """(simulation time ns, q (7,) rad) of the latest physics period."""
        with self._snap_lock:
            return self._snapshot

    def take_contacts(self) -> list:
        with self._snap_lock:
            out = list(self.contacts)
            self.contacts.clear()
        return out


class TwinDepthSource(DepthSource):
    """The simulated scanner as a scanner-driver depth source.

    Every ``period_s`` of simulation time it renders the jaw from the scanner pose of the arm's
    latest state (FK of the same URDF the world uses) and yields it stamped ``t0 + sim time``.
    It also keeps the recent frames' world points for the evaluator. While :attr:`paused` is
    set it renders nothing (a scanner that stopped delivering frames).
    """

    def __init__(self, arm: TwinArm, scanner: SimScanner, kinematics: Kinematics, clock: SimClock,
                 period_s: float = 0.05, seed: int = 0) -> None:
        self.arm, self.scanner, self.kin, self.clock = arm, scanner, kinematics, clock
        self.period_ns = int(period_s * 1e9)
        self._rng = np.random.default_rng(seed)
        self._closed = threading.Event()
        self.paused = threading.Event()
        self.frames_by_stamp: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._order: deque[int] = deque()
        self._lock = threading.Lock()

    def open(self) -> None:
        self._closed.clear()

    def intrinsics(self) -> Intrinsics:
        c = self.scanner.camera_info
        return Intrinsics(K=c.K, width=c.width, height=c.height, frame_id="scanner")

    def frames(self) -> Iterator[tuple[int, np.ndarray]]:
        next_t = self.arm.snapshot()[0] + self.period_ns
        while not self._closed.is_set():
            t, q = self.arm.snapshot()
            if t < next_t or self.paused.is_set():
                time.sleep(0.001)
                continue
            next_t += self.period_ns * max(1, (t - next_t) // self.period_ns + 1)
            T_ws = self.kin.fk(q, "scanner")  # world = base in the twin
            depth = self.scanner.render(T_ws, self._rng)
            stamp = self.clock.stamp(t)
            pts = depth_to_points(depth, self.scanner.K)
            world = pts @ T_ws[:3, :3].T + T_ws[:3, 3]
            with self._lock:
                self.frames_by_stamp[stamp] = (world, T_ws)
                self._order.append(stamp)
                while len(self._order) > 200:
                    self.frames_by_stamp.pop(self._order.popleft(), None)
            yield stamp, depth

    def frame(self, stamp: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(points (P, 3) world, T_world_scanner) of a recent frame, or None if not kept."""
        with self._lock:
            return self.frames_by_stamp.get(stamp)

    def close(self) -> None:
        self._closed.set()


class Evaluator:
    """Scores the runtime's scan against the twin's ground truth (see the module docstring)."""

    def __init__(self, jaw: JawModel, T_world_jaw: np.ndarray, source: TwinDepthSource, keys: Keys,
                 run_dir: Path | None, horizon_hint: int = 150) -> None:
        self.jaw = jaw
        self.reference = ReferenceSurfaces.from_jaw(jaw)
        self.T_world_jaw = T_world_jaw
        self.cov_cfg = CoverageConfig()
        self.tracker = CoverageTracker(self.reference, self.cov_cfg, T_world_ref=T_world_jaw)
        self.source, self.keys, self.run_dir = source, keys, run_dir
        self.c_bar: list[float] = []
        self.horizon = horizon_hint
        self.cloud: np.ndarray | None = None
        self.scanning_seen = False
        self.done = threading.Event()
        self.metrics: dict | None = None
        self._steps: bus.RingBuffer[bus.Received] = bus.RingBuffer(1024)
        self._cloud: bus.LatestSlot[bus.Received] = bus.LatestSlot()
        self._status: bus.LatestSlot[bus.Received] = bus.LatestSlot()
        self._coverage_pub = None
        teeth = ~self.reference.is_gum
        centroids_jaw = np.array([self.reference.points[teeth & (self.reference.tooth == t)].mean(axis=0)
                                  for t in self.reference.tooth_ids])
        self._centroids_world = centroids_jaw @ T_world_jaw[:3, :3].T + T_world_jaw[:3, 3]

    def subscribe(self, session) -> list:
        """Subscribe to the runtime's decisions and declare the per-tooth coverage publisher."""
        k = self.keys
        self._coverage_pub = bus.Publisher(session, k.tooth_coverage, protocol.TOOTH_COVERAGE)
        return [bus.subscribe(session, k.policy_step, protocol.POLICY_STEP, self._steps.put),
                bus.subscribe(session, k.cloud, protocol.POINT_CLOUD2, self._cloud.put),
                bus.subscribe(session, k.status, protocol.RUNTIME_STATUS, self._status.put)]

    def run(self, stop: threading.Event) -> None:
        """Evaluator thread: consume steps; score once the runtime reports the scan over."""
        while not stop.wait(0.02):
            for rec in self._steps.drain():
                try:
                    msg = rec.decode()
                except ProtocolError:
                    continue
                frame = self.source.frame(protocol.stamp_ns(msg))
                if frame is not None:
                    self.tracker.update(frame[0], frame[1])
                self.c_bar.append(self.tracker.c_bar)
                self._publish_coverage(protocol.stamp_ns(msg), int(msg.step_index))
            _, status = self._status.get()
            if status is None:
                continue
            try:
                st = status.decode()
            except ProtocolError:
                continue
            if st.state == _STATE_SCANNING:
                self.scanning_seen = True
            if self.scanning_seen and st.state in (_STATE_DONE, _STATE_RETRACT, _STATE_FAULT, 0) \
                    and self.metrics is None:
                termination = {1: "success", 2: "horizon", 3: "far", 4: "stopped", 5: "fault"}.get(
                    int(st.termination), "fault" if st.state == _STATE_FAULT else "stopped")
                time.sleep(0.3)  # the final cloud is published just before the state changes
                self._finish(termination)

    def _publish_coverage(self, stamp_ns: int, step: int) -> None:
        """Per-tooth coverage for the operator view (``<ns>/twin/coverage``, ToothCoverage)."""
        if self._coverage_pub is None:
            return
        t = self.tracker
        tc = ToothCoverage(stamp_ns=stamp_ns, step_index=step,
                           tooth_ids=np.asarray(self.reference.tooth_ids),
                           coverage=np.asarray(t.tooth_coverage), centroids=self._centroids_world,
                           c_teeth=float(t.c_teeth), c_adj_gum=float(t.c_adj_gum),
                           avg_coverage=float(t.c_bar), tau_cov=float(self.cov_cfg.tau_cov))
        try:
            self._coverage_pub.put(protocol.tooth_coverage(tc))
        except ProtocolError:
            pass  # a tooth without samples gives NaN coverage: nothing valid to show this step

    def _finish(self, termination: str) -> None:
        _, rec = self._cloud.get()
        cloud = np.zeros((0, 3))
        if rec is not None:
            try:
                cloud = protocol.pointcloud2_arrays(rec.decode())[1]
            except ProtocolError:
                pass
        # metrics are computed in the jaw frame (the reference's frame)
        T_jw = np.linalg.inv(self.T_world_jaw)
        P = cloud @ T_jw[:3, :3].T + T_jw[:3, 3] if len(cloud) else np.zeros((0, 3))
        m = None
        if len(P):
            em = episode_metrics(P, self.reference, self.c_bar or [0.0], self.horizon,
                                 self.cov_cfg.tau_cov, termination)
            m = {"chamfer_distance": em.chamfer, "avg_coverage": em.avg_coverage, "c_teeth": em.c_teeth,
                 "c_adj_gum": em.c_adj_gum, "auc": em.auc, "q10": em.q10, "success": em.success,
                 "per_tooth": dict(zip([int(t) for t in em.tooth_ids], em.per_tooth)),
                 "steps": em.executed_steps, "horizon": em.horizon, "termination": termination,
                 "tau_cov": self.cov_cfg.tau_cov, "jaw": self.jaw.id, "points": int(len(P)),
                 "coverage_over_steps": self.c_bar}
        else:
            m = {"termination": termination, "jaw": self.jaw.id, "points": 0, "steps": len(self.c_bar),
                 "avg_coverage": 0.0, "q10": 0.0, "success": False, "coverage_over_steps": self.c_bar}
        self.metrics = m
        if self.run_dir is not None:
            self._write(m, P)
        self.done.set()

    def _write(self, m: dict, P: np.ndarray) -> None:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot(np.arange(1, len(self.c_bar) + 1), self.c_bar, lw=2)
        ax.set_xlabel("decision step")
        ax.set_ylabel("average coverage c̄")
        ax.set_ylim(0, 1)
        ax.set_title(f"coverage over steps — {self.jaw.id} ({m['termination']})")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(self.run_dir / "coverage.png", dpi=110)
        plt.close(fig)
        if len(P):
            # colour each reconstructed point by the final coverage of the nearest tooth; a point
            # farther than tau_cov from every reference sample (e.g. the distal gum behind the
            # last molar, which is not reference) is drawn grey, not as a scanned tooth patch
            ref = self.reference
            per = m["per_tooth"]
            idx = _nearest_index(ref.points, P)
            inside = np.linalg.norm(ref.points[idx] - P, axis=1) <= self.cov_cfg.tau_cov
            cov = np.array([per.get(int(t), np.nan) for t in ref.tooth[idx]])
            fig, ax = plt.subplots(figsize=(6, 5))
            ax.scatter(ref.points[:, 0] * 1e3, ref.points[:, 1] * 1e3, s=0.2, c="0.85")
            ax.scatter(P[~inside, 0] * 1e3, P[~inside, 1] * 1e3, s=0.5, c="0.55")
            sc = ax.scatter(P[inside, 0] * 1e3, P[inside, 1] * 1e3, s=0.5, c=cov[inside], cmap="RdYlGn",
                            vmin=0, vmax=1)
            fig.colorbar(sc, ax=ax, label="per-tooth coverage")
            ax.set_aspect("equal")
            ax.set_xlabel("x (mm)")
            ax.set_ylabel("y (mm)")
            ax.set_title("reconstruction (occlusal view); light grey = reference,\n"
                         "dark grey = reconstruction outside the reference", fontsize=9)
            fig.tight_layout()
            fig.savefig(self.run_dir / "reconstruction.png", dpi=110)
            plt.close(fig)
        if len(P):
            cmap = coverage_map(P, self.reference, self.cov_cfg.tau_cov)
            cmap.save(self.run_dir / "coverage_map.npz")
            m["region_coverage"] = {str(t): {side: (None if np.isnan(c) else c) for side, c in row.items()}
                                   for t, row in cmap.region_coverage().items()}   # null: no sample
        (self.run_dir / "metrics.json").write_text(json.dumps(m, indent=2))


def _nearest_index(base: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index into ``base`` (N, 3) of the nearest point to each ``query`` (M, 3) (open3d KD-tree)."""
    import open3d as o3d
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.ascontiguousarray(base, np.float64)))
    nns.knn_index()
    idx, _ = nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(query, np.float64)), 1)
    return idx.numpy()[:, 0].astype(np.int64)


class _ScannerSwitch:
    """The twin's scanner driver, stoppable and restartable (fault injection ``scanner_off/on``)."""

    def __init__(self, session, source: TwinDepthSource, keys: Keys) -> None:
        self.session, self.source, self.keys = session, source, keys
        self._lock = threading.Lock()
        self._driver: ScannerDriver | None = None
        self._thread: threading.Thread | None = None

    def on(self) -> bool:
        """Start the driver (declares its liveliness); False if it already runs."""
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                return False
            self._driver = ScannerDriver(self.session, self.source, self.keys)
            self._thread = threading.Thread(target=self._driver.run, name="scanner-driver", daemon=True)
            self._thread.start()
            return True

    def off(self) -> bool:
        """Stop the driver and wait for it (its liveliness token goes); False if it was off."""
        with self._lock:
            if self._driver is None or self._thread is None or not self._thread.is_alive():
                return False
            self._driver.stop()
            self._thread.join(timeout=5.0)
            return True


def _serve_inject(query, scanner: _ScannerSwitch, source: TwinDepthSource, key: str,
                  mute_contacts: Callable[[], None]) -> None:
    """Apply one fault-injection request and answer it (main loop thread)."""
    try:
        what = protocol.decode(protocol.STRING, query.payload.to_bytes()).data.strip() \
            if query.payload is not None else ""
    except ProtocolError as exc:
        query.reply_err(f"twin/inject: bad request: {exc}".encode())
        return
    actions = {"pause_depth": lambda: source.paused.set() or "depth paused",
               "resume_depth": lambda: source.paused.clear() or "depth resumed",
               "scanner_off": lambda: "scanner driver stopped" if scanner.off() else "scanner was off",
               "scanner_on": lambda: "scanner driver started" if scanner.on() else "scanner was on",
               "mute_contacts": lambda: mute_contacts() or f"contacts muted for {CONTACT_MUTE_S} s"}
    if what not in actions:
        query.reply_err(f"twin/inject: unknown request {what!r}; one of {sorted(actions)}".encode())
        return
    done = actions[what]()
    bus.reply(query, key, protocol.STRING, protocol.make(protocol.STRING, data=done))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="oralscan-twin", description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint(s) to connect to")
    p.add_argument("--listen", action="append", default=[], help="Zenoh endpoint(s) to listen on")
    p.add_argument("--namespace", default="oralscan")
    p.add_argument("--jaw", default="held-out:0", help="held-out:N, train:N, seed:N or a Teeth3DS .obj")
    p.add_argument("--arch", choices=("lower", "upper"), default="lower")
    p.add_argument("--centre", type=float, nargs=3, default=WorkspaceConfig().centre,
                   help="where the jaw's dental centre sits in world (m; default: the twin's placement)")
    p.add_argument("--run-dir", type=Path, default=None, help="write metrics.json and pictures here")
    p.add_argument("--no-noise", action="store_true", help="switch the scanner noise model off")
    p.add_argument("--seed", type=int, default=0, help="scanner noise seed")
    p.add_argument("--realtime-priority", type=int, default=0, metavar="N",
                   help="SCHED_FIFO priority of the arm's 1 kHz driver thread (0: normal scheduling)")
    add_security_arguments(p)
    p.add_argument("--parent-pid", type=int, default=None, metavar="PID",
                   help="exit when this process (the parent) ends, SIGKILL included (Linux)")
    return finish_parser(p)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.parent_pid is not None and not die_with_parent(args.parent_pid):
        print(f"oralscan-twin: the parent process {args.parent_pid} is gone; not starting", file=sys.stderr)
        return 1
    try:
        jaw = resolve_jaw(args.jaw, args.arch)
    except (ValueError, OSError) as exc:
        print(f"oralscan-twin: {exc}", file=sys.stderr)
        return 2
    if not 0 <= args.realtime_priority <= 99:
        print(f"oralscan-twin: --realtime-priority {args.realtime_priority} must be 0..99", file=sys.stderr)
        return 2
    try:
        plan = plan_bus("oralscan-twin", load_security_file(args.security) if args.security else None,
                        ("twin",), listen=args.listen, connect=args.connect, mode="peer")
    except ConfigError as exc:
        print(f"oralscan-twin: {exc}", file=sys.stderr)
        return 2
    keys = Keys(args.namespace)
    T_world_jaw = np.eye(4)
    T_world_jaw[:3, 3] = args.centre
    verts_w = jaw.vertices @ T_world_jaw[:3, :3].T + T_world_jaw[:3, 3]
    world = World(np.array(jaw.vertices), np.array(jaw.faces), T_world_jaw)
    kin = Kinematics()
    q0 = np.array([0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398])
    world.reset(q0)
    arm = TwinArm(world, realtime=True)
    scanner = SimScanner(SimScannerConfig(noise=not args.no_noise))
    scanner.set_mesh(verts_w, np.array(jaw.faces))
    clock = SimClock(world)
    source = TwinDepthSource(arm, scanner, kin, clock, seed=args.seed)
    stop = threading.Event()

    def shut_down(*_) -> None:
        stop.set()
        faulthandler.dump_traceback_later(SHUTDOWN_GRACE_S, exit=True)

    signal.signal(signal.SIGTERM, shut_down)
    signal.signal(signal.SIGINT, shut_down)
    with plan.open() as session:
        driver = FR3Driver(session, arm, DriverConfig(realtime_priority=args.realtime_priority),
                           keys=keys, clock=clock.now)
        scan_switch = _ScannerSwitch(session, source, keys)
        evaluator = Evaluator(jaw, T_world_jaw, source, keys, args.run_dir)
        subs = evaluator.subscribe(session)
        contact_pub = bus.Publisher(session, keys.contact, protocol.CONTACT_EVENT)
        requests: bus.RingBuffer = bus.RingBuffer(16)
        inject = session.declare_queryable(inject_key(args.namespace), requests.put)  # hand over only
        driver.start()
        scan_switch.on()
        eval_thread = threading.Thread(target=evaluator.run, args=(stop,), name="evaluator", daemon=True)
        eval_thread.start()
        next_trim = time.monotonic() + HEAP_TRIM_PERIOD_S
        muted_until = [0.0]  # monotonic s until which contacts are not published (mute_contacts)

        def mute() -> None:
            muted_until[0] = time.monotonic() + CONTACT_MUTE_S

        try:
            while not stop.wait(0.01):
                if time.monotonic() >= next_trim:
                    trim_heap()
                    next_trim = time.monotonic() + HEAP_TRIM_PERIOD_S
                for query in requests.drain():
                    try:
                        _serve_inject(query, scan_switch, source, inject_key(args.namespace), mute)
                    finally:
                        query.drop()
                contacts = arm.take_contacts()
                if time.monotonic() < muted_until[0]:
                    contacts = []
                for ev in contacts:
                    T = world.T_world_frame("scanner")
                    contact_pub.put(protocol.make(
                        protocol.CONTACT_EVENT, header=protocol.header(clock.stamp(ev.time_ns), "world"),
                        body_a=str(ev.robot_geom), body_b=str(ev.jaw_geom),
                        position=protocol.msg_class("geometry_msgs/msg/Point")(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                        penetration=max(float(ev.penetration), 0.0)))
        finally:
            inject.undeclare()
            scan_switch.off()
            source.close()
            driver.stop()
            eval_thread.join(timeout=2.0)
            for s in subs:
                s.undeclare()
            contact_pub.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
