"""The host's own timer jitter: a bare 100 Hz sleeper, nothing else (a small cyclictest).

    .venv/bin/python benchmarks/host_jitter.py --duration 60                 # normal scheduling
    .venv/bin/python benchmarks/host_jitter.py --duration 60 --priority 20   # SCHED_FIFO 20

One thread sleeps to absolute deadlines every ``--period`` and records how late it woke
(wake-up − deadline). No Python work happens between wake-ups, so what this measures is the
floor that the operating system (and, on a virtual machine, the hypervisor) sets for any periodic
loop on this host: the runtime's control tick cannot be more punctual than this.
``bench_service.py`` runs it beside the service while the scan runs, so the two can be read
side by side. Prints median, p95, p99, max lateness (ms) and the count of wake-ups later than
2 ms; ``--json`` prints the same as one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from oralscan.runtime.ticker import percentile_summary, set_realtime_priority


def measure(duration_s: float, period_s: float = 0.01, priority: int = 0) -> dict[str, object]:
    """Sleep to absolute deadlines every ``period_s`` for ``duration_s``; lateness statistics.

    Returns ``{"lateness": percentile_summary (ms), "late_over_2ms": int, "wakeups": int,
    "priority_error": str | None}``.
    """
    error = set_realtime_priority(priority)
    period = int(period_s * 1e9)
    deadline = time.monotonic_ns() + period
    end = deadline + int(duration_s * 1e9)
    late = []
    while deadline < end:
        wait = deadline - time.monotonic_ns()
        if wait > 0:
            time.sleep(wait * 1e-9)
        late.append((time.monotonic_ns() - deadline) * 1e-9)
        deadline += period
    lateness = np.asarray(late)
    return {"lateness": percentile_summary(lateness), "late_over_2ms": int((lateness > 2e-3).sum()),
            "wakeups": int(lateness.size), "priority_error": error}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds to measure (default 60)")
    ap.add_argument("--period", type=float, default=0.01, help="wake-up period, s (default 0.01)")
    ap.add_argument("--priority", type=int, default=0, help="SCHED_FIFO priority (0: normal)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    r = measure(args.duration, args.period, args.priority)
    if args.json:
        print(json.dumps(r))
        return 0
    d = r["lateness"]
    print(f"host timer, {1 / args.period:.0f} Hz bare sleeper, {args.duration:.0f} s, "
          f"{'SCHED_FIFO ' + str(args.priority) if args.priority else 'normal scheduling'}"
          f"{' (refused: ' + r['priority_error'] + ')' if r['priority_error'] else ''}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print(f"  wake-up lateness  median {d['p50_ms']:.3f}  p95 {d['p95_ms']:.3f}  p99 {d['p99_ms']:.3f}  "
          f"max {d['max_ms']:.3f} ms; later than 2 ms: {r['late_over_2ms']} of {r['wakeups']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
