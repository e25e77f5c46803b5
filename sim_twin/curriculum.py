"""The progressive curriculum (appendix table "Progressive curriculum schedule").

At stage s an episode's success is *latched* the first time global coverage c̄_t ≥ τ_g,
tooth-surface coverage c_teeth ≥ τ_t and the minimum per-tooth coverage min_k c_k ≥ τ_min all
hold (τ_min = 0 where the table has a dash: no per-tooth constraint). After the latch the episode
goes on for the stage's refinement steps, then ends as a success. The stage advances when the
success rate over the last N_s finished episodes (a full window of N_s) reaches ρ_s; the window
starts empty at every stage. The last stage never advances.

With ``enabled = false`` (the "w/o Curriculum" ablation) the last stage's criteria apply from
the start.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from oralscan.drivers.config import ConfigError, param

__all__ = ["CurriculumStage", "PAPER_STAGES", "CurriculumConfig", "Curriculum"]


@dataclass(frozen=True)
class CurriculumStage:
    """One stage: thresholds as fractions in [0, 1]."""

    tau_global: float
    tau_teeth: float
    tau_min: float
    rho: float
    window: int
    refine_steps: int


PAPER_STAGES: tuple[CurriculumStage, ...] = (
    CurriculumStage(0.750, 0.750, 0.00, 0.28, 120, 0),
    CurriculumStage(0.780, 0.800, 0.30, 0.36, 150, 0),
    CurriculumStage(0.840, 0.860, 0.45, 0.44, 180, 0),
    CurriculumStage(0.880, 0.900, 0.55, 0.52, 220, 0),
    CurriculumStage(0.900, 0.920, 0.63, 0.54, 260, 15),
    CurriculumStage(0.900, 0.920, 0.68, 0.60, 300, 15),
    CurriculumStage(0.910, 0.930, 0.72, 0.71, 380, 15),
    CurriculumStage(0.915, 0.935, 0.76, 0.75, 430, 15),
    CurriculumStage(0.920, 0.940, 0.80, 0.79, 500, 20),
    CurriculumStage(0.925, 0.945, 0.84, 0.83, 580, 20),
    CurriculumStage(0.930, 0.950, 0.88, 0.86, 660, 20),
)
"""The paper's 11 stages (thresholds in the table are percent)."""


@dataclass(frozen=True)
class CurriculumConfig:
    """Curriculum switches (the schedule itself is :data:`PAPER_STAGES`)."""

    enabled: bool = param(True, doc="progressive curriculum on; off = the last stage from the start (ablation)")
    start_stage: int = param(0, lo=0, hi=len(PAPER_STAGES) - 1, doc="stage to start at (resume / tests)")


class Curriculum:
    """Stage, rolling success window and advance rule (module docstring).

    Args:
        cfg: switches.
        stages: the schedule (default the paper's).
    """

    def __init__(self, cfg: CurriculumConfig = CurriculumConfig(),
                 stages: tuple[CurriculumStage, ...] = PAPER_STAGES) -> None:
        if not stages:
            raise ConfigError("a curriculum needs at least one stage")
        self.cfg = cfg
        self.stages = tuple(stages)
        if not cfg.enabled:
            self.stage = len(self.stages) - 1
        elif cfg.start_stage >= len(self.stages):
            raise ConfigError(f"start_stage = {cfg.start_stage} but the schedule has {len(self.stages)} stages")
        else:
            self.stage = cfg.start_stage
        self._window: deque[bool] = deque(maxlen=self.current.window)
        self.episodes = 0
        """Episodes recorded over all stages."""

    @property
    def current(self) -> CurriculumStage:
        """The current stage's parameters."""
        return self.stages[self.stage]

    @property
    def success_rate(self) -> float:
        """Success rate over the current window (0 while empty)."""
        return sum(self._window) / len(self._window) if self._window else 0.0

    def satisfied(self, c_bar: float, c_teeth: float, min_tooth: float) -> bool:
        """True when the current stage's success condition holds."""
        s = self.current
        return c_bar >= s.tau_global and c_teeth >= s.tau_teeth and min_tooth >= s.tau_min

    def record(self, success: bool) -> bool:
        """Record a finished episode; returns True when this advanced the stage."""
        self.episodes += 1
        self._window.append(bool(success))
        s = self.current
        if (self.cfg.enabled and self.stage < len(self.stages) - 1 and len(self._window) == s.window
                and self.success_rate >= s.rho):
            self.stage += 1
            self._window = deque(maxlen=self.current.window)
            return True
        return False

    def state_dict(self) -> dict:
        """JSON-serialisable state (for resume)."""
        return {"stage": self.stage, "window": [bool(w) for w in self._window], "episodes": self.episodes}

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict` output."""
        stage = int(state["stage"])
        if not 0 <= stage < len(self.stages):
            raise ConfigError(f"curriculum state stage {stage} outside 0..{len(self.stages) - 1}")
        self.stage = stage
        self._window = deque((bool(w) for w in state["window"]), maxlen=self.current.window)
        self.episodes = int(state["episodes"])
