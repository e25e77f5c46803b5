"""``oralscan-report RUN_DIR``: one self-contained HTML page per scan, ``RUN_DIR/report.html``.

    oralscan-report runs/20261213T060116_129083Z      # then open report.html in any browser

The page needs no network access: the pictures are PNGs inlined as base64 ``data:`` URIs, the
style is inline CSS, and there is no script. It is built from what a run folder holds
(``oralscan-runtime`` writes it):

- ``runtime_summary.json``: termination, faults, timing (control ticks, lateness, perception step,
  frame-to-command latency) and counters;
- ``metrics.json`` (twin runs): the paper's metrics, per-tooth coverage and the coverage over steps;
  a hardware run has no ground truth, and the page says so in those sections;
- ``scan.mcap``: the final accumulated cloud (the last ``/<ns>/runtime/cloud``), drawn from three
  sides (occlusal, front, side; orthographic, coloured by the distance toward the viewer), and the
  safety supervisor's events (``/<ns>/runtime/safety_event``), read with
  :func:`oralscan.runtime.recorder.read_messages`.

Sections (each an ``<section id=…>``, :data:`SECTIONS`): summary, coverage-over-steps,
per-tooth-coverage, reconstruction, termination, faults, timing.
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
from oralscan.runtime.recorder import RecordingError, read_messages

__all__ = ["SECTIONS", "SUCCESS_Q10", "SafetyRow", "RunData", "load_run", "render_report",
           "write_report", "main"]

SECTIONS: tuple[str, ...] = ("summary", "coverage-over-steps", "per-tooth-coverage", "reconstruction",
                             "termination", "faults", "timing")
"""The ``id`` of every section of the page, in order."""

SUCCESS_Q10 = 0.85
"""Success: the 10th percentile of per-tooth coverage reaches this (the paper's criterion)."""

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


@dataclass
class RunData:
    """What :func:`render_report` draws; ``cloud`` (N, 3) m world or None; times in s from the
    recording's first message."""

    run_dir: Path
    summary: dict[str, Any]
    metrics: dict[str, Any] | None
    cloud: np.ndarray | None
    safety: list[SafetyRow] = field(default_factory=list)
    fault_events: list[tuple[float, str]] = field(default_factory=list)
    recording_error: str | None = None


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
    mcap = run_dir / "scan.mcap"
    if not mcap.exists():
        run.recording_error = "no scan.mcap in the run folder"
        return run
    keys = Keys(namespace)
    cloud_topic, safety_topic = Keys.topic(keys.cloud), Keys.topic(keys.safety_event)
    reactions = {v: n[len("REACTION_"):].lower() for n, _, v in protocol.typestore().fielddefs[protocol.SAFETY_EVENT][0]
                 if n.startswith("REACTION_")}
    rows: dict[str, dict[str, Any]] = {}
    t0: int | None = None
    try:
        for rec in read_messages(mcap, [cloud_topic, safety_topic]):
            t0 = rec.log_time_ns if t0 is None else t0
            t = (rec.log_time_ns - t0) / 1e9
            if rec.topic == cloud_topic:
                run.cloud = protocol.pointcloud2_arrays(rec.msg)[1]
            elif rec.msg.reaction:
                ev = rec.msg
                row = rows.setdefault(ev.rule_name, dict(n=0, reaction=0, first=t, last=t, detail=ev.detail))
                row["n"] += 1
                row["last"] = t
                if ev.reaction >= row["reaction"]:
                    row["reaction"], row["detail"] = int(ev.reaction), ev.detail
                if reactions.get(int(ev.reaction)) == "fault":
                    run.fault_events.append((t, f"{ev.rule_name}: {ev.detail}"))
    except RecordingError as exc:
        run.recording_error = str(exc)
    run.safety = [SafetyRow(rule, r["n"], reactions.get(r["reaction"], str(r["reaction"])), r["first"],
                            r["last"], r["detail"]) for rule, r in sorted(rows.items(), key=lambda kv: -kv[1]["n"])]
    return run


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


def _termination(run: RunData) -> str:
    t = run.summary.get("termination")
    text = _TERMINATION_TEXT.get(t or "", "the scan did not end normally")
    m = run.metrics or {}
    steps = f"{run.summary.get('steps', 0)} decisions" + (f" of a horizon of {m['horizon']}" if "horizon" in m else "")
    body = f"<p>{_badge(t)} {_esc(text)}; {_esc(steps)}.</p>"
    return _section("termination", "Termination", body)


def _faults(run: RunData) -> str:
    faults = list(run.summary.get("faults") or [])
    body = ("<p><b>Faults:</b></p><ul>" + "".join(f"<li>{_esc(f)}</li>" for f in faults) + "</ul>"
            if faults else '<p><span class="badge ok">no fault</span> the supervisor latched no fault.</p>')
    if run.fault_events:
        body += "<table><tr><th>t (s)</th><th>fault event</th></tr>" + "".join(
            f'<tr><td class="num">{t:.2f}</td><td>{_esc(d)}</td></tr>' for t, d in run.fault_events[:50]) + "</table>"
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
    sections = [_summary(run), _coverage_curve(run), _per_tooth(run), _reconstruction(run), _termination(run),
                _faults(run), _timing(run)]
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
    args = p.parse_args(argv)
    try:
        out = write_report(args.run_dir, args.namespace)
    except (FileNotFoundError, ValueError) as exc:
        print(f"oralscan-report: {exc}", file=sys.stderr)
        return 2
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
