"""Periodic ticks for the asyncio control loop, released by a timer thread.

``asyncio.sleep`` on this class of machine wakes 1.2 ms late at the median and 3 ms at p99 (the
selector rounds timeouts up to whole milliseconds). A dedicated thread that sleeps to an absolute
deadline and then hands the tick to the loop with ``call_soon_threadsafe`` arrives within a few
hundred microseconds. :class:`Ticker` does that, and :class:`TickStats` measures how late each
tick ran (release → callback start) and how long the callback took.

Ticks never queue up: if the loop is still busy with tick k when tick k+1 is due, tick k+1 is
counted as an overrun and skipped, so a stall never turns into a burst of catch-up commands.

Where a late tick lost its time is measured in two parts: *wake* (the timer thread woke this long
after the deadline: the OS did not schedule it) and *hand-over* (the loop started the callback
this long after the timer thread woke: the GIL or the loop thread was busy elsewhere).
:func:`set_realtime_priority` puts a thread under ``SCHED_FIFO`` so that the OS part vanishes on
a busy host.
"""

from __future__ import annotations

import asyncio
import os
import threading
import time
from collections.abc import Callable

import numpy as np

__all__ = ["SampleWindow", "Ticker", "TickStats", "percentile_summary", "set_realtime_priority"]


def set_realtime_priority(priority: int) -> str | None:
    """Run the *calling thread* under ``SCHED_FIFO`` at ``priority`` (1–99; 0 leaves it alone).

    Returns None on success (or for 0), else why it could not (no CAP_SYS_NICE / rtprio limit,
    not Linux); the caller decides whether that matters.
    """
    if priority == 0:
        return None
    try:  # on Linux pid 0 is the calling thread
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (OSError, AttributeError) as exc:
        return f"SCHED_FIFO priority {priority} refused: {exc}"
    return None


class SampleWindow:
    """The most recent ``size`` samples of one float quantity, in memory allocated up front.

    A ``deque(maxlen=...)`` of Python floats grows by about 32 bytes a sample until it is full;
    at 100 Hz a 200,000-sample window takes 33 minutes to fill, which reads as a leak in a soak.
    This ring is one float64 array, written (so its pages are resident) when it is made: the
    process's memory is the same after one tick and after a week.

    Args:
        size: number of samples kept (≥ 1).
    """

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"SampleWindow size must be >= 1, got {size!r}")
        self._buf = np.full(int(size), np.nan)  # written now: resident from the start
        self._next = 0                          # total samples ever appended

    def append(self, value: float) -> None:
        self._buf[self._next % self._buf.size] = value
        self._next += 1

    def __len__(self) -> int:
        return min(self._next, self._buf.size)

    def values(self) -> np.ndarray:
        """(len(self),) the kept samples, oldest first (a copy)."""
        n, size = self._next, self._buf.size
        if n <= size:
            return self._buf[:n].copy()
        i = n % size
        return np.concatenate((self._buf[i:], self._buf[:i]))


def percentile_summary(values_s: list[float] | np.ndarray | SampleWindow) -> dict[str, float]:
    """Median, p95, p99 and max of a list of durations, in milliseconds (NaN when empty)."""
    if isinstance(values_s, SampleWindow):
        values_s = values_s.values()
    v = np.asarray(values_s, dtype=float) * 1e3
    if v.size == 0:
        return {"n": 0, "p50_ms": float("nan"), "p95_ms": float("nan"), "p99_ms": float("nan"),
                "max_ms": float("nan")}
    return {"n": int(v.size), "p50_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95)),
            "p99_ms": float(np.percentile(v, 99)), "max_ms": float(v.max())}


class TickStats:
    """Per-tick timing of one periodic loop, over the most recent ``window`` ticks.

    lateness_s: callback start − scheduled deadline, s. wake_s: timer-thread wake-up −
    deadline, s (the OS's share of the lateness). duration_s: callback run time (wall), s.
    cpu_s: the callback's CPU time on its thread (``time.thread_time``), s: duration minus the
    time it waited for the GIL or for a core.
    ticks / overruns / late_over_2ms: totals since start (ints, never reset); overruns are
    ticks skipped because the previous one was still running. The percentile windows (default
    200,000 ticks = 33 min at 100 Hz) are :class:`SampleWindow` rings allocated up front, so a
    service that runs for days holds constant memory.
    """

    def __init__(self, period_s: float, window: int = 200_000) -> None:
        self.period_s = period_s
        self.lateness_s = SampleWindow(window)
        self.wake_s = SampleWindow(window)
        self.duration_s = SampleWindow(window)
        self.cpu_s = SampleWindow(window)
        self.ticks = 0
        self.overruns = 0
        self.late_over_2ms = 0

    def add(self, lateness: float, duration: float, wake: float = 0.0, cpu: float | None = None) -> None:
        self.ticks += 1
        self.late_over_2ms += lateness > 2e-3
        self.lateness_s.append(lateness)
        self.duration_s.append(duration)
        self.wake_s.append(wake)
        if cpu is not None:
            self.cpu_s.append(cpu)

    def summary(self) -> dict[str, object]:
        """Lateness (total and its wake-up part), duration percentiles (ms), overruns, ticks later
        than 2 ms, and the period between successive tick starts (jitter around period_ms)."""
        late = self.lateness_s.values()
        return {
            "period_ms": self.period_s * 1e3,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "late_over_2ms": int(self.late_over_2ms),
            "lateness": percentile_summary(late),
            "wake": percentile_summary(self.wake_s),
            "duration": percentile_summary(self.duration_s),
            "cpu": percentile_summary(self.cpu_s),
            "jitter": percentile_summary(np.abs(np.diff(late)) if late.size > 1 else []),
        }


class Ticker:
    """Calls ``callback(deadline_ns)`` on ``loop`` every ``period_s``, from a timer thread.

    Args:
        loop: the running asyncio loop the callback must run on.
        period_s: tick period, s (0.01 for the 100 Hz control loop).
        callback: a plain (non-async) function; it must return quickly.
        name: thread name, for debugging.
        priority: SCHED_FIFO priority of the timer thread (0: normal scheduling); if the OS
            refuses, the reason is kept in :attr:`priority_error` and the ticker runs normally.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, period_s: float,
                 callback: Callable[[int], None], name: str = "ticker", priority: int = 0) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self._loop = loop
        self._period_ns = int(round(period_s * 1e9))
        self._callback: Callable[[int], None] | None = callback
        self._stop = threading.Event()
        self._busy = threading.Event()
        self.stats = TickStats(period_s)
        self._priority = int(priority)
        self.priority_error: str | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Stop ticking and let go of the callback (a bound method would otherwise keep its
        object alive in a reference cycle until the interpreter's last collection)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=1.0)
        self._callback = None

    def _run(self) -> None:
        self.priority_error = set_realtime_priority(self._priority)
        next_ns = time.monotonic_ns() + self._period_ns
        while not self._stop.is_set():
            delay = (next_ns - time.monotonic_ns()) / 1e9
            if delay > 0:
                time.sleep(delay)
            if self._stop.is_set():
                break
            if self._busy.is_set():
                self.stats.overruns += 1
            else:
                self._busy.set()
                try:
                    self._loop.call_soon_threadsafe(self._fire, next_ns, time.monotonic_ns())
                except RuntimeError:  # loop closed while we slept
                    break
            next_ns += self._period_ns
            now = time.monotonic_ns()
            if now > next_ns + self._period_ns:  # fell far behind: resynchronise, never burst
                missed = (now - next_ns) // self._period_ns
                self.stats.overruns += int(missed)
                next_ns += int(missed) * self._period_ns

    def _fire(self, deadline_ns: int, woke_ns: int) -> None:
        callback = self._callback
        if callback is None:  # stopped while this tick was queued on the loop
            self._busy.clear()
            return
        start, cpu0 = time.monotonic_ns(), time.thread_time_ns()
        try:
            callback(deadline_ns)
        finally:
            end, cpu1 = time.monotonic_ns(), time.thread_time_ns()
            self.stats.add((start - deadline_ns) / 1e9, (end - start) / 1e9, (woke_ns - deadline_ns) / 1e9,
                           (cpu1 - cpu0) / 1e9)
            self._busy.clear()
