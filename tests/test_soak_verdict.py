"""The soak's memory verdict (benchmarks/soak.py): judged on the RSS floor, not the scatter."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np


def _soak():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "soak.py"
    spec = importlib.util.spec_from_file_location("soak_under_test", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _samples(floor_rate_mb_h: float, scatter_mb: float, restarts_at_s: float | None = None) -> list[dict]:
    rng = np.random.default_rng(0)
    out = []
    for t in np.arange(15.0, 1800.0 + 1, 15.0):
        restarts = int(restarts_at_s is not None and t >= restarts_at_s)
        floor = 340.0 + floor_rate_mb_h * t / 3600.0
        twin = floor + (30.0 if restarts else 0.0)               # a fresh twin process sits higher
        out.append({"t_s": float(t), "twin_restarts": restarts,
                    "rss_mb": {"runtime": floor + rng.uniform(0, scatter_mb), "twin": twin + rng.uniform(0, scatter_mb)},
                    "rss_floor_mb": {"runtime": floor, "twin": twin}})
    return out


def test_a_scattering_rss_over_a_flat_floor_is_no_growth():
    soak = _soak()
    v = soak._verdict(_samples(0.0, 60.0))
    for name in ("runtime", "twin"):
        assert v[name]["growth"] == "no growth"
        assert abs(v[name]["floor_slope_mb_per_h"]) < 1e-9


def test_a_rising_floor_grows_and_a_restarted_twin_shares_one_slope():
    soak = _soak()
    v = soak._verdict(_samples(8.0, 0.0, restarts_at_s=900.0))
    assert v["runtime"]["growth"] == "GROWS"
    np.testing.assert_allclose(v["runtime"]["floor_slope_mb_per_h"], 8.0, rtol=1e-9)
    assert v["twin"]["processes"] == 2                     # the 30 MB jump of the restart is not growth
    np.testing.assert_allclose(v["twin"]["floor_slope_mb_per_h"], 8.0, rtol=1e-9)
    assert soak._verdict(_samples(4.0, 0.0))["runtime"]["growth"] == "no growth"   # goal: ≤ 5 MB/h
