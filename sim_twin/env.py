"""The training environment: lockstep scanning episodes with the paper's reward and curriculum.

:class:`ScanEnv` is one environment; :class:`VecScanEnv` batches several for rsl-rl-lib
(``rsl_rl.env.VecEnv``: TensorDict observations, auto-reset).

Observation = the runtime's (:mod:`oralscan.runtime.observation`): ``memory`` (3, 51, 55, 30)
float32 one-hot tri-state (or (1, 51, 55, 30) binary occupancy, the ablation) and ``proprio``
(21,) float32. Action = the raw 6-D relative motion the runtime takes (clipped to ±action_clip,
scaled by (0.01 m ×3, 0.04 rad ×3), composed in the TCP frame, clamped to the workspace).

One episode runs on the parts of a :class:`~oralscan.sim_twin.rollout.LockstepRollout` (jaw
placement, start pose, simulated scanner, kinematic arm, coverage tracker) with a
:class:`~oralscan.runtime.session.ScanSession` and :class:`~oralscan.runtime.session.DecisionGate`
in the same order as :meth:`LockstepRollout.run`: the arm advances in control ticks until the
gate opens, the scanner renders at that instant, the session integrates the frame and builds the
proprioception, the coverage tracker takes the points the memory kept. The difference: the
session's own policy call returns a zero action and the *agent's* action, given after the
observation, is composed here exactly as the session composes it (``T_world_tcp · [Exp(ω) | v]``
on the TCP of that decision, then the workspace clamp) — the session cannot hand an observation
out and wait for the action.

Termination: ``success`` (the curriculum stage's condition latched and its refinement steps
done), ``far`` and ``horizon`` (the session's rules). ``horizon`` is a time-out (PPO bootstraps
it), the others are terminal. Jaws: training seeds only; a held-out seed raises
:class:`~oralscan.drivers.config.ConfigError`.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict

from oralscan.drivers.config import ConfigError, param
from oralscan.runtime.observation import OBS_SPEC, DepthFrame
from oralscan.runtime.policy import Policy
from oralscan.runtime.pose_history import JointHistoryConfig, JointStateHistory
from oralscan.drivers.transforms import so3_exp
from oralscan.runtime.session import DecisionGate, ScanSession, StepRecord
from oralscan.runtime.workspace import clamp_to_workspace
from oralscan.sim_twin.coverage import CoverageConfig
from oralscan.sim_twin.curriculum import Curriculum, CurriculumConfig
from oralscan.sim_twin.jaws import HELD_OUT_SEEDS, TRAIN_SEEDS, generate_jaw
from oralscan.sim_twin.pose_errors import (PerturbedScanSession, PoseErrorConfig, PoseErrorRandomization,
                                          push_rest_history, sample_pose_errors)
from oralscan.sim_twin.reward import TERMS, RewardConfig, RewardFunction, snapshot
from oralscan.sim_twin.rollout import LockstepRollout, RolloutConfig

try:  # rsl-rl-lib is a training dependency; the env works without it
    from rsl_rl.env import VecEnv as _VecEnvBase
except ImportError:  # pragma: no cover - exercised only where rsl-rl-lib is absent
    _VecEnvBase = object

__all__ = ["EnvConfig", "ScanEnv", "VecScanEnv", "StepResult"]


def _training_rollout() -> RolloutConfig:
    return RolloutConfig(coverage=CoverageConfig(gate="normal"))


@dataclass(frozen=True)
class EnvConfig:
    """One training environment."""

    rollout: RolloutConfig = param(default_factory=_training_rollout,
                                   doc="lockstep episode settings; coverage gate 'normal' (the paper's visibility gate)")
    reward: RewardConfig = param(default_factory=RewardConfig, doc="reward terms and group switches")
    jaw_seeds: tuple[int, ...] = param(TRAIN_SEEDS, lo=0, hi=2**31 - 1, doc="generator seeds of the training jaws")
    arch: str = param("lower", choices=("lower", "upper"), doc="arch scanned")
    memory_encoding: str = param("tristate", choices=("tristate", "binary"),
                                 doc="memory input: 3-channel tri-state or 1-channel binary occupancy (ablation)")
    jaw_cache: int = param(8, lo=1, hi=1000, doc="jaws kept built per environment (each ≈ 0.6 s to build)")
    pose_errors: PoseErrorRandomization = param(
        default_factory=PoseErrorRandomization,
        doc="per-episode pose errors (hand-eye, joint bias, stamp offset, drift, jitter) the memory "
            "integrates frames with, so the policy sees realistic memories; off by default")

    def __post_init__(self) -> None:
        if not self.jaw_seeds:
            raise ConfigError("jaw_seeds must name at least one training jaw")
        held = sorted(set(self.jaw_seeds) & set(HELD_OUT_SEEDS))
        if held:
            raise ConfigError(f"jaw_seeds {held} are held-out jaws; training never sees them")

    @property
    def channels(self) -> int:
        """Memory input channels."""
        return 1 if self.memory_encoding == "binary" else len(OBS_SPEC.channels)


class _ZeroPolicy(Policy):
    """The session's policy inside the env: the agent's action is applied by the env."""

    def reset(self) -> None:
        """Nothing to forget."""

    def act(self, memory: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        """(6,) zeros."""
        return np.zeros(OBS_SPEC.action_dim)


@dataclass
class StepResult:
    """One env step.

    Attributes:
        memory: (C, 51, 55, 30) float32 (a copy); proprio: (21,) float32.
        reward: total reward; terms: every reward term (and ``total``).
        done: the episode ended with this step; time_out: it ended at the horizon.
        info: per-step diagnostics; at the episode's end also ``episode`` (summary dict).
    """

    memory: np.ndarray
    proprio: np.ndarray
    reward: float
    terms: dict[str, float]
    done: bool
    time_out: bool
    info: dict = field(default_factory=dict)


class ScanEnv:
    """One environment (module docstring).

    Args:
        cfg: environment settings.
        curriculum: the (possibly shared) curriculum that sets success and the global bonus.
        seed: seed of the jaw choice and the scanner noise.
    """

    def __init__(self, cfg: EnvConfig = EnvConfig(), curriculum: Curriculum | None = None, seed: int = 0) -> None:
        self.cfg = cfg
        self.curriculum = curriculum or Curriculum(CurriculumConfig())
        self.rng = np.random.default_rng(seed)
        self.reward = RewardFunction(cfg.reward)
        self._cache: OrderedDict[int, LockstepRollout] = OrderedDict()
        self._kinematics = None
        self._scale = np.asarray(OBS_SPEC.action_scale, dtype=np.float64)
        self.episodes = 0
        self.ro: LockstepRollout | None = None
        self.pose_errors = None                   # PoseErrorConfig of this episode (None: none)

    # ---------------------------------------------------------------- jaws
    def _rollout(self, seed: int) -> LockstepRollout:
        if seed in self._cache:
            self._cache.move_to_end(seed)
            return self._cache[seed]
        rcfg = self.cfg.rollout
        ro = LockstepRollout(generate_jaw(seed, self.cfg.arch), rcfg, kinematics=self._kinematics)
        self._kinematics = ro.kinematics
        self._cache[seed] = ro
        while len(self._cache) > self.cfg.jaw_cache:
            self._cache.popitem(last=False)
        return ro

    # ---------------------------------------------------------------- episode
    def reset(self, jaw_seed: int | None = None, noise_seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Start an episode on ``jaw_seed`` (default: a random training jaw) with scanner-noise
        seed ``noise_seed`` (default: drawn from the env's generator).

        Returns:
            (memory (C, 51, 55, 30) float32, proprio (21,) float32) after the first frame.
        """
        seed = int(self.rng.choice(self.cfg.jaw_seeds)) if jaw_seed is None else int(jaw_seed)
        if seed not in self.cfg.jaw_seeds:
            raise ConfigError(f"jaw seed {seed} is not one of this env's training jaws")
        self.ro = ro = self._rollout(seed)
        rc = self.cfg.rollout
        if self.cfg.pose_errors.enabled:  # frames integrated at the pose a real runtime would believe
            self.pose_errors = sample_pose_errors(self.cfg.pose_errors, self.rng)
            self.session = PerturbedScanSession(_ZeroPolicy(), ro.kinematics, rc.session, ro.T_world_base,
                                                errors=self.pose_errors, seed=int(self.rng.integers(2**31)))
        else:
            self.pose_errors = None
            self.session = ScanSession(_ZeroPolicy(), ro.kinematics, rc.session, ro.T_world_base)
        self.session.shield = ro.shield   # the rollout's shield guards ro.arm from this memory
        self.gate = DecisionGate(rc.gate)
        self.history = JointStateHistory(JointHistoryConfig(max_gap=max(0.05, 2.0 * rc.tick)))
        self.noise = np.random.default_rng(int(self.rng.integers(2**31)) if noise_seed is None else int(noise_seed))
        ro.tracker.reset()
        self._fed = 0
        self._camera = np.eye(4)
        ro.arm.reset(ro.q_start)
        self.session.reset(rc.workspace, self._feed_tracker)
        self.t_ns = 0
        push_rest_history(self.history, self.pose_errors or PoseErrorConfig(), rc.tick, ro.arm.q, ro.arm.dq)
        self.reward.reset(ro.reference.num_teeth)
        self.latched_at: int | None = None
        self.ep_return = 0.0
        self.ep_terms = dict.fromkeys(TERMS, 0.0)
        self.record = self._decide(None)
        x = self.record.T_world_tcp[:3, 3]
        self._terms(x, x)        # primes the reward state with the first frame (no action caused it)
        self.ep_return = 0.0
        self.ep_terms = dict.fromkeys(TERMS, 0.0)
        return self._obs()

    def _feed_tracker(self, memory) -> bool:
        """The session's success callback: feed the tracker what the memory kept; never ends."""
        cloud = memory.cloud()
        self.ro.tracker.update(np.asarray(cloud[self._fed:], dtype=np.float64), self._camera)
        self._fed = len(cloud)
        return False

    def _decide(self, T_target: np.ndarray | None) -> StepRecord:
        """Advance the arm until the gate opens, render, integrate: the new decision's record."""
        ro, rc = self.ro, self.cfg.rollout
        kin, arm = ro.kinematics, ro.arm
        T_tcp = ro.T_world_base @ kin.fk(arm.q, "tcp")
        while not self.gate.ready(self.t_ns, T_tcp, T_target):
            arm.advance(rc.tick)
            self.t_ns += rc.tick_ns
            self.history.push(self.t_ns, arm.q, arm.dq)
            T_tcp = ro.T_world_base @ kin.fk(arm.q, "tcp")
        T_sc = ro.T_world_base @ kin.fk(arm.q, "scanner")
        self._camera = T_sc
        record = self.session.step(DepthFrame(self.t_ns, ro.scanner.render(T_sc, self.noise), ro.scanner.K),
                                   self.history)
        if record is None:   # cannot happen in lockstep (the stamp is a pushed joint sample)
            raise RuntimeError(f"lockstep frame at {self.t_ns} ns dropped: {self.session.drops.as_dict()}")
        self.gate.mark(self.t_ns)
        return record

    def target_for(self, action: np.ndarray) -> np.ndarray:
        """(4, 4) the TCP target of raw ``action`` (6,) at the current decision (session rule)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (OBS_SPEC.action_dim,) or not np.all(np.isfinite(a)):
            a = np.zeros(OBS_SPEC.action_dim)
        clip = self.cfg.rollout.session.action_clip
        scaled = np.clip(a, -clip, clip) * self._scale
        delta = np.eye(4)
        delta[:3, :3] = so3_exp(scaled[3:])
        delta[:3, 3] = scaled[:3]
        T = self.record.T_world_tcp @ delta
        T[:3, 3] = clamp_to_workspace(T[:3, 3], self.cfg.rollout.workspace)[0]
        return T

    def _obs(self) -> tuple[np.ndarray, np.ndarray]:
        mem = self.session.memory
        m = mem.binary() if self.cfg.memory_encoding == "binary" else mem.onehot()
        return np.array(m, dtype=np.float32), np.asarray(self.record.proprio, dtype=np.float32)

    def _terms(self, x_prev: np.ndarray, x_now: np.ndarray, early_exit: bool = False) -> dict[str, float]:
        tr = self.ro.tracker
        snap = snapshot(tr, x_prev, x_now)
        terms = self.reward.step(snap, x_prev, x_now, self.cfg.rollout.workspace.centre_array, self.session.steps,
                                 self.cfg.rollout.session.horizon, self.curriculum.current.tau_global,
                                 early_exit=early_exit)
        self.ep_return += terms["total"]
        for k in TERMS:
            self.ep_terms[k] += terms[k]
        return terms

    def step(self, action: np.ndarray) -> StepResult:
        """Apply raw ``action`` (6,), take the next decision, score it."""
        if self.ro is None or self.session.done:
            raise RuntimeError("ScanEnv.step before reset() or after the episode ended")
        T_target = self.target_for(action)
        x_prev = self.record.T_world_tcp[:3, 3].copy()
        self.ro.arm.command(T_target)
        self.record = self._decide(T_target)
        x_now = self.record.T_world_tcp[:3, 3]
        tr = self.ro.tracker
        cur = self.curriculum.current
        if self.latched_at is None and self.curriculum.satisfied(tr.c_bar, tr.c_teeth,
                                                                 float(np.nanmin(tr.tooth_gum_coverage))):
            self.latched_at = self.session.steps
        termination = self.session.termination
        if self.latched_at is not None and self.session.steps - self.latched_at >= cur.refine_steps:
            termination = "success"
        terms = self._terms(x_prev, x_now, early_exit=termination == "far" and self.latched_at is None)
        memory, proprio = self._obs()
        info = {"c_bar": tr.c_bar, "termination": termination}
        done = termination is not None
        if done:
            self.episodes += 1
            success = self.latched_at is not None
            advanced = self.curriculum.record(success)
            info["episode"] = {"c_bar": tr.c_bar, "c_teeth": tr.c_teeth, "c_adj_gum": tr.c_adj_gum,
                               "q10": float(np.quantile(np.nan_to_num(tr.tooth_coverage), 0.1)),
                               "min_tooth": float(np.nanmin(tr.tooth_gum_coverage)), "success": float(success),
                               "steps": self.session.steps, "return": self.ep_return,
                               "termination": termination, "jaw": self.ro.jaw.id, "advanced": advanced,
                               "terms": dict(self.ep_terms)}
        return StepResult(memory, proprio, float(terms["total"]), terms, done, termination == "horizon", info)


class VecScanEnv(_VecEnvBase):
    """``num_envs`` :class:`ScanEnv` stepped in turn, sharing one curriculum (rsl-rl VecEnv).

    Observations: TensorDict {"memory": (N, C, 51, 55, 30), "proprio": (N, 21)} float32. A
    finished episode is reset at once (the returned observation is the new episode's first).
    ``extras["time_outs"]`` (N,) marks horizon ends; ``extras["log"]`` holds, for episodes that
    ended in this step, the means of their coverage, success and per-term returns under
    ``"Episode/…"`` and ``"Reward/…"``, and the curriculum stage under ``"Curriculum/stage"``.
    Finished-episode summaries are also appended to :attr:`finished` (for curves).
    """

    def __init__(self, num_envs: int, cfg: EnvConfig = EnvConfig(), curriculum: Curriculum | None = None,
                 seed: int = 0) -> None:
        if num_envs < 1:
            raise ConfigError(f"num_envs must be >= 1, got {num_envs}")
        self.cfg = cfg
        self.curriculum = curriculum or Curriculum(CurriculumConfig())
        self.envs = [ScanEnv(cfg, self.curriculum, seed=seed * 1000 + i) for i in range(num_envs)]
        self.num_envs = num_envs
        self.num_actions = OBS_SPEC.action_dim
        self.max_episode_length = cfg.rollout.session.horizon
        self.device = "cpu"
        self.episode_length_buf = torch.zeros(num_envs, dtype=torch.long)
        self.finished: list[dict] = []
        self.env_steps = 0
        mem, prop = zip(*(e.reset() for e in self.envs))
        self._memory = torch.from_numpy(np.stack(mem))
        self._proprio = torch.from_numpy(np.stack(prop))

    def get_observations(self) -> TensorDict:
        """The current observations."""
        return TensorDict({"memory": self._memory.clone(), "proprio": self._proprio.clone()},
                          batch_size=[self.num_envs])

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """Step every env with its row of ``actions`` (N, 6)."""
        acts = actions.detach().cpu().numpy().astype(np.float64)
        rewards = torch.zeros(self.num_envs)
        dones = torch.zeros(self.num_envs, dtype=torch.long)
        time_outs = torch.zeros(self.num_envs)
        ended: list[dict] = []
        for i, env in enumerate(self.envs):
            res = env.step(acts[i])
            rewards[i], dones[i], time_outs[i] = res.reward, int(res.done), float(res.time_out)
            mem, prop = res.memory, res.proprio
            self.episode_length_buf[i] += 1
            if res.done:
                ended.append(res.info["episode"])
                self.episode_length_buf[i] = 0
                mem, prop = env.reset()
            self._memory[i] = torch.from_numpy(mem)
            self._proprio[i] = torch.from_numpy(prop)
        self.env_steps += self.num_envs
        self.finished.extend(ended)
        log: dict[str, float] = {"Curriculum/stage": float(self.curriculum.stage)}
        if ended:
            for key in ("c_bar", "c_teeth", "q10", "min_tooth", "success", "steps"):
                log[f"Episode/{key}"] = float(np.mean([e[key] for e in ended]))
            for term in TERMS:
                log[f"Reward/{term}"] = float(np.mean([e["terms"][term] for e in ended]))
        return self.get_observations(), rewards, dones, {"time_outs": time_outs, "log": log}
