"""Training throughput on this machine: env step, policy forward (collection) and PPO update.

    .venv/bin/python benchmarks/bench_env.py [--steps 200] [--envs 4] [--threads 1]

Prints median and p95 of: one ScanEnv.step (random actions; render + memory + coverage tracker +
reward), the batched actor+critic forward for ``--envs`` observations (rsl-rl ``PPO.act``), and
one PPO update of a ``--envs`` × 16 batch (4 epochs × 4 minibatches), plus the resulting
end-to-end env steps per second. The paper's figure beside them: 27.5 ms full simulated step
(preprocess + tracker + policy, GPU machine) and 2048 transitions per update on 4 × RTX 3090.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from oralscan.policy_models.train import TrainConfig, make_runner
from oralscan.sim_twin.env import EnvConfig, ScanEnv, VecScanEnv


def _stats(xs: list[float]) -> str:
    a = np.asarray(xs) * 1e3
    return f"median {np.median(a):8.2f} ms   p95 {np.percentile(a, 95):8.2f} ms   (n = {len(a)})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=200, help="env steps to time")
    ap.add_argument("--envs", type=int, default=4, help="environments per batch")
    ap.add_argument("--updates", type=int, default=3, help="PPO updates to time")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)

    env = ScanEnv(EnvConfig(jaw_seeds=(0, 1, 2)), seed=0)
    env.reset()
    step_s = []
    for _ in range(args.steps):
        t = time.perf_counter()
        res = env.step(rng.normal(scale=0.5, size=6))
        step_s.append(time.perf_counter() - t)
        if res.done:
            env.reset()
    print(f"env step (render + memory + tracker + reward): {_stats(step_s)}   paper full step 27.5 ms")

    cfg = TrainConfig(num_envs=args.envs, env=EnvConfig(jaw_seeds=(0,)))
    vec = VecScanEnv(args.envs, cfg.env, seed=1)
    runner = make_runner(vec, cfg, None)
    alg = runner.alg
    alg.eval_mode()
    obs = vec.get_observations()
    act_s, upd_s = [], []
    for _ in range(args.updates):
        with torch.inference_mode():
            for _ in range(cfg.num_steps_per_env):
                t = time.perf_counter()
                actions = alg.act(obs)
                act_s.append(time.perf_counter() - t)
                obs, rew, dones, extras = vec.step(actions)
                alg.process_env_step(obs, rew, dones, extras)
            alg.compute_returns(obs)
        t = time.perf_counter()
        alg.update()
        upd_s.append(time.perf_counter() - t)
    print(f"actor+critic forward, batch {args.envs}:        {_stats(act_s)}   paper policy forward 2.59 ms (CPU, batch 1)")
    batch = args.envs * cfg.num_steps_per_env
    print(f"PPO update, {batch} transitions × 4 epochs:     {_stats(upd_s)}   paper: 2048 transitions per update")
    per_iter = batch * (np.median(step_s) + np.median(act_s) / args.envs) + np.median(upd_s)
    print(f"end to end: {batch / per_iter:.1f} env steps/s training "
          f"({1.0 / np.median(step_s):.0f} env steps/s for the env alone)")


if __name__ == "__main__":
    main()
