"""The paper's training reward (appendix "Reward Function"), every term separately.

r_t = r_cov + r_eq + r_safe + r_eff, with the appendix's parameter table as the defaults
(:class:`RewardConfig`). Per decision t the terms are (names as logged, one float each):

coverage group (``r_cov``)
    ``coverage_progress`` λ_cov·Δc̄_t; ``stagnation`` −λ_cov·β_stag when Δc̄_t ≤ 0;
    ``tooth_hit`` λ_tooth·β_hit per tooth first hit (c_k > 0); ``tooth_milestone``
    λ_tooth·β_mile per tooth and milestone m ∈ M first reached (c_k ≥ m); ``global_completion``
    λ_global once, when c̄_t first reaches the curriculum stage's global threshold τ_g.
equity group (``r_eq``)
    ``focus`` λ_focus·[S_t − S_{t−1}]₊, S = α·L + (1−α)·mean_k c_k, L the mean of the
    K_tail = max(1, ⌈q_tail·K⌉) lowest c_k; ``frontier`` λ_frontier·min([d_{t−1} − d_t]₊ / s,
    cap), d the scanpoint's distance to the active tooth's coverage frontier (the same frontier
    measured from the previous and the current scanpoint); ``region`` λ_region·[U_t − U_{t−1}]₊
    on the active tooth, U = w_low·Quantile_q(u_j) + w_mean·mean_j u_j over its local regions;
    ``departure`` −λ_depart·β_depart per tooth left (d_k ≥ d_leave) after being approached
    (d_k ≤ d_approach at some step) while c_k < τ_depart, at most once per tooth;
    ``side_buccal`` / ``side_lingual`` λ·[μ_t − μ_{t−1}]₊, μ = min_k of the side coverage.
safety group (``r_safe``)
    ``near`` −λ_near·β_near·clip((d_t − d_start)/(d_full − d_start), 0, 1), d_t the distance to
    the nearest tooth surface; ``out`` −λ_out·β_out when ‖x_t − x_centre‖ > d_out;
    ``early_exit`` (not in the paper, see below) on the decision that ends the episode early.

Early exit. With the paper's terms alone, leaving pays: a scan that drives away ends on "far"
after a few decisions with one ``out`` penalty (returns −44 to −99 measured), while staying
collects ``stagnation`` (−2 per decision without progress), ``step`` and ``near`` for the rest of
the horizon (−270 to −420 for every non-expert behaviour). So an early termination (``far``) is
charged, for every decision it skips up to the horizon, the most that staying could have lost on
that decision: λ_cov·β_stag + λ_near·β_near + λ_step·m/T (:meth:`RewardFunction.exit_charge`).
Leaving then never beats holding still, whatever the jaw; scanning beats both.
efficiency group (``r_eff``)
    ``motion`` −λ_motion·‖x_t − x_{t−1}‖ (m); ``step`` −λ_step·n_t / T.

Conventions (the appendix's): per-tooth coverage c_k for milestones, focus, departure and the
curriculum is each tooth *with its adjacent gum* (``CoverageTracker.tooth_gum_coverage``); the
active tooth is the tooth whose surface is nearest to the scanpoint; local regions and sides
with fewer than ``min_region_samples`` (8) reference samples are NaN in the tracker and ignored
here. The scanpoint x_t is the TCP (the scanner's working point), in world, m.

:func:`snapshot` reads everything a step needs from a :class:`CoverageTracker`; the terms
themselves (:class:`RewardFunction`) take a plain :class:`CoverageSnapshot`, so tests build
cases by hand.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from oralscan.drivers.config import ConfigError, param
from oralscan.sim_twin.coverage import CoverageTracker

__all__ = ["RewardConfig", "CoverageSnapshot", "RewardFunction", "snapshot", "TERM_GROUPS", "TERMS",
           "tooth_distances"]

TERM_GROUPS: dict[str, tuple[str, ...]] = {
    "coverage": ("coverage_progress", "stagnation", "tooth_hit", "tooth_milestone", "global_completion"),
    "equity": ("focus", "frontier", "region", "departure", "side_buccal", "side_lingual"),
    "safety": ("near", "out", "early_exit"),
    "efficiency": ("motion", "step"),
}
"""The reward groups of the paper and their terms (the ablation switches act on groups)."""

TERMS: tuple[str, ...] = tuple(t for g in TERM_GROUPS.values() for t in g)


@dataclass(frozen=True)
class RewardConfig:
    """Reward parameters (defaults: the appendix's table) and the group ablation switches."""

    # coverage
    lambda_cov: float = param(40.0, lo=0.0, hi=1e4, doc="coverage progress coefficient λ_cov")
    beta_stag: float = param(0.05, lo=0.0, hi=10.0, doc="stagnation offset β_stag (applied when Δc̄ ≤ 0)")
    lambda_tooth: float = param(1.0, lo=0.0, hi=1e4, doc="per-tooth bonus coefficient λ_tooth")
    beta_hit: float = param(0.05, lo=0.0, hi=100.0, doc="first-hit bonus β_hit per tooth")
    beta_mile: float = param(0.25, lo=0.0, hi=100.0, doc="milestone bonus β_mile per tooth and milestone")
    milestones: tuple[float, ...] = param((0.2, 0.4, 0.6, 0.8, 0.9, 0.95, 0.98, 1.0), lo=0.0, hi=1.0,
                                          doc="per-tooth coverage milestones M")
    lambda_global: float = param(10.0, lo=0.0, hi=1e4, doc="global completion bonus λ_global (once per episode)")
    # equity
    lambda_focus: float = param(12.0, lo=0.0, hi=1e4, doc="tooth-focused coefficient λ_focus")
    tail_fraction: float = param(0.10, lo=0.0, hi=1.0, doc="lower-tail fraction q_tail of the teeth")
    focus_w_tail: float = param(0.65, lo=0.0, hi=1.0, doc="lower-tail score weight α")
    focus_w_mean: float = param(0.35, lo=0.0, hi=1.0, doc="mean score weight 1 − α")
    lambda_frontier: float = param(0.5, lo=0.0, hi=1e4, doc="frontier coefficient λ_frontier")
    frontier_scale: float = param(0.01, lo=1e-5, hi=1.0, unit="m", doc="frontier distance scale s_frontier")
    frontier_cap: float = param(1.0, lo=0.0, hi=100.0, doc="frontier reward cap r_max (before λ)")
    lambda_region: float = param(2.0, lo=0.0, hi=1e4, doc="regional coefficient λ_region")
    region_percentile: float = param(0.20, lo=0.0, hi=1.0, doc="low percentile q_region of the local-region coverages")
    region_w_low: float = param(0.75, lo=0.0, hi=1.0, doc="weight of the low percentile in U")
    region_w_mean: float = param(0.25, lo=0.0, hi=1.0, doc="weight of the mean in U")
    lambda_depart: float = param(1.0, lo=0.0, hi=1e4, doc="departure coefficient λ_depart")
    beta_depart: float = param(0.25, lo=0.0, hi=100.0, doc="raw departure penalty β_depart")
    tau_depart: float = param(0.70, lo=0.0, hi=1.0, doc="undercoverage threshold τ_depart")
    d_approach: float = param(0.022, lo=0.0, hi=1.0, unit="m", doc="a tooth is approached within this distance")
    d_leave: float = param(0.035, lo=0.0, hi=1.0, unit="m", doc="a tooth is left beyond this distance")
    lambda_buccal: float = param(8.0, lo=0.0, hi=1e4, doc="buccal side-progress coefficient")
    lambda_lingual: float = param(8.0, lo=0.0, hi=1e4, doc="lingual side-progress coefficient")
    # safety
    lambda_near: float = param(1.5, lo=0.0, hi=1e4, doc="nearest-distance coefficient λ_near")
    beta_near: float = param(2.0, lo=0.0, hi=1e4, doc="raw working-distance penalty β_near")
    d_near_start: float = param(0.022, lo=0.0, hi=1.0, unit="m", doc="working-distance penalty starts here")
    d_near_full: float = param(0.050, lo=0.0, hi=1.0, unit="m", doc="full working-distance penalty from here")
    lambda_out: float = param(1.0, lo=0.0, hi=1e4, doc="scanpoint-out coefficient λ_out")
    beta_out: float = param(50.0, lo=0.0, hi=1e5, doc="raw scanpoint-out penalty β_out")
    d_out: float = param(0.08, lo=0.0, hi=1.0, unit="m", doc="scanpoint-out radius about the dental centre")
    exit_charge: bool = param(True, doc="charge an early (far) termination the most staying could lose on "
                                        "each skipped decision (off: the paper's terms only)")
    # efficiency
    lambda_motion: float = param(0.1, lo=0.0, hi=1e4, unit="1/m", doc="motion coefficient λ_motion")
    lambda_step: float = param(0.4, lo=0.0, hi=1e4, doc="step coefficient λ_step")
    # ablation switches
    coverage: bool = param(True, doc="coverage group on (off: its terms are 0)")
    equity: bool = param(True, doc="tooth-wise equity group on")
    safety: bool = param(True, doc="safety group on")
    efficiency: bool = param(True, doc="efficiency group on")

    def __post_init__(self) -> None:
        if self.d_near_full <= self.d_near_start:
            raise ConfigError(f"d_near_full = {self.d_near_full} must exceed d_near_start = {self.d_near_start}")
        if self.d_leave < self.d_approach:
            raise ConfigError(f"d_leave = {self.d_leave} must be >= d_approach = {self.d_approach}")
        if list(self.milestones) != sorted(self.milestones):
            raise ConfigError(f"milestones {self.milestones} must be increasing")

    def group_on(self, group: str) -> bool:
        """Whether reward group ``group`` (a key of :data:`TERM_GROUPS`) is switched on."""
        if group not in TERM_GROUPS:
            raise ValueError(f"unknown reward group {group!r}; groups: {', '.join(TERM_GROUPS)}")
        return bool(getattr(self, group))


@dataclass(frozen=True)
class CoverageSnapshot:
    """What one decision's reward needs, K teeth, J local regions (fractions in [0, 1]).

    Attributes:
        c_bar: global coverage c̄_t.
        tooth_cov: (K,) c_k, each tooth with its adjacent gum.
        region_cov: (K, J) local-region coverage, NaN = too few samples.
        buccal, lingual: (K,) side coverage, NaN = too few samples.
        tooth_dist: (K,) m, scanpoint → nearest surface sample of each tooth.
        frontier_prev, frontier_now: m, previous / current scanpoint → the active tooth's
            current frontier (NaN when the active tooth has nothing left to cover).
    """

    c_bar: float
    tooth_cov: np.ndarray
    region_cov: np.ndarray
    buccal: np.ndarray
    lingual: np.ndarray
    tooth_dist: np.ndarray
    frontier_prev: float
    frontier_now: float

    @property
    def active(self) -> int:
        """Index of the active tooth (nearest surface)."""
        return int(np.argmin(self.tooth_dist))


_TOOTH_TREES: "weakref.WeakKeyDictionary[object, list[o3d.geometry.KDTreeFlann | None]]" = \
    weakref.WeakKeyDictionary()
"""Per reference surface: one k-d tree over each tooth's surface samples (None: no samples)."""


def _tooth_trees(ref) -> list[o3d.geometry.KDTreeFlann | None]:
    trees = _TOOTH_TREES.get(ref)
    if trees is None:
        trees = []
        for k in range(ref.num_teeth):
            pts = ref.points[(ref.tooth_index == k) & ~ref.is_gum]
            trees.append(o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
                         if len(pts) else None)
        _TOOTH_TREES[ref] = trees
    return trees


def tooth_distances(tracker: CoverageTracker, x: np.ndarray) -> np.ndarray:
    """(K,) m distance from ``x`` (3,) to each tooth's surface samples (gum excluded; inf for a
    tooth with none). Exact nearest-sample distances, from a k-d tree per tooth."""
    q = np.asarray(x, dtype=np.float64).reshape(3)
    out = np.full(tracker.reference.num_teeth, np.inf)
    for k, tree in enumerate(_tooth_trees(tracker.reference)):
        if tree is not None:
            out[k] = math.sqrt(tree.search_knn_vector_3d(q, 1)[2][0])
    return out


def snapshot(tracker: CoverageTracker, x_prev: np.ndarray, x_now: np.ndarray) -> CoverageSnapshot:
    """The :class:`CoverageSnapshot` after the tracker's latest update.

    The active tooth's frontier is ``tracker.frontier_mask`` of that tooth; while none of the
    tooth is covered yet it is all of the tooth's uncovered samples (approaching the tooth is
    progress toward its frontier).

    Args:
        tracker: the coverage tracker (already updated with this step's points).
        x_prev, x_now: (3,) m previous and current scanpoint in world.
    """
    ref = tracker.reference
    dist = tooth_distances(tracker, x_now)
    k = int(np.argmin(dist))
    fdi = int(ref.tooth_ids[k])
    mask = tracker.frontier_mask(fdi)
    if not mask.any():
        mask = (ref.tooth == fdi) & ~np.asarray(tracker.covered)
    if mask.any():
        pts = ref.points[mask]
        f_prev = float(np.min(np.linalg.norm(pts - np.asarray(x_prev, dtype=np.float64), axis=1)))
        f_now = float(np.min(np.linalg.norm(pts - np.asarray(x_now, dtype=np.float64), axis=1)))
    else:
        f_prev = f_now = math.nan
    return CoverageSnapshot(c_bar=float(tracker.c_bar), tooth_cov=np.nan_to_num(tracker.tooth_gum_coverage),
                            region_cov=tracker.region_coverage, buccal=tracker.buccal_coverage,
                            lingual=tracker.lingual_coverage, tooth_dist=dist, frontier_prev=f_prev,
                            frontier_now=f_now)


def _nanmin(a: np.ndarray) -> float:
    a = np.asarray(a, dtype=np.float64)
    return float(np.nanmin(a)) if np.any(np.isfinite(a)) else 0.0


class RewardFunction:
    """The per-episode reward state machine (module docstring).

    Usage: :meth:`reset` with the number of teeth at the start of an episode, then one
    :meth:`step` per decision; it returns every term (dict name → float) and ``total``.
    """

    def __init__(self, cfg: RewardConfig = RewardConfig()) -> None:
        self.cfg = cfg
        self._milestones = np.asarray(cfg.milestones, dtype=np.float64)
        self.reset(0)

    def reset(self, num_teeth: int) -> None:
        """A new episode on a jaw with ``num_teeth`` teeth."""
        K, M = int(num_teeth), len(self._milestones)
        self._c_prev = 0.0
        self._hit = np.zeros(K, dtype=bool)
        self._mile = np.zeros((K, M), dtype=bool)
        self._global_done = False
        self._S_prev = 0.0
        self._region_prev: np.ndarray | None = None
        self._approached = np.zeros(K, dtype=bool)
        self._departed = np.zeros(K, dtype=bool)
        self._mu_b_prev = 0.0
        self._mu_l_prev = 0.0

    # ---------------------------------------------------------------- scores
    def focus_score(self, c: np.ndarray) -> float:
        """S = α·L + (1 − α)·mean(c): L the mean of the K_tail lowest of ``c`` (K,)."""
        cfg = self.cfg
        c = np.sort(np.asarray(c, dtype=np.float64))
        k_tail = max(1, math.ceil(cfg.tail_fraction * len(c)))
        return cfg.focus_w_tail * float(c[:k_tail].mean()) + cfg.focus_w_mean * float(c.mean())

    def region_score(self, u: np.ndarray) -> float:
        """U = w_low·Quantile_q(u) + w_mean·mean(u) over the finite entries of ``u`` (J,); 0 if none."""
        u = np.asarray(u, dtype=np.float64)
        u = u[np.isfinite(u)]
        if len(u) == 0:
            return 0.0
        return (self.cfg.region_w_low * float(np.quantile(u, self.cfg.region_percentile))
                + self.cfg.region_w_mean * float(u.mean()))

    def exit_charge(self, n: int, horizon: int) -> float:
        """The (≥ 0) charge of an episode that ends early at decision ``n`` of ``horizon``.

        Σ over the skipped decisions m = n+1 … T of the largest loss staying could take on one
        decision: stagnation λ_cov·β_stag (coverage group), the full working-distance penalty
        λ_near·β_near (safety group) and the step term λ_step·m/T (efficiency group)."""
        cfg = self.cfg
        skipped = max(0, int(horizon) - int(n))
        if not cfg.exit_charge or skipped == 0:
            return 0.0
        per_step = (cfg.lambda_cov * cfg.beta_stag if cfg.coverage else 0.0) \
            + (cfg.lambda_near * cfg.beta_near if cfg.safety else 0.0)
        steps_sum = (horizon * (horizon + 1) - n * (n + 1)) / 2.0     # Σ m for m = n+1 … T
        return per_step * skipped + (cfg.lambda_step * steps_sum / horizon if cfg.efficiency else 0.0)

    # ---------------------------------------------------------------- step
    def step(self, snap: CoverageSnapshot, x_prev: np.ndarray, x_now: np.ndarray, centre: np.ndarray,
             n: int, horizon: int, tau_global: float, early_exit: bool = False) -> dict[str, float]:
        """All terms of decision ``n`` (1-based) of ``horizon``.

        Args:
            snap: coverage after this decision's frame.
            x_prev, x_now: (3,) m previous / current scanpoint in world (equal on the first step).
            centre: (3,) m the dental target centre in world.
            n, horizon: the episode step n_t and the horizon T.
            tau_global: the curriculum stage's global-coverage threshold τ_g.
            early_exit: this decision ends the episode before the horizon with no success
                (``far``): ``early_exit`` = −:meth:`exit_charge`.

        Returns:
            {term: value} for every name in :data:`TERMS` (0 for switched-off groups) and
            ``total``, their sum.
        """
        cfg = self.cfg
        c = np.asarray(snap.tooth_cov, dtype=np.float64)
        if len(c) != len(self._hit):
            raise ValueError(f"snapshot has {len(c)} teeth, the episode was reset for {len(self._hit)}")
        r = dict.fromkeys(TERMS, 0.0)
        x_prev = np.asarray(x_prev, dtype=np.float64)
        x_now = np.asarray(x_now, dtype=np.float64)

        # coverage
        dc = snap.c_bar - self._c_prev
        r["coverage_progress"] = cfg.lambda_cov * dc
        r["stagnation"] = -cfg.lambda_cov * cfg.beta_stag if dc <= 0.0 else 0.0
        new_hit = (c > 0.0) & ~self._hit
        new_mile = (c[:, None] >= self._milestones[None, :]) & ~self._mile
        r["tooth_hit"] = cfg.lambda_tooth * cfg.beta_hit * int(new_hit.sum())
        r["tooth_milestone"] = cfg.lambda_tooth * cfg.beta_mile * int(new_mile.sum())
        if not self._global_done and snap.c_bar >= tau_global:
            r["global_completion"] = cfg.lambda_global
            self._global_done = True
        self._hit |= new_hit
        self._mile |= new_mile
        self._c_prev = snap.c_bar

        # equity
        S = self.focus_score(c)
        r["focus"] = cfg.lambda_focus * max(0.0, S - self._S_prev)
        self._S_prev = S
        if math.isfinite(snap.frontier_prev) and math.isfinite(snap.frontier_now):
            gain = max(0.0, snap.frontier_prev - snap.frontier_now) / cfg.frontier_scale
            r["frontier"] = cfg.lambda_frontier * min(gain, cfg.frontier_cap)
        k = snap.active
        region = np.asarray(snap.region_cov, dtype=np.float64)
        if self._region_prev is not None:
            gain = self.region_score(region[k]) - self.region_score(self._region_prev[k])
            r["region"] = cfg.lambda_region * max(0.0, gain)
        else:
            r["region"] = cfg.lambda_region * self.region_score(region[k])
        self._region_prev = region.copy()
        d = np.asarray(snap.tooth_dist, dtype=np.float64)
        self._approached |= d <= cfg.d_approach
        leaving = self._approached & (c < cfg.tau_depart) & (d >= cfg.d_leave) & ~self._departed
        r["departure"] = -cfg.lambda_depart * cfg.beta_depart * int(leaving.sum())
        self._departed |= leaving
        mu_b, mu_l = _nanmin(snap.buccal), _nanmin(snap.lingual)
        r["side_buccal"] = cfg.lambda_buccal * max(0.0, mu_b - self._mu_b_prev)
        r["side_lingual"] = cfg.lambda_lingual * max(0.0, mu_l - self._mu_l_prev)
        self._mu_b_prev, self._mu_l_prev = mu_b, mu_l

        # safety
        d_t = float(d.min())
        frac = (d_t - cfg.d_near_start) / (cfg.d_near_full - cfg.d_near_start)
        r["near"] = -cfg.lambda_near * cfg.beta_near * float(np.clip(frac, 0.0, 1.0))
        if np.linalg.norm(x_now - np.asarray(centre, dtype=np.float64)) > cfg.d_out:
            r["out"] = -cfg.lambda_out * cfg.beta_out
        if early_exit:
            r["early_exit"] = -self.exit_charge(n, horizon)

        # efficiency
        r["motion"] = -cfg.lambda_motion * float(np.linalg.norm(x_now - x_prev))
        r["step"] = -cfg.lambda_step * n / horizon

        for group, terms in TERM_GROUPS.items():
            if not cfg.group_on(group):
                for t in terms:
                    r[t] = 0.0
        r["total"] = float(sum(r[t] for t in TERMS))
        return r
