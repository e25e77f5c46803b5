"""``oralscan-distill``: DAgger from the privileged planned teacher into the paper's actor (issue 23).

Usage::

    oralscan-distill --out runs/distill                       # defaults: both arches, Ray, one worker per core
    oralscan-distill --out runs/distill                       # again: resumes after the last finished round
    oralscan-distill --out runs/distill --workers 0           # in-process, no Ray
    oralscan-distill --out runs/distill --address auto        # join an existing Ray cluster
    oralscan-train --init runs/distill/checkpoints/student.pt --out runs/ppo   # PPO fine-tune from it

Rounds (:func:`distill`). Round 0: the teacher drives (β = 1). Round r ≥ 1: in every decision the
executed action is the teacher's with probability β_r = ``beta_decay``^r, else the student's mean
(the student drives more and more). In every round the teacher labels every visited state — its
raw action from exactly that state (:class:`~.baselines.planned_teacher.PlannedTeacherPolicy` is
closed-loop: it takes the farthest pose of its plan within one action of the measured pose, and
re-plans when the arm does not follow) — and the student (the paper's network,
:class:`~.network.ActorCritic`; the actor's mean regresses the labels, MSE) refits on everything
gathered so far: in the first ``encoder_rounds`` rounds the whole network for ``epochs`` passes
(≈ 13–40 ms of CPU per sample here, so only a few hundred steps fit the budget), then in every
round the MLPs alone for ``head_epochs`` passes on the pooled voxel features of the encoder as it
stands, cached (the encoder frozen from round ``encoder_rounds`` on; ≈ 3 ms per sample to encode
once, microseconds per sample and pass after that). After each round ``validation_episodes`` episodes on the *validation* jaws (the
last ``validation_jaws`` training seeds of each arch, never collected from; held-out jaws are never
touched) run with the student alone (β = 0), their teacher labels giving the validation MSE.

Collection fans out on Ray (:mod:`~.fanout`): each worker actor owns ``envs_per_worker``
:class:`~oralscan.sim_twin.env.ScanEnv` slots (per arch) and their teachers; the learner batches
the student's inference over every active slot, one Ray call per worker and decision.
``workers = 0`` runs the same workers in this process.

On disk under ``OUT`` (resumable: a rerun loads every finished round and goes on; the schedule ahead —
``rounds``, ``epochs``, ``encoder_rounds``, ``head_epochs``, ``head_batch_size``, ``validation_episodes`` — and ``workers``,
``threads`` may change on a resume, the rest of the configuration may not):
``data/round_XX.npz`` (states (N, 51, 55, 30) uint8 tri-state memory, proprio (N, 21) float32,
labels (N, 6) float32, episode (N,) int32), ``rounds.jsonl`` (one line per finished round: dataset
size, driver and validation coverage, losses), ``checkpoints/student.pt`` (export format, with the
optimiser state beside it), ``policy.onnx``, ``curves.png``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from oralscan.drivers.cli_common import finish_parser
from oralscan.drivers.config import ConfigError, load_toml, param, to_dict
from oralscan.sim_twin.curriculum import Curriculum, CurriculumConfig
from oralscan.sim_twin.env import EnvConfig, ScanEnv
from oralscan.sim_twin.jaws import TRAIN_SEEDS
from oralscan.sim_twin.metrics import is_success

__all__ = ["DistillConfig", "DistillWorker", "WorkerPool", "run_episodes", "fit", "distill", "main"]

ARCHES = ("lower", "upper")


@dataclass(frozen=True)
class DistillConfig:
    """A DAgger run (module docstring)."""

    env: EnvConfig = param(default_factory=lambda: EnvConfig(jaw_cache=4),
                           doc="environment settings (its arch is replaced by each of ``arches``)")
    arches: tuple[str, ...] = param(ARCHES, choices=ARCHES, doc="arches collected, alternating by episode")
    validation_jaws: int = param(4, lo=0, hi=40, doc="last training seeds kept for validation only")
    rounds: int = param(5, lo=1, hi=100, doc="rounds, the teacher-driven round 0 included")
    episodes: int = param(16, lo=1, hi=10_000, doc="collected episodes per round")
    beta_decay: float = param(0.5, lo=0.0, hi=1.0, doc="β_r = beta_decay^r: chance the teacher's action is executed")
    epochs: int = param(3, lo=1, hi=1000, doc="passes of the whole network over all data so far after each round")
    encoder_rounds: int = param(2, lo=1, hi=100,
                                doc="rounds whose fit trains the whole network; later rounds keep the voxel "
                                    "encoder (convolutions, BatchNorm) frozen and fit only the MLPs")
    head_epochs: int = param(60, lo=0, hi=100_000,
                             doc="passes of the MLPs alone over all data so far after each round, on the frozen "
                                 "encoder's cached features")
    head_batch_size: int = param(128, lo=2, hi=65_536, doc="minibatch size of the MLP-only fit")
    batch_size: int = param(32, lo=2, hi=4096, doc="minibatch size")
    learning_rate: float = param(1e-3, lo=1e-6, hi=1.0, doc="Adam learning rate")
    validation_episodes: int = param(4, lo=0, hi=1000, doc="student-only episodes on validation jaws per round")
    workers: int = param(2, lo=0, hi=4096, doc="Ray worker actors (0 = in this process)")
    envs_per_worker: int = param(2, lo=1, hi=64, doc="environment slots per worker (inference batch = workers × slots)")
    threads: int = param(1, lo=1, hi=256, doc="torch CPU threads of the learner")
    std_after: float = param(0.3, lo=1e-3, hi=10.0, doc="action std written into the checkpoint (PPO fine-tune start)")
    seed: int = param(0, lo=0, hi=2**31 - 1, doc="seed of torch, the episode schedule and the β coins")

    def __post_init__(self) -> None:
        if not self.arches:
            raise ConfigError("arches must name at least one arch")
        if self.validation_jaws >= len(self.env.jaw_seeds):
            raise ConfigError(f"validation_jaws = {self.validation_jaws} leaves no training jaw of "
                              f"{len(self.env.jaw_seeds)}")

    @property
    def train_seeds(self) -> tuple[int, ...]:
        """Jaw seeds collected from."""
        return tuple(self.env.jaw_seeds[:len(self.env.jaw_seeds) - self.validation_jaws])

    @property
    def validation_seeds(self) -> tuple[int, ...]:
        """Jaw seeds of the validation episodes."""
        return tuple(self.env.jaw_seeds[len(self.env.jaw_seeds) - self.validation_jaws:])


# ------------------------------------------------------------------------------------ workers
class DistillWorker:
    """Environment slots with their teachers (a Ray actor, or a plain object in-process).

    Args:
        env_cfg: environment settings (arch replaced per slot).
        slots: environment slots.
        seed: seed of the environments' generators.
        nice: scheduling priority to run at (the learner's; None: leave it).
    """

    def __init__(self, env_cfg: EnvConfig, slots: int, seed: int, nice: int | None = None) -> None:
        torch.set_num_threads(1)
        if nice is not None:
            from oralscan.policy_models.fanout import adopt_priority
            adopt_priority(nice)
        self.env_cfg = env_cfg
        self.seed = seed
        self._envs: dict[tuple[int, str], ScanEnv] = {}
        self._teachers: dict[tuple[int, str, int], Any] = {}
        self._slot: list[dict | None] = [None] * slots

    def _env(self, slot: int, arch: str) -> ScanEnv:
        key = (slot, arch)
        if key not in self._envs:
            cfg = replace(self.env_cfg, arch=arch)
            self._envs[key] = ScanEnv(cfg, Curriculum(CurriculumConfig(enabled=False)),
                                      seed=self.seed * 1000 + slot * 2 + ARCHES.index(arch))
        return self._envs[key]

    def _teacher(self, slot: int, arch: str, jaw_seed: int, env: ScanEnv):
        """The planned teacher of the env's current jaw (rebuilt when the env rebuilt the jaw)."""
        from oralscan.policy_models.baselines import PlannedTeacherPolicy
        key = (slot, arch, jaw_seed)
        ro = env.ro
        t = self._teachers.get(key)
        if t is None or t.tracker is not ro.tracker:
            for k in [k for k in self._teachers if k[:2] == (slot, arch) and k[2] not in env._cache]:
                del self._teachers[k]
            t = PlannedTeacherPolicy(ro.jaw, ro.T_world_jaw, env.cfg.rollout.workspace, ro.tracker, ro.q_start,
                                     ro.kinematics, T_world_base=ro.T_world_base)
            self._teachers[key] = t
        t.reset()
        return t

    def start(self, slot: int, task: dict) -> dict:
        """Begin ``task`` ({arch, jaw_seed, noise_seed, beta, coin_seed}) in ``slot``; returns the
        first observation {states (51, 55, 30) uint8, proprio (21,) float32}."""
        env = self._env(slot, task["arch"])
        memory, proprio = env.reset(task["jaw_seed"], task["noise_seed"])
        teacher = self._teacher(slot, task["arch"], task["jaw_seed"], env)
        label = np.asarray(teacher.act(memory, proprio), dtype=np.float32)
        states = np.array(env.session.memory.states(), dtype=np.uint8)
        self._slot[slot] = {"task": task, "env": env, "teacher": teacher, "label": label, "states": states,
                            "proprio": proprio, "coin": np.random.default_rng(task["coin_seed"]),
                            "rec": ([], [], []), "teacher_steps": 0}
        return {"states": states, "proprio": proprio}

    def step(self, actions: dict[int, np.ndarray | None]) -> dict[int, dict]:
        """One decision in each named slot. ``actions[slot]``: the student's (6,) raw action, or
        None (the teacher's is executed). Returns per slot the next observation, or at the
        episode's end {"done": True, "samples": {...}, "summary": {...}}."""
        out = {}
        for slot, student in actions.items():
            s = self._slot[slot]
            if s is None:
                raise RuntimeError(f"DistillWorker.step: slot {slot} has no episode (call start first)")
            env, teacher = s["env"], s["teacher"]
            st, pr, lb = s["rec"]
            st.append(s["states"])
            pr.append(s["proprio"])
            lb.append(s["label"])
            use_teacher = student is None or s["coin"].random() < s["task"]["beta"]
            s["teacher_steps"] += int(use_teacher)
            res = env.step(s["label"] if use_teacher else np.asarray(student, dtype=np.float64))
            if res.done:
                ep = res.info["episode"]
                tr = env.ro.tracker
                summary = {**{k: s["task"][k] for k in ("arch", "jaw_seed", "beta")},
                           "c_bar": float(ep["c_bar"]), "q10": float(ep["q10"]), "success": is_success(ep["q10"]),
                           "steps": int(ep["steps"]), "termination": str(ep["termination"]),
                           "teacher_share": s["teacher_steps"] / max(len(lb), 1), "c_teeth": float(tr.c_teeth)}
                out[slot] = {"done": True, "summary": summary,
                             "samples": {"states": np.stack(st), "proprio": np.stack(pr).astype(np.float32),
                                         "labels": np.stack(lb).astype(np.float32)}}
                self._slot[slot] = None
                continue
            s["label"] = np.asarray(teacher.act(res.memory, res.proprio), dtype=np.float32)
            s["states"] = np.array(env.session.memory.states(), dtype=np.uint8)
            s["proprio"] = res.proprio
            out[slot] = {"done": False, "states": s["states"], "proprio": s["proprio"]}
        return out


class WorkerPool:
    """``workers`` :class:`DistillWorker` Ray actors (or one in-process worker when 0)."""

    def __init__(self, env_cfg: EnvConfig, workers: int, slots: int, seed: int) -> None:
        self.slots = slots
        self.remote = workers > 0
        if self.remote:
            import ray
            actor = ray.remote(num_cpus=1)(DistillWorker)
            nice = os.getpriority(os.PRIO_PROCESS, 0)
            self._w = [actor.remote(env_cfg, slots, seed * 100 + i, nice) for i in range(workers)]
        else:
            self._w = [DistillWorker(env_cfg, slots, seed * 100)]

    def __len__(self) -> int:
        return len(self._w)

    def call(self, calls: list[tuple[int, str, tuple]]) -> list[Any]:
        """Run ``(worker, method, args)`` calls (concurrently on Ray); their results in order."""
        if not self.remote:
            return [getattr(self._w[i], m)(*a) for i, m, a in calls]
        import ray
        return ray.get([getattr(self._w[i], m).remote(*a) for i, m, a in calls])


# ------------------------------------------------------------------------------------ collection
def _memory_input(states: np.ndarray) -> torch.Tensor:
    """(B, 3, 51, 55, 30) float32 one-hot from (B, 51, 55, 30) uint8 tri-state."""
    t = torch.from_numpy(np.ascontiguousarray(states)).long()
    return torch.nn.functional.one_hot(t, 3).permute(0, 4, 1, 2, 3).float()


def run_episodes(pool: WorkerPool, actor: torch.nn.Module | None, tasks: list[dict],
                 on_episode=None, on_step=None) -> tuple[dict[str, np.ndarray], list[dict]]:
    """Run ``tasks`` on the pool's slots; the student ``actor`` (None: teacher only) infers in
    one batch per decision over every active slot.

    Returns:
        (samples {states, proprio, labels, episode (index into ``tasks``)}, per-task summaries
        in ``tasks`` order). ``on_episode(summary, done, total)`` after each episode,
        ``on_step(decisions so far)`` after each batched decision.
    """
    queue = list(range(len(tasks)))[::-1]
    obs: dict[tuple[int, int], dict] = {}
    running: dict[tuple[int, int], int] = {}
    samples: list[tuple[int, dict]] = []
    summaries: list[dict | None] = [None] * len(tasks)
    decisions = 0

    def start(keys: list[tuple[int, int]]) -> None:
        keys = keys[:len(queue)]
        picks = [queue.pop() for _ in keys]
        res = pool.call([(w, "start", (s, tasks[t])) for (w, s), t in zip(keys, picks)])
        for k, t, o in zip(keys, picks, res):
            running[k], obs[k] = t, o

    start([(w, s) for w in range(len(pool)) for s in range(pool.slots)])
    while running:
        keys = sorted(running)
        acts: dict[tuple[int, int], np.ndarray | None] = dict.fromkeys(keys)
        need = [k for k in keys if actor is not None and tasks[running[k]]["beta"] < 1.0]
        if need:
            with torch.inference_mode():
                a = actor(_memory_input(np.stack([obs[k]["states"] for k in need])),
                          torch.from_numpy(np.stack([obs[k]["proprio"] for k in need]))).numpy()
            acts.update({k: a[i] for i, k in enumerate(need)})
        workers = sorted({w for w, _ in keys})
        res = pool.call([(w, "step", ({s: acts[(w, s)] for ww, s in keys if ww == w},)) for w in workers])
        decisions += 1
        free = []
        for w, r in zip(workers, res):
            for s, o in r.items():
                k = (w, s)
                if o["done"]:
                    t = running.pop(k)
                    obs.pop(k)
                    summaries[t] = o["summary"]
                    samples.append((t, o["samples"]))
                    free.append(k)
                    if on_episode is not None:
                        on_episode(o["summary"], sum(x is not None for x in summaries), len(tasks))
                else:
                    obs[k] = o
        if free:
            start(free)
        if on_step is not None:
            on_step(decisions)
    samples.sort(key=lambda x: x[0])
    data = {k: np.concatenate([d[k] for _, d in samples]) for k in ("states", "proprio", "labels")}
    data["episode"] = np.concatenate([np.full(len(d["labels"]), t, dtype=np.int32) for t, d in samples])
    return data, summaries


def round_tasks(cfg: DistillConfig, r: int, validation: bool = False) -> list[dict]:
    """The episodes of round ``r`` (deterministic from the seed): arches alternate, jaws cycle
    through the training seeds in a seeded order. ``validation``: the same validation episodes
    every round (so the rounds' validation numbers compare)."""
    seeds = cfg.validation_seeds if validation else cfg.train_seeds
    n = cfg.validation_episodes if validation else cfg.episodes
    rng = np.random.default_rng([cfg.seed, 0 if validation else r, int(validation)])
    order = rng.permutation(len(seeds)) if seeds else np.zeros(0, dtype=int)
    beta = 0.0 if validation else (1.0 if r == 0 else cfg.beta_decay ** r)
    tasks = []
    for e in range(n):
        j = seeds[int(order[(e // len(cfg.arches)) % len(seeds)])]
        tasks.append({"arch": cfg.arches[e % len(cfg.arches)], "jaw_seed": int(j), "beta": float(beta),
                      "noise_seed": int(rng.integers(2**31)), "coin_seed": int(rng.integers(2**31))})
    return tasks


# ------------------------------------------------------------------------------------ fitting
def fit(actor: torch.nn.Module, opt: torch.optim.Optimizer, data: dict[str, np.ndarray], epochs: int,
        batch_size: int, seed: int, on_batch=None) -> list[float]:
    """Regress the actor's mean onto ``data["labels"]`` (MSE) for ``epochs`` passes in train
    mode (BatchNorm statistics follow the data); leaves it in eval mode. Returns the mean loss
    per epoch. ``on_batch(done, total)`` after every optimiser step."""
    gen = torch.Generator().manual_seed(seed)
    n = len(data["labels"])
    prop = torch.from_numpy(data["proprio"])
    lab = torch.from_numpy(data["labels"])
    total_b = epochs * math.ceil(n / batch_size)
    done, losses = 0, []
    actor.train()
    for _ in range(epochs):
        order = torch.randperm(n, generator=gen).numpy()
        acc = 0.0
        for i in range(0, n, batch_size):
            idx = np.sort(order[i:i + batch_size])
            if len(idx) < 2:          # BatchNorm needs two samples
                continue
            pred = actor(_memory_input(data["states"][idx]), prop[idx])
            loss = torch.nn.functional.mse_loss(pred, lab[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            acc += loss.item() * len(idx)
            done += 1
            if on_batch is not None:
                on_batch(done, total_b)
        losses.append(acc / n)
    actor.eval()
    return losses


def validation_mse(actor: torch.nn.Module, data: dict[str, np.ndarray], batch: int = 64) -> float:
    """Mean squared error of the actor's mean against ``data``'s labels (eval mode)."""
    if not len(data["labels"]):
        return float("nan")
    err = 0.0
    with torch.inference_mode():
        for i in range(0, len(data["labels"]), batch):
            pred = actor(_memory_input(data["states"][i:i + batch]), torch.from_numpy(data["proprio"][i:i + batch]))
            err += float(((pred - torch.from_numpy(data["labels"][i:i + batch])) ** 2).mean(1).sum())
    return err / len(data["labels"])


def encode(net: torch.nn.Module, states: np.ndarray, batch: int = 32) -> np.ndarray:
    """(N, 512) float32 pooled voxel features of (N, 51, 55, 30) uint8 states (eval mode)."""
    net.eval()
    out = []
    with torch.inference_mode():
        for i in range(0, len(states), batch):
            out.append(net.pool(net.voxel_encoder(_memory_input(states[i:i + batch]))).flatten(1).numpy())
    return np.concatenate(out) if out else np.zeros((0, 512), np.float32)


def head_parameters(net: torch.nn.Module) -> list[torch.nn.Parameter]:
    """The MLPs' parameters (everything after the pooled voxel features)."""
    return [p for m in (net.voxel_mlp, net.proprio_mlp, net.fusion, net.head) for p in m.parameters()]


def fit_head(net: torch.nn.Module, opt: torch.optim.Optimizer, feats: np.ndarray, proprio: np.ndarray,
             labels: np.ndarray, epochs: int, batch_size: int, seed: int, on_epoch=None) -> list[float]:
    """Regress the MLPs (voxel MLP, proprioception MLP, fusion, head) onto ``labels`` (MSE) from
    cached pooled voxel ``feats`` (N, 512): the encoder is not touched. Returns the mean loss per
    epoch; ``on_epoch(done, total)`` after each."""
    gen = torch.Generator().manual_seed(seed)
    f, p, y = torch.from_numpy(feats), torch.from_numpy(proprio), torch.from_numpy(labels)
    losses = []
    for e in range(epochs):
        order = torch.randperm(len(y), generator=gen)
        acc = 0.0
        for i in range(0, len(y), batch_size):
            idx = order[i:i + batch_size]
            z = torch.cat([net.voxel_mlp(f[idx]), net.proprio_mlp(p[idx])], dim=1)
            loss = torch.nn.functional.mse_loss(net.head(net.fusion(z)), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            acc += loss.item() * len(idx)
        losses.append(acc / max(len(y), 1))
        if on_epoch is not None:
            on_epoch(e + 1, epochs)
    return losses


# ------------------------------------------------------------------------------------ run
def _summary(rows: list[dict]) -> dict[str, float]:
    if not rows:
        return {"c_bar": float("nan"), "q10": float("nan"), "success": float("nan")}
    return {"c_bar": float(np.mean([r["c_bar"] for r in rows])), "q10": float(np.mean([r["q10"] for r in rows])),
            "success": float(np.mean([r["success"] for r in rows]))}


def _load_round(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in ("states", "proprio", "labels", "episode")}


class _Progress:
    """``[distill] round r/R phase done/total unit, elapsed`` lines, at most one a second."""

    def __init__(self, enabled: bool) -> None:
        self.enabled, self.t0, self._last = enabled, time.perf_counter(), -math.inf

    def line(self, text: str, force: bool = False) -> None:
        now = time.perf_counter()
        if self.enabled and (force or now - self._last >= 1.0):
            self._last = now
            print(f"[distill] {text}, {now - self.t0:.0f} s", flush=True)


def distill(cfg: DistillConfig, out: Path, progress: bool = True, address: str | None = None,
            export: bool = True) -> dict[str, Any]:
    """Run (or resume) the rounds of the module docstring under ``out``; returns the last
    round's record."""
    from oralscan.policy_models.export import config_hash, export_actor, save_checkpoint
    from oralscan.policy_models.fanout import ray_cluster
    from oralscan.policy_models.network import ActorCritic, NetworkConfig

    out = Path(out)
    (out / "data").mkdir(parents=True, exist_ok=True)
    (out / "checkpoints").mkdir(exist_ok=True)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    cfg_dict = to_dict(cfg)
    cfg_file = out / "distill_config.json"
    if cfg_file.exists():     # a resume may change the schedule ahead; anything else makes another run
        free = ("rounds", "epochs", "workers", "encoder_rounds", "head_epochs", "head_batch_size", "threads",
                "validation_episodes")
        same = {k: v for k, v in json.loads(cfg_file.read_text(encoding="utf-8")).items() if k not in free}
        if same != {k: v for k, v in json.loads(json.dumps(cfg_dict)).items() if k not in free}:
            raise ConfigError(f"{out} holds a run with another configuration ({cfg_file}); use a new --out "
                              f"(only {', '.join(free)} may change on a resume)")
    cfg_file.write_text(json.dumps(cfg_dict, indent=1), encoding="utf-8")
    model = ActorCritic(NetworkConfig(in_channels=cfg.env.channels))
    opt = torch.optim.Adam(model.actor.parameters(), lr=cfg.learning_rate)
    opt_head = torch.optim.Adam(head_parameters(model.actor.net), lr=cfg.learning_rate)
    feats: list[np.ndarray] = []          # cached encoder features per round (frozen-encoder rounds)
    records_file = out / "rounds.jsonl"
    records = [json.loads(x) for x in records_file.read_text(encoding="utf-8").splitlines()] \
        if records_file.exists() else []
    ckpt = out / "checkpoints" / "student.pt"
    state = out / "checkpoints" / "optimiser.pt"
    if records:
        saved = torch.load(ckpt, weights_only=False)
        model.actor.load_state_dict(saved["actor"])
        opts = torch.load(state, weights_only=False)
        opt.load_state_dict(opts["network"])
        opt_head.load_state_dict(opts["head"])
    model.actor.eval()
    data = [_load_round(out / "data" / f"round_{r:02d}.npz") for r in range(len(records))]
    bar = _Progress(progress)
    if records:
        bar.line(f"resuming after round {len(records) - 1}: {sum(len(d['labels']) for d in data)} samples", True)
    with ray_cluster(address, num_cpus=cfg.workers) if cfg.workers else contextlib.nullcontext():
        pool = WorkerPool(cfg.env, cfg.workers, cfg.envs_per_worker, cfg.seed)
        for r in range(len(records), cfg.rounds):
            tr = time.perf_counter()
            tasks = round_tasks(cfg, r)
            saved_round = out / "data" / f"round_{r:02d}.npz"
            rows_file = out / "data" / f"round_{r:02d}.episodes.json"
            if saved_round.exists():                   # collected before an interrupted fit
                new = _load_round(saved_round)
                rows = json.loads(rows_file.read_text(encoding="utf-8")) if rows_file.exists() else []
                bar.line(f"round {r}/{cfg.rounds - 1}: {len(new['labels'])} samples already collected", True)
            else:
                new, rows = run_episodes(
                    pool, model.actor if r > 0 else None, tasks,
                    on_episode=lambda s, d, n: bar.line(
                        f"round {r}/{cfg.rounds - 1} collect {d}/{n} episodes (β {s['beta']:.2f}; last: {s['arch']} "
                        f"jaw {s['jaw_seed']} c̄ {s['c_bar']:.3f} q10 {s['q10']:.3f})", True),
                    on_step=lambda k: bar.line(f"round {r}/{cfg.rounds - 1} collect, decision {k}"))
                with open(saved_round.with_suffix(".part"), "wb") as f:     # a kill never leaves half a file
                    np.savez_compressed(f, **new)
                os.replace(saved_round.with_suffix(".part"), saved_round)
                rows_file.write_text(json.dumps(rows), encoding="utf-8")
            data.append(new)
            collect_s = time.perf_counter() - tr
            tf = time.perf_counter()
            losses: list[float] = []
            if r < cfg.encoder_rounds:
                allx = {k: np.concatenate([d[k] for d in data]) for k in ("states", "proprio", "labels")}
                losses = fit(model.actor, opt, allx, cfg.epochs, cfg.batch_size, cfg.seed + r,
                             on_batch=lambda d, n: bar.line(f"round {r}/{cfg.rounds - 1} fit {d}/{n} batches "
                                                            f"on {len(allx['labels'])} samples"))
                del allx
                feats = []                                # the encoder changed: features are stale
            head_losses: list[float] = []
            if cfg.head_epochs:
                net = model.actor.net
                for k in range(len(feats), len(data)):
                    bar.line(f"round {r}/{cfg.rounds - 1} encode round {k} ({len(data[k]['labels'])} samples)", True)
                    feats.append(encode(net, data[k]["states"]))
                head_losses = fit_head(net, opt_head, np.concatenate(feats),
                                       np.concatenate([d["proprio"] for d in data]),
                                       np.concatenate([d["labels"] for d in data]), cfg.head_epochs,
                                       cfg.head_batch_size, cfg.seed + 1000 + r,
                                       on_epoch=lambda d, n: bar.line(f"round {r}/{cfg.rounds - 1} head fit "
                                                                      f"{d}/{n} epochs"))
                model.actor.eval()
            fit_s = time.perf_counter() - tf
            val_data, val_rows = ({"labels": np.zeros((0, 6))}, [])
            if cfg.validation_episodes and cfg.validation_jaws:
                val_data, val_rows = run_episodes(
                    pool, model.actor, round_tasks(cfg, r, validation=True),
                    on_step=lambda k: bar.line(f"round {r}/{cfg.rounds - 1} validate, decision {k}"))
            with torch.no_grad():
                model.actor.log_std.fill_(math.log(cfg.std_after))
            save_checkpoint(ckpt, model, cfg_dict, f"distill-round{r}-{sum(len(d['labels']) for d in data)}samples")
            torch.save({"network": opt.state_dict(), "head": opt_head.state_dict()}, state)
            rec = {"round": r, "beta": tasks[0]["beta"], "new_samples": int(len(new["labels"])),
                   "samples": int(sum(len(d["labels"]) for d in data)), "driver": _summary(rows),
                   "teacher_share": float(np.mean([x["teacher_share"] for x in rows])) if rows else float("nan"),
                   "train_mse": losses, "head_mse": head_losses[-1:] and [head_losses[0], head_losses[-1]],
                   "validation": {**_summary(val_rows), "mse": validation_mse(model.actor, val_data)
                                                       if len(val_data["labels"]) else float("nan"),
                                                       "episodes": val_rows},
                   "collect_s": round(collect_s, 1), "fit_s": round(fit_s, 1),
                   "wall_s": round(time.perf_counter() - tr, 1)}
            records.append(rec)
            with open(records_file, "a", encoding="utf-8") as f:
                f.write(json.dumps(rec) + "\n")
            v = rec["validation"]
            bar.line(f"round {r}/{cfg.rounds - 1} done: {rec['samples']} samples, driver c̄ {rec['driver']['c_bar']:.3f}, "
                     f"train MSE {(head_losses or losses)[-1]:.4f}, validation MSE {v['mse']:.4f} c̄ {v['c_bar']:.3f} "
                     f"q10 {v['q10']:.3f} success {v['success']:.2f} ({collect_s:.0f} s collect, {fit_s:.0f} s fit)",
                     True)
    if export and records:
        export_actor(model.actor.eval(), out / "policy.onnx", f"distill-{len(records)}rounds-{records[-1]['samples']}samples",
                     config_hash(cfg_dict))
        plot_rounds(records, out / "curves.png")
    return records[-1] if records else {}


def plot_rounds(records: list[dict], png: Path) -> Path:
    """Validation curves per round: MSE (train, validation) and validation c̄ / q10 / success."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    r = [x["round"] for x in records]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.plot(r, [(x.get("head_mse") or x["train_mse"])[-1] for x in records], "o-", label="train MSE (last epoch)")
    a.plot(r, [x["validation"]["mse"] for x in records], "s-", label="validation MSE (student-driven)")
    a.set_xlabel("round")
    a.legend()
    for key in ("c_bar", "q10", "success"):
        b.plot(r, [x["validation"][key] for x in records], "o-", label=f"validation {key}")
    b.plot(r, [x["driver"]["c_bar"] for x in records], "--", label="collection driver c̄")
    b.set_xlabel("round")
    b.set_ylim(0, 1.02)
    b.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return png


# ------------------------------------------------------------------------------------ CLI
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="oralscan-distill", description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True, help="run folder (a rerun resumes it)")
    p.add_argument("--config", type=Path, help="TOML DistillConfig (default: built-in defaults)")
    p.add_argument("--rounds", type=int, help="rounds in all (overrides the config)")
    p.add_argument("--episodes", type=int, help="episodes per round (overrides the config)")
    p.add_argument("--epochs", type=int, help="passes over the data after each round (overrides the config)")
    p.add_argument("--encoder-rounds", type=int, help="rounds that fit the whole network (overrides the config)")
    p.add_argument("--head-epochs", type=int, help="MLP-only passes after each round (overrides the config)")
    p.add_argument("--threads", type=int, help="torch CPU threads of the learner (overrides the config)")
    p.add_argument("--validation-episodes", type=int, help="student-only validation episodes per round (overrides the config)")
    p.add_argument("--workers", type=int, help="Ray worker actors, 0 = in-process (overrides the config)")
    p.add_argument("--address", help="join this Ray cluster instead of starting one ('auto', 'host:port')")
    p.add_argument("--no-export", action="store_true", help="do not export policy.onnx at the end")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return finish_parser(p)


def main(argv: list[str] | None = None) -> int:
    """``oralscan-distill`` (module docstring)."""
    args = _parser().parse_args(argv)
    try:
        cfg = load_toml(DistillConfig, args.config) if args.config else DistillConfig()
        over = {k: getattr(args, k) for k in ("rounds", "episodes", "epochs", "workers", "encoder_rounds", "head_epochs",
                                                     "threads", "validation_episodes") if getattr(args, k) is not None}
        cfg = replace(cfg, **over)
        rec = distill(cfg, args.out, progress=not args.quiet, address=args.address, export=not args.no_export)
    except (ConfigError, ValueError, FileNotFoundError) as exc:
        print(f"oralscan-distill: {exc}", file=sys.stderr)
        return 2
    v = rec.get("validation", {})
    print(f"oralscan-distill: {len(cfg.arches)} arch(es), round {rec.get('round')}, {rec.get('samples')} samples; "
          f"validation c̄ {v.get('c_bar', float('nan')):.3f} q10 {v.get('q10', float('nan')):.3f} "
          f"success {v.get('success', float('nan')):.2f}; {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
