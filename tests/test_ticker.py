"""The control loop's timing statistics: bounded windows allocated up front, right percentiles."""

from __future__ import annotations

import numpy as np
import pytest

from oralscan.runtime.ticker import SampleWindow, TickStats, percentile_summary


def test_sample_window_keeps_the_newest_samples_oldest_first():
    w = SampleWindow(4)
    assert len(w) == 0 and w.values().size == 0
    for x in range(3):
        w.append(float(x))
    np.testing.assert_array_equal(w.values(), [0.0, 1.0, 2.0])
    for x in range(3, 10):
        w.append(float(x))
    assert len(w) == 4
    np.testing.assert_array_equal(w.values(), [6.0, 7.0, 8.0, 9.0])


def test_sample_window_memory_is_allocated_when_made():
    w = SampleWindow(1000)
    buf = w._buf
    for x in range(5000):
        w.append(float(x))
    assert w._buf is buf and buf.nbytes == 8000  # never reallocated, never grows


def test_sample_window_refuses_an_empty_size():
    with pytest.raises(ValueError, match="size must be >= 1, got 0"):
        SampleWindow(0)


def test_tick_stats_summary_over_its_window():
    stats = TickStats(0.01, window=100)
    for k in range(250):
        stats.add(lateness=k * 1e-4, duration=1e-3)
    s = stats.summary()
    assert s["ticks"] == 250 and s["late_over_2ms"] == 250 - 21  # 0 … 2.0 ms are not late
    assert s["lateness"]["n"] == 100
    assert s["lateness"]["p50_ms"] == pytest.approx(np.median(np.arange(150, 250) * 0.1))
    assert s["jitter"]["max_ms"] == pytest.approx(0.1)
    assert percentile_summary(SampleWindow(3))["n"] == 0
