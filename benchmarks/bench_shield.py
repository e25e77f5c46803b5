"""Clearance shield cost on one core: the check per control tick and the distance-field refresh.

    .venv/bin/python benchmarks/bench_shield.py [--jaws 2] [--horizon 150] [--policy dense-sweep]

Pins the process to one CPU core (BLAS / OpenMP one thread), runs lockstep episodes of a policy
on held-out jaws with the kinematic arm and the shield on, and times, from those real episodes:

- refresh: :meth:`ClearanceShield.refresh` after each memory update (the session calls it at
  every decision, 20 Hz on the robot) — median, p95, p99 (goal: p95 <= 2 ms);
- check: :meth:`ClearanceShield.check_motion` for each control tick's step (the rollout arm's
  guard, whose steps are large: it moves at half the FR3 joint speeds) — median, p95, p99; then
  the same steps again with the two forward kinematics (:class:`MotionShield.check`, Pinocchio
  FK of the last command and of the extrapolated proposal), and scaled to a tenth (the size of
  the supervisor's steps under the 0.05 m/s TCP cap; goal: p99 <= 0.2 ms), replayed after the
  episode against the final field.

Wall-clock and thread-CPU figures are both printed: on a shared host the wall clock includes
waiting for the core.

Prints the host load (``os.getloadavg``) beside the figures: the machine is shared.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def _stats(name: str, seconds: list[float], goal: str) -> str:
    ms = np.asarray(seconds) * 1e3
    return (f"{name:<28} n={len(ms):>6}  median {np.median(ms):.3f} ms  p95 {np.percentile(ms, 95):.3f} ms  "
            f"p99 {np.percentile(ms, 99):.3f} ms  max {ms.max():.3f} ms   ({goal})")


def main(argv: list[str] | None = None) -> int:
    from oralscan.policy_models import eval as ev
    from oralscan.runtime.clearance import ClearanceShield
    from oralscan.runtime.session import SessionConfig
    from oralscan.sim_twin.jaws import HELD_OUT_SEEDS, generate_jaw
    from oralscan.sim_twin.rollout import LockstepRollout, RolloutConfig

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jaws", type=int, default=2, help="held-out jaws (one episode each)")
    p.add_argument("--horizon", type=int, default=150, help="decisions per episode")
    p.add_argument("--policy", default="dense-sweep", help="dense-sweep | nbv-volumetric | nbv-frontier")
    args = p.parse_args(argv)
    try:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    except (AttributeError, OSError):
        pass

    refresh_s: list[float] = []
    check_s: list[float] = []
    refresh_cpu: list[float] = []
    check_cpu: list[float] = []
    steps: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    original_refresh = ClearanceShield.refresh
    original_check = ClearanceShield.check_motion

    def timed_refresh(self, states):
        t0, c0 = time.perf_counter(), time.thread_time()
        out = original_refresh(self, states)
        refresh_s.append(time.perf_counter() - t0)
        refresh_cpu.append(time.thread_time() - c0)
        return out

    def timed_check(self, T_from, T_to):
        t0, c0 = time.perf_counter(), time.thread_time()
        out = original_check(self, T_from, T_to)
        check_s.append(time.perf_counter() - t0)
        check_cpu.append(time.thread_time() - c0)
        return out

    ClearanceShield.refresh = timed_refresh
    ClearanceShield.check_motion = timed_check
    last = None
    try:
        for seed in HELD_OUT_SEEDS[:args.jaws]:
            ro = LockstepRollout(generate_jaw(seed, "lower"), RolloutConfig(session=SessionConfig(horizon=args.horizon)))
            guard = ro.arm.guard
            record = guard.check

            def recording(q_from, q_to, dq_to=None, lookahead_s=None, _record=record):
                steps.append((np.array(q_from), np.array(q_to), None if dq_to is None else np.array(dq_to),
                              lookahead_s))
                return _record(q_from, q_to, dq_to, lookahead_s)
            guard.check = recording
            policy = ev.make_policy(args.policy, args.policy, None, ro)
            res = ro.run(policy, args.policy)
            print(f"jaw {ro.jaw.id}: Avg. Cov. {100 * res.metrics.avg_coverage:.2f} %, {res.shield_events} holds, "
                  f"{ro.shield.field.n_obstacles} obstacle voxels (seen, unknown band)")
            last = (ro, guard, record)
    finally:
        ClearanceShield.refresh = original_refresh
        ClearanceShield.check_motion = original_check
    ro, guard, record = last
    with_fk: list[float] = []
    with_fk_cpu: list[float] = []
    small: list[float] = []
    for q_from, q_to, dq_to, lookahead_s in steps[-2000:]:
        t0, c0 = time.perf_counter(), time.thread_time()
        record(q_from, q_to, dq_to, lookahead_s)
        with_fk.append(time.perf_counter() - t0)
        with_fk_cpu.append(time.thread_time() - c0)
    # the supervisor's steps are small (TCP <= 0.05 m/s: <= 0.5 mm a tick, 2.5 mm with the
    # 50 ms lookahead): the same poses, each step scaled to 1/10 of the lockstep arm's
    shield = ro.shield
    for q_from, q_to, _, _ in steps[-2000:]:
        T_a = guard.scanner_pose(q_from)
        T_b = guard.scanner_pose(q_from + 0.1 * (q_to - q_from))
        c0 = time.thread_time()
        shield.check_motion(T_a, T_b)
        small.append(time.thread_time() - c0)
    load = os.getloadavg()
    print(f"host load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (1, 5, 15 min); one core")
    print("wall clock:")
    print(_stats("field refresh", refresh_s, "goal p95 <= 2 ms"))
    print(_stats("shield check per tick", check_s, "goal p99 <= 0.2 ms"))
    print(_stats("check incl. 2 FK", with_fk, "MotionShield.check"))
    print("thread CPU time (less disturbed by a shared host):")
    print(_stats("field refresh", refresh_cpu, "goal p95 <= 2 ms"))
    print(_stats("shield check per tick", check_cpu, "lockstep arm's steps"))
    print(_stats("check incl. 2 FK", with_fk_cpu, "MotionShield.check"))
    print(_stats("check, supervisor-size step", small, "goal p99 <= 0.2 ms"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
