"""``oralscan-eval``: the paper's comparison, rerun on the twin with lockstep rollouts.

Usage::

    oralscan-eval --policy dense-sweep --policy nbv-volumetric --policy nbv-frontier \\
                  --policy random-net --jaws held-out --episodes 10 --jobs 2 --out eval_out

Policies: ``onnx:FILE`` (an exported policy, run by :class:`~oralscan.runtime.policy.OnnxPolicy`),
``random-net[:SEED]`` (a randomly initialised actor exported to ONNX first, the floor),
``dense-sweep``, ``nbv-volumetric``, ``nbv-frontier`` (:mod:`oralscan.policy_models.baselines`),
``hold`` (never moves), ``planned-teacher`` (privileged: it reads the twin's true coverage state)
and ``view-cover`` (privileged: IK-checked greedy set-cover views run with the action clip, the
gate's wait, the IK iterations and the clearance shield lifted — the ceiling row every policy is
compared to; it alone runs unlimited); rows of
privileged policies are marked "(privileged)". Jaws: ``held-out`` | ``train`` (generator seeds) or a folder of
Teeth3DS files; episode i scans jaw i mod (number of jaws) with scanner-noise seed ``seed + i``.

Every episode is one :class:`~oralscan.sim_twin.rollout.LockstepRollout` run; its metrics are
the appendix's (:mod:`oralscan.sim_twin.metrics`): CD, Avg. Cov., q_T^0.1, normalised AUC over the
horizon, success (q_T^0.1 ≥ 0.85), executed steps, termination (success / horizon / far).

Output (``--out``): ``report.json`` (settings, every episode, aggregates, the paper's rows),
``report.md``, ``eval_coverage.png`` (mean c̄ over steps per policy, held after termination as
the AUC holds it, with the min–max band), ``episodes/<policy>/<jaw>.npz`` (final
reconstruction and histories: :func:`recompute_metrics` recomputes the numbers from it) and,
with ``--mcap``, ``mcap/<policy>/<jaw>.mcap``. The main-table and termination-table rows are
printed side by side for all policies with the paper's numbers as reference rows.

``--jobs 1`` (the default) runs the episodes one after another in this process, with no Ray.
``--jobs N > 1`` fans them out on Ray (:func:`~oralscan.policy_models.fanout.ray_cluster`): N
worker actors of one CPU each, on a local Ray instance started for the run, or on an existing
cluster joined with ``--address`` (then ``--jobs`` counts the cluster's worker slots to use, every
node needs this package installed, and ``--out`` must be a folder every node can write, since
workers save the episode files). The rows
are the same whichever way they ran (each episode is seeded on its own). A progress line on
stderr moves with every decision step of every running episode (:class:`EvalProgress`; Ray
workers report through a small inbox actor). A failing episode stops the run with an
:class:`EpisodeError` naming it (exit status 1); Ray is shut down on every way out.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import traceback
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from oralscan.drivers.config import ConfigError, to_dict
from oralscan.runtime.clearance import ClearanceConfig
from oralscan.runtime.policy import OnnxPolicy, Policy, PolicyError
from oralscan.runtime.session import SessionConfig
from oralscan.sim_twin.coverage import CoverageConfig
from oralscan.sim_twin.jaws import HELD_OUT_SEEDS, TRAIN_SEEDS, JawModel, ReferenceSurfaces, jaws_from_spec
from oralscan.sim_twin.metrics import EpisodeMetrics, episode_metrics
from oralscan.sim_twin.rollout import MUJOCO_ACCEL_FRACTION, EpisodeResult, LockstepRollout, RolloutConfig
from oralscan.drivers.cli_common import finish_parser

__all__ = ["PAPER_MAIN", "PAPER_TERMINATION", "PRIVILEGED", "JawRef", "EvalSettings", "EpisodeError", "parse_policy",
           "jaw_refs", "make_policy", "run_episode", "aggregate", "format_tables", "recompute_metrics",
           "evaluate", "main"]

BASELINES = ("dense-sweep", "nbv-volumetric", "nbv-frontier", "planned-teacher", "hold", "view-cover")

PRIVILEGED = ("planned-teacher", "view-cover")
"""Policies marked "(privileged)" in the tables: they read the twin's ground truth (the planned
teacher its true coverage state; view-cover also runs with no motion limit: the ceiling)."""

PAPER_MAIN: dict[str, dict[str, Any]] = {
    "dense-sweep": {"method": "Anatomy-Guided Dense Sweep", "cd": 0.00784, "avg_cov": 47.28, "q10": 3.79,
                    "auc": 0.3754, "success": "0 / 10"},
    "nbv-volumetric": {"method": "Volumetric Information-Gain NBV", "cd": 0.02830, "avg_cov": 21.73,
                       "q10": 0.00, "auc": 0.1949, "success": "0 / 10"},
    "nbv-frontier": {"method": "Surface-Frontier NBV", "cd": 0.02166, "avg_cov": 21.69, "q10": 0.00,
                     "auc": 0.1974, "success": "0 / 10"},
    "coverage-only": {"method": "Coverage Completion Only", "cd": 0.01146, "avg_cov": 71.89, "q10": 2.61,
                      "auc": 0.5183, "success": "0 / 10"},
    "full-reward": {"method": "Full Reward (RobOralScan)", "cd": 0.00838, "avg_cov": 92.58, "q10": 88.45,
                    "auc": 0.6674, "success": "8 / 10"},
}
"""The paper's main table (10 held-out jaws; CD in its units, coverages in %)."""

PAPER_TERMINATION: dict[str, dict[str, Any]] = {
    "full-reward": {"method": "Full Reward (RobOralScan)", "steps": 25.7, "success": "8 / 10",
                    "horizon": "0 / 10", "far": "2 / 10"},
    "coverage-only": {"method": "Coverage Completion Only", "steps": 14.9, "success": "0 / 10",
                      "horizon": "0 / 10", "far": "10 / 10"},
}
"""The paper's termination diagnostics (it gives none for the scripted baselines)."""


@dataclass(frozen=True)
class JawRef:
    """How a worker builds one jaw: ``seed`` + ``arch`` (generator) or ``path`` (Teeth3DS .obj)."""

    jaw_id: str
    arch: str
    seed: int | None = None
    path: str | None = None

    def build(self) -> JawModel:
        """The jaw model."""
        spec = [self.seed] if self.seed is not None else Path(self.path)
        return next(iter(jaws_from_spec(spec, arch=self.arch)))


@dataclass(frozen=True)
class EvalSettings:
    """Everything that makes two evaluations comparable (all of it goes into the report)."""

    horizon: int
    tau_cov: float
    jaws: str
    arch: str
    episodes: int
    seed: int
    mujoco: bool
    reference_spacing: float
    shield: bool = True

    def rollout_config(self, episode: int, kind: str | None = None) -> RolloutConfig:
        """The rollout settings of episode ``episode`` for a policy of ``kind`` (see
        :func:`parse_policy`): the ceiling (``view-cover``) runs with every motion limit lifted
        (:func:`~oralscan.policy_models.baselines.unlimited_rollout_config`), every other
        policy, the planned teacher included, under the plain settings. With ``mujoco`` the
        arm's lines ramp (``arm.accel_fraction`` = :data:`MUJOCO_ACCEL_FRACTION`)."""
        cfg = RolloutConfig(session=SessionConfig(horizon=self.horizon),
                            coverage=CoverageConfig(tau_cov=self.tau_cov, gate="none"),
                            mujoco=self.mujoco, seed=self.seed + episode,
                            reference_spacing=self.reference_spacing,
                            shield=ClearanceConfig(enabled=self.shield))
        if self.mujoco:             # the MuJoCo PD cannot follow a line that starts at full rate
            cfg = replace(cfg, arm=replace(cfg.arm, accel_fraction=MUJOCO_ACCEL_FRACTION))
        if kind == "view-cover":
            from oralscan.policy_models.baselines import unlimited_rollout_config
            cfg = unlimited_rollout_config(cfg)
        return cfg


def parse_policy(text: str) -> tuple[str, str | None]:
    """(kind, argument) of a ``--policy`` value; raises ValueError naming the bad value."""
    if text in BASELINES:
        return text, None
    if text.startswith("onnx:") and len(text) > 5:
        return "onnx", text[5:]
    if text == "random-net" or text.startswith("random-net:"):
        arg = text.partition(":")[2] or "0"
        if not arg.isdigit():
            raise ValueError(f"--policy {text!r}: the seed after random-net: must be a non-negative integer")
        return "random-net", arg
    raise ValueError(f"--policy {text!r}: expected onnx:FILE, random-net[:SEED] or one of {', '.join(BASELINES)}")


def jaw_refs(spec: str, arch: str = "lower") -> list[JawRef]:
    """The jaws of ``spec`` ("held-out", "train" or a folder of Teeth3DS files), in order."""
    seeds = {"held-out": HELD_OUT_SEEDS, "train": TRAIN_SEEDS}.get(spec)
    if seeds is not None:
        return [JawRef(f"gen{s:05d}_{arch}", arch, seed=int(s)) for s in seeds]
    folder = Path(spec)
    if not folder.is_dir():
        raise ValueError(f"--jaws {spec!r}: expected held-out, train or an existing folder of Teeth3DS files")
    files = sorted(folder.rglob(f"*_{arch}.obj"))
    if not files:
        raise ValueError(f"--jaws {spec!r}: no '*_{arch}.obj' files under the folder")
    return [JawRef(p.stem, arch, path=str(p)) for p in files]


def make_policy(label: str, kind: str, arg: str | None, rollout: LockstepRollout) -> Policy:
    """Build a policy for one episode (scripted ones get the rollout's jaw placement and workspace)."""
    from oralscan.policy_models.baselines import (DenseSweepPolicy, FrontierNBVPolicy, HoldPolicy,
                                                  PlannedTeacherPolicy, VolumetricNBVPolicy)
    ws = rollout.cfg.workspace
    if kind == "onnx":
        return OnnxPolicy(arg)
    if kind == "dense-sweep":
        return DenseSweepPolicy(rollout.jaw, rollout.T_world_jaw, ws, rollout.kinematics, q_plan=rollout.q_start)
    if kind == "planned-teacher":
        return PlannedTeacherPolicy(rollout.jaw, rollout.T_world_jaw, ws, rollout.tracker, rollout.q_start,
                                    rollout.kinematics, T_world_base=rollout.T_world_base)
    if kind == "nbv-volumetric":
        return VolumetricNBVPolicy(ws, rollout.kinematics)
    if kind == "nbv-frontier":
        return FrontierNBVPolicy(ws, rollout.kinematics)
    if kind == "hold":
        return HoldPolicy()
    if kind == "view-cover":
        from oralscan.policy_models.baselines import ViewCoverPolicy
        return ViewCoverPolicy(rollout)
    raise ValueError(f"policy {label!r}: unknown kind {kind!r}")


# ------------------------------------------------------------------------------------ episodes
_CACHE: dict[str, Any] = {}


def _rollout(jaw: JawRef, cfg: RolloutConfig) -> LockstepRollout:
    """The rollout for ``jaw`` and ``cfg`` up to the seed (each process keeps the last one:
    tasks come jaw by jaw)."""
    key = (jaw, replace(cfg, seed=0))
    if _CACHE.get("key") != key:
        _CACHE["key"], _CACHE["rollout"] = key, LockstepRollout(jaw.build(), cfg)
    return _CACHE["rollout"]


class McapObserver:
    """Writes one lockstep episode to MCAP (:class:`~oralscan.runtime.recorder.Recorder`, sim
    time stamps): joint states every tick; per decision the depth frame, the TF world → scanner,
    the policy step and the TCP target; camera info once; the final cloud at :meth:`close`."""

    def __init__(self, path: Path, metadata: dict[str, str]) -> None:
        from oralscan.drivers import protocol
        from oralscan.runtime.recorder import Recorder
        self.p = protocol
        self.keys = protocol.Keys()
        self.path = Path(path)
        self.rec = Recorder(self.path, metadata=metadata)
        self._t = 0
        self._info = False

    def on_tick(self, stamp_ns: int, q: np.ndarray, dq: np.ndarray) -> None:
        self._t = int(stamp_ns)
        self.rec.record_msg(self.keys.joint_states, self.p.JOINT_STATE, self.p.joint_state(stamp_ns, q, dq), stamp_ns)

    def on_step(self, frame, T_world_scanner: np.ndarray, record, c_bar: float) -> None:
        p, k, t = self.p, self.keys, int(frame.stamp_ns)
        if not self._info:
            H, W = frame.depth.shape
            self.rec.record_msg(k.camera_info, p.CAMERA_INFO, p.camera_info(t, frame.K, W, H), t)
            self._info = True
        self.rec.record_msg(k.depth, p.IMAGE, p.depth_image(t, frame.depth), t)
        self.rec.record_msg(k.tf, p.TF_MESSAGE, p.tf_message([(t, "world", "scanner", T_world_scanner)]), t)
        codes = {None: 0, "success": 1, "horizon": 2, "far": 3}
        step = p.make(p.POLICY_STEP, header=p.header(t, "world"), step_index=record.step,
                      raw_action=np.asarray(record.action_raw, dtype=np.float32).reshape(-1)[:6] if record.action_valid
                      else np.full(6, np.nan, dtype=np.float32),
                      scaled_action=np.asarray(record.action_scaled, dtype=np.float32),
                      target_pose=p.pose_msg(record.T_target), termination=codes.get(record.termination, 0),
                      coverage=float(c_bar))
        self.rec.record_msg(k.policy_step, p.POLICY_STEP, step, t)
        self.rec.record_msg(k.tcp_target, p.POSE_STAMPED, p.pose_stamped(t, record.T_target), t)

    def close(self, cloud: np.ndarray | None = None) -> None:
        """Write the final cloud (if given) and finish the file."""
        if cloud is not None and len(cloud):
            self.rec.record_msg(self.keys.cloud, self.p.POINT_CLOUD2,
                                self.p.pointcloud2(self._t, np.asarray(cloud, dtype=np.float32)), self._t)
        self.rec.close()


def _slug(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in text)


class _StepReporter:
    """Rollout observer: sends ``(task index, step, horizon, c̄)`` after each decision step to
    ``send`` and passes every call on to ``inner`` (the MCAP observer, or None)."""

    def __init__(self, index: int, horizon: int, send: Callable[[tuple], None], inner: Any = None) -> None:
        self.index, self.horizon, self.send, self.inner = index, horizon, send, inner
        self.steps = 0

    def on_tick(self, stamp_ns: int, q: np.ndarray, dq: np.ndarray) -> None:
        if self.inner is not None:
            self.inner.on_tick(stamp_ns, q, dq)

    def on_step(self, frame, T_world_scanner: np.ndarray, record, c_bar: float) -> None:
        if self.inner is not None:
            self.inner.on_step(frame, T_world_scanner, record, c_bar)
        self.steps += 1
        self.send((self.index, self.steps, self.horizon, float(c_bar)))


def _normal_scheduling() -> None:
    """Run this worker process under normal scheduling: a parent that set itself SCHED_FIFO (the
    fault-injection tests' runtime does) must not make the episodes real-time, they would starve
    the parent's progress loop."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):     # not Linux, or not permitted: keep the inherited policy
        pass


class EpisodeError(RuntimeError):
    """An episode failed, here or in a Ray worker; the message names it (policy, jaw, seed) and
    the cause, ``detail`` holds the traceback text (the worker's, for a Ray worker)."""

    def __init__(self, message: str, detail: str = "") -> None:
        super().__init__(message)
        self.detail = detail


def _describe(task: dict[str, Any]) -> str:
    """The episode of ``task`` in words, for error messages."""
    return (f"episode {task['episode']} of policy {task['label']!r} (jaw {task['jaw'].jaw_id}, "
            f"noise seed {task['settings'].seed + task['episode']})")


def run_episode(task: dict[str, Any], report: Callable[[tuple], None] | None = None) -> dict[str, Any]:
    """One episode (a picklable task → a picklable row); the worker function of the pool.

    Task keys: index (position in the run), label, kind, arg (the policy), jaw (:class:`JawRef`),
    episode (index), settings (:class:`EvalSettings`), out (folder), mcap (bool). ``report``
    receives ``(index, step, horizon, c̄)`` after every decision step (in a Ray worker: a
    call that puts it into the run's inbox actor).
    """
    settings: EvalSettings = task["settings"]
    cfg = settings.rollout_config(task["episode"], task["kind"])
    rollout = _rollout(task["jaw"], cfg)
    policy = make_policy(task["label"], task["kind"], task["arg"], rollout)
    out = Path(task["out"])
    name = f"{task['episode']:03d}_{_slug(task['jaw'].jaw_id)}"
    mcap = None
    if task["mcap"]:
        mcap = McapObserver(out / "mcap" / _slug(task["label"]) / f"{name}.mcap",
                            {"jaw": task["jaw"].jaw_id, "policy": task["label"],
                             "horizon": str(settings.horizon), "tau_cov": repr(settings.tau_cov)})
    observer = mcap if report is None else _StepReporter(task.get("index", 0), settings.horizon, report, mcap)
    result = None
    try:
        result = rollout.run(policy, task["label"], observer, seed=cfg.seed)
    finally:
        if mcap is not None:
            mcap.close(cloud=None if result is None else result.reconstruction)
    npz = result.save_npz(out / "episodes" / _slug(task["label"]) / f"{name}.npz")
    return _row(result, task, npz.relative_to(out), None if mcap is None else mcap.path.relative_to(out))


class _EpisodeWorker:
    """Body of a Ray worker actor (one CPU): runs episodes one at a time, sending each decision
    step's report to the inbox actor and waiting for it to arrive, so a step is in the inbox
    before its episode's row is returned."""

    def __init__(self, inbox: Any, nice: int) -> None:
        from oralscan.policy_models.fanout import adopt_priority
        _normal_scheduling()
        adopt_priority(nice)
        self.inbox = inbox

    def _report(self, report: tuple) -> None:
        import ray
        ray.get(self.inbox.put.remote(report))

    def run(self, task: dict[str, Any]) -> dict[str, Any]:
        """The row of ``task`` (:func:`run_episode`)."""
        return run_episode(task, self._report)


class _Inbox:
    """Body of the Ray actor (no CPU slot) that holds step reports until the driver takes them."""

    def __init__(self) -> None:
        self.reports: list[tuple] = []

    def put(self, report: tuple) -> None:
        """Keep one ``(index, step, horizon, c̄)`` report."""
        self.reports.append(report)

    def take(self) -> list[tuple]:
        """Every report kept so far, in arrival order (the inbox is then empty)."""
        out, self.reports = self.reports, []
        return out


def _run_serial(tasks: list[dict[str, Any]], step: Callable[[tuple], None],
                done: Callable[[dict[str, Any], int], None]) -> None:
    """Every task in this process, in order."""
    for task in tasks:
        try:
            row = run_episode(task, step)
        except Exception as exc:      # whatever the episode raised: named, the cause chained
            raise EpisodeError(f"{_describe(task)} failed: {type(exc).__name__}: {exc}",
                               "".join(traceback.format_exception(exc))) from exc
        done(row, task["index"])


def _run_on_ray(tasks: list[dict[str, Any]], jobs: int, address: str | None, step: Callable[[tuple], None],
                done: Callable[[dict[str, Any], int], None], poll_s: float = 0.2) -> None:
    """Every task on ``jobs`` Ray worker actors (a local instance, or the cluster at ``address``).

    Each worker takes the next task when it finishes one (tasks come jaw by jaw, so a worker
    mostly reuses its rollout). Every ``poll_s`` and before each finished row, the step reports
    in the inbox go to ``step``. Workers and inbox are killed and Ray is shut down (unless the
    caller had initialised it) on every way out, a failed episode included."""
    from oralscan.policy_models.fanout import ray_cluster
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")     # inherited by the workers of a local instance: one core each
    with ray_cluster(address, num_cpus=jobs) as ray:
        slots = ray.cluster_resources().get("CPU", 0.0)
        if slots < jobs:
            where = "the local Ray instance" if address is None else f"the Ray cluster at {address!r}"
            raise ValueError(f"--jobs {jobs}: {where} has only {slots:g} CPU slots")
        inbox = ray.remote(num_cpus=0)(_Inbox).remote()
        worker_cls = ray.remote(num_cpus=1)(_EpisodeWorker)
        workers = [worker_cls.remote(inbox, os.getpriority(os.PRIO_PROCESS, 0)) for _ in range(min(jobs, len(tasks)))]
        todo = list(reversed(tasks))
        running: dict[Any, tuple[Any, dict[str, Any]]] = {}     # object ref → (worker, task)

        def submit(worker: Any) -> None:
            if todo:
                task = todo.pop()
                running[worker.run.remote(task)] = (worker, task)

        try:
            for worker in workers:
                submit(worker)
            while running:
                ready, _ = ray.wait(list(running), num_returns=1, timeout=poll_s)
                for report in ray.get(inbox.take.remote()):
                    step(report)
                for ref in ready:
                    worker, task = running.pop(ref)
                    try:
                        row = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:       # the episode raised
                        cause = getattr(exc, "cause", None)
                        if isinstance(cause, BaseException):
                            what = f"{type(cause).__name__}: {cause}"
                        else:
                            what = str(exc).splitlines()[0]
                        raise EpisodeError(f"{_describe(task)} failed in a Ray worker: {what}", str(exc)) from exc
                    except ray.exceptions.RayError as exc:           # its worker died or was lost
                        raise EpisodeError(f"{_describe(task)} failed: its Ray worker was lost "
                                           f"({type(exc).__name__}: {str(exc).splitlines()[0]})", str(exc)) from exc
                    done(row, task["index"])
                    submit(worker)
        finally:
            for actor in [*workers, inbox]:
                try:
                    ray.kill(actor)
                except ray.exceptions.RayError:     # already gone with its node: nothing to stop
                    pass


def _row(r: EpisodeResult, task: dict[str, Any], npz: Path, mcap: Path | None) -> dict[str, Any]:
    m = r.metrics
    pt = r.policy_time_s * 1e3
    return {
        "policy": task["label"], "jaw": r.jaw_id, "episode": task["episode"], "seed": task["settings"].seed + task["episode"],
        "cd": m.chamfer, "avg_cov": m.avg_coverage, "c_teeth": m.c_teeth, "c_adj_gum": m.c_adj_gum, "q10": m.q10,
        "auc": m.auc, "success": m.success, "executed_steps": m.executed_steps, "termination": m.termination,
        "horizon": m.horizon, "per_tooth": list(m.per_tooth), "tooth_ids": list(m.tooth_ids),
        "c_bar": r.c_bar.tolist(), "policy_ms_median": float(np.median(pt)) if len(pt) else 0.0,
        "policy_ms_p95": float(np.percentile(pt, 95)) if len(pt) else 0.0,
        "policy_ms_max": float(np.max(pt)) if len(pt) else 0.0,
        "sim_time_s": r.sim_time_s, "wall_time_s": r.wall_time_s, "ik_failures": r.ik_failures,
        "clamped_steps": r.clamped_steps, "invalid_actions": r.invalid_actions, "contacts": r.contacts,
        "shield_events": r.shield_events,
        "shield_min_clearance": r.shield_min_clearance if math.isfinite(r.shield_min_clearance) else None,
        "reconstruction_points": int(len(r.reconstruction)), "npz": str(npz),
        "mcap": None if mcap is None else str(mcap),
    }


def recompute_metrics(npz_path: str | Path, jaw: JawModel, reference_spacing: float = 0.0005) -> EpisodeMetrics:
    """The appendix metrics recomputed from a saved episode (reconstruction + c̄ history) and
    the jaw (its reference surfaces sampled again and placed by the saved ``T_world_jaw``)."""
    with np.load(npz_path) as z:
        ref = ReferenceSurfaces.from_jaw(jaw, spacing=reference_spacing).transformed(z["T_world_jaw"])
        return episode_metrics(z["reconstruction"], ref, z["c_bar"], int(z["horizon"]), float(z["tau_cov"]),
                               str(z["termination"]))


# ------------------------------------------------------------------------------------ reports
def aggregate(rows: list[dict[str, Any]], labels: list[str]) -> dict[str, dict[str, Any]]:
    """Per policy: means of CD, Avg. Cov. (%), q_T^0.1 (%), AUC, executed steps; success and
    termination counts; policy-time percentiles; robot–jaw contacts and clearance-shield hold
    onsets summed over the episodes."""
    out = {}
    for label in labels:
        rs = [r for r in rows if r["policy"] == label]
        n = len(rs)
        if n == 0:
            continue
        terms = [r["termination"] for r in rs]
        cds = [r["cd"] for r in rs]
        out[label] = {
            "episodes": n, "cd": float(np.mean(cds)), "avg_cov": 100.0 * float(np.mean([r["avg_cov"] for r in rs])),
            "q10": 100.0 * float(np.mean([r["q10"] for r in rs])), "auc": float(np.mean([r["auc"] for r in rs])),
            "success": sum(bool(r["success"]) for r in rs), "executed_steps": float(np.mean([r["executed_steps"] for r in rs])),
            "term_success": terms.count("success"), "term_horizon": terms.count("horizon"), "term_far": terms.count("far"),
            "policy_ms_p95": float(np.max([r["policy_ms_p95"] for r in rs])),
            "policy_ms_median": float(np.median([r["policy_ms_median"] for r in rs])),
            "wall_time_s": float(np.sum([r["wall_time_s"] for r in rs])),
            "contacts": int(sum(r["contacts"] for r in rs)),
            "shield_events": int(sum(r.get("shield_events", 0) for r in rs)),
        }
    return out


def _kind_of(label: str) -> str:
    return label.partition(":")[0]


def format_tables(agg: dict[str, dict[str, Any]], markdown: bool = False) -> str:
    """The main-table and termination-table rows, ours beside the paper's reference rows."""
    main_head = ("Method", "CD (L2) m", "Avg. Cov. (%)", "q_T^0.1 (%)", "AUC (Norm.)", "Success")
    term_head = ("Method", "Exec. steps", "Success", "Horizon", "Far", "act() p95 ms")
    main_rows, term_rows = [], []
    for label, a in agg.items():
        n = a["episodes"]
        shown = f"{label} (privileged)" if _kind_of(label) in PRIVILEGED else label
        main_rows.append((shown, f"{a['cd']:.5f}", f"{a['avg_cov']:.2f}", f"{a['q10']:.2f}", f"{a['auc']:.4f}",
                          f"{a['success']} / {n}"))
        ref = PAPER_MAIN.get(_kind_of(label))
        if ref is not None:
            main_rows.append((f"  paper: {ref['method']}", f"{ref['cd']:.5f}", f"{ref['avg_cov']:.2f}",
                              f"{ref['q10']:.2f}", f"{ref['auc']:.4f}", ref["success"]))
        term_rows.append((shown, f"{a['executed_steps']:.1f}", f"{a['term_success']} / {n}",
                          f"{a['term_horizon']} / {n}", f"{a['term_far']} / {n}", f"{a['policy_ms_p95']:.1f}"))
    for key in ("coverage-only", "full-reward"):
        ref = PAPER_MAIN[key]
        main_rows.append((f"  paper: {ref['method']}", f"{ref['cd']:.5f}", f"{ref['avg_cov']:.2f}",
                          f"{ref['q10']:.2f}", f"{ref['auc']:.4f}", ref["success"]))
        t = PAPER_TERMINATION[key]
        term_rows.append((f"  paper: {t['method']}", f"{t['steps']:.1f}", t["success"], t["horizon"], t["far"], "-"))
    return _table(main_head, main_rows, markdown) + "\n\n" + _table(term_head, term_rows, markdown)


def _table(head: tuple[str, ...], rows: list[tuple[str, ...]], markdown: bool) -> str:
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
        lines += ["| " + " | ".join(c.strip() if i == 0 else c for i, c in enumerate(r)) + " |" for r in rows]
        return "\n".join(lines)
    widths = [max(len(str(x[i])) for x in (head, *rows)) for i in range(len(head))]
    fmt = lambda r: "  ".join(str(c).ljust(w) if i == 0 else str(c).rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
    return "\n".join([fmt(head), "  ".join("-" * w for w in widths)] + [fmt(r) for r in rows])


def _plot(rows: list[dict[str, Any]], labels: list[str], horizon: int, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=120)
    steps = np.arange(1, horizon + 1)
    for label in labels:
        curves = []
        for r in rows:
            if r["policy"] != label or not r["c_bar"]:
                continue
            c = np.asarray(r["c_bar"])
            curves.append(np.concatenate([c, np.full(horizon - len(c), c[-1])]) * 100.0)
        if not curves:
            continue
        C = np.asarray(curves)
        line, = ax.plot(steps, C.mean(axis=0), label=f"{label} (n={len(C)})")
        ax.fill_between(steps, C.min(axis=0), C.max(axis=0), color=line.get_color(), alpha=0.15, linewidth=0)
    ax.set_xlabel("step t (held after termination)")
    ax.set_ylabel("average coverage c̄_t (%)")
    ax.set_xlim(1, horizon)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("Coverage over steps: mean, min–max band")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


class EvalProgress:
    """Progress of an evaluation on ``stream`` (default stderr): updated after every decision step
    of every running episode (reported from the worker processes) and every finished episode,
    with the elapsed time and an ETA from the steps done so far (an episode counts ``horizon``
    steps; one that ends early counts the rest as done). On a terminal the line is rewritten in
    place; otherwise a line is written per finished episode and at most one step line per
    ``min_interval_s``."""

    def __init__(self, total: int, horizon: int, stream: Any = None, min_interval_s: float = 1.0) -> None:
        self.total, self.horizon, self.done = total, horizon, 0
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.min_interval_s = min_interval_s
        self.t0 = time.monotonic()
        self._running: dict[int, tuple[int, float]] = {}     # task index → (step, c̄)
        self._last_line = -float("inf")
        self._show("", force=True)

    def on_step(self, index: int, step: int, horizon: int, c_bar: float) -> None:
        """Decision ``step`` (1-based) of task ``index`` is done, with c̄ after it."""
        self._running[index] = (step, c_bar)
        self._show("", force=self.tty)

    def on_episode(self, index: int, note: str) -> None:
        """Task ``index`` has finished (``note``: its result in words)."""
        self._running.pop(index, None)
        self.done += 1
        self._show(note, force=True)

    def _show(self, note: str, force: bool) -> None:
        now = time.monotonic()
        if not force and now - self._last_line < self.min_interval_s:
            return
        self._last_line = now
        el = now - self.t0
        steps_done = self.done * self.horizon + sum(st for st, _ in self._running.values())
        steps_all = self.total * self.horizon
        eta = el / steps_done * (steps_all - steps_done) if steps_done else float("nan")
        width = 24
        bar = "#" * round(width * steps_done / max(steps_all, 1))
        running = ", ".join(f"step {st}/{self.horizon} c̄ {100 * c:.0f} %" for st, c in self._running.values())
        text = (f"oralscan-eval [{bar:<{width}}] {self.done}/{self.total} episodes"
                + (f" ({running})" if running else "") + f", {el:.0f} s elapsed"
                + (f", ~{eta:.0f} s left" if steps_done else "") + (f"  {note}" if note else ""))
        self.stream.write(("\r" + text + "\x1b[K") if self.tty else text + "\n")
        if self.tty and self.done == self.total:
            self.stream.write("\n")
        self.stream.flush()


def evaluate(policies: list[str], settings: EvalSettings, out: Path, jobs: int = 1, mcap: bool = False,
             command: str = "", progress: bool | EvalProgress = True, address: str | None = None) -> dict[str, Any]:
    """Run every (policy, episode) pair and write the reports; returns the report dict.

    ``jobs``: 1 runs the episodes in this process (no Ray), N > 1 on N Ray worker actors.
    ``address``: None = a local Ray instance started for the run (only if ``jobs`` > 1);
    otherwise the Ray cluster to join (``"auto"``, ``"host:port"``), used whatever ``jobs`` is.
    ``progress``: True for an :class:`EvalProgress` on stderr, False for none, or one to use
    (its ``total`` must be the number of (policy, episode) pairs).
    Raises :class:`EpisodeError` naming the first episode that failed."""
    out.mkdir(parents=True, exist_ok=True)
    refs = jaw_refs(settings.jaws, settings.arch)
    parsed = []
    for text in policies:
        kind, arg = parse_policy(text)
        if kind == "random-net":
            from oralscan.policy_models.export import export_random_policy
            arg = str(export_random_policy(out / f"random_init_seed{arg}.onnx", seed=int(arg)))
            kind = "onnx"
        if kind == "onnx":
            OnnxPolicy(arg)     # fail now, with the file's problem, not in a worker
        parsed.append((text, kind, arg))
    tasks = [{"label": label, "kind": kind, "arg": arg, "jaw": refs[i % len(refs)], "episode": i,
              "settings": settings, "out": str(out), "mcap": mcap}
             for i in range(settings.episodes) for label, kind, arg in parsed]
    for index, task in enumerate(tasks):
        task["index"] = index
    bar = progress if isinstance(progress, EvalProgress) else (
        EvalProgress(len(tasks), settings.horizon) if progress else None)
    rows = []
    t0 = time.perf_counter()

    def step(report: tuple) -> None:
        if bar is not None:
            bar.on_step(*report)

    def done(row: dict[str, Any], index: int) -> None:
        rows.append(row)
        if bar is not None:
            bar.on_episode(index, f"{row['policy']} {row['jaw']}: c̄ {100 * row['avg_cov']:.1f} %, {row['termination']}")

    if jobs <= 1 and address is None:
        _run_serial(tasks, step, done)
    else:
        _run_on_ray(tasks, jobs, address, step, done)
    rows.sort(key=lambda r: ([p[0] for p in parsed].index(r["policy"]), r["episode"]))
    labels = [p[0] for p in parsed]
    agg = aggregate(rows, labels)
    report = {
        "command": command, "settings": asdict(settings),
        "rollout_config": to_dict(settings.rollout_config(0)),
        "policies": {label: {"kind": kind, "arg": arg} for label, kind, arg in parsed},
        "jaws": [r.jaw_id for r in refs[:settings.episodes]], "jobs": jobs, "ray_address": address,
        "wall_time_s": time.perf_counter() - t0, "aggregate": agg, "episodes": rows,
        "paper": {"main": PAPER_MAIN, "termination": PAPER_TERMINATION},
    }
    (out / "report.json").write_text(json.dumps(report, indent=1, allow_nan=True), encoding="utf-8")
    _plot(rows, labels, settings.horizon, out / "eval_coverage.png")
    (out / "report.md").write_text(_markdown(report, agg), encoding="utf-8")
    return report


def _markdown(report: dict[str, Any], agg: dict[str, dict[str, Any]]) -> str:
    s = report["settings"]
    lines = ["# oralscan-eval report", "", f"Command: `{report['command']}`", "",
             f"Jaws `{s['jaws']}` ({s['arch']}), {s['episodes']} episodes per policy, horizon T = {s['horizon']}, "
             f"τ_cov = {s['tau_cov'] * 1e3:.3f} mm, seed {s['seed']}, arm "
             f"{'MuJoCo' if s['mujoco'] else 'kinematic'}, reference spacing {s['reference_spacing'] * 1e3:.2f} mm, "
             f"wall time {report['wall_time_s']:.0f} s on {report['jobs']} "
             f"{'worker(s) on Ray' if report['jobs'] > 1 or report.get('ray_address') else 'process'}.", "",
             "CD in metres (L2, sum of both directed means); coverages in %; act() p95 is the worst "
             "episode's 95th-percentile policy time.", "", format_tables(agg, markdown=True), "",
             "![coverage over steps](eval_coverage.png)", "", "## Episodes", "",
             "| policy | jaw | CD (m) | Avg. Cov. (%) | q_T^0.1 (%) | AUC | success | steps | termination |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in report["episodes"]:
        lines.append(f"| {r['policy']} | {r['jaw']} | {r['cd']:.5f} | {100 * r['avg_cov']:.2f} | {100 * r['q10']:.2f} "
                     f"| {r['auc']:.4f} | {r['success']} | {r['executed_steps']} | {r['termination']} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------ command
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="oralscan-eval", description=__doc__.split("\n")[0])
    p.add_argument("--policy", action="append", required=True,
                   help="onnx:FILE | random-net[:SEED] | dense-sweep | nbv-volumetric | nbv-frontier | hold | "
                        "planned-teacher (privileged) | view-cover (privileged ceiling) (repeatable)")
    p.add_argument("--jaws", default="held-out", help="held-out | train | folder of Teeth3DS files (default held-out)")
    p.add_argument("--arch", default="lower", choices=("lower", "upper"), help="arch to scan (default lower)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per policy (default 10)")
    p.add_argument("--horizon", type=int, default=SessionConfig().horizon,
                   help=f"fixed evaluation horizon T in decisions (default {SessionConfig().horizon})")
    p.add_argument("--tau-cov", type=float, default=CoverageConfig().tau_cov,
                   help=f"coverage threshold τ_cov in m (default {CoverageConfig().tau_cov})")
    p.add_argument("--seed", type=int, default=0, help="scanner-noise seed of episode 0 (episode i: seed + i)")
    p.add_argument("--jobs", type=int, default=1,
                   help="episodes in parallel: N > 1 runs them on N Ray worker actors (default 1: in this "
                        "process, no Ray)")
    p.add_argument("--address", default=None,
                   help="join this Ray cluster (auto | host:port | ray://host:10001) instead of starting a "
                        "local one; --jobs then counts its worker slots to use")
    p.add_argument("--out", type=Path, default=Path("eval_out"), help="report folder (default eval_out)")
    p.add_argument("--mcap", action="store_true", help="write one MCAP recording per episode")
    p.add_argument("--mujoco", action="store_true", help="drive the MuJoCo world instead of the kinematic arm")
    p.add_argument("--no-shield", action="store_true",
                   help="switch the clearance shield off (ablation: its cost in coverage and contacts)")
    p.add_argument("--reference-spacing", type=float, default=RolloutConfig().reference_spacing,
                   help="reference-surface sample spacing in m")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return finish_parser(p)


def main(argv: list[str] | None = None) -> int:
    """The ``oralscan-eval`` command."""
    args = _parser().parse_args(argv)
    argv_text = " ".join(sys.argv[1:] if argv is None else argv)
    try:
        if args.episodes < 1 or args.horizon < 1 or args.jobs < 1:
            raise ValueError("--episodes, --horizon and --jobs must be >= 1")
        if not 0.0 < args.tau_cov <= 0.005:
            raise ValueError(f"--tau-cov = {args.tau_cov} m is out of range (0, 0.005]")
        settings = EvalSettings(horizon=args.horizon, tau_cov=args.tau_cov, jaws=args.jaws, arch=args.arch,
                                episodes=args.episodes, seed=args.seed, mujoco=args.mujoco,
                                reference_spacing=args.reference_spacing, shield=not args.no_shield)
        for text in args.policy:
            parse_policy(text)
        if args.mcap and (args.out / "mcap").exists():
            raise ValueError(f"--mcap: {args.out / 'mcap'} exists and recordings are never overwritten; "
                             "choose a new --out")
        jaw_refs(args.jaws, args.arch)
        report = evaluate(args.policy, settings, args.out, jobs=args.jobs, mcap=args.mcap,
                          command=f"oralscan-eval {argv_text}", progress=not args.quiet, address=args.address)
    except EpisodeError as exc:
        print(f"\noralscan-eval: {exc}\n{exc.detail}".rstrip(), file=sys.stderr)
        return 1
    except (ValueError, PolicyError, ConfigError) as exc:
        print(f"oralscan-eval: {exc}", file=sys.stderr)
        return 2
    print(format_tables(report["aggregate"]))
    print(f"\nreports: {args.out / 'report.json'}, {args.out / 'report.md'}, {args.out / 'eval_coverage.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
