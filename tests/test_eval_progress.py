"""``oralscan-eval`` progress moves with every decision step, also from its Ray worker actors.

Asserts the order and number of the reports, never their timing.
"""

from __future__ import annotations

import io

import pytest

from oralscan.policy_models import eval as ev


class Recorder(ev.EvalProgress):
    """An EvalProgress that also keeps every call, in arrival order."""

    def __init__(self, total: int, horizon: int) -> None:
        self.calls: list[tuple] = []
        super().__init__(total, horizon, stream=io.StringIO(), min_interval_s=0.0)   # a line per report

    def on_step(self, index, step, horizon, c_bar):
        self.calls.append(("step", index, step))
        super().on_step(index, step, horizon, c_bar)

    def on_episode(self, index, note):
        self.calls.append(("episode", index))
        super().on_episode(index, note)


def _settings(episodes: int, horizon: int) -> ev.EvalSettings:
    return ev.EvalSettings(horizon=horizon, tau_cov=0.0005, jaws="held-out", arch="lower", episodes=episodes,
                           seed=0, mujoco=False, reference_spacing=0.002)


def _check(rec: Recorder, report: dict, tasks: int) -> None:
    steps = {r["episode"]: r["executed_steps"] for r in report["episodes"]}
    assert len(steps) == tasks
    for index in range(tasks):
        mine = [c for c in rec.calls if c[1] == index]
        # every decision step, in order, then the episode
        assert mine == [("step", index, s) for s in range(1, steps[index] + 1)] + [("episode", index)]
    assert rec.done == tasks
    lines = rec.stream.getvalue().splitlines()
    assert len(lines) == 1 + len(rec.calls)                    # the opening line, then one per report
    assert f"{tasks}/{tasks} episodes" in lines[-1]
    assert any("step 1/" in line for line in lines[1:])


def test_progress_reports_every_decision_step(tmp_path):
    rec = Recorder(1, 4)
    report = ev.evaluate(["nbv-frontier"], _settings(1, 4), tmp_path, jobs=1, progress=rec)
    _check(rec, report, 1)


@pytest.mark.slow
def test_progress_reports_every_step_from_ray_workers(tmp_path):
    rec = Recorder(2, 4)
    report = ev.evaluate(["nbv-frontier"], _settings(2, 4), tmp_path, jobs=2, progress=rec)
    _check(rec, report, 2)
