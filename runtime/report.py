"""``oralscan-report RUN_DIR``: one self-contained HTML page per scan, ``RUN_DIR/report.html``.

    oralscan-report runs/20261213T060116_129083Z      # then open report.html in any browser

The page needs no network access: the pictures are PNGs inlined as base64 ``data:`` URIs, the
style is inline CSS, and there is no script. It is built from what a run folder holds
(``oralscan-runtime`` writes it):

- ``runtime_summary.json``: termination, faults, timing (control ticks, lateness, perception step,
  frame-to-command latency) and counters;
- ``metrics.json`` (twin runs): the paper's metrics, per-tooth coverage and the coverage over steps;
  a hardware run has no ground truth, and the page says so in those sections;
- ``coverage_map.npz`` (twin runs, :func:`load_coverage_map`): every reference sample of the jaw
  with its tooth, side (occlusal / buccal / lingual / proximal, −1 gum) and whether the
  reconstruction covers it — drawn as the per-tooth map (each tooth side covered / thin / missed,
  seen from occlusal, buccal and lingual) and the region-coverage table;
- ``reconstruction.png`` and ``coverage.png`` (twin runs): the twin's own pictures, embedded;
- ``scan.mcap``: the final accumulated cloud (the last ``/<ns>/runtime/cloud``), drawn from three
  sides (occlusal, front, side; orthographic, coloured by the distance toward the viewer), and the
  safety supervisor's events (``/<ns>/runtime/safety_event``), read with
  :func:`oralscan.runtime.recorder.read_messages`.

Times are seconds from the recording's start (its first message on any topic). Sections (each an
``<section id=…>``, :data:`SECTIONS`): summary, tooth-map, coverage-over-steps,
per-tooth-coverage, region-coverage, reconstruction, twin-images, termination, faults, timing.
"""

from __future__ import annotations

import argparse
import base64
import html
import io
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from oralscan.drivers import protocol
from oralscan.drivers.protocol import Keys
from oralscan.drivers.protocol import ProtocolError
from oralscan.runtime.recorder import RecordingError, read_raw
from oralscan.drivers.cli_common import finish_parser

__all__ = ["SECTIONS", "SUCCESS_Q10", "THIN", "STATES", "SIDES", "SafetyRow", "FaultRow", "CoverageMap",
           "RunData", "load_coverage_map", "state_of", "load_run", "render_report", "write_report", "main"]

SECTIONS: tuple[str, ...] = ("summary", "tooth-map", "coverage-over-steps", "per-tooth-coverage",
                             "region-coverage", "reconstruction", "twin-images", "termination", "faults",
                             "timing")
"""The ``id`` of every section of the page, in order."""

SUCCESS_Q10 = 0.85
"""Success: the 10th percentile of per-tooth coverage reaches this (the paper's criterion)."""

THIN = 0.5
"""A tooth (or one side of it) is *covered* at ≥ :data:`SUCCESS_Q10`, *thin* at ≥ this, else *missed*."""

STATES = ("covered", "thin", "missed")
"""Coverage states of the per-tooth map, best first."""

SIDES = ("occlusal", "buccal", "lingual")
"""Tooth sides of the map and the region table; ``coverage_map.npz``'s ``group`` indexes
``SIDES + ("proximal",)`` (−1 gum)."""

_STATE_RGB = {"covered": "#2e9e4f", "thin": "#f0a500", "missed": "#d62828"}
_GUM_RGB = "#d9d4cf"

_TERMINATION_TEXT = {
    "success": f"every tooth covered: the 10th percentile of per-tooth coverage reached {SUCCESS_Q10:.2f}",
    "horizon": "the decision horizon was reached before every tooth was covered",
    "far": "the scanner was farther than the far limit from every scanned surface on consecutive decisions",
    "stopped": "the scan was stopped (operator request or service shutdown)",
    "fault": "a safety fault ended the scan (see Faults)",
}
_VIEWS = (("occlusal (from +z)", 0, 1, 2), ("front (from −y)", 0, 2, 1), ("side (from +x)", 1, 2, 0))
_VIEW_SIGN = (1.0, -1.0, 1.0)      # toward the viewer along the dropped axis
_MAX_DRAWN_POINTS = 60_000


@dataclass(frozen=True)
class SafetyRow:
    """Safety events of one rule: activations, their strongest reaction and an example."""

    rule: str
    activations: int
    reaction: str
    first_s: float
    last_s: float
    detail: str


@dataclass(frozen=True)
class FaultRow:
    """One distinct fault (by rule): when it first fired (s from the recording's start, None when
    only the summary names it), how often the recording holds it, and its text."""

    rule: str
    first_s: float | None
    occurrences: int
    detail: str


@dataclass(frozen=True)
class CoverageMap:
    """``coverage_map.npz`` of a twin run (written by the twin's evaluator).

    Attributes:
        points: (S, 3) m reference samples in the jaw frame (+z occlusal).
        arch: (S, 2) m the samples unrolled along the arch (u along the arch, v = jaw z).
        tooth: (S,) FDI of the owner (tooth samples) or adjacent tooth (gum samples).
        group: (S,) index into ``SIDES + ("proximal",)``, −1 gum.
        covered: (S,) bool: a reconstructed point within tau_cov.
        tau_cov: coverage threshold (m).
    """

    points: np.ndarray
    arch: np.ndarray
    tooth: np.ndarray
    group: np.ndarray
    covered: np.ndarray
    tau_cov: float

    @property
    def teeth(self) -> list[int]:
        """FDI numbers with tooth samples, in the arch's order (the map's left to right)."""
        teeth = sorted(set(int(t) for t in self.tooth[self.group >= 0]))
        u = {t: float(np.median(self.arch[(self.tooth == t) & (self.group >= 0), 0])) for t in teeth}
        return sorted(teeth, key=u.__getitem__)

    def coverage(self, tooth: int, side: str | None = None) -> float:
        """Covered fraction of ``tooth``'s samples (one side of it, or all); NaN with no sample."""
        sel = (self.tooth == tooth) & (self.group >= 0)
        if side is not None:
            sel &= self.group == SIDES.index(side)
        return float(self.covered[sel].mean()) if np.any(sel) else float("nan")


def load_coverage_map(path: str | Path) -> CoverageMap:
    """Read ``coverage_map.npz``.

    Raises:
        ValueError: not an npz with the arrays above, or their lengths disagree.
    """
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in ("points", "arch", "tooth", "group", "covered", "tau_cov")}
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"{path}: not a coverage map: {exc}") from exc
    n = len(arrays["points"])
    if arrays["points"].shape != (n, 3) or arrays["arch"].shape != (n, 2) or any(
            arrays[k].shape != (n,) for k in ("tooth", "group", "covered")):
        raise ValueError(f"{path}: coverage map arrays disagree in shape: "
                         + ", ".join(f"{k} {a.shape}" for k, a in arrays.items()))
    return CoverageMap(arrays["points"].astype(np.float64), arrays["arch"].astype(np.float64),
                       arrays["tooth"].astype(np.int64), arrays["group"].astype(np.int64),
                       arrays["covered"].astype(bool), float(arrays["tau_cov"]))


def state_of(coverage: float) -> str:
    """``covered`` / ``thin`` / ``missed`` for a coverage in 0..1 (NaN: missed)."""
    if coverage >= SUCCESS_Q10:
        return "covered"
    return "thin" if coverage >= THIN else "missed"


@dataclass
class RunData:
    """What :func:`render_report` draws; ``cloud`` (N, 3) m world or None; times in s from the
    recording's start (its first message on any topic)."""

    run_dir: Path
    summary: dict[str, Any]
    metrics: dict[str, Any] | None
    cloud: np.ndarray | None
    safety: list[SafetyRow] = field(default_factory=list)
    faults: list[FaultRow] = field(default_factory=list)
    coverage_map: CoverageMap | None = None
    twin_images: dict[str, bytes] = field(default_factory=dict)
    recording_error: str | None = None
    map_error: str | None = None


def _read_json(path: Path) -> dict[str, Any] | None:
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object")
    return data


def load_run(run_dir: str | Path, namespace: str = "oralscan") -> RunData:
    """Read a run folder.

    Raises:
        FileNotFoundError: no such folder, or no ``runtime_summary.json`` in it.
        ValueError: a JSON file does not parse.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir}: no such run folder")
    summary = _read_json(run_dir / "runtime_summary.json")
    if summary is None:
        raise FileNotFoundError(f"{run_dir}: no runtime_summary.json (not a run folder of oralscan-runtime)")
    run = RunData(run_dir, summary, _read_json(run_dir / "metrics.json"), None)
    if (run_dir / "coverage_map.npz").exists():
        try:
            run.coverage_map = load_coverage_map(run_dir / "coverage_map.npz")
        except ValueError as exc:
            run.map_error = str(exc)
    for name in TWIN_IMAGES:
        if (run_dir / name).is_file():
            run.twin_images[name] = (run_dir / name).read_bytes()
    events: list[tuple[float, str, str]] = []
    mcap = run_dir / "scan.mcap"
    if not mcap.exists():
        run.recording_error = "no scan.mcap in the run folder"
    else:
        events = _read_recording(run, mcap, Keys(namespace))
    run.faults = _distinct_faults(list(summary.get("faults") or []), events)
    return run


TWIN_IMAGES = ("reconstruction.png", "coverage.png")
"""The twin's own pictures in a run folder, embedded as they are."""


def _read_recording(run: RunData, mcap: Path, keys: Keys) -> list[tuple[float, str, str]]:
    """Fill ``run.cloud`` and ``run.safety`` from the recording; return its fault events
    ``(t s from the recording's start, rule, detail)``."""
    cloud_topic, safety_topic = Keys.topic(keys.cloud), Keys.topic(keys.safety_event)
    reactions = {v: n[len("REACTION_"):].lower() for n, _, v in protocol.typestore().fielddefs[protocol.SAFETY_EVENT][0]
                 if n.startswith("REACTION_")}
    rows: dict[str, dict[str, Any]] = {}
    faults: list[tuple[float, str, str]] = []
    t0: int | None = None
    try:
        for raw in read_raw(mcap):                      # every topic: the start is the first message
            t0 = raw.log_time_ns if t0 is None else t0
            if raw.topic not in (cloud_topic, safety_topic):
                continue
            try:
                msg = protocol.decode(raw.typename, raw.payload, raw.typename)
            except ProtocolError as exc:
                raise RecordingError(f"{mcap}: {raw.topic} at log time {raw.log_time_ns} ns does not "
                                     f"decode: {exc}") from exc
            t = (raw.log_time_ns - t0) / 1e9
            if raw.topic == cloud_topic:
                run.cloud = protocol.pointcloud2_arrays(msg)[1]
            elif msg.reaction:
                row = rows.setdefault(msg.rule_name, dict(n=0, reaction=0, first=t, last=t, detail=msg.detail))
                row["n"] += 1
                row["last"] = t
                if msg.reaction >= row["reaction"]:
                    row["reaction"], row["detail"] = int(msg.reaction), msg.detail
                if reactions.get(int(msg.reaction)) == "fault":
                    faults.append((t, msg.rule_name, msg.detail))
    except RecordingError as exc:
        run.recording_error = str(exc)
    run.safety = [SafetyRow(rule, r["n"], reactions.get(r["reaction"], str(r["reaction"])), r["first"],
                            r["last"], r["detail"]) for rule, r in sorted(rows.items(), key=lambda kv: -kv[1]["n"])]
    return faults


def _distinct_faults(summary_faults: list[str], events: list[tuple[float, str, str]]) -> list[FaultRow]:
    """One row per fault rule: the summary's ``"rule: detail"`` strings and the recording's fault
    events of the same rule are the same fault, listed once (first time, number of events)."""
    by_rule: dict[str, dict[str, Any]] = {}
    for t, rule, detail in events:
        row = by_rule.setdefault(rule, dict(first=t, n=0, detail=f"{rule}: {detail}"))
        row["n"] += 1
    for text in summary_faults:
        rule = str(text).split(":", 1)[0].strip()
        row = by_rule.setdefault(rule, dict(first=None, n=0, detail=str(text)))
        row["detail"] = str(text)          # the supervisor's latched text wins over an event's
    return [FaultRow(rule, r["first"], r["n"], r["detail"]) for rule, r in by_rule.items()]


# --------------------------------------------------------------------------------------------
# Pictures (matplotlib Agg → inline PNG)
# --------------------------------------------------------------------------------------------

def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    _pyplot().close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def coverage_curve_png(c_bar: list[float], horizon: int | None) -> str:
    """Inline PNG of the average coverage c̄ (0..1) after each decision step."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 3.2))
    steps = np.arange(1, len(c_bar) + 1)
    ax.plot(steps, c_bar, lw=2, color="#1a7fb8")
    ax.fill_between(steps, c_bar, alpha=0.15, color="#1a7fb8")
    ax.set_xlim(0, max(horizon or 0, len(c_bar), 1))
    ax.set_ylim(0, 1)
    ax.set_xlabel("decision step")
    ax.set_ylabel("average coverage c̄")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def per_tooth_png(per_tooth: dict[int, float]) -> str:
    """Inline PNG of per-tooth coverage bars (FDI numbers, 0..1) with the success line."""
    plt = _pyplot()
    from oralscan.runtime.view_scene import colour_ramp
    teeth = sorted(per_tooth)
    values = np.array([per_tooth[t] for t in teeth], dtype=np.float64)
    fig, ax = plt.subplots(figsize=(7.5, 3.2))
    bars = ax.bar([str(t) for t in teeth], values, color=colour_ramp(values) / 255.0, edgecolor="0.3", lw=0.5)
    ax.bar_label(bars, labels=[f"{v:.2f}" for v in values], fontsize=7, padding=2)
    ax.axhline(SUCCESS_Q10, color="0.2", ls="--", lw=1)
    ax.text(len(teeth) - 0.5, SUCCESS_Q10 + 0.02, f"{SUCCESS_Q10:.2f}", ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("tooth (FDI)")
    ax.set_ylabel("coverage")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def reconstruction_png(cloud: np.ndarray) -> str:
    """Inline PNG of the cloud (N, 3) m from three sides, mm about its centroid."""
    plt = _pyplot()
    P = np.asarray(cloud, dtype=np.float64)
    if len(P) > _MAX_DRAWN_POINTS:
        P = P[::int(np.ceil(len(P) / _MAX_DRAWN_POINTS))]
    P = (P - P.mean(axis=0)) * 1e3
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.3))
    names = "xyz"
    for ax, (title, a, b, depth_axis), sign in zip(axes, _VIEWS, _VIEW_SIGN):
        toward = sign * P[:, depth_axis]
        order = np.argsort(toward)                   # nearer points drawn last
        ax.scatter(P[order, a], P[order, b], c=toward[order], s=0.6, cmap="viridis", linewidths=0)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(f"{names[a]} (mm)")
        ax.set_ylabel(f"{names[b]} (mm)")
        ax.grid(alpha=0.2)
    fig.tight_layout()
    return _png(fig)


def tooth_map_png(cmap: CoverageMap) -> str:
    """Inline PNG of the per-tooth map: every reference sample coloured by the state (covered /
    thin / missed, :func:`state_of`) of its tooth's side, gum grey; the occlusal view (jaw x–y,
    mm) above the buccal and lingual views (the arch unrolled: along-arch u × height z, mm, same
    left-to-right order as the occlusal view), FDI numbers at the teeth."""
    plt = _pyplot()
    from matplotlib.colors import to_rgb
    teeth = cmap.teeth
    colour = np.tile(to_rgb(_GUM_RGB), (len(cmap.points), 1))          # (S, 3) RGB 0..1
    for t in teeth:
        whole = state_of(cmap.coverage(t))
        for g in range(len(SIDES) + 1):
            sel = (cmap.tooth == t) & (cmap.group == g)
            state = state_of(cmap.coverage(t, SIDES[g])) if g < len(SIDES) else whole
            colour[sel] = to_rgb(_STATE_RGB[state])
    fig = plt.figure(figsize=(11, 8.2))
    grid = fig.add_gridspec(3, 1, height_ratios=[3.2, 1, 1])
    ax = fig.add_subplot(grid[0])
    P = cmap.points * 1e3
    order = np.argsort(P[:, 2])                      # occlusal surfaces drawn last (on top)
    ax.scatter(P[order, 0], P[order, 1], c=colour[order], s=2.0, linewidths=0)
    for t in teeth:
        c = P[(cmap.tooth == t) & (cmap.group >= 0)].mean(axis=0)
        ax.text(c[0], c[1], str(t), ha="center", va="center", fontsize=8, weight="bold",
                bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.75))
    ax.set_aspect("equal")
    ax.set_title("occlusal view (from +z)", fontsize=10)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    A = cmap.arch * 1e3
    for row, side in ((1, "buccal"), (2, "lingual")):
        ax = fig.add_subplot(grid[row])
        sel = cmap.group == SIDES.index(side)
        ax.scatter(A[sel, 0], A[sel, 1], c=colour[sel], s=2.0, linewidths=0)
        for t in teeth:
            at = sel & (cmap.tooth == t)
            if np.any(at):
                ax.text(np.median(A[at, 0]), A[at, 1].max() + 1.0, str(t), ha="center", va="bottom", fontsize=7)
        ax.set_title(f"{side} view (arch unrolled)", fontsize=10)
        ax.set_xlabel("along the arch (mm)")
        ax.set_ylabel("z (mm)")
        ax.margins(y=0.35)
    handles = [plt.Line2D([], [], ls="", marker="o", color=_STATE_RGB[k], label=k) for k in STATES]
    handles.append(plt.Line2D([], [], ls="", marker="o", color=_GUM_RGB, label="gum"))
    fig.legend(handles=handles, loc="upper right", ncol=4, fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return _png(fig)


# --------------------------------------------------------------------------------------------
# HTML
# --------------------------------------------------------------------------------------------

_CSS = """
body{font-family:-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:0;background:#f4f6f8;color:#1d2630}
header{background:#1d3557;color:#fff;padding:18px 32px}
header h1{margin:0;font-size:22px} header p{margin:4px 0 0;opacity:.85;font-size:13px}
main{max-width:1100px;margin:0 auto;padding:16px 24px 40px}
section{background:#fff;border-radius:8px;box-shadow:0 1px 3px rgba(0,0,0,.08);margin:16px 0;padding:14px 20px}
h2{font-size:17px;margin:4px 0 10px;color:#1d3557}
table{border-collapse:collapse;font-size:13px} td,th{padding:4px 10px;border-bottom:1px solid #e3e7eb;text-align:left}
th{background:#eef2f5;font-weight:600} td.num{text-align:right;font-variant-numeric:tabular-nums}
img{max-width:100%} .note{color:#5c6b7a;font-size:13px}
.badge{display:inline-block;padding:2px 10px;border-radius:10px;font-weight:600;font-size:13px}
.ok{background:#d8f3dc;color:#1b5e20} .warn{background:#fff3cd;color:#7a5b00} .bad{background:#fde2e1;color:#9b1c1c}
.cards{display:flex;flex-wrap:wrap;gap:12px} .card{background:#eef2f5;border-radius:6px;padding:8px 14px;min-width:120px}
.card b{display:block;font-size:20px} .card span{font-size:12px;color:#5c6b7a}
.teeth{display:flex;flex-wrap:wrap;gap:4px;margin:8px 0}
.tooth{display:inline-flex;flex-direction:column;align-items:center;min-width:44px;padding:3px 4px;border-radius:5px;
color:#fff;font-size:12px;font-weight:600} .tooth small{font-weight:400;font-size:10px}
.covered{background:#2e9e4f} .thin{background:#f0a500} .missed{background:#d62828}
td.covered,td.thin,td.missed{color:#fff}
"""


def _esc(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _num(value: Any, digits: int = 3) -> str:
    if isinstance(value, bool) or value is None:
        return _esc(value)
    if isinstance(value, (int, np.integer)):
        return f"{int(value):,}"
    if isinstance(value, (float, np.floating)):
        return "—" if not np.isfinite(value) else f"{float(value):.{digits}f}"
    return _esc(value)


def _section(sid: str, title: str, body: str) -> str:
    return f'<section id="{sid}"><h2>{_esc(title)}</h2>\n{body}\n</section>'


def _img(src: str, alt: str) -> str:
    return f'<img src="{src}" alt="{_esc(alt)}">'


def _badge(termination: str | None) -> str:
    cls = {"success": "ok", "horizon": "warn", "far": "warn", "stopped": "warn"}.get(termination or "", "bad")
    return f'<span class="badge {cls}">{_esc(termination or "unknown")}</span>'


def _summary(run: RunData) -> str:
    s, m = run.summary, run.metrics or {}
    cards = [("termination", _badge(s.get("termination"))), ("decisions", _num(s.get("steps", 0)))]
    for key, label in (("avg_coverage", "average coverage c̄"), ("c_teeth", "teeth coverage"),
                       ("c_adj_gum", "adjacent-gum coverage"), ("q10", "q10 per-tooth coverage"),
                       ("auc", "coverage AUC"), ("chamfer_distance", "Chamfer distance (m)")):
        if key in m:
            cards.append((label, _num(m[key], 4 if key == "chamfer_distance" else 3)))
    if "success" in m:
        cards.append(("success", _badge("success") if m["success"] else '<span class="badge bad">no</span>'))
    if run.cloud is not None:
        cards.append(("reconstructed points", _num(len(run.cloud))))
    body = '<div class="cards">' + "".join(f"<div class=card><b>{v}</b><span>{_esc(k)}</span></div>"
                                           for k, v in cards) + "</div>"
    if not run.metrics:
        body += '<p class="note">No metrics.json: a hardware run has no ground truth to score.</p>'
    return _section("summary", "Summary", body)


def _coverage_curve(run: RunData) -> str:
    c_bar = (run.metrics or {}).get("coverage_over_steps") or []
    if not c_bar:
        body = '<p class="note">No coverage over steps in this run folder (hardware run, or no step scored).</p>'
    else:
        body = _img(coverage_curve_png([float(c) for c in c_bar], (run.metrics or {}).get("horizon")),
                    "average coverage after each decision step")
    return _section("coverage-over-steps", "Coverage over steps", body)


def _per_tooth(run: RunData) -> str:
    per = {int(k): float(v) for k, v in ((run.metrics or {}).get("per_tooth") or {}).items()}
    if not per:
        body = '<p class="note">No per-tooth coverage in this run folder (hardware run, or an empty reconstruction).</p>'
    else:
        missing = [t for t, c in sorted(per.items()) if c < SUCCESS_Q10]
        body = _img(per_tooth_png(per), "coverage of each tooth")
        body += (f'<p class="note">Below {SUCCESS_Q10:.2f}: {", ".join(map(str, missing))}</p>' if missing
                 else '<p class="note">Every tooth reached the success level.</p>')
    return _section("per-tooth-coverage", "Per-tooth coverage", body)


def _reconstruction(run: RunData) -> str:
    if run.cloud is None or len(run.cloud) == 0:
        why = run.recording_error or "the recording holds no accumulated cloud"
        body = f'<p class="note">No reconstruction to draw: {_esc(why)}.</p>'
    else:
        body = _img(reconstruction_png(run.cloud), "final reconstruction from three sides")
        body += (f'<p class="note">Final accumulated cloud, {len(run.cloud):,} points; colour: distance '
                 'toward the viewer (yellow = nearest).</p>')
    return _section("reconstruction", "Reconstruction from three sides", body)


def _no_map(run: RunData) -> str:
    why = run.map_error or ("no coverage_map.npz in the run folder (hardware run: no reference to score against)"
                            if not run.metrics else "no coverage_map.npz in the run folder (empty reconstruction)")
    return f'<p class="note">No per-tooth map: {_esc(why)}.</p>'


def _tooth_map(run: RunData) -> str:
    cmap = run.coverage_map
    if cmap is None:
        return _section("tooth-map", "What was missed", _no_map(run))
    chips = []
    for t in cmap.teeth:
        whole = state_of(cmap.coverage(t))
        sides = {side: state_of(cmap.coverage(t, side)) for side in SIDES}
        weak = [side for side, st in sides.items() if st != "covered"]
        attrs = " ".join(f'data-{side}="{st}"' for side, st in sides.items())
        chips.append(f'<span class="tooth {whole}" data-tooth="{t}" data-state="{whole}" {attrs} '
                     f'title="{_esc(", ".join(f"{k} {v}" for k, v in sides.items()))}">{t}'
                     f'<small>{_esc("/".join(side[0].upper() for side in weak) or "ok")}</small></span>')
    missed = [t for t in cmap.teeth if state_of(cmap.coverage(t)) == "missed"]
    thin = [t for t in cmap.teeth if state_of(cmap.coverage(t)) == "thin"]
    body = (f'<div class="teeth" id="tooth-states">{"".join(chips)}</div>'
            f'<p class="note">Each tooth: <span class="badge ok">covered</span> ≥ {SUCCESS_Q10:.2f} of its '
            f'reference surface within τ_cov = {cmap.tau_cov * 1e3:.2f} mm, thin ≥ {THIN:.2f}, missed below; '
            'the letters name its sides that are not covered (O occlusal, B buccal, L lingual).</p>'
            + _img(tooth_map_png(cmap), "per-tooth map: occlusal, buccal and lingual views coloured by coverage state")
            + f'<p class="note">Missed teeth: {_esc(", ".join(map(str, missed)) or "none")}; thin: '
            f'{_esc(", ".join(map(str, thin)) or "none")}.</p>')
    return _section("tooth-map", "What was missed", body)


def _region_coverage(run: RunData) -> str:
    cmap = run.coverage_map
    if cmap is None:
        return _section("region-coverage", "Region coverage per tooth", _no_map(run))
    head = "<tr><th>tooth</th><th>whole tooth</th>" + "".join(f"<th>{side}</th>" for side in SIDES) + "</tr>"
    rows = []
    for t in cmap.teeth:
        cells = [cmap.coverage(t)] + [cmap.coverage(t, side) for side in SIDES]
        rows.append(f'<tr data-tooth="{t}"><td>{t}</td>' + "".join(
            f'<td class="num {state_of(c)}">{_num(c, 2)}</td>' if np.isfinite(c) else '<td class="num">—</td>'
            for c in cells) + "</tr>")
    body = (f'<table id="region-table">{head}{"".join(rows)}</table><p class="note">Covered fraction of each '
            'side of each tooth (from coverage_map.npz); — : the side has no reference sample.</p>')
    return _section("region-coverage", "Region coverage per tooth", body)


def _twin_images(run: RunData) -> str:
    if not run.twin_images:
        return _section("twin-images", "The twin's pictures",
                        '<p class="note">No twin pictures in the run folder (hardware run).</p>')
    body = "".join(f'<figure>{_img("data:image/png;base64," + base64.b64encode(data).decode("ascii"), name)}'
                   f"<figcaption class=note>{_esc(name)}</figcaption></figure>"
                   for name, data in run.twin_images.items())
    return _section("twin-images", "The twin's pictures", body)


def _termination(run: RunData) -> str:
    t = run.summary.get("termination")
    text = _TERMINATION_TEXT.get(t or "", "the scan did not end normally")
    m = run.metrics or {}
    steps = f"{run.summary.get('steps', 0)} decisions" + (f" of a horizon of {m['horizon']}" if "horizon" in m else "")
    body = f"<p>{_badge(t)} {_esc(text)}; {_esc(steps)}.</p>"
    return _section("termination", "Termination", body)


def _faults(run: RunData) -> str:
    if run.faults:
        body = ("<p><b>Faults</b> (each once; t from the start of the recording):</p><table id=\"fault-table\">"
                "<tr><th>first (s)</th><th>rule</th><th>events</th><th>fault</th></tr>" + "".join(
                    f'<tr><td class="num">{"—" if f.first_s is None else f"{f.first_s:.2f}"}</td><td>{_esc(f.rule)}</td>'
                    f'<td class="num">{f.occurrences}</td><td>{_esc(f.detail)}</td></tr>' for f in run.faults)
                + "</table>")
    else:
        body = '<p><span class="badge ok">no fault</span> the supervisor latched no fault.</p>'
    if run.safety:
        body += ("<p><b>Safety supervisor events</b> (activations per rule; t from the start of the recording):</p>"
                 "<table><tr><th>rule</th><th>activations</th><th>strongest reaction</th><th>first (s)</th>"
                 "<th>last (s)</th><th>example</th></tr>" + "".join(
                     f'<tr><td>{_esc(r.rule)}</td><td class="num">{r.activations:,}</td><td>{_esc(r.reaction)}</td>'
                     f'<td class="num">{r.first_s:.2f}</td><td class="num">{r.last_s:.2f}</td><td>{_esc(r.detail)}</td></tr>'
                     for r in run.safety) + "</table>")
    elif run.recording_error:
        body += f'<p class="note">Safety events unavailable: {_esc(run.recording_error)}.</p>'
    else:
        body += '<p class="note">The supervisor reported no safety event.</p>'
    return _section("faults", "Faults and safety events", body)


def _timing(run: RunData) -> str:
    s = run.summary
    control, perception, latency = s.get("control") or {}, s.get("perception") or {}, s.get("latency") or {}
    rows = [(f"control tick {k}", control[k]) for k in ("lateness", "wake", "duration") if isinstance(control.get(k), dict)]
    if isinstance(perception.get("step"), dict):
        rows.append(("perception-policy step", perception["step"]))
    rows += [(f"latency {k.replace('_', ' ')}", v) for k, v in latency.items() if isinstance(v, dict)]
    cols = ("n", "p50_ms", "p95_ms", "p99_ms", "max_ms")
    body = ""
    if rows:
        body += ("<table><tr><th></th>" + "".join(f"<th>{_esc(c.replace('_ms', ' (ms)'))}</th>" for c in cols) + "</tr>"
                 + "".join("<tr><td>" + _esc(name) + "</td>" + "".join(
                     f'<td class="num">{_num(v.get(c), 2)}</td>' for c in cols) + "</tr>" for name, v in rows)
                 + "</table>")
    scalars = [(f"control {k.replace('_', ' ')}", v) for k, v in control.items() if not isinstance(v, dict)]
    scalars += [(k.replace("_", " "), v) for k, v in (s.get("counters") or {}).items()]
    scalars += [(f"perception {k.replace('_', ' ')}", v) for k, v in perception.items() if not isinstance(v, dict)]
    scalars += [(f"dropped frames: {k}", v) for k, v in (perception.get("drops") or {}).items()]
    if scalars:
        body += "<p></p><table><tr><th>counter</th><th>value</th></tr>" + "".join(
            f'<tr><td>{_esc(k)}</td><td class="num">{_num(v)}</td></tr>' for k, v in scalars) + "</table>"
    if s.get("priority_error"):
        body += f'<p class="note">Real-time priority: {_esc(s["priority_error"])}</p>'
    return _section("timing", "Timing", body or '<p class="note">No timing figures in runtime_summary.json.</p>')


def render_report(run: RunData) -> str:
    """The whole page (HTML5, self-contained)."""
    m = run.metrics or {}
    subtitle = " · ".join(x for x in (f"run {run.run_dir.name}", f"jaw {m['jaw']}" if "jaw" in m else "",
                                      f"recording {Path(run.summary.get('recording') or 'scan.mcap').name}") if x)
    sections = [_summary(run), _tooth_map(run), _coverage_curve(run), _per_tooth(run), _region_coverage(run),
                _reconstruction(run), _twin_images(run), _termination(run), _faults(run), _timing(run)]
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>OralScan report {_esc(run.run_dir.name)}</title><style>{_CSS}</style></head><body>\n"
            f"<header><h1>OralScan scan report</h1><p>{_esc(subtitle)}</p></header>\n<main>\n"
            + "\n".join(sections) + "\n</main></body></html>\n")


def write_report(run_dir: str | Path, namespace: str = "oralscan") -> Path:
    """Render ``run_dir/report.html``; returns its path (see :func:`load_run` for errors)."""
    run = load_run(run_dir, namespace)
    out = run.run_dir / "report.html"
    out.write_text(render_report(run), encoding="utf-8")
    return out


def main(argv: list[str] | None = None) -> int:
    """``oralscan-report RUN_DIR [--namespace NS]``: exit 0, or 2 when the folder is not a run folder."""
    p = argparse.ArgumentParser(prog="oralscan-report", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path, help="a run folder written by oralscan-runtime")
    p.add_argument("--namespace", default="oralscan", help="bus namespace of the recording's topics")
    args = finish_parser(p).parse_args(argv)
    try:
        out = write_report(args.run_dir, args.namespace)
    except (FileNotFoundError, ValueError) as exc:
        print(f"oralscan-report: {exc}", file=sys.stderr)
        return 2
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
