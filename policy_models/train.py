"""``oralscan-train``: PPO (rsl-rl-lib) on the twin with the paper's reward and curriculum.

Usage::

    oralscan-train --config policy_models/configs/train.toml --out runs/ppo --time-budget 3600
    oralscan-train --config … --out runs/ppo --resume runs/ppo/checkpoints/rsl_latest.pt
    oralscan-train --config … --out runs/abl --binary --reward-off equity --no-curriculum --no-bc

Pipeline (:func:`train`):

1. a :class:`~oralscan.sim_twin.env.VecScanEnv` of ``num_envs`` training-jaw environments
   sharing one :class:`~oralscan.sim_twin.curriculum.Curriculum`;
2. rsl-rl-lib's ``OnPolicyRunner`` builds PPO with :class:`~.rsl_models.VoxelModel` actor and
   critic (separate parameters) and the paper's hyperparameters (:class:`PPOConfig`);
3. optional behaviour-cloning warm start (:func:`behaviour_cloning`): the dense-sweep planner
   drives ``bc.episodes`` training episodes, the actor's mean regresses its raw actions (MSE),
   optionally ``bc.dagger_rounds`` DAgger rounds follow (the clone drives, the planner labels the
   states it visits, the actor refits on all data so far); then the action std is set to
   ``bc.std_after`` (``OUT/checkpoints/policy_bc.pt``);
4. PPO iterations (rollout of ``num_steps_per_env`` steps per env, GAE, ``update``) until
   ``max_iterations`` or the wall-clock budget; each iteration goes to TensorBoard (rsl-rl's
   logger, under ``OUT/tb``), to ``OUT/curves.csv`` and to a progress line (every phase —
   ``[bc]``, ``[dagger<k>]``, ``[ppo]`` — prints at least once a second while it steps, with an
   ETA; rsl-rl's model dump and per-iteration block only with ``--verbose``);
5. every ``save_interval`` iterations and at the end: ``OUT/checkpoints/rsl_latest.pt`` (rsl-rl
   state + curriculum + counters, for ``--resume``) and ``OUT/checkpoints/policy_latest.pt``
   (:mod:`~oralscan.policy_models.export` format); at the end ``OUT/policy.onnx`` (ONNX parity
   checked), ``OUT/train_config.toml`` and ``OUT/training_curves.png``.

BatchNorm: the models run in eval mode throughout PPO (the running statistics, from the BC warm
start or the initial identity, stay fixed), so the policy that collects, the one PPO updates and
the exported one are the same function; BC trains in train mode.

Deviations from the paper, forced by the 2-core CPU (the paper: 4 × RTX 3090): the batch is
``num_envs × num_steps_per_env`` transitions (default 4 × 16 = 64, the paper 128 × 16 = 2048),
still 4 minibatches and 4 epochs.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import sys
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from oralscan.drivers.config import ConfigError, load_toml, param, to_dict
from oralscan.policy_models.export import config_hash, export_actor, save_checkpoint
from oralscan.policy_models.rsl_models import to_actor_critic
from oralscan.sim_twin.curriculum import Curriculum, CurriculumConfig
from oralscan.sim_twin.env import EnvConfig, ScanEnv, VecScanEnv
from oralscan.drivers.cli_common import finish_parser

__all__ = ["PPOConfig", "BCConfig", "TrainConfig", "TrainResult", "rsl_config", "make_runner",
           "behaviour_cloning", "collect_demonstrations", "train", "plot_curves", "main"]


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (defaults: the paper's table)."""

    learning_rate: float = param(3e-4, lo=1e-7, hi=1.0, doc="Adam learning rate (start of the adaptive schedule)")
    schedule: str = param("adaptive", choices=("adaptive", "fixed"), doc="learning-rate schedule (adaptive: KL-driven)")
    desired_kl: float = param(0.01, lo=1e-5, hi=1.0, doc="target KL of the adaptive schedule (rsl-rl default)")
    num_learning_epochs: int = param(4, lo=1, hi=100, doc="PPO epochs per update")
    num_mini_batches: int = param(4, lo=1, hi=1024, doc="minibatches per epoch")
    clip_param: float = param(0.2, lo=0.0, hi=1.0, doc="clip range ε")
    gamma: float = param(0.99, lo=0.0, hi=1.0, doc="discount γ")
    lam: float = param(0.95, lo=0.0, hi=1.0, doc="GAE λ")
    value_loss_coef: float = param(1.0, lo=0.0, hi=100.0, doc="value loss coefficient")
    entropy_coef: float = param(0.001, lo=0.0, hi=1.0, doc="entropy coefficient")
    max_grad_norm: float = param(1.0, lo=0.0, hi=100.0, doc="gradient-norm clip")
    init_std: float = param(1.0, lo=1e-3, hi=10.0, doc="initial action standard deviation")
    use_clipped_value_loss: bool = param(True, doc="clip the value update like the policy (rsl-rl default)")


@dataclass(frozen=True)
class BCConfig:
    """Behaviour-cloning warm start from the dense-sweep planner."""

    enabled: bool = param(True, doc="warm-start the actor by behaviour cloning")
    episodes: int = param(12, lo=1, hi=10_000, doc="dense-sweep demonstration episodes (training jaws)")
    epochs: int = param(6, lo=1, hi=1000, doc="passes over the demonstrations")
    batch_size: int = param(32, lo=1, hi=4096, doc="minibatch size")
    learning_rate: float = param(1e-3, lo=1e-6, hi=1.0, doc="Adam learning rate")
    std_after: float = param(0.3, lo=1e-3, hi=10.0, doc="action std set after cloning (exploration around the clone)")
    dagger_rounds: int = param(0, lo=0, hi=100, doc="DAgger rounds after cloning: the clone drives, the planner labels")
    dagger_episodes: int = param(12, lo=1, hi=10_000, doc="episodes per DAgger round")
    dagger_epochs: int = param(3, lo=1, hi=1000, doc="passes over all data gathered so far after each round")


@dataclass(frozen=True)
class TrainConfig:
    """A training run."""

    env: EnvConfig = param(default_factory=EnvConfig, doc="environment (jaws, episode, reward)")
    curriculum: CurriculumConfig = param(default_factory=CurriculumConfig, doc="progressive curriculum")
    ppo: PPOConfig = param(default_factory=PPOConfig, doc="PPO hyperparameters")
    bc: BCConfig = param(default_factory=BCConfig, doc="behaviour-cloning warm start")
    num_envs: int = param(4, lo=1, hi=4096, doc="parallel environments (paper: 128)")
    num_steps_per_env: int = param(16, lo=1, hi=10_000, doc="rollout length per environment and update")
    max_iterations: int = param(100_000, lo=1, hi=10**9, doc="PPO updates at most")
    time_budget_s: float = param(0.0, lo=0.0, hi=1e7, unit="s", doc="stop after this wall time (0 = no limit)")
    save_interval: int = param(10, lo=1, hi=100_000, doc="checkpoint every this many updates")
    seed: int = param(0, lo=0, hi=2**31 - 1, doc="seed of torch, the jaw choice and the scanner noise")
    threads: int = param(1, lo=1, hi=256, doc="torch CPU threads")

    def __post_init__(self) -> None:
        batch = self.num_envs * self.num_steps_per_env
        if batch % self.ppo.num_mini_batches:
            raise ConfigError(f"num_envs × num_steps_per_env = {batch} is not divisible by "
                              f"ppo.num_mini_batches = {self.ppo.num_mini_batches}")


@dataclass
class TrainResult:
    """What a run produced."""

    iterations: int
    env_steps: int
    episodes: int
    wall_s: float
    env_steps_per_s: float
    stage: int
    checkpoint: Path
    onnx: Path | None


# ------------------------------------------------------------------------------------ rsl-rl
def rsl_config(cfg: TrainConfig) -> dict[str, Any]:
    """The rsl-rl-lib runner dict for ``cfg``."""
    p = cfg.ppo
    return {
        "num_steps_per_env": cfg.num_steps_per_env,
        "save_interval": cfg.save_interval,
        "obs_groups": {"actor": ["memory", "proprio"], "critic": ["memory", "proprio"]},
        "check_for_nan": True,
        "logger": "tensorboard",
        "actor": {"class_name": "oralscan.policy_models.rsl_models:VoxelModel",
                  "distribution_cfg": {"class_name": "oralscan.policy_models.rsl_models:ScalarGaussian",
                                       "init_std": p.init_std}},
        "critic": {"class_name": "oralscan.policy_models.rsl_models:VoxelModel"},
        "algorithm": {"class_name": "PPO", "learning_rate": p.learning_rate, "schedule": p.schedule,
                      "desired_kl": p.desired_kl, "num_learning_epochs": p.num_learning_epochs,
                      "num_mini_batches": p.num_mini_batches, "clip_param": p.clip_param, "gamma": p.gamma,
                      "lam": p.lam, "value_loss_coef": p.value_loss_coef, "entropy_coef": p.entropy_coef,
                      "max_grad_norm": p.max_grad_norm, "use_clipped_value_loss": p.use_clipped_value_loss},
    }


def make_runner(env: VecScanEnv, cfg: TrainConfig, log_dir: Path | None):
    """rsl-rl's OnPolicyRunner on ``env`` (TensorBoard under ``log_dir`` when given)."""
    from rsl_rl.runners import OnPolicyRunner
    return OnPolicyRunner(env, rsl_config(cfg), log_dir=None if log_dir is None else str(log_dir), device="cpu")


# ------------------------------------------------------------------------------------ BC
def collect_demonstrations(env: ScanEnv, episodes: int, learner=None,
                           on_step: Callable[[int, int], None] | None = None) -> dict[str, np.ndarray]:
    """Episodes of ``env`` labelled by the dense-sweep planner.

    Args:
        env: a training environment.
        episodes: how many.
        learner: None = the planner drives (behaviour cloning); an actor model = its mean drives
            and the planner, run alongside on the same observations, only labels (DAgger).
        on_step: called ``(episode index, steps so far in it)`` after every environment step.

    Returns:
        {"states": (N, 51, 55, 30) uint8 memory states seen, "proprio": (N, 21) float32,
        "actions": (N, 6) float32 the planner's raw actions, "c_bar": (episodes,) final gated c̄
        of the driving policy}.
    """
    from oralscan.policy_models.baselines import DenseSweepPolicy
    from tensordict import TensorDict
    states, props, acts, finals = [], [], [], []
    ws = env.cfg.rollout.workspace
    for episode in range(episodes):
        memory, proprio = env.reset()
        teacher = DenseSweepPolicy(env.ro.jaw, env.ro.T_world_jaw, ws, env.ro.kinematics)
        done = False
        steps = 0
        while not done:
            a = np.asarray(teacher.act(env.session.memory.onehot(), proprio), dtype=np.float64)
            states.append(np.array(env.session.memory.states(), dtype=np.uint8))
            props.append(proprio)
            acts.append(a.astype(np.float32))
            if learner is not None:
                obs = TensorDict({"memory": torch.from_numpy(memory)[None], "proprio": torch.from_numpy(proprio)[None]},
                                 batch_size=[1])
                with torch.inference_mode():
                    a = learner(obs)[0].numpy().astype(np.float64)
            res = env.step(a)
            memory, proprio, done = res.memory, res.proprio, res.done
            steps += 1
            if on_step is not None:
                on_step(episode, steps)
        finals.append(res.info["episode"]["c_bar"])
    return {"states": np.stack(states), "proprio": np.stack(props), "actions": np.stack(acts),
            "c_bar": np.asarray(finals)}


def _concat(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([a[k], b[k]]) for k in a}


def _memory_input(states: torch.Tensor, channels: int) -> torch.Tensor:
    """(B, C, 51, 55, 30) float32 from (B, 51, 55, 30) uint8 states (one-hot or occupied)."""
    from oralscan.runtime.memory import OCCUPIED
    if channels == 1:
        return (states == OCCUPIED).float().unsqueeze(1)
    return torch.nn.functional.one_hot(states.long(), channels).permute(0, 4, 1, 2, 3).float()


def behaviour_cloning(actor_model, demos: dict[str, np.ndarray], cfg: BCConfig, channels: int,
                      seed: int = 0, epochs: int | None = None,
                      on_batch: Callable[[int, int], None] | None = None) -> list[float]:
    """Fit the actor's mean to the demonstrations (MSE) for ``epochs`` (default ``cfg.epochs``)
    passes; returns the mean loss per epoch. ``on_batch`` is called ``(batches done, batches in
    all epochs)`` after every optimiser step.

    The actor trains in train mode (BatchNorm statistics follow the demonstrations) and is left
    in eval mode with its std set to ``cfg.std_after``.
    """
    gen = torch.Generator().manual_seed(seed)
    states = torch.from_numpy(demos["states"])
    prop = torch.from_numpy(demos["proprio"])
    act = torch.from_numpy(demos["actions"])
    net = actor_model.net
    opt = torch.optim.Adam(net.parameters(), lr=cfg.learning_rate)
    losses = []
    net.train()
    n_epochs = cfg.epochs if epochs is None else epochs
    n_batches = n_epochs * math.ceil(len(act) / cfg.batch_size)
    batches = 0
    for _ in range(n_epochs):
        order = torch.randperm(len(act), generator=gen)
        total = 0.0
        for i in range(0, len(order), cfg.batch_size):
            idx = order[i:i + cfg.batch_size]
            if len(idx) < 2:     # BatchNorm needs two samples
                continue
            pred = net(_memory_input(states[idx], channels), prop[idx])
            loss = torch.nn.functional.mse_loss(pred, act[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
            batches += 1
            if on_batch is not None:
                on_batch(batches, n_batches)
        losses.append(total / len(order))
    net.eval()
    with torch.no_grad():
        actor_model.distribution.log_std.fill_(math.log(cfg.std_after))
    return losses


# ------------------------------------------------------------------------------------ curves
CURVE_FIELDS = ("iteration", "env_steps", "wall_s", "episodes", "mean_return", "c_bar", "q10", "success",
                "stage", "learning_rate", "action_std", "value_loss", "surrogate_loss", "entropy", "env_steps_per_s")


def plot_curves(csv_path: Path, png_path: Path, title: str = "PPO training") -> Path:
    """Plot ``curves.csv`` (return, coverage, success, stage against env steps) to ``png_path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    with open(csv_path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{csv_path} holds no iterations")
    x = np.array([float(r["env_steps"]) for r in rows])

    def col(name: str) -> np.ndarray:
        return np.array([float(r[name]) if r[name] not in ("", "nan") else np.nan for r in rows])

    fig, ax = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    ax[0, 0].plot(x, col("mean_return"))
    ax[0, 0].set_ylabel("episode return (last 20 episodes)")
    ax[0, 1].plot(x, col("c_bar"), label="c̄ (gated)")
    ax[0, 1].plot(x, col("q10"), label="q_T^0.1")
    ax[0, 1].set_ylabel("final coverage")
    ax[0, 1].legend()
    ax[1, 0].plot(x, col("success"))
    ax[1, 0].set_ylabel("stage success rate (last 20)")
    ax[1, 1].plot(x, col("stage"), label="stage")
    ax[1, 1].plot(x, col("action_std") * 10, label="action std × 10")
    ax[1, 1].legend()
    for a in ax[1]:
        a.set_xlabel("env steps")
    fig.suptitle(title)
    fig.tight_layout()
    png_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return png_path


# ------------------------------------------------------------------------------------ train
def _save(runner, env: VecScanEnv, cfg: TrainConfig, ckpt_dir: Path, counters: dict[str, Any]) -> Path:
    """Write the resume checkpoint and the export-format policy checkpoint; returns the latter."""
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    runner.save(str(ckpt_dir / "rsl_latest.pt"), infos={"curriculum": env.curriculum.state_dict(), **counters})
    ac = to_actor_critic(runner.alg.actor, runner.alg.critic)
    version = f"ppo-it{counters['iteration']}-steps{counters['env_steps']}"
    return save_checkpoint(ckpt_dir / "policy_latest.pt", ac, to_dict(cfg), version)


def _mean(rows: list[dict], key: str) -> float:
    return float(np.mean([r[key] for r in rows])) if rows else float("nan")


def _load_actor(actor_model, path: Path) -> None:
    """Copy an export-format checkpoint's actor (weights, BatchNorm statistics, std) into the rsl-rl actor."""
    from oralscan.policy_models.export import load_checkpoint
    actor, _ = load_checkpoint(path)
    actor_model.net.load_state_dict(actor.net.state_dict())
    actor_model.eval()
    with torch.no_grad():
        actor_model.distribution.log_std.copy_(actor.log_std.detach())


class PhaseProgress:
    """A progress line of one training phase (``bc``, ``dagger<k>``, ``ppo``) on ``stream``
    (default stdout): ``[phase] what done/total unit, elapsed, ~ETA left  note``.

    :meth:`update` prints when ``interval_s`` has passed since the last line (so a phase that
    updates every step prints about once per ``interval_s``) or when forced; silent when not
    ``enabled``. The ETA is linear in ``done`` (and, with a ``deadline``, at most the time left
    before it).
    """

    def __init__(self, phase: str, total: float, unit: str, enabled: bool = True, stream: Any = None,
                 interval_s: float = 1.0, deadline: float = math.inf) -> None:
        self.phase, self.total, self.unit, self.enabled = phase, total, unit, enabled
        self.stream, self.interval_s, self.deadline = stream, interval_s, deadline
        self.t0 = time.perf_counter()
        self._last = -math.inf
        self.lines = 0

    def update(self, done: float, what: str = "", note: str = "", force: bool = False) -> None:
        """``done`` of ``total`` units finished (fractions allowed)."""
        now = time.perf_counter()
        if not self.enabled or (not force and now - self._last < self.interval_s):
            return
        self._last = now
        el = now - self.t0
        eta = el / done * max(self.total - done, 0.0) if done > 0 else math.nan
        if math.isfinite(self.deadline):
            eta = min(eta, max(self.deadline - now, 0.0)) if math.isfinite(eta) else max(self.deadline - now, 0.0)
        shown = f"{done:.0f}" if float(done).is_integer() else f"{done:.1f}"
        text = (f"[{self.phase}] {what + ' ' if what else ''}{shown}/{self.total:.0f} {self.unit}, {el:.0f} s"
                + (f", ~{eta:.0f} s left" if math.isfinite(eta) else "") + (f"  {note}" if note else ""))
        print(text, file=self.stream if self.stream is not None else sys.stdout, flush=True)
        self.lines += 1


def _fmt(value: float, spec: str) -> str:
    """``value`` formatted, or ``—`` before it exists (NaN: no episode finished yet)."""
    return "—" if not math.isfinite(value) else format(value, spec)


def _warm_start(actor_model, env: ScanEnv, cfg: TrainConfig, clone: bool, progress: bool) -> dict[str, Any]:
    """Behaviour cloning (when ``clone``) then ``dagger_rounds`` DAgger rounds; returns a summary.
    With ``progress``, each phase's collection (per environment step) and fit (per batch) print
    progress lines with an ETA."""
    bc, tb = cfg.bc, time.perf_counter()
    summary: dict[str, Any] = {"demo_steps": 0, "rounds": []}
    horizon = env.cfg.rollout.session.horizon

    def collect(phase: str, episodes: int, learner=None) -> dict[str, np.ndarray]:
        bar = PhaseProgress(phase, episodes, "episodes", progress)
        bar.update(0, "collect", force=True)
        new = collect_demonstrations(env, episodes, learner,
                                     on_step=lambda ep, st: bar.update(ep + min(st / horizon, 0.99), "collect"))
        bar.update(episodes, "collect", force=True)
        return new

    def fit(phase: str, data: dict[str, np.ndarray], seed: int, epochs: int | None = None) -> list[float]:
        bar = PhaseProgress(phase, 1, "", progress)
        def on_batch(done: int, total: int) -> None:
            bar.total, bar.unit = total, "batches"
            bar.update(done, "fit", force=done == total)
        return behaviour_cloning(actor_model, data, bc, cfg.env.channels, seed, epochs=epochs, on_batch=on_batch)

    def done(kind: str, new: dict[str, np.ndarray], losses: list[float]) -> None:
        rd = {"kind": kind, "steps": int(len(new["actions"])), "driver_c_bar": float(new["c_bar"].mean()),
              "losses": losses}
        summary["rounds"].append(rd)
        if progress:
            print(f"[bc] {kind}: {rd['steps']} steps, driver c̄ {rd['driver_c_bar']:.3f}, "
                  f"MSE per epoch {[round(v, 4) for v in losses]}, {time.perf_counter() - tb:.0f} s", flush=True)

    data = None
    if clone:
        data = collect("bc", bc.episodes)
        done("bc", data, fit("bc", data, cfg.seed))
    for r in range(bc.dagger_rounds):
        new = collect(f"dagger{r + 1}", bc.dagger_episodes, learner=actor_model)
        data = new if data is None else _concat(data, new)
        done(f"dagger{r + 1}", new, fit(f"dagger{r + 1}", data, cfg.seed + r + 1, epochs=bc.dagger_epochs))
    summary["demo_steps"] = 0 if data is None else int(len(data["actions"]))
    summary["wall_s"] = time.perf_counter() - tb
    return summary


@contextlib.contextmanager
def _quiet(verbose: bool):
    """Unless ``verbose``: swallow what rsl-rl prints (the model dump, its per-iteration block)
    and the warnings it raises meanwhile; our own progress lines say what matters."""
    if verbose:
        yield
        return
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def train(cfg: TrainConfig, out: Path, resume: Path | None = None, export: bool = True,
          tensorboard: bool = True, progress: bool = True, init: Path | None = None,
          verbose: bool = False) -> TrainResult:
    """Run the pipeline of the module docstring; writes everything under ``out``.

    ``init``: start the actor from an export-format checkpoint (e.g. an earlier run's
    ``policy_bc.pt``); with BC enabled, cloning is then skipped and only the DAgger rounds run.
    """
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    (out / "train_config.json").write_text(json.dumps(to_dict(cfg), indent=1), encoding="utf-8")
    curriculum = Curriculum(cfg.curriculum)
    env = VecScanEnv(cfg.num_envs, cfg.env, curriculum, seed=cfg.seed)
    with _quiet(verbose):
        runner = make_runner(env, cfg, out / "tb" if tensorboard else None)
    alg = runner.alg
    counters: dict[str, Any] = {"iteration": 0, "env_steps": 0, "episodes": 0, "env_time_s": 0.0, "bc": None}
    curves = out / "curves.csv"
    if resume is not None:
        infos = runner.load(str(resume))
        curriculum.load_state_dict(infos["curriculum"])
        counters.update({k: infos[k] for k in counters if k in infos})
    else:
        if curves.exists():
            curves.unlink()
        if init is not None:
            _load_actor(alg.actor, init)
        if cfg.bc.enabled:
            counters["bc"] = _warm_start(alg.actor, env.envs[0], cfg, init is None, progress)
            (out / "checkpoints").mkdir(parents=True, exist_ok=True)
            save_checkpoint(out / "checkpoints" / "policy_bc.pt", to_actor_critic(alg.actor, alg.critic), to_dict(cfg),
                            f"bc-dense-sweep-{counters['bc']['demo_steps']}steps")
            env.envs[0].reset()
    alg.eval_mode()
    runner.logger.init_logging_writer()
    deadline = t0 + cfg.time_budget_s if cfg.time_budget_s > 0 else math.inf
    ckpt_dir = out / "checkpoints"
    recent: list[dict] = []
    new_file = not curves.exists()
    with open(curves, "a", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=CURVE_FIELDS)
        if new_file:
            writer.writeheader()
        obs = env.get_observations()
        start_it = counters["iteration"]
        last = None
        bar = PhaseProgress("ppo", cfg.max_iterations, "updates", progress, deadline=deadline)
        while counters["iteration"] - start_it < cfg.max_iterations and time.perf_counter() < deadline:
            it = counters["iteration"]
            ts = time.perf_counter()
            env_s = 0.0
            with torch.inference_mode():
                for k in range(cfg.num_steps_per_env):
                    bar.update(it - start_it + k / cfg.num_steps_per_env, "collect")
                    actions = alg.act(obs)
                    te = time.perf_counter()
                    obs, rewards, dones, extras = env.step(actions)
                    env_s += time.perf_counter() - te
                    alg.process_env_step(obs, rewards, dones, extras)
                    runner.logger.process_env_step(rewards, dones, extras, None)
                collect_s = time.perf_counter() - ts
                tl = time.perf_counter()
                alg.compute_returns(obs)
            loss = alg.update()
            learn_s = time.perf_counter() - tl
            with _quiet(verbose):
                runner.logger.log(it=it, start_it=start_it, total_it=start_it + cfg.max_iterations,
                                  collect_time=collect_s, learn_time=learn_s, loss_dict=loss,
                                  learning_rate=alg.learning_rate, action_std=alg.actor.output_std,
                                  rnd_weight=None, print_minimal=True)
            counters["iteration"] += 1
            counters["env_steps"] += cfg.num_envs * cfg.num_steps_per_env
            counters["env_time_s"] += env_s
            new = env.finished
            counters["episodes"] += len(new)
            recent = (recent + new)[-20:]
            env.finished = []
            row = {"iteration": counters["iteration"], "env_steps": counters["env_steps"],
                   "wall_s": round(time.perf_counter() - t0, 2), "episodes": counters["episodes"],
                   "mean_return": _mean(recent, "return"), "c_bar": _mean(recent, "c_bar"),
                   "q10": _mean(recent, "q10"), "success": _mean(recent, "success"), "stage": curriculum.stage,
                   "learning_rate": alg.learning_rate, "action_std": float(alg.actor.output_std.detach().mean()),
                   "value_loss": loss["value"], "surrogate_loss": loss["surrogate"], "entropy": loss["entropy"],
                   "env_steps_per_s": cfg.num_envs * cfg.num_steps_per_env / max(env_s, 1e-9)}
            writer.writerow(row)
            f.flush()
            bar.update(counters["iteration"] - start_it, "updated",
                       f"steps {row['env_steps']} episodes {row['episodes']} stage {row['stage']} "
                       f"c̄ {_fmt(row['c_bar'], '.3f')} q10 {_fmt(row['q10'], '.3f')} "
                       f"ret {_fmt(row['mean_return'], '.1f')} std {row['action_std']:.3f} "
                       f"lr {row['learning_rate']:.2e} ({collect_s:.1f}+{learn_s:.1f} s, "
                       f"env {row['env_steps_per_s']:.0f} steps/s)", force=True)
            if counters["iteration"] % cfg.save_interval == 0:
                last = _save(runner, env, cfg, ckpt_dir, counters)
    last = _save(runner, env, cfg, ckpt_dir, counters)
    onnx_path = None
    if export:
        ac = to_actor_critic(alg.actor, alg.critic)
        version = f"ppo-it{counters['iteration']}-steps{counters['env_steps']}"
        onnx_path = export_actor(ac.actor.eval(), out / "policy.onnx", version, config_hash(to_dict(cfg)))
    if counters["iteration"] > 0 and curves.exists():
        plot_curves(curves, out / "training_curves.png")
    (out / "train_summary.json").write_text(json.dumps({**counters, "stage": curriculum.stage,
                                                       "curriculum": curriculum.state_dict()}, indent=1),
                                            encoding="utf-8")
    wall = time.perf_counter() - t0
    return TrainResult(iterations=counters["iteration"], env_steps=counters["env_steps"],
                       episodes=counters["episodes"], wall_s=wall,
                       env_steps_per_s=counters["env_steps"] / max(counters["env_time_s"], 1e-9),
                       stage=curriculum.stage, checkpoint=last, onnx=onnx_path)


# ------------------------------------------------------------------------------------ CLI
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="oralscan-train", description=__doc__.split("\n")[0])
    p.add_argument("--config", type=Path, help="TOML training config (default: built-in defaults = the paper's)")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--resume", type=Path, help="resume from an rsl_latest.pt checkpoint")
    p.add_argument("--init", type=Path, help="start the actor from an export-format checkpoint (skips cloning)")
    p.add_argument("--dagger", type=int, help="DAgger rounds after cloning (overrides the config)")
    p.add_argument("--time-budget", type=float, help="wall-clock budget in s (overrides the config)")
    p.add_argument("--iterations", type=int, help="PPO updates at most (overrides the config)")
    p.add_argument("--envs", type=int, help="parallel environments (overrides the config)")
    p.add_argument("--binary", action="store_true", help="ablation: binary occupancy input")
    p.add_argument("--reward-off", action="append", default=[], choices=("coverage", "equity", "safety", "efficiency"),
                   help="ablation: switch a reward group off (repeatable)")
    p.add_argument("--no-curriculum", action="store_true", help="ablation: the last curriculum stage from the start")
    p.add_argument("--no-bc", action="store_true", help="no behaviour-cloning warm start")
    p.add_argument("--no-export", action="store_true", help="do not export policy.onnx at the end")
    p.add_argument("--no-tensorboard", action="store_true", help="no TensorBoard logs")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--verbose", action="store_true",
                   help="also print rsl-rl's model summary, its per-iteration block and warnings")
    return finish_parser(p)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The TrainConfig of the parsed command line."""
    cfg = load_toml(TrainConfig, args.config) if args.config else TrainConfig()
    env = cfg.env
    if args.binary:
        env = replace(env, memory_encoding="binary")
    if args.reward_off:
        env = replace(env, reward=replace(env.reward, **{g: False for g in args.reward_off}))
    changes: dict[str, Any] = {"env": env}
    if args.no_curriculum:
        changes["curriculum"] = replace(cfg.curriculum, enabled=False)
    if args.no_bc:
        changes["bc"] = replace(cfg.bc, enabled=False)
    elif args.dagger is not None:
        changes["bc"] = replace(cfg.bc, dagger_rounds=args.dagger)
    if args.time_budget is not None:
        changes["time_budget_s"] = args.time_budget
    if args.iterations is not None:
        changes["max_iterations"] = args.iterations
    if args.envs is not None:
        changes["num_envs"] = args.envs
    return replace(cfg, **changes)


def main(argv: list[str] | None = None) -> int:
    """``oralscan-train`` (module docstring)."""
    args = _parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        print(f"oralscan-train: {exc}", file=sys.stderr)
        return 2
    res = train(cfg, args.out, resume=args.resume, export=not args.no_export, tensorboard=not args.no_tensorboard,
                progress=not args.quiet, init=args.init, verbose=args.verbose)
    print(f"oralscan-train: {res.iterations} updates, {res.env_steps} env steps, {res.episodes} episodes, "
          f"curriculum stage {res.stage}, {res.wall_s:.0f} s wall, env {res.env_steps_per_s:.1f} steps/s; "
          f"checkpoint {res.checkpoint}" + (f", policy {res.onnx}" if res.onnx else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
