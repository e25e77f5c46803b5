"""Cost of one 1 kHz cycle of the FR3 joint streamer (median, p99), while it follows a 100 Hz
setpoint stream from the runtime's trajectory generator, and while braking after a timeout.

    .venv/bin/python benchmarks/bench_streamer.py
"""

from __future__ import annotations

import time

import numpy as np

from oralscan.drivers.fr3.streamer import JointStreamer
from oralscan.runtime.trajectory import TrajectoryGenerator

Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])
MS = 1_000_000


def _report(name: str, samples_s: list[float]) -> None:
    us = np.array(samples_s) * 1e6
    print(f"{name:<30} median {np.median(us):7.1f} us   p99 {np.percentile(us, 99):7.1f} us   "
          f"max {us.max():7.1f} us   (n={len(us)}, budget 1000 us)")


def main(n: int = 20000) -> None:
    rng = np.random.default_rng(0)
    gen, streamer = TrajectoryGenerator(), JointStreamer()
    gen.reset(Q0)
    streamer.reset(Q0)
    goal = Q0
    tracking, braking = [], []
    for k in range(n):
        if k % 1000 == 0:
            goal = Q0 + rng.uniform(-0.4, 0.4, 7)
        if k % 10 == 0:
            sp = gen.step(goal)
            streamer.set_setpoint(sp.q, sp.dq, k * MS)
        t0 = time.perf_counter()
        streamer.cycle(k * MS)
        tracking.append(time.perf_counter() - t0)
    for k in range(n, n + 2000):  # setpoints stopped: timeout, brake, hold
        t0 = time.perf_counter()
        streamer.cycle(k * MS)
        braking.append(time.perf_counter() - t0)
    _report("streamer cycle (tracking)", tracking)
    _report("streamer cycle (brake/hold)", braking)


if __name__ == "__main__":
    main()
