"""Rows of the fault table, their verdicts, and the table as Markdown."""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["Row", "ROWS", "table_markdown"]


@dataclass
class Row:
    """One injected fault and what the system did.

    Attributes:
        fault: what was injected.
        expected: the specified reaction (PASS, HOLD, FAULT, REJECT …) with its rule.
        observed: the strongest reaction seen for the fault's rules (and any other fault).
        deadline_ms: the specified deadline (None: none applies).
        latency_ms: injection → first matching safety event (event stamp), None if none.
        violations: commands the runtime sent outside the FR3 limits during the window.
        recorded: whether the recording holds the observed events ("—" when none are expected).
        verdict: "ok", or "BUG: …" for a known defect (the test is xfail(strict=True)).
        test: the pytest node that proves it.
        notes: background events and counters worth reading.
    """

    fault: str
    expected: str
    observed: str = ""
    deadline_ms: float | None = None
    latency_ms: float | None = None
    violations: int = 0
    recorded: str = "—"
    verdict: str = ""
    test: str = ""
    notes: list[str] = field(default_factory=list)


ROWS: list[Row] = []
"""Every row produced in this pytest session, in order."""


def _ms(v: float | None) -> str:
    return "—" if v is None else f"{v:.0f}"


def table_markdown(rows: list[Row]) -> str:
    """The rows as a Markdown table (one line per fault)."""
    head = ("| fault | expected | observed | deadline ms | worst latency ms | limit violations | "
            "recorded | verdict | test |\n|---|---|---|---|---|---|---|---|---|\n")
    lines = [f"| {r.fault} | {r.expected} | {r.observed} | {_ms(r.deadline_ms)} | {_ms(r.latency_ms)} | "
             f"{r.violations} | {r.recorded} | {r.verdict} | `{r.test}` |" for r in rows]
    return head + "\n".join(lines) + "\n"
