"""Cost of the planned teacher's act() (privileged label source; goal p95 <= 20 ms on one core).

Runs full lockstep episodes (horizon 150) of ``planned-teacher`` on training jaws, pinned to one
CPU core with single-threaded math libraries, and prints the construction time (planning,
visibility) and act() median / p95 / max over every decision, with the load average.

    .venv/bin/python benchmarks/bench_teacher.py [--jaws 0 1] [--arch lower]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from oralscan.policy_models.baselines import PlannedTeacherPolicy  # noqa: E402
from oralscan.sim_twin.jaws import generate_jaw  # noqa: E402
from oralscan.sim_twin.rollout import LockstepRollout, RolloutConfig  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--jaws", type=int, nargs="+", default=[0, 1], help="training-jaw generator seeds")
    p.add_argument("--arch", default="lower", choices=("lower", "upper"))
    args = p.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    act_ms, init_s = [], []
    for seed in args.jaws:
        ro = LockstepRollout(generate_jaw(seed, args.arch), RolloutConfig())
        t0 = time.perf_counter()
        teacher = PlannedTeacherPolicy(ro.jaw, ro.T_world_jaw, ro.cfg.workspace, ro.tracker, ro.q_start,
                                       ro.kinematics, T_world_base=ro.T_world_base)
        init_s.append(time.perf_counter() - t0)
        r = ro.run(teacher, "planned-teacher")
        act_ms.extend((r.policy_time_s * 1e3).tolist())
        print(f"jaw {seed} {args.arch}: c̄ {100 * r.metrics.avg_coverage:.1f} %, {r.executed_steps} steps, "
              f"construction {init_s[-1]:.2f} s")
    a = np.asarray(act_ms)
    print(f"planned-teacher act()  median {np.median(a):6.2f} ms   p95 {np.percentile(a, 95):6.2f} ms   "
          f"max {a.max():7.2f} ms   (n={len(a)}, 1 core)")
    print(f"construction           median {np.median(init_s):6.2f} s    (n={len(init_s)})")
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}")


if __name__ == "__main__":
    main()
