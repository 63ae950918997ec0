"""The run report: one self-contained HTML page for a whole ``rlpipe run``.

Per stage: its status, fingerprint and duration, a link to its artifact directory and to the
files a person opens first (reports, scorecards), its headline metric records, and its plots
embedded as data URIs; at the top, every gate decision. Nothing is fetched from outside the
page, so it can be mailed or attached to a ticket as it is.
"""

from __future__ import annotations

import base64
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from evals.names import html_text
from evals.records import MetricRecord
from evals.report.scorecard import STYLE

MAX_RECORDS = 12


@dataclass(frozen=True)
class StageView:
    """What the page shows of one stage (read from its artifact by the caller)."""

    name: str
    status: str
    fingerprint: str
    duration_s: float
    href: str  # link to the artifact directory, relative to the page
    error: str | None = None
    documents: Sequence[tuple[str, str]] = ()  # (label, href)
    records: Sequence[MetricRecord] = ()
    plots: Sequence[tuple[str, bytes]] = ()  # (caption, PNG bytes)
    notes: Mapping[str, Any] = field(default_factory=dict)


_e = html_text


def _number(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, int | float) and not isinstance(value, bool) else "–"


def _record_row(r: MetricRecord) -> str:
    interval = ""
    if r.ci_low is not None and r.ci_high is not None:
        interval = f"[{_number(r.ci_low)}, {_number(r.ci_high)}]"
    slices = ", ".join(f"{k}={v}" for k, v in sorted(r.slice.items()))
    flag = " <span class=muted>(not reliable)</span>" if r.reliable is False else ""
    return (
        f"<tr><td>{_e(r.name)}</td><td>{_e(r.target or '')}</td>"
        f"<td>{_e(r.method)}</td><td>{_e(slices)}</td>"
        f"<td class=num>{_number(r.value)}</td><td class=num>{_e(interval)}{flag}</td></tr>"
    )


def _stage_section(stage: StageView) -> str:
    parts = [
        f"<h2 id='{_e(stage.name)}'>{_e(stage.name)} "
        f"<span class='badge o-{'pass' if stage.status in ('completed', 'skipped') else 'fail'}'>"
        f"{_e(stage.status)}</span></h2>",
        f"<p><code>{_e(stage.fingerprint)}</code> · {stage.duration_s:.1f} s · "
        f"<a href='{_e(stage.href)}'>artifact</a>"
        + "".join(f" · <a href='{_e(href)}'>{_e(label)}</a>" for label, href in stage.documents)
        + "</p>",
    ]
    if stage.error:
        parts.append(f"<div class='box warn'>{_e(stage.error)}</div>")
    if stage.notes:
        parts.append(
            "<p class=muted>"
            + " · ".join(f"{_e(k)}: {_e(v)}" for k, v in stage.notes.items())
            + "</p>"
        )
    if stage.records:
        shown = list(stage.records)[:MAX_RECORDS]
        more = len(stage.records) - len(shown)
        parts.append(
            "<table><thead><tr><th>metric</th><th>target</th><th>method</th><th>slice</th>"
            "<th>value</th><th>interval</th></tr></thead><tbody>"
            + "".join(_record_row(r) for r in shown)
            + "</tbody></table>"
        )
        if more:
            parts.append(f"<p class=muted>… and {more} more records in metrics.json</p>")
    for caption, png in stage.plots:
        data = base64.b64encode(png).decode("ascii")
        parts.append(
            f"<figure><img alt='{_e(caption)}' src='data:image/png;base64,{data}' "
            f"style='max-width:100%'><figcaption>{_e(caption)}</figcaption></figure>"
        )
    return "\n".join(parts)


def _decisions_section(decisions: Mapping[str, Mapping[str, Any]], gate_href: str) -> str:
    if not decisions:
        return ""
    rows = []
    for candidate, d in decisions.items():
        verdict = str(d.get("verdict", "unknown"))
        badge = {"ship": "o-pass", "block": "o-fail"}.get(verdict, "o-inconclusive")
        reasons = "".join(f"<li>{_e(r)}</li>" for r in d.get("reasons", []))
        card = f"{gate_href}/{d['scorecard']}" if d.get("scorecard") else gate_href
        rows.append(
            f"<tr><td>{_e(candidate)}</td><td><span class='badge {badge}'>{_e(verdict)}</span>"
            f"</td><td>{_e(d.get('baseline', ''))}</td><td><ul>{reasons}</ul></td>"
            f"<td><a href='{_e(card)}'>scorecard</a></td></tr>"
        )
    return (
        "<h2>Decisions</h2><table><thead><tr><th>candidate</th><th>verdict</th>"
        "<th>baseline</th><th>reasons</th><th></th></tr></thead><tbody>"
        + "".join(rows)
        + "</tbody></table>"
    )


def render_run_report(
    record: Mapping[str, Any],
    stages: Sequence[StageView],
    decisions: Mapping[str, Mapping[str, Any]] | None = None,
    gate_href: str = "",
) -> str:
    """The page for one run record (``runs/<run_id>.json``) and what its stages published."""
    ok = all(s.status in ("completed", "skipped") for s in stages)
    index = " · ".join(f"<a href='#{_e(s.name)}'>{_e(s.name)}</a>" for s in stages)
    body = [
        f"<h1>rlpipe run {_e(record.get('run_id', ''))}</h1>",
        f"<p>{_e(record.get('started_at', ''))} → {_e(record.get('finished_at', ''))} · code "
        f"<code>{_e(record.get('code_version', ''))}</code> · "
        f"{'every stage completed or was up to date' if ok else 'a stage failed'}</p>",
        f"<p>{index}</p>",
        _decisions_section(decisions or {}, gate_href),
        *(_stage_section(s) for s in stages),
    ]
    return (
        "<!doctype html><html lang=en><head><meta charset=utf-8>"
        f"<title>rlpipe run {_e(record.get('run_id', ''))}</title><style>{STYLE}</style>"
        "</head><body>" + "\n".join(part for part in body if part) + "</body></html>\n"
    )
