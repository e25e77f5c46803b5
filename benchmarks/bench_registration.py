"""Online pose correction: per-frame cost, and the error table of docs/results.md (issue 10).

Usage::

    .venv/bin/python benchmarks/bench_registration.py                 # cost per frame + GIL probe
    git show HEAD~1:runtime/registration.py > /tmp/reg_old.py
    .venv/bin/python benchmarks/bench_registration.py --baseline /tmp/reg_old.py   # + before/after
    .venv/bin/python benchmarks/bench_registration.py --table --jaws 10 --jobs 1 \\
        --out /tmp/reg_table                                          # the results table (defaults)
    .venv/bin/python benchmarks/bench_registration.py --table --jaws 2 \
        --conditions "joint bias,drift"                               # some rows (perfect always)
    .venv/bin/python benchmarks/bench_registration.py --table --jaws 10 --jaw-set train \
        --reg '{"min_update": 3e-05}'                                 # tuning jaws, another setting
    nice -n 10 .venv/bin/python benchmarks/bench_registration.py --table --jaws 10 --jobs 1 \
        --protocols calibrated --out /tmp/reg_cal                     # calibrate-then-scan only (issue 24)
    .venv/bin/python benchmarks/bench_registration.py --from-rows /tmp/reg_cal/rows.json   # tables again

Two protocols (``--protocols``). **calibrated** (calibrate-then-scan, the headline of issue 24,
:mod:`oralscan.sim_twin.calibrated`): the twin first runs ``oralscan-calibrate``'s collect and
solve (the bench phantom, the generator's jaw 0, at 0.5 m; the phantom's placement estimated) on
joint readings that carry the error's joint bias and stamp offset, with the tool's prior mount
off by its hand-eye error; the scan integrates with the solved mount and base
(``T_world_base = T_world_phantom · T_base_phantom⁻¹``) and the error's joint bias, stamp offset,
drift and jitter; one calibration per error, shared by all jaws. **scan** (the stress test):
the error injected after calibration, against the true mount and base. The table says per row
what acted in the calibration and what in the scan. Degradation is always against the
perfect-pose scan (true mount and base); the jitter goal is on trueness, not CD.

Every episode is a lockstep rollout (:class:`~oralscan.sim_twin.pose_errors.PerturbedRollout`)
of the fixed scripted dense sweep on a held-out jaw (generator seeds 10000…; ``--jaw-set train``: the
training jaws 0…, where the registration defaults were tuned), scanner-noise and
jitter seed 0. Per injected error it runs: perfect poses, the error without correction, the error
with correction; plus perfect poses with correction (the "never worse by more than 2 %" check).
Reported per condition (mean over jaws): the appendix CD and Avg. Cov. in world; the same after a
best rigid fit of the reconstruction onto the true jaw surface (shape); trueness = the mean
distance from the reconstruction's points to the true surface (raw / after the fit); the
integration-pose surface
error (RMS displacement of the field of view at 11.5 mm, median over frames). Rows with a joint-1
bias also give the most any correction can remove in world (:func:`joint1_turned_cd`). Cost: wall time of
each ``PoseCorrector.correct`` call (median, p95; budget 50 ms per frame), and how late 1 ms
timer sleeps on the main thread wake while a worker thread registers (the control loop's view).
``--baseline FILE`` also replays the cost episode's ``correct()`` inputs (frame points, kinematic
pose, model prefix) ``--replay`` times through the current corrector and the ``PoseCorrector`` of
another version of ``registration.py``, interleaved frame by frame, so both see the same machine
load.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import multiprocessing as mp
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from oralscan.drivers.transforms import make_pose, so3_exp
from oralscan.policy_models.baselines import DenseSweepPolicy
from oralscan.runtime.registration import PoseCorrector, RegistrationConfig, depth_points
from oralscan.runtime.session import SessionConfig
from oralscan.sim_twin.coverage import CoverageConfig
from oralscan.sim_twin.jaws import HELD_OUT_SEEDS, TRAIN_SEEDS, generate_jaw
from oralscan.sim_twin.metrics import chamfer_distance, episode_metrics
from oralscan.sim_twin.calibrated import (TwinCalibration, calibrate_twin, calibration_errors, injection_sites,
                                          scan_errors)
from oralscan.sim_twin.pose_errors import PerturbedRollout, PoseErrorConfig, SurfaceFit
from oralscan.sim_twin.rollout import RolloutConfig

BUDGET_S = 0.05
"""The perception step's budget per frame (20 Hz)."""

ERRORS: dict[str, PoseErrorConfig] = {
    "hand-eye 0.71 mm, 0.54°": PoseErrorConfig(handeye_translation=(0.0005, -0.0003, 0.0004),
                                               handeye_rotation=(0.005, -0.0035, 0.007)),
    "joint bias ±1 mrad": PoseErrorConfig(joint_bias=(0.001, -0.001, 0.001, 0.001, -0.001, 0.001, -0.001)),
    "joint bias ±1 mrad, joints 2–7": PoseErrorConfig(joint_bias=(0.0, -0.001, 0.001, 0.001, -0.001, 0.001, -0.001)),
    "stamp offset −20 ms": PoseErrorConfig(stamp_offset=-0.02),
    "drift 0.12 mm/s, 0.58 mrad/s": PoseErrorConfig(drift_translation_rate=(1e-4, -5e-5, 5e-5),
                                                    drift_rotation_rate=(5e-4, 0.0, -3e-4)),
    "jitter 0.1 mm, 1 mrad": PoseErrorConfig(jitter_translation_sd=1e-4, jitter_rotation_sd=1e-3),
    "all of the above": PoseErrorConfig(handeye_translation=(0.0005, -0.0003, 0.0004),
                                        handeye_rotation=(0.005, -0.0035, 0.007),
                                        joint_bias=(0.001, -0.001, 0.001, 0.001, -0.001, 0.001, -0.001),
                                        stamp_offset=-0.02, drift_translation_rate=(1e-4, -5e-5, 5e-5),
                                        drift_rotation_rate=(5e-4, 0.0, -3e-4),
                                        jitter_translation_sd=1e-4, jitter_rotation_sd=1e-3),
}
"""The injected errors of the table (each a typical post-calibration magnitude). "joints 2–7" is
the joint bias without its joint-1 part, which no scan can observe (a rigid turn about the base
axis): it shows how much of the observable part the scan-end joint-bias anchor removes."""

_JOINT1_BIASES = sorted({e.joint_bias[0] for e in ERRORS.values() if e.joint_bias[0] != 0.0})
"""rad, the joint-1 biases of the table's errors: the part of a joint bias no correction can see."""

CALIBRATED = [name for name in ERRORS if name != "joint bias ±1 mrad, joints 2–7"]
"""The errors run through calibrate-then-scan (:mod:`oralscan.sim_twin.calibrated`): the twin is
calibrated with ``oralscan-calibrate``'s collect and solve under the error's calibration part, and
the scan integrates with the solved mount and base under its scan part."""

PROTOCOLS = ("scan", "calibrated")
"""``scan``: the error injected after calibration (the runtime has the true mount and base: the
stress test); ``calibrated``: calibrate-then-scan, the headline protocol."""

_ROLLOUT: dict[int, PerturbedRollout] = {}
_CALIBRATION: dict[tuple, TwinCalibration] = {}


def twin_calibration(errors: PoseErrorConfig, kinematics) -> TwinCalibration:
    """The bench calibration under ``errors``' calibration part (cached per process: it does
    not depend on the scanned jaw)."""
    key = (calibration_errors(errors), errors.handeye_translation, errors.handeye_rotation)
    if key not in _CALIBRATION:
        _CALIBRATION[key] = calibrate_twin(kinematics, errors)
    return _CALIBRATION[key]


def _rollout(seed: int) -> PerturbedRollout:
    if seed not in _ROLLOUT:
        _ROLLOUT.clear()
        cfg = RolloutConfig(session=SessionConfig(horizon=150), coverage=CoverageConfig(gate="none"), seed=0)
        _ROLLOUT[seed] = PerturbedRollout(generate_jaw(seed, "lower"), cfg)
    return _ROLLOUT[seed]


def run_condition(task: tuple) -> dict:
    """One episode: (jaw seed, error name or "perfect", corrected?, RegistrationConfig overrides
    [, protocol: "scan" (default) | "calibrated"])."""
    t0 = time.perf_counter()
    seed, name, corrected, overrides = task[:4]
    protocol = task[4] if len(task) > 4 else "scan"
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol {protocol!r}: choose one of {PROTOCOLS}")
    ro = _rollout(seed)
    errors = PoseErrorConfig() if name == "perfect" else ERRORS[name]
    corrector = PoseCorrector(RegistrationConfig(enabled=True, **overrides)) if corrected else None
    policy = DenseSweepPolicy(ro.jaw, ro.T_world_jaw, ro.cfg.workspace, ro.kinematics)
    cal = None
    if protocol == "calibrated":
        cal = twin_calibration(errors, ro.kinematics)
        ep = ro.run_perturbed(policy, scan_errors(errors), corrector, seed=0, calibration=cal.runtime)
    else:
        ep = ro.run_perturbed(policy, errors, corrector, seed=0)
    m = ep.result.metrics
    recon = ep.result.reconstruction
    R, t = ro.T_world_jaw[:3, :3], ro.T_world_jaw[:3, 3]
    surface = SurfaceFit(ro.jaw.vertices @ R.T + t, ro.jaw.faces)
    fitted, _ = surface.fit(recon)
    ma = episode_metrics(fitted, ro.reference, [m.avg_coverage], m.horizon, ro.cfg.coverage.tau_cov)
    surf = ep.log.surface_errors("used")
    turned = ({str(b): joint1_turned_cd(ro, recon, b) for b in _JOINT1_BIASES}
              if name == "perfect" and not corrected and protocol == "scan" else {})
    return dict(jaw=seed, error=name, corrected=corrected, protocol=protocol, cd=m.chamfer, cov=m.avg_coverage,
                calibration=None if cal is None else dict(
                    X_error=list(cal.X_error), base_error=list(cal.base_error), surface_rms=cal.surface_rms,
                    n_views=cal.n_views),
                cd_joint1_turned=turned,
                cd_aligned=ma.chamfer, cov_aligned=ma.avg_coverage,
                trueness=float(surface.distances(recon).mean()),
                trueness_fitted=float(surface.distances(fitted).mean()),
                n_points=int(len(recon)), surface_error_median=float(np.median(surf)),
                surface_error_p95=float(np.percentile(surf, 95)),
                accepted=corrector.accepted if corrector else 0, updates=corrector.updates if corrector else 0,
                anchor=None if ep.anchor is None else dict(
                    residual=ep.anchor.residual, n_frames=ep.anchor.n_frames, z_sd=list(ep.anchor.z_sd),
                    translation=float(np.linalg.norm(ep.anchor.T_world_model[:3, 3])), model=ep.anchor.model,
                    constant_residual=ep.anchor.constant_residual, noise_floor=ep.anchor.noise_floor,
                    elapsed_s=ep.anchor.elapsed_s,
                    joint_bias=None if ep.anchor.joint_bias is None else ep.anchor.joint_bias.tolist(),
                    joint_bias_sd=None if ep.anchor.joint_bias_sd is None else ep.anchor.joint_bias_sd.tolist()),
                anchor_fit=None if corrector is None or corrector.anchor_fit is None else {
                    k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in corrector.anchor_fit.items()},
                stamp_offset=corrector.stamp_offset if corrector else 0.0,
                stamp_established=bool(corrector.stamp_established) if corrector else False,
                skipped=int(sum(not r.integrate for r in ep.log.reports)) if corrector else 0,
                rejected=dict(corrector.rejected) if corrector else {},
                times=[r.elapsed_s for r in ep.log.reports] if corrector else [],
                wall_s=time.perf_counter() - t0)


def joint1_turned_cd(ro: PerturbedRollout, reconstruction: np.ndarray, bias: float) -> float:
    """m, the world CD of a perfect-pose ``reconstruction`` (N, 3) m turned the way a joint-1
    encoder bias ``bias`` (rad) turns every kinematic pose: about the base's z axis (joint 1's
    axis), ``T_world_base · Exp(bias ẑ) · T_world_base⁻¹``. Registration and the scan-end anchor
    see only what differs between frames, and this turn is the same for all of them, so no
    correction that uses the scan and the kinematics gets below it: (CD_kinematic − this) /
    (CD_kinematic − CD_perfect) bounds the share of a joint-bias row's degradation it can remove."""
    Tb = ro.T_world_base
    T = Tb @ make_pose(so3_exp(np.array([0.0, 0.0, bias])), np.zeros(3)) @ np.linalg.inv(Tb)
    cloud = np.asarray(reconstruction, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    return chamfer_distance(cloud, ro.reference.points)


def _mean(rows: list[dict], key: str) -> float:
    return float(np.mean([r[key] for r in rows]))


def _sites(name: str, protocol: str) -> str:
    """'calibration / scan': what of error ``name`` acts where under ``protocol``."""
    errors = PoseErrorConfig() if name == "perfect" else ERRORS[name]
    if protocol == "calibrated":
        return " / ".join(injection_sites(errors))
    cal, scan = injection_sites(errors)
    scan = ", ".join(([] if cal == "—" or "prior mount" not in cal else ["hand-eye"])
                     + ([] if scan == "—" else [scan])) or "—"
    return f"— (true mount and base) / {scan}"


def _removed(raw: float, cor: float, base: float, resolution: float = 1e-7) -> str:
    """(raw − cor) / (raw − base) in %, or n/a when the uncorrected value is worse than ``base`` by
    no more than ``resolution`` (nothing measurable left to remove)."""
    deg = raw - base
    return f"{100 * (raw - cor) / deg:.0f} %" if deg > resolution else "n/a (no degradation)"


def _cd_resolution(by: dict[tuple[str, str, bool], list[dict]], jaw: int | None = None) -> float:
    """m: the smallest world-CD degradation the calibrate-then-scan rows can judge, the correction's
    own change of the CD on the calibrated error-free scan (|corrected − perfect|; the issue's
    reason for judging jitter on trueness). A degradation below it is "no degradation left": the
    corrected scan is then held to the perfect-pose bar (≤ 2 % against perfect) instead. 1e-7
    without that row."""
    pick = (lambda rs: [r for r in rs if jaw is None or r["jaw"] == jaw])
    cor, perfect = pick(by.get(("calibrated", "perfect", True), [])), pick(by.get(("scan", "perfect", False), []))
    if not cor or not perfect:
        return 1e-7
    return max(1e-7, abs(_mean(cor, "cd") - _mean(perfect, "cd")))


def _group(rows: list[dict]) -> dict[tuple[str, str, bool], list[dict]]:
    by: dict[tuple[str, str, bool], list[dict]] = {}
    for r in rows:
        by.setdefault((r.get("protocol", "scan"), r["error"], r["corrected"]), []).append(r)
    return by


def table(rows: list[dict]) -> str:
    """The markdown results table (means over jaws) and the removal fractions: the
    calibrate-then-scan rows first (the headline), then the errors injected after calibration
    (the stress test). Degradation is always against the perfect-pose scan (true mount and base)."""
    by = _group(rows)
    perfect = by[("scan", "perfect", False)]
    p_cd, p_cda, p_tr = _mean(perfect, "cd"), _mean(perfect, "cd_aligned"), _mean(perfect, "trueness")
    head = ("| protocol | injected error | injected in: calibration / scan | poses | CD (mm) | Avg. Cov. | CD fitted (mm) "
            "| Avg. Cov. fitted | trueness / fitted (µm) | surface error median / p95 (mm) "
            "| CD degradation removed (world / fitted) | trueness error removed |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]

    labels = {"calibrated": "calibrate-then-scan", "scan": "after calibration", "perfect": "perfect"}

    def row(proto: str, err: str, label: str, rs: list[dict], removed: str = "", true_removed: str = "") -> None:
        name = "none" if err == "perfect" else err
        where = "— (true mount and base) / —" if proto == "perfect" else _sites(err, proto)
        lines.append(f"| {labels[proto]} | {name} | {where} | {label} | {_mean(rs, 'cd') * 1e3:.4f} | {_mean(rs, 'cov'):.4f} | "
                     f"{_mean(rs, 'cd_aligned') * 1e3:.4f} | {_mean(rs, 'cov_aligned'):.4f} | "
                     f"{_mean(rs, 'trueness') * 1e6:.1f} / {_mean(rs, 'trueness_fitted') * 1e6:.1f} | "
                     f"{_mean(rs, 'surface_error_median') * 1e3:.3f} / "
                     f"{_mean(rs, 'surface_error_p95') * 1e3:.3f} | {removed} | {true_removed} |")

    row("perfect", "perfect", "perfect", perfect)
    if ("scan", "perfect", True) in by:
        pc = by[("scan", "perfect", True)]
        row("perfect", "perfect", "perfect + correction", pc,
            f"change {100 * (_mean(pc, 'cd') / p_cd - 1):+.2f} % / {100 * (_mean(pc, 'cd_aligned') / p_cda - 1):+.2f} %")
    for proto in ("calibrated", "scan"):
        for name in (["perfect"] + CALIBRATED if proto == "calibrated" else list(ERRORS)):
            if (proto, name, False) not in by:
                continue
            raw, cor = by[(proto, name, False)], by.get((proto, name, True))
            row(proto, name, "kinematic (no correction)", raw,
                f"degradation {(_mean(raw, 'cd') - p_cd) * 1e3:+.4f} mm" if name == "perfect" else "")
            if cor:
                fr = [_removed(_mean(raw, k), _mean(cor, k), base) for k, base in (("cd", p_cd), ("cd_aligned", p_cda))]
                b1 = ERRORS[name].joint_bias[0] if name != "perfect" else 0.0
                if b1 != 0.0 and proto == "scan":      # every perfect row holds each of _JOINT1_BIASES
                    turned = float(np.mean([r["cd_joint1_turned"][str(b1)] for r in perfect]))
                    reach = 100 * (_mean(raw, "cd") - turned) / (_mean(raw, "cd") - p_cd)
                    fr[0] += f" (≤ {reach:.0f} % reachable: the joint-1 turn, {turned * 1e3:.4f} mm)"
                if name == "perfect":
                    fr = [f"change {100 * (_mean(cor, 'cd') / p_cd - 1):+.2f} %",
                          f"{100 * (_mean(cor, 'cd_aligned') / p_cda - 1):+.2f} % against perfect"]
                row(proto, name, "corrected", cor, " / ".join(fr),
                    _removed(_mean(raw, "trueness"), _mean(cor, "trueness"), p_tr) if name != "perfect" else "")
    return "\n".join(lines)


GOALS = {"hand-eye 0.71 mm, 0.54°": "cd", "joint bias ±1 mrad": "cd", "stamp offset −20 ms": "cd",
         "drift 0.12 mm/s, 0.58 mrad/s": "cd", "all of the above": "cd", "jitter 0.1 mm, 1 mrad": "trueness"}
"""Issue 24's goals under calibrate-then-scan: ≥ 80 % of the world-CD degradation removed (``cd``)
or ≥ 40 % of the trueness error (``trueness``); plus perfect poses + correction within 2 % of CD."""


def goals(rows: list[dict]) -> str:
    """The goals of issue 24 against the rows (markdown table): measured value, bound, met?"""
    by = _group(rows)
    perfect = by[("scan", "perfect", False)]
    base = {"cd": _mean(perfect, "cd"), "trueness": _mean(perfect, "trueness")}
    lines = ["| goal (calibrate-then-scan) | measured | bound | met |", "|---|---|---|---|"]
    if ("scan", "perfect", True) in by:
        ch = 100 * (_mean(by[("scan", "perfect", True)], "cd") / base["cd"] - 1)
        lines.append(f"| perfect poses + correction: CD change | {ch:+.2f} % | ≤ 2 % | {'yes' if abs(ch) <= 2 else 'no'} |")
    for name, key in GOALS.items():
        if ("calibrated", name, True) not in by or ("calibrated", name, False) not in by:
            continue
        raw, cor = _mean(by[("calibrated", name, False)], key), _mean(by[("calibrated", name, True)], key)
        deg = raw - base[key]
        what = "world-CD degradation removed" if key == "cd" else "trueness error removed"
        bound = 80.0 if key == "cd" else 40.0
        resolution = _cd_resolution(by) if key == "cd" else 1e-7
        if deg <= resolution:
            change = 100 * (cor / base[key] - 1)
            below = "" if resolution <= 1e-7 else f", below the correction's own {resolution * 1e3:.4g} mm on the error-free scan"
            lines.append(f"| {name}: {what} | n/a: no degradation left ({deg * (1e3 if key == 'cd' else 1e6):+.4g} "
                         f"{'mm' if key == 'cd' else 'µm'}{below}; corrected {change:+.2f} % against "
                         f"perfect) | ≥ {bound:.0f} %; else corrected ≤ 2 % against perfect | "
                         f"{'n/a; within 2 %: yes' if abs(change) <= 2 else 'n/a; within 2 %: no'} |")
            continue
        pct = 100 * (raw - cor) / deg
        unit = 1e3 if key == "cd" else 1e6
        lines.append(f"| {name}: {what} | {pct:.0f} % (degradation {deg * unit:.4g} {'mm' if key == 'cd' else 'µm'}) "
                     f"| ≥ {bound:.0f} % | {'yes' if pct >= bound else 'no'} |")
    return "\n".join(lines)


def per_jaw(rows: list[dict]) -> str:
    """Per calibrate-then-scan condition, the world-CD degradation removed on each jaw (and the
    trueness error removed for jitter), in the jaws' order."""
    by = _group(rows)
    perfect = {r["jaw"]: r for r in by[("scan", "perfect", False)]}
    lines = []
    for name in ["perfect"] + CALIBRATED:
        raw = {r["jaw"]: r for r in by.get(("calibrated", name, False), [])}
        cor = {r["jaw"]: r for r in by.get(("calibrated", name, True), [])}
        jaws = [j for j in perfect if j in raw and j in cor]
        if not jaws:
            continue
        key = "trueness" if name.startswith("jitter") else "cd"
        if name == "perfect":
            vals = [f"{100 * (cor[j]['cd'] / perfect[j]['cd'] - 1):+.2f}" for j in jaws]
            lines.append(f"calibrated, no errors + correction (world CD change vs perfect, %): {', '.join(vals)}")
            continue
        vals = [_removed(raw[j][key], cor[j][key], perfect[j][key],
                         _cd_resolution(by, j) if key == "cd" else 1e-7).replace(" %", "") for j in jaws]
        lines.append(f"{name} ({'trueness' if key == 'trueness' else 'world CD'} degradation removed, %): "
                     + ", ".join(vals))
    return "\n".join(lines)


def calibrations(rows: list[dict]) -> str:
    """Per calibrate-then-scan condition, what the bench calibration produced (the same on every jaw)."""
    seen = {}
    for r in rows:
        if r.get("calibration") and r["error"] not in seen:
            seen[r["error"]] = r["calibration"]
    out = []
    for name in ["perfect"] + CALIBRATED:
        c = seen.get(name)
        if c is None:
            continue
        out.append(f"calibration for {'no errors' if name == 'perfect' else name}: {c['n_views']} views, surface RMS "
                   f"{c['surface_rms'] * 1e6:.2f} µm; X vs true mount {c['X_error'][0] * 1e6:.1f} µm, "
                   f"{c['X_error'][1] * 1e3:.3f} mrad; base vs true {c['base_error'][0] * 1e6:.1f} µm, "
                   f"{c['base_error'][1] * 1e3:.3f} mrad")
    return "\n".join(out)


def complete_jaws(rows: list[dict]) -> list[dict]:
    """The rows of the jaws that ran every condition the first jaw ran (an interrupted run's
    last jaw left out, so that every mean is over the same jaws)."""
    def key(r: dict) -> tuple:
        return r.get("protocol", "scan"), r["error"], r["corrected"]
    if not rows:
        return rows
    want = {key(r) for r in rows if r["jaw"] == rows[0]["jaw"]}
    have: dict[int, set] = {}
    for r in rows:
        have.setdefault(r["jaw"], set()).add(key(r))
    return [r for r in rows if have[r["jaw"]] >= want]


def anchors(rows: list[dict]) -> str:
    """Per corrected condition: which scan-end anchor model was applied on how many jaws, and
    the scan-end solve's wall time (median, max over the jaws)."""
    lines = []
    for proto in PROTOCOLS:
        for name in ["perfect"] + list(ERRORS):
            rs = [r for r in rows if r["error"] == name and r["corrected"] and r.get("protocol", "scan") == proto]
            if not rs:
                continue
            models = Counter("none" if r["anchor"] is None else r["anchor"]["model"] for r in rs)
            t = [r["anchor"]["elapsed_s"] for r in rs if r["anchor"] is not None]
            lines.append(f"{proto} / {name}: anchor " + ", ".join(f"{k} {v}/{len(rs)}" for k, v in sorted(models.items()))
                         + (f"; solve median {np.median(t) * 1e3:.1f} ms, max {max(t) * 1e3:.1f} ms" if t else ""))
    return "\n".join(lines)


def cost(rows: list[dict]) -> str:
    """Median and p95 of the per-frame correction time over every corrected episode."""
    t = np.array([x for r in rows for x in r["times"]])
    return (f"correct() per frame over {len(t)} frames: median {np.median(t) * 1e3:.2f} ms, "
            f"p95 {np.percentile(t, 95) * 1e3:.2f} ms, max {t.max() * 1e3:.2f} ms "
            f"(budget {BUDGET_S * 1e3:.0f} ms per perception step)")


def gil_probe(seed: int, seconds: float = 3.0) -> str:
    """Control-loop view of the cost: 1 ms sleeps on the main thread (the event loop's timer
    ticks) while a worker thread runs ``correct()`` back to back on frames of a dense sweep,
    against the same sleeps with an idle worker. open3d calls that hold the GIL would show up
    as late wake-ups of the whole call's length."""
    ro = _rollout(seed)
    policy = DenseSweepPolicy(ro.jaw, ro.T_world_jaw, ro.cfg.workspace, ro.kinematics)
    errors = ERRORS["all of the above"]
    ep = ro.run_perturbed(policy, errors, PoseCorrector(RegistrationConfig(enabled=True)), seed=0)
    model = np.array(ep.result.reconstruction)
    frames = [(depth_points(ro.scanner.render(T), ro.scanner.K), Tk) for T, Tk in
              zip(ep.log.T_true[-40:], ep.log.T_kin[-40:])]
    corrector = PoseCorrector(RegistrationConfig(enabled=True))
    stop = threading.Event()

    def work() -> None:
        while not stop.is_set():
            for pts, Tk in frames:
                corrector.reset()
                corrector.correct(pts, Tk, model)

    def late(duration: float) -> np.ndarray:
        out = []
        t = time.perf_counter()
        end = t + duration
        while t < end:
            time.sleep(0.001)
            now = time.perf_counter()
            out.append(now - t - 0.001)
            t = now
        return np.asarray(out)

    idle = late(seconds)
    worker = threading.Thread(target=work)
    worker.start()
    busy = late(seconds)
    stop.set()
    worker.join()
    return "\n".join(f"1 ms sleep lateness, {name}: median {np.median(x) * 1e3:.2f} ms, p99 "
                     f"{np.percentile(x, 99) * 1e3:.2f} ms, max {x.max() * 1e3:.2f} ms"
                     for name, x in (("idle worker", idle), ("worker running correct()", busy)))


def replay(seed: int, baseline: Path, reps: int) -> str:
    """Median and p95 of ``correct()`` for the current and the ``baseline`` module on the same
    recorded inputs, interleaved (each corrector keeps its own state across the episode)."""
    ro = _rollout(seed)
    policy = DenseSweepPolicy(ro.jaw, ro.T_world_jaw, ro.cfg.workspace, ro.kinematics)
    inputs: list[tuple[np.ndarray, np.ndarray, int]] = []

    class Recording(PoseCorrector):
        def correct(self, points_scanner, T_world_camera_kin, model_cloud, *args, **kwargs):
            inputs.append((np.array(points_scanner), np.array(T_world_camera_kin), len(model_cloud)))
            return super().correct(points_scanner, T_world_camera_kin, model_cloud, *args, **kwargs)

    ep = ro.run_perturbed(policy, ERRORS["all of the above"], Recording(RegistrationConfig(enabled=True)), seed=0)
    model = np.asarray(ep.result.reconstruction, dtype=np.float64)
    if ep.anchor is not None:                      # back into the model frame the corrector saw
        P = np.linalg.inv(ep.anchor.T_world_model)
        model = model @ P[:3, :3].T + P[:3, 3]
    model = model.astype(np.float32)
    spec = importlib.util.spec_from_file_location("registration_baseline", baseline)
    old = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = old
    spec.loader.exec_module(old)
    correctors = {"current": PoseCorrector(RegistrationConfig(enabled=True)),
                  f"baseline {baseline.name}": old.PoseCorrector(old.RegistrationConfig(enabled=True))}
    times: dict[str, list[float]] = {k: [] for k in correctors}
    for _ in range(reps):
        for c in correctors.values():
            c.reset()
        for pts, T, n in inputs:
            if len(pts) == 0:                      # empty frames: the old version raised on them
                continue
            for name, c in correctors.items():
                t0 = time.perf_counter()
                c.correct(pts, T, model[:n])
                times[name].append(time.perf_counter() - t0)
    return "\n".join(f"replay, {name}: median {np.median(t) * 1e3:.2f} ms, p95 {np.percentile(t, 95) * 1e3:.2f} ms "
                     f"over {len(t)} calls" for name, t in times.items())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--table", action="store_true", help="run every error condition (default: cost only)")
    ap.add_argument("--jaws", type=int, default=1, help="jaws (the first N of the set)")
    ap.add_argument("--jaw-set", choices=("held-out", "train"), default="held-out",
                    help="held-out jaws (seeds 10000…, the table) or training jaws (seeds 0…, where the "
                         "registration defaults were tuned)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes")
    ap.add_argument("--reg", default="{}", help="RegistrationConfig overrides as JSON")
    ap.add_argument("--out", type=Path, default=None, help="folder for rows.json and table.md")
    ap.add_argument("--conditions", default=None,
                    help="with --table: comma-separated error names to run (substrings of the table's names, "
                         "'perfect' included); default all")
    ap.add_argument("--protocols", default="calibrated,scan",
                    help="with --table: comma-separated protocols: calibrated (calibrate-then-scan, the headline), "
                         "scan (errors injected after calibration, the stress test); the perfect-pose rows always run")
    ap.add_argument("--from-rows", type=Path, default=None,
                    help="print the tables of a finished (or interrupted: its complete jaws) run's rows.json "
                         "instead of running")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="another registration.py to compare the cost with (replayed inputs, interleaved)")
    ap.add_argument("--replay", type=int, default=3, help="replays of the recorded inputs for --baseline")
    a = ap.parse_args(argv)
    if a.from_rows is not None:
        rows = complete_jaws(json.loads(a.from_rows.read_text()))
        print("\n\n".join(x for x in (table(rows), goals(rows), calibrations(rows), per_jaw(rows), anchors(rows)) if x))
        return 0
    overrides = json.loads(a.reg)
    seeds = (HELD_OUT_SEEDS if a.jaw_set == "held-out" else TRAIN_SEEDS)[:a.jaws]
    if a.table:
        protocols = [p.strip() for p in a.protocols.split(",") if p.strip()]
        bad = [p for p in protocols if p not in PROTOCOLS]
        if bad:
            ap.error(f"--protocols {a.protocols!r}: {bad} not among {list(PROTOCOLS)}")
        conds = [("perfect", False, "scan"), ("perfect", True, "scan")]
        if "calibrated" in protocols:
            conds += [(n, c, "calibrated") for n in ["perfect"] + CALIBRATED for c in (False, True)]
        if "scan" in protocols:
            conds += [(n, c, "scan") for n in ERRORS for c in (False, True)]
        if a.conditions is not None:
            want = [w.strip() for w in a.conditions.split(",") if w.strip()]
            conds = [(n, c, p) for n, c, p in conds if n == "perfect" or any(w in n for w in want)]
    else:
        conds = [("all of the above", True, "scan")]
    tasks = [(s, n, c, overrides, p) for s in seeds for n, c, p in conds]
    rows: list[dict] = []

    def save() -> None:
        if a.out is not None and a.table:
            a.out.mkdir(parents=True, exist_ok=True)
            (a.out / "rows.json").write_text(json.dumps(rows))

    if a.jobs > 1:
        with mp.get_context("spawn").Pool(a.jobs) as pool:
            for r in pool.imap(run_condition, tasks, chunksize=1):
                rows.append(r)
                save()
    else:
        for t in tasks:
            rows.append(run_condition(t))
            save()
    print(cost(rows))
    if not a.table:
        print(gil_probe(seeds[0]))
        if a.baseline is not None:
            print(replay(seeds[0], a.baseline, a.replay))
    if a.table:
        md = "\n\n".join(x for x in (table(rows), goals(rows), calibrations(rows), per_jaw(rows), anchors(rows)) if x)
        print(md)
        if a.out is not None:
            save()
            (a.out / "table.md").write_text(md + "\n\n" + cost(rows) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
