"""Bus codec and loopback timings: encode/decode cost per message type, Zenoh JointState latency.

Run: .venv/bin/python benchmarks/bench_protocol.py
Prints median and p95 in microseconds. (The paper gives no figure for these.)
"""

from __future__ import annotations

import threading
import time

import numpy as np

from oralscan.drivers import bus
from oralscan.drivers import protocol as p

PORT = 7439


def _stats(samples_s: list[float]) -> str:
    us = np.asarray(samples_s) * 1e6
    return f"median {np.median(us):8.1f} us   p95 {np.percentile(us, 95):8.1f} us"


def _time(fn, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def bench_codecs(n: int = 2000) -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.001, 0.022, (120, 144)).astype(np.float32)
    messages = {
        p.JOINT_STATE: p.joint_state(1, rng.uniform(-1, 1, 7), rng.uniform(-1, 1, 7)),
        p.IMAGE: p.depth_image(1, depth),
        p.POSE_STAMPED: p.pose_stamped(1, np.eye(4)),
        p.POINT_CLOUD2: p.pointcloud2(1, rng.uniform(-1, 1, (20_000, 3)).astype(np.float32)),
    }
    for typename, msg in messages.items():
        payload = p.encode(typename, msg)
        reps = n if len(payload) < 100_000 else n // 10
        print(f"encode {typename:32s} {len(payload):8d} B  {_stats(_time(lambda: p.encode(typename, msg), reps))}")
        print(f"decode {typename:32s} {len(payload):8d} B  {_stats(_time(lambda: p.decode(typename, payload, typename), reps))}")


def bench_loopback(n: int = 1000) -> None:
    keys = p.Keys("oralscan_bench")
    with bus.open_session(listen=[bus.endpoint(PORT)]) as a, \
            bus.open_session(connect=[bus.endpoint(PORT)]) as b:
        bus.wait_for_peers(b)
        got = threading.Event()
        arrivals: list[int] = []

        def on_rx(rec: bus.Received) -> None:
            arrivals.append(time.perf_counter_ns())
            got.set()

        bus.subscribe(a, keys.joint_states, p.JOINT_STATE, on_rx)
        pub = bus.Publisher(b, keys.joint_states, p.JOINT_STATE)
        msg = p.joint_state(1, np.zeros(7), np.zeros(7))
        while not got.wait(0.05):
            pub.put(msg)
        latencies = []
        for _ in range(n):
            got.clear()
            t0 = time.perf_counter_ns()
            pub.put(msg)
            if got.wait(1.0):
                latencies.append((arrivals[-1] - t0) * 1e-9)
        print(f"zenoh loopback JointState put→callback ({len(latencies)}/{n})  {_stats(latencies)}")


if __name__ == "__main__":
    bench_codecs()
    bench_loopback()
