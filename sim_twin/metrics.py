"""Evaluation metrics exactly as the paper's appendix ("Evaluation Metrics") defines them.

- Chamfer distance (L2), the *sum* of the two directed mean nearest-neighbour distances::

      CD(P, S) = 1/|P| Σ_p min_s ‖p − s‖₂ + 1/|S| Σ_s min_p ‖s − p‖₂      (metres)

- Coverage of a reference set S' by a reconstruction P: Cov(P, S'; τ) = fraction of s ∈ S' with
  min_p ‖s − p‖₂ ≤ τ (no visibility gate).
- Average coverage c̄ = ½(c_teeth + c_adj-gum); AvgCov = c̄ at the final executed step.
- Normalised AUC over the fixed horizon T with the final value held:
  AUC = 1/T Σ_{t=1..T} c̄_{min(t, T_exec)}.
- q_T^0.1 = the 10th percentile of the final per-tooth coverages c_{k,T} (tooth surfaces only),
  numpy's default "linear" interpolation (Hyndman–Fan type 7: position 0.1·(K − 1) in the sorted
  values, linearly interpolated); success ⇔ q_T^0.1 ≥ 0.85.

The reference S is ``ReferenceSurfaces``: S^teeth its tooth samples, S^adj-gum its gum samples,
S_k^tooth the tooth samples of tooth k, S = all samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from oralscan.sim_twin.jaws.reference import ReferenceSurfaces

__all__ = ["nearest_distances", "chamfer_distance", "coverage", "average_coverage",
           "normalized_auc", "lower_tail_quantile", "is_success", "EpisodeMetrics",
           "episode_metrics", "SUCCESS_THRESHOLD", "QUANTILE", "SIDE_GROUPS", "CoverageMap",
           "coverage_map"]

SUCCESS_THRESHOLD = 0.85
QUANTILE = 0.1


def _points(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} holds non-finite coordinates")
    return a


def nearest_distances(query: np.ndarray, base: np.ndarray) -> np.ndarray:
    """(Q,) m: exact distance from each query point (Q, 3) to its nearest base point (B, 3)."""
    query, base = _points(query, "query"), _points(base, "base")
    if len(base) == 0:
        return np.full(len(query), np.inf)
    if len(query) == 0:
        return np.zeros(0)
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(base))
    nns.knn_index()
    _, d2 = nns.knn_search(o3d.core.Tensor(query), 1)
    return np.sqrt(d2.numpy()[:, 0])


def chamfer_distance(P: np.ndarray, S: np.ndarray) -> float:
    """L2 Chamfer distance (m), sum of both directed means; inf when P is empty.

    Raises:
        ValueError: S is empty.
    """
    P, S = _points(P, "P"), _points(S, "S")
    if len(S) == 0:
        raise ValueError("chamfer_distance: the reference S is empty")
    if len(P) == 0:
        return float("inf")
    return float(nearest_distances(P, S).mean() + nearest_distances(S, P).mean())


def coverage(P: np.ndarray, S_prime: np.ndarray, tau_cov: float) -> float:
    """Cov(P, S'; τ_cov) in [0, 1]; NaN when S' is empty."""
    S_prime = _points(S_prime, "S'")
    if len(S_prime) == 0:
        return float("nan")
    return float(np.mean(nearest_distances(S_prime, P) <= tau_cov))


def average_coverage(c_teeth: float, c_adj_gum: float) -> float:
    """c̄ = ½(c_teeth + c_adj-gum)."""
    return 0.5 * (float(c_teeth) + float(c_adj_gum))


def normalized_auc(c_bar_history, horizon: int) -> float:
    """1/T Σ_{t=1..T} c̄_{min(t, T_exec)}.

    Args:
        c_bar_history: (T_exec,) c̄_1 … c̄_{T_exec} (the value after each executed step).
        horizon: T, the fixed evaluation horizon (steps).

    Raises:
        ValueError: horizon < 1, or more executed steps than the horizon.
    """
    h = np.asarray(c_bar_history, dtype=np.float64).reshape(-1)
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon!r}")
    if len(h) > horizon:
        raise ValueError(f"{len(h)} executed steps exceed the horizon T = {horizon}")
    if len(h) == 0:
        return 0.0
    return float((h.sum() + h[-1] * (horizon - len(h))) / horizon)


def lower_tail_quantile(per_tooth, q: float = QUANTILE) -> float:
    """Quantile_q of the per-tooth coverages, numpy "linear" interpolation (type 7)."""
    v = np.asarray(per_tooth, dtype=np.float64).reshape(-1)
    if len(v) == 0 or np.any(np.isnan(v)):
        raise ValueError("lower_tail_quantile needs at least one tooth and no NaN coverages")
    return float(np.quantile(v, q, method="linear"))


def is_success(q10: float) -> bool:
    """Tooth-level success: q_T^0.1 ≥ 0.85."""
    return bool(q10 >= SUCCESS_THRESHOLD)


@dataclass(frozen=True)
class EpisodeMetrics:
    """One evaluation episode.

    Attributes:
        chamfer: CD_L2(P̄_{T_exec}, S) (m); avg_coverage: c̄_{T_exec}; c_teeth, c_adj_gum: final
        coverages; auc: normalised AUC; q10: q_T^0.1; success: q10 ≥ 0.85; per_tooth: (K,) final
        c_k (reference.tooth_ids order); tooth_ids: FDI numbers; executed_steps: T_exec;
        horizon: T; termination: "success" | "horizon" | "far" | other reason.
    """

    chamfer: float
    avg_coverage: float
    c_teeth: float
    c_adj_gum: float
    auc: float
    q10: float
    success: bool
    per_tooth: tuple[float, ...]
    tooth_ids: tuple[int, ...]
    executed_steps: int
    horizon: int
    termination: str


def episode_metrics(reconstruction: np.ndarray, reference: ReferenceSurfaces, c_bar_history,
                    horizon: int, tau_cov: float, termination: str = "horizon") -> EpisodeMetrics:
    """The appendix metrics of one episode.

    Args:
        reconstruction: (N, 3) m accumulated points P̄_{T_exec}, in the reference's frame.
        reference: the jaw's reference surfaces (S).
        c_bar_history: (T_exec,) c̄ after each executed step (from a gate="none" tracker it
            is exactly the appendix's c̄_t).
        horizon: T; tau_cov: τ_cov (m); termination: why the episode ended.
    """
    P = _points(reconstruction, "reconstruction")
    d = nearest_distances(reference.points, P)
    hit = d <= tau_cov
    teeth = ~reference.is_gum
    c_teeth = float(hit[teeth].mean())
    c_gum = float(hit[reference.is_gum].mean()) if np.any(reference.is_gum) else float("nan")
    per_tooth = tuple(float(hit[teeth & (reference.tooth == t)].mean()) for t in reference.tooth_ids)
    q10 = lower_tail_quantile(per_tooth)
    hist = np.asarray(c_bar_history, dtype=np.float64).reshape(-1)
    return EpisodeMetrics(
        chamfer=chamfer_distance(P, reference.points), avg_coverage=average_coverage(c_teeth, c_gum),
        c_teeth=c_teeth, c_adj_gum=c_gum, auc=normalized_auc(hist, horizon), q10=q10,
        success=is_success(q10), per_tooth=per_tooth, tooth_ids=reference.tooth_ids,
        executed_steps=len(hist), horizon=int(horizon), termination=termination)


SIDE_GROUPS = ("occlusal", "buccal", "lingual", "proximal")
"""Side groups of a tooth sample in a :class:`CoverageMap` (``group`` indexes this; −1 gum): the
reference's regions merged — occlusal_mesial/distal → occlusal, buccal_* → buccal, lingual_* →
lingual, mesial / distal → proximal."""

_GROUP_OF_REGION = np.array([0, 0, 1, 1, 2, 2, 3, 3], dtype=np.int8)   # REGIONS index → SIDE_GROUPS


def _arch_order_key(fdi: int) -> int:
    """Position along the arch, from the patient's right third molar to the left one."""
    quadrant, number = divmod(int(fdi), 10)
    return -number if quadrant in (1, 4) else number


@dataclass(frozen=True)
class CoverageMap:
    """Which reference samples a reconstruction covers, laid out for drawing (the report's
    per-tooth map, :func:`oralscan.runtime.report.load_coverage_map` reads it back).

    Attributes:
        points: (S, 3) m reference samples in the jaw frame (+z occlusal, +y anterior).
        arch: (S, 2) m the samples unrolled along the arch: u = arc length of the tooth centres
            (from the last tooth on the jaw's −x side to the one on its +x side) plus the offset along the arch's tangent at the owner
            tooth, v = jaw z.
        tooth: (S,) FDI owner (tooth samples) or adjacent tooth (gum samples).
        group: (S,) index into :data:`SIDE_GROUPS`, −1 for gum.
        covered: (S,) bool, a reconstructed point lies within ``tau_cov``.
        tau_cov: the coverage threshold τ_cov (m).
    """

    points: np.ndarray
    arch: np.ndarray
    tooth: np.ndarray
    group: np.ndarray
    covered: np.ndarray
    tau_cov: float

    def region_coverage(self) -> dict[int, dict[str, float]]:
        """FDI → {occlusal, buccal, lingual: covered fraction, NaN where a tooth has no sample}."""
        out: dict[int, dict[str, float]] = {}
        for t in sorted(set(int(x) for x in self.tooth[self.group >= 0])):
            row = {}
            for g, name in enumerate(SIDE_GROUPS[:3]):
                sel = (self.tooth == t) & (self.group == g)
                row[name] = float(self.covered[sel].mean()) if np.any(sel) else float("nan")
            out[t] = row
        return out

    def save(self, path) -> None:
        """Write a compressed ``.npz`` (points and arch in float32 m)."""
        np.savez_compressed(path, points=self.points.astype(np.float32), arch=self.arch.astype(np.float32),
                            tooth=self.tooth.astype(np.int16), group=self.group.astype(np.int8),
                            covered=self.covered.astype(bool), tau_cov=np.float64(self.tau_cov))


def coverage_map(reconstruction: np.ndarray, reference: ReferenceSurfaces, tau_cov: float) -> CoverageMap:
    """The :class:`CoverageMap` of ``reconstruction`` (N, 3) m, in the reference's frame."""
    P = _points(reconstruction, "reconstruction")
    covered = nearest_distances(reference.points, P) <= tau_cov
    region = np.asarray(reference.region)
    group = np.where(region >= 0, _GROUP_OF_REGION[np.clip(region, 0, 7)], -1).astype(np.int8)
    order = sorted(reference.tooth_ids, key=_arch_order_key)
    centres = np.array([reference.tooth_centres[reference.tooth_ids.index(t)] for t in order])
    if len(order) > 1 and centres[0, 0] > centres[-1, 0]:     # run from −x to +x, as the occlusal view
        order, centres = order[::-1], centres[::-1]
    xy = centres[:, :2]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    ahead = np.vstack([xy[1:], xy[-1:]]) if len(xy) > 1 else xy + [1.0, 0.0]
    behind = np.vstack([xy[:1], xy[:-1]]) if len(xy) > 1 else xy
    tangent = ahead - behind
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    slot = {t: i for i, t in enumerate(order)}
    k = np.array([slot.get(int(t), 0) for t in reference.tooth])
    u = s[k] + np.einsum("ij,ij->i", reference.points[:, :2] - xy[k], tangent[k])
    arch = np.stack([u, reference.points[:, 2]], axis=1)
    return CoverageMap(np.asarray(reference.points, np.float64), arch, np.asarray(reference.tooth), group,
                       covered, float(tau_cov))
