"""Lockstep rollout throughput on one core: env steps per second and policy act() times.

    .venv/bin/python benchmarks/bench_rollout.py [--jaws 2] [--horizon 150] [--no-onnx]

Pins the process to one CPU core (and BLAS / OpenMP to one thread), runs full episodes of each
policy on held-out jaws with the kinematic arm, and reports per decision:

- env step: wall time between consecutive decisions = the control ticks until the gate opens,
  the scanner render, ScanSession.step (memory update, proprioception, policy, clamp,
  termination), the coverage-tracker update and the arm's IK — median, p95 and steps/s;
- act(): the policy's own time inside the step (median, p95, max).

The paper's figure beside it (Table "Simulated perception-to-action timing"): full simulated
step (tri-state preprocess + coverage tracker + policy) 27.5 ms mean, p95 ≈ 29 ms, i.e. ≈ 36
steps/s — on their machine, with their ray-casting.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

PAPER_STEP_MS = (27.5, 29.0)


class _StepClock:
    """A RolloutObserver that stamps each decision with perf_counter."""

    def __init__(self) -> None:
        self.t: list[float] = []

    def on_tick(self, stamp_ns, q, dq) -> None:
        pass

    def on_step(self, frame, T_world_scanner, record, c_bar) -> None:
        self.t.append(time.perf_counter())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--jaws", type=int, default=2, help="held-out jaws per policy (default 2)")
    parser.add_argument("--horizon", type=int, default=150, help="steps per episode (default 150)")
    parser.add_argument("--no-onnx", action="store_true", help="skip the random-weight ONNX network")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

    from oralscan.policy_models.baselines import (DenseSweepPolicy, FrontierNBVPolicy, HoldPolicy,
                                                  VolumetricNBVPolicy)
    from oralscan.runtime.kinematics import Kinematics
    from oralscan.runtime.policy import OnnxPolicy
    from oralscan.runtime.session import SessionConfig
    from oralscan.sim_twin.jaws import HELD_OUT_SEEDS, generate_jaw
    from oralscan.sim_twin.rollout import LockstepRollout, RolloutConfig

    kin = Kinematics()
    cfg = RolloutConfig(session=SessionConfig(horizon=args.horizon))
    makers = {
        "hold": lambda ro: HoldPolicy(),
        "dense-sweep": lambda ro: DenseSweepPolicy(ro.jaw, ro.T_world_jaw, cfg.workspace, kin, q_plan=ro.q_start),
        "nbv-volumetric": lambda ro: VolumetricNBVPolicy(cfg.workspace, kin),
        "nbv-frontier": lambda ro: FrontierNBVPolicy(cfg.workspace, kin),
    }
    tmp = tempfile.TemporaryDirectory()
    if not args.no_onnx:
        from oralscan.policy_models.export import export_random_policy
        path = export_random_policy(Path(tmp.name) / "random.onnx", seed=0)
        makers["random-net (onnx)"] = lambda ro: OnnxPolicy(path)

    rollouts = [LockstepRollout(generate_jaw(s, "lower"), cfg, kinematics=kin) for s in HELD_OUT_SEEDS[:args.jaws]]
    print(f"lockstep rollouts, one core, kinematic arm, {args.jaws} held-out jaws x {args.horizon} steps")
    print(f"{'policy':<20} {'steps':>6} {'step med ms':>12} {'step p95 ms':>12} {'steps/s':>8} "
          f"{'act med ms':>11} {'act p95 ms':>11} {'act max ms':>11}")
    steps = {name: [] for name in makers}
    acts = {name: [] for name in makers}
    totals = {name: [0.0, 0] for name in makers}
    for ro in rollouts:                       # policies interleaved per jaw: shared-machine noise spreads evenly
        for name, make in makers.items():
            clock = _StepClock()
            t0 = time.perf_counter()
            r = ro.run(make(ro), name, observer=clock)
            stamps = np.asarray([t0] + clock.t)
            steps[name].append(np.diff(stamps))
            acts[name].append(r.policy_time_s)
            totals[name][0] += stamps[-1] - t0
            totals[name][1] += r.executed_steps
    for name in makers:
        st = np.concatenate(steps[name]) * 1e3
        ac = np.concatenate(acts[name]) * 1e3
        total_s, total_n = totals[name]
        print(f"{name:<20} {total_n:>6} {np.median(st):>12.2f} {np.percentile(st, 95):>12.2f} "
              f"{total_n / total_s:>8.1f} {np.median(ac):>11.2f} {np.percentile(ac, 95):>11.2f} {ac.max():>11.2f}")
    print(f"paper: full simulated step {PAPER_STEP_MS[0]} ms mean, p95 ~{PAPER_STEP_MS[1]} ms "
          f"(~{1e3 / PAPER_STEP_MS[0]:.0f} steps/s)")
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
