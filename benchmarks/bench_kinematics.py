"""Cycle cost of the runtime's 100 Hz control math: one DLS IK step and one trajectory cycle,
plus FK and the 1 kHz follower cycle. Prints median and p95 (µs).

    .venv/bin/python benchmarks/bench_kinematics.py
"""

from __future__ import annotations

import time

import numpy as np

from oralscan.drivers.fr3.otg import JointFollower
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.trajectory import TrajectoryGenerator

Q_SCAN = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])


def _report(name: str, samples_s: list[float]) -> None:
    us = np.array(samples_s) * 1e6
    print(f"{name:<34} median {np.median(us):8.1f} us   p95 {np.percentile(us, 95):8.1f} us   (n={len(us)})")


def main(n: int = 5000) -> None:
    rng = np.random.default_rng(0)
    kin = Kinematics()
    targets = [kin.fk(Q_SCAN + rng.uniform(-0.05, 0.05, 7)) for _ in range(n)]
    fk, ik = [], []
    q = Q_SCAN.copy()
    for T in targets:
        t0 = time.perf_counter()
        kin.fk(q)
        t1 = time.perf_counter()
        q = kin.ik_step(q, T)
        t2 = time.perf_counter()
        fk.append(t1 - t0)
        ik.append(t2 - t1)
    _report("FK (tcp)", fk)
    _report("IK step (DLS, lambda=0.01)", ik)

    for label, make in (("trajectory cycle 100 Hz", lambda: TrajectoryGenerator()),
                        ("follower cycle 1 kHz", lambda: JointFollower(0.001))):
        gen = make()
        gen.reset(Q_SCAN)
        cycle = []
        target = Q_SCAN.copy()
        for k in range(n):
            if k % 10 == 0:
                target = Q_SCAN + rng.uniform(-0.2, 0.2, 7)
            t0 = time.perf_counter()
            gen.step(target)
            cycle.append(time.perf_counter() - t0)
        _report(label, cycle)


if __name__ == "__main__":
    main()
