"""The progressive curriculum (sim_twin/curriculum.py)."""

from __future__ import annotations

import pytest

from oralscan.drivers.config import ConfigError
from oralscan.sim_twin.curriculum import PAPER_STAGES, Curriculum, CurriculumConfig, CurriculumStage


def test_schedule_is_the_papers_table():
    assert len(PAPER_STAGES) == 11
    s0, s4, s10 = PAPER_STAGES[0], PAPER_STAGES[4], PAPER_STAGES[10]
    assert (s0.tau_global, s0.tau_teeth, s0.tau_min, s0.rho, s0.window, s0.refine_steps) == (0.75, 0.75, 0.0, 0.28, 120, 0)
    assert (s4.tau_global, s4.tau_teeth, s4.tau_min, s4.rho, s4.window, s4.refine_steps) == (0.90, 0.92, 0.63, 0.54, 260, 15)
    assert (s10.tau_global, s10.tau_teeth, s10.tau_min, s10.rho, s10.window, s10.refine_steps) == (0.93, 0.95, 0.88, 0.86, 660, 20)
    for a, b in zip(PAPER_STAGES[:-1], PAPER_STAGES[1:]):
        assert b.tau_global >= a.tau_global and b.tau_teeth >= a.tau_teeth and b.tau_min >= a.tau_min
        assert b.rho > a.rho and b.window > a.window


def test_success_condition_per_stage():
    c = Curriculum()
    assert c.satisfied(0.75, 0.75, 0.0)            # stage 0: no per-tooth minimum
    assert not c.satisfied(0.749, 0.9, 0.9)
    assert not c.satisfied(0.9, 0.749, 0.9)
    c1 = Curriculum(CurriculumConfig(start_stage=1))
    assert not c1.satisfied(0.8, 0.8, 0.29)        # stage 1: min per-tooth 30 %
    assert c1.satisfied(0.78, 0.80, 0.30)


def test_advance_needs_a_full_window_at_the_rate():
    stages = (CurriculumStage(0.5, 0.5, 0.0, 0.5, 4, 0), CurriculumStage(0.6, 0.6, 0.1, 0.75, 4, 2),
              CurriculumStage(0.7, 0.7, 0.2, 0.9, 2, 3))
    c = Curriculum(stages=stages)
    assert not c.record(True) and not c.record(True) and not c.record(True)   # window not full
    assert c.record(False)                      # 3 / 4 = 0.75 ≥ 0.5 → stage 1
    assert c.stage == 1 and c.success_rate == 0.0
    for ok in (True, True, False, False):       # 0.5 < 0.75
        assert not c.record(ok)
    assert c.record(True) is False              # window slides: T F F T = 0.5
    c.record(True)                              # F F T T
    assert c.stage == 1
    c.record(True)                              # F T T T = 0.75 → stage 2
    assert c.stage == 2
    for _ in range(10):                         # the last stage never advances
        assert not c.record(True)
    assert c.stage == 2 and c.episodes == 4 + 7 + 10


def test_disabled_uses_the_last_stage_and_state_round_trips():
    off = Curriculum(CurriculumConfig(enabled=False))
    assert off.stage == 10 and not off.satisfied(0.92, 0.99, 0.99) and off.satisfied(0.93, 0.95, 0.88)
    for _ in range(700):
        off.record(True)
    assert off.stage == 10
    c = Curriculum()
    for ok in (True, False, True):
        c.record(ok)
    d = Curriculum()
    d.load_state_dict(c.state_dict())
    assert d.state_dict() == c.state_dict() and d.success_rate == pytest.approx(2 / 3)
    with pytest.raises(ConfigError):
        d.load_state_dict({"stage": 11, "window": [], "episodes": 0})
    with pytest.raises(ConfigError):
        Curriculum(stages=())
