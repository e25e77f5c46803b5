"""Env rollout throughput on Ray: 1 worker actor against 2, each owning one ScanEnv.

    .venv/bin/python benchmarks/bench_ray_rollout.py [--steps 150] [--warmup 5] [--no-pin] [--address ADDR]

Each worker is a Ray actor (one CPU slot) that owns one :class:`~oralscan.sim_twin.env.ScanEnv`
on one training jaw and steps it with seeded random actions (normal, scale ``--action-scale``: a
cheap scripted policy), resetting when an episode ends, for ``--steps`` steps. Phase 1 runs one
worker, phase 2 two workers at once (worker 0 repeats phase 1's exact work: same jaw, same
noise and action seeds). Before each phase every worker builds its jaw and takes ``--warmup``
untimed steps, so actor start-up and jaw building are not counted.

Reported per phase: median and p95 of one ``ScanEnv.step`` (render, memory, coverage tracker,
reward) inside the workers, and the rollout throughput = all workers' steps / the phase's wall
time seen by the driver (resets included, as in collection); then the speed-up of 2 workers over
1 (issue 23's goal: ≥ 1.8×). Observations stay in the workers (nothing is shipped to a learner).

By default worker i is pinned to core i (``os.sched_setaffinity``): open3d's ray casting uses
every core it may (``cast_rays(nthreads=0)``), so an unpinned single worker already borrows the
second core and the comparison would not be one core against two. The load average is printed
beside the numbers: on a shared machine they say as much about the other jobs as about Ray.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from oralscan.policy_models.fanout import ray_cluster  # noqa: E402

JAW_SEED = 0            # one training jaw for every worker (its build is not timed)


class EnvWorker:
    """Body of a Ray actor: one ScanEnv, stepped with seeded random actions.

    Args:
        index: worker number (its action / noise seeds are derived from it).
        core: the CPU core to pin this process to, or None to leave it free.
        action_scale: standard deviation of the random raw actions (the policy's output units).
    """

    def __init__(self, index: int, core: int | None, action_scale: float) -> None:
        if core is not None:
            os.sched_setaffinity(0, {core})
        import torch
        torch.set_num_threads(1)
        from oralscan.sim_twin.env import EnvConfig, ScanEnv
        self.index, self.action_scale = index, action_scale
        self.env = ScanEnv(EnvConfig(jaw_seeds=(JAW_SEED,)), seed=index)

    def _roll(self, steps: int, seed: int) -> tuple[list[float], int]:
        """``steps`` timed steps from a fresh episode; (step times in s, resets)."""
        rng = np.random.default_rng(seed)
        self.env.reset(jaw_seed=JAW_SEED, noise_seed=seed)
        times, resets = [], 0
        for _ in range(steps):
            action = rng.normal(scale=self.action_scale, size=6)
            t = time.perf_counter()
            res = self.env.step(action)
            times.append(time.perf_counter() - t)
            if res.done:
                self.env.reset(jaw_seed=JAW_SEED, noise_seed=int(rng.integers(2**31)))
                resets += 1
        return times, resets

    def warm(self, steps: int) -> int:
        """Build the jaw and take ``steps`` untimed steps; returns this worker's pid."""
        self._roll(steps, seed=10_000 + self.index)
        return os.getpid()

    def run(self, steps: int) -> tuple[list[float], int]:
        """The timed rollout: (``steps`` step times in s, episode resets)."""
        return self._roll(steps, seed=self.index)


def _phase(ray, workers: list, steps: int, warmup: int) -> dict:
    """Warm every worker, then run them all at once; timings of the run."""
    ray.get([w.warm.remote(warmup) for w in workers])
    t0 = time.perf_counter()
    out = ray.get([w.run.remote(steps) for w in workers])
    wall = time.perf_counter() - t0
    times = np.concatenate([np.asarray(t) for t, _ in out]) * 1e3
    return {"workers": len(workers), "wall_s": wall, "steps": len(times), "resets": sum(r for _, r in out),
            "median_ms": float(np.median(times)), "p95_ms": float(np.percentile(times, 95)),
            "steps_per_s": len(times) / wall}


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f}, {five:.2f}, {fifteen:.2f} on {os.cpu_count()} cores"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=150, help="timed env steps per worker and phase")
    ap.add_argument("--warmup", type=int, default=5, help="untimed steps per worker before each phase")
    ap.add_argument("--action-scale", type=float, default=0.3, help="std of the random raw actions")
    ap.add_argument("--no-pin", action="store_true", help="leave the workers free to use every core")
    ap.add_argument("--address", default=None, help="join this Ray cluster instead of starting a local one")
    args = ap.parse_args()
    if args.steps < 1 or args.warmup < 0:
        raise SystemExit(f"--steps must be >= 1 and --warmup >= 0 (got {args.steps}, {args.warmup})")
    cores = sorted(os.sched_getaffinity(0))
    if not args.no_pin and len(cores) < 2:
        print(f"only core(s) {cores} available: the workers run unpinned")
        args.no_pin = True
    print(f"before: {_load()}")
    with ray_cluster(args.address, num_cpus=2) as ray:
        actor = ray.remote(num_cpus=1)(EnvWorker)
        pin = (lambda i: None) if args.no_pin else (lambda i: cores[i])
        w0 = actor.remote(0, pin(0), args.action_scale)
        one = _phase(ray, [w0], args.steps, args.warmup)
        w1 = actor.remote(1, pin(1), args.action_scale)
        two = _phase(ray, [w0, w1], args.steps, args.warmup)
    print(f"Ray rollout, ScanEnv on jaw seed {JAW_SEED}, random actions (scale {args.action_scale}), "
          f"{args.steps} steps per worker, {'unpinned' if args.no_pin else 'worker i pinned to core i'}:")
    for r in (one, two):
        print(f"  {r['workers']} worker(s): env step median {r['median_ms']:7.2f} ms   p95 {r['p95_ms']:7.2f} ms   "
              f"{r['steps_per_s']:6.1f} env steps/s ({r['steps']} steps, {r['resets']} resets, "
              f"{r['wall_s']:.1f} s wall)")
    speedup = two["steps_per_s"] / one["steps_per_s"]
    print(f"  speed-up 2 workers / 1: {speedup:.2f}x   (goal >= 1.8x)")
    print(f"after: {_load()}")


if __name__ == "__main__":
    main()
