"""Cost of the runtime service's 100 Hz control tick alone, the service's real objects in lockstep.

    .venv/bin/python benchmarks/bench_tick.py                 # approach + 2000 scanning ticks
    .venv/bin/python benchmarks/bench_tick.py --ticks 5000 --profile tick.prof

A :class:`RuntimeService` on a real Zenoh session (its own loopback port, scouting off; the
drivers' liveliness tokens come from a second session) runs ``_tick`` back to back, with no
timer, no perception worker and no recorder thread beside it, so nothing else takes the GIL:
what is measured is the tick's own work. Its inputs are real encoded messages handed over by
the service's own Zenoh-callback sinks (untimed: they run on Zenoh's threads live; the tick
decodes what it reads) (2–3 joint states per tick, as at 250 Hz, a depth frame every 5
ticks), the arm tracks perfectly (the measured state is the last command), and while scanning a
new TCP target arrives every 5 ticks (a 20 Hz policy: a few mm and a few hundredths of a rad from
the current pose, inside the workspace). The scan starts with ``start_scan`` (approach: a joint
move, then a Cartesian move) and is timed per phase. Printed: per tick, wall time (perf_counter)
and the main thread's CPU time (thread_time), median / p95 / p99 / max, and the load average.

``bench_service.py`` times the same tick inside a live twin scan, where it also waits for the
GIL behind the worker, the recorder and the Zenoh callbacks, and for a core on a busy host.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import time
from dataclasses import replace

import numpy as np

from oralscan.drivers import bus, protocol
from oralscan.drivers.protocol import Keys
from oralscan.drivers.transforms import so3_exp
from oralscan.runtime.cli import free_port
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.observation import DEPTH_SHAPE, OBS_SPEC
from oralscan.runtime.policy import Policy
from oralscan.runtime.runtime_config import load_runtime_config
from oralscan.runtime.service import RuntimeService
from oralscan.runtime.state_machine import ScanState

Q0 = np.array([0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398])


class _ZeroPolicy(Policy):
    """Not asked (no perception worker runs): zero action."""

    def reset(self) -> None:
        """Nothing to forget."""

    def act(self, memory: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        return np.zeros(OBS_SPEC.action_dim)


def _received(key: str, typename: str, msg) -> bus.Received:
    return bus.Received(key, typename, protocol.encode(typename, msg), typename, time.time_ns(),
                        recv_mono_ns=time.monotonic_ns())


def _summary(values_ms: list[float]) -> str:
    a = np.asarray(values_ms)
    return (f"median {np.median(a):7.3f}  p95 {np.percentile(a, 95):7.3f}  p99 {np.percentile(a, 99):7.3f}  "
            f"max {a.max():7.3f} ms  (n = {a.size})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=2000, help="scanning ticks to time (default 2000)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the targets' random steps")
    ap.add_argument("--profile", default=None, metavar="FILE",
                    help="write a cProfile (thread CPU time) of the scanning ticks to FILE")
    args = ap.parse_args(argv)
    port = free_port()
    base = load_runtime_config()
    cfg = replace(base, bus=replace(base.bus, listen=(bus.endpoint(port),), connect=()),
                  reach=replace(base.reach, enabled=False),
                  control=replace(base.control, realtime_priority=0, waypoint_timeout_s=600.0))
    keys = Keys(cfg.bus.namespace)
    rng = np.random.default_rng(args.seed)
    depth = np.full(DEPTH_SHAPE, 0.0115, np.float32)
    load0 = os.getloadavg()
    server = bus.open_session(listen=[bus.endpoint(port)])
    client = bus.open_session(connect=[bus.endpoint(port)])
    tokens = [bus.declare_alive(client, keys, n) for n in cfg.safety.staleness.required_drivers]
    svc = RuntimeService(cfg, server, _ZeroPolicy(), Kinematics())
    times: dict[str, tuple[list[float], list[float]]] = {}
    try:
        svc._open_bus()
        deadline = time.monotonic() + 10.0
        while not all(svc._watcher.alive(n) for n in cfg.safety.staleness.required_drivers):
            if time.monotonic() > deadline:
                raise RuntimeError("the stand-in drivers' liveliness never arrived")
            time.sleep(0.01)
        q, dq = Q0.copy(), np.zeros(7)
        tick = 0
        # the service's own Zenoh-callback sinks (they only hand the raw samples over)
        joint_sink = svc._sink(svc._joint_latest, svc._joint_ring, svc._joint_tick_ring)
        depth_sink = svc._sink(svc._depth_latest)

        def feed() -> None:
            """The arm's states of one 10 ms tick (2-3 at 250 Hz) and, every 5 ticks, a depth frame."""
            for _ in range(2 + (tick % 2)):
                joint_sink(_received(keys.joint_states, protocol.JOINT_STATE,
                                     protocol.joint_state(time.time_ns(), q, dq)))
            if tick % 5 == 0:
                depth_sink(_received(keys.depth, protocol.IMAGE, protocol.depth_image(time.time_ns(), depth)))
            svc._record_ring.drain()   # no recorder thread here: keep the ring from filling

        def run_tick(phase: str, profiler: cProfile.Profile | None = None) -> None:
            nonlocal q, dq, tick
            feed()
            w0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            if profiler is not None:
                profiler.enable()
            svc._tick(0)
            if profiler is not None:
                profiler.disable()
            w1, c1 = time.perf_counter_ns(), time.thread_time_ns()
            wall, cpu = times.setdefault(phase, ([], []))
            wall.append((w1 - w0) * 1e-6)
            cpu.append((c1 - c0) * 1e-6)
            last = svc.supervisor.last_command
            if last is not None:
                q, dq = np.array(last.q), np.array(last.dq)   # the arm tracks perfectly
            tick += 1

        for _ in range(50):                                   # seed the command stream, idle
            run_tick("idle")
        svc.start_scan({})
        for _ in range(200_000):
            state = svc.supervisor.scan.state
            if state is not ScanState.APPROACH:
                break
            run_tick("approach (joint move)" if svc._waypoints and svc._waypoints[0].kind == "joint"
                     else "approach (Cartesian move)")
        if svc.supervisor.scan.state is not ScanState.SCANNING:
            raise RuntimeError(f"the approach ended in {svc.supervisor.scan.state.value}, "
                               f"latched {svc.supervisor.status().latched}")
        profiler = cProfile.Profile(time.thread_time) if args.profile else None
        T_goal = svc.kin.fk(q, "tcp")
        T_start = T_goal.copy()
        for k in range(args.ticks):
            if k % 5 == 0:                                    # a 20 Hz policy's next target
                T_goal = svc.kin.fk(q, "tcp")
                T_goal[:3, 3] += rng.uniform(-0.003, 0.003, 3)
                T_goal[:3, 3] = T_start[:3, 3] + np.clip(T_goal[:3, 3] - T_start[:3, 3], -0.01, 0.01)
                T_goal[:3, :3] = T_goal[:3, :3] @ so3_exp(rng.uniform(-0.02, 0.02, 3))
                svc._target_slot.put(T_goal)
            run_tick("scanning", profiler)
        latched = svc.supervisor.status().latched
        if profiler is not None:
            profiler.dump_stats(args.profile)
    finally:
        svc._close_bus()
        for t in tokens:
            t.undeclare()
        client.close()
        server.close()
    load1 = os.getloadavg()
    print(f"control tick alone (no worker, no timer), load average {load0[0]:.2f} -> {load1[0]:.2f} "
          f"on {os.cpu_count()} CPUs; {svc._commands_sent} commands, latched: "
          f"{'none' if latched is None else latched.rule.value + ': ' + latched.detail}")
    for phase, (wall, cpu) in times.items():
        print(f"  {phase:<26} wall {_summary(wall)}")
        print(f"  {'':<26} CPU  {_summary(cpu)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
