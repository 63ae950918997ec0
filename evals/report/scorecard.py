"""The gate's scorecard: one self-contained HTML page from a decision record
(``evals.gates.decide.Decision.to_dict()``, plus the optional ``inputs`` and ``diagnostics`` the
gate stage adds).

The page carries no script, no external resource and a ``default-src 'none'`` content security
policy; plots are inline SVG drawn here. Every string of the record is logged content (check
names, sentences, slice values, category names, paths) and is HTML-escaped wherever it lands,
SVG text and attributes included, so a hostile prompt in the logs stays text.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from numbers import Real
from pathlib import Path
from typing import Any

from evals.gates.policy import AREAS
from evals.names import html_text

DASH = "—"
CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"
OUTCOME_COLOURS = {
    "pass": "#1a7f37",
    "fail": "#cf222e",
    "inconclusive": "#bf8700",
    "skipped": "#6e7781",
    "not_applicable": "#6e7781",
}
VERDICT_WORDS = {"ship": "SHIP", "block": "BLOCK", "inconclusive": "INCONCLUSIVE"}
BASELINE_COLOUR, CANDIDATE_COLOUR = "#8c959f", "#0969da"
MAX_DRIFT_CATEGORIES = 40

STYLE = """
body{font:14px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;color:#1f2328;
margin:0 auto;max-width:1200px;padding:16px 24px 48px}
h1{font-size:16px;font-weight:600;color:#57606a;margin:0 0 4px}
h2{font-size:20px;border-bottom:1px solid #d0d7de;padding-bottom:4px;margin-top:36px}
h3{font-size:15px;margin:20px 0 6px}
.verdict{border-radius:8px;padding:16px 20px;color:#fff;margin:8px 0 16px}
.verdict .word{font-size:56px;font-weight:800;letter-spacing:2px;line-height:1}
.verdict .who{font-size:16px;margin-top:6px}
.v-ship{background:#1a7f37}.v-block{background:#cf222e}.v-inconclusive{background:#bf8700}
.v-unknown{background:#57606a}
.box{border:1px solid #d0d7de;border-radius:6px;padding:8px 16px;margin:10px 0}
.box.warn{background:#fff8c5;border-color:#d4a72c}
table{border-collapse:collapse;width:100%;margin:8px 0;font-size:13px}
th,td{border:1px solid #d0d7de;padding:4px 6px;text-align:left;vertical-align:top}
th{background:#f6f8fa}
td.num{font-variant-numeric:tabular-nums;white-space:nowrap}
.badge{display:inline-block;border-radius:10px;padding:1px 8px;color:#fff;font-size:12px;
font-weight:600}
.o-pass{background:#1a7f37}.o-fail{background:#cf222e}.o-inconclusive{background:#bf8700}
.o-skipped,.o-not_applicable,.o-unknown{background:#6e7781}
figure{margin:10px 0}figcaption{color:#57606a;font-size:12px}
svg{max-width:100%;height:auto;font-family:system-ui,sans-serif}
code{font-size:12px;white-space:nowrap}
code.wrap{white-space:normal;overflow-wrap:anywhere}
.muted{color:#57606a}
"""


# ---- text and numbers -------------------------------------------------------------------------
def _esc(value: Any) -> str:
    """The logged value as HTML text, quotes escaped too (safe in attributes); None → "—"."""
    return DASH if value is None else html_text(value)


def _fmt(value: Any, spec: str = "+.4g") -> str:
    """A number in ``spec``, or "—" for None, NaN, ±inf and anything that is not a number."""
    if isinstance(value, bool) or not isinstance(value, Real):
        return DASH
    x = float(value)
    return format(x, spec) if math.isfinite(x) else DASH


def _finite(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, Real):
        return None
    x = float(value)
    return x if math.isfinite(x) else None


def _str(value: Any) -> str:
    return value if isinstance(value, str) else ""


def _map(value: Any) -> Mapping[str, Any]:
    return value if isinstance(value, Mapping) else {}


def _list(value: Any) -> list[Any]:
    return list(value) if isinstance(value, list | tuple) else []


def _clip(text: str, n: int) -> str:
    """``text`` cut to ``n`` characters (before escaping, so no entity is cut)."""
    return text if len(text) <= n else text[: n - 1] + "…"


def _outcome(value: Any) -> str:
    """The outcome's CSS/colour key: one of ours, never the logged string itself."""
    key = _str(value)
    return key if key in OUTCOME_COLOURS else "unknown"


def _badge(outcome: Any) -> str:
    return f'<span class="badge o-{_outcome(outcome)}">{_esc(outcome)}</span>'


def _interval(c: Mapping[str, Any]) -> str:
    return f"{_fmt(c.get('delta'))} [{_fmt(c.get('ci_low'))}, {_fmt(c.get('ci_high'))}]"


def _items(values: Sequence[Any]) -> str:
    return "".join(f"<li>{_esc(v)}</li>" for v in values)


# ---- the page ---------------------------------------------------------------------------------
def render_scorecard(decision: Mapping[str, Any]) -> str:
    """The scorecard of ``decision`` as one HTML document: the verdict and its reasons, per area
    a table and a forest plot of the checks, every slice, the drift charts, the estimator
    diagnostics and the inputs the decision was made from."""
    checks = [_map(c) for c in _list(decision.get("checks"))]
    verdict = _str(decision.get("verdict"))
    word = VERDICT_WORDS.get(verdict, verdict.upper() or "UNKNOWN")
    title = f"{word}: {_str(decision.get('candidate'))} vs {_str(decision.get('baseline'))}"
    body = [
        _header(decision, checks, word),
        *_area_sections(checks),
        _slice_section(checks),
        _drift_section(checks),
        _diagnostics_section(decision),
        _provenance_section(decision),
    ]
    return (
        "<!DOCTYPE html>\n"
        '<html lang="en"><head><meta charset="utf-8">\n'
        f'<meta http-equiv="Content-Security-Policy" content="{CSP}">\n'
        '<meta name="viewport" content="width=device-width,initial-scale=1">\n'
        f"<title>Gate scorecard: {_esc(title)}</title>\n"
        f"<style>{STYLE}</style></head>\n<body>\n" + "\n".join(p for p in body if p) + "\n"
        "</body></html>\n"
    )


def write_scorecard(decision: Mapping[str, Any], path: Path) -> Path:
    """Write :func:`render_scorecard` of ``decision`` to ``path`` (UTF-8; a lone surrogate, which
    UTF-8 cannot encode, as ``?``) and return ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render_scorecard(decision), encoding="utf-8", errors="replace")
    return path


def _header(decision: Mapping[str, Any], checks: list[Mapping[str, Any]], word: str) -> str:
    verdict = _str(decision.get("verdict"))
    css = verdict if verdict in VERDICT_WORDS else "unknown"
    counts = {o: sum(_str(c.get("outcome")) == o for c in checks) for o in OUTCOME_COLOURS}
    tally = ", ".join(f"{n} {o}" for o, n in counts.items() if n)
    parts = [
        "<header>",
        "<h1>Regression gate scorecard</h1>",
        f'<div class="verdict v-{css}"><div class="word">{_esc(word)}</div>',
        f'<div class="who">candidate <b>{_esc(decision.get("candidate"))}</b> vs baseline '
        f"<b>{_esc(decision.get('baseline'))}</b> · {len(checks)} checks ({tally or 'none'})"
        f" · exit code {_fmt(decision.get('exit_code'), '.0f')}</div></div>",
    ]
    reasons = _list(decision.get("reasons"))
    if reasons:
        parts.append(f'<div class="box"><h3>Why</h3><ol>{_items(reasons)}</ol></div>')
    warnings = _list(decision.get("warnings"))
    diagnostics = _list(decision.get("diagnostics"))
    if warnings or diagnostics:
        more = (
            f'<p><a href="#diagnostics">{len(diagnostics)} estimator diagnostics warn</a></p>'
            if diagnostics
            else ""
        )
        parts.append(
            f'<div class="box warn"><h3>Warnings</h3><ul>{_items(warnings)}</ul>{more}</div>'
        )
    parts.append("</header>")
    return "\n".join(parts)


# ---- areas: table and forest plot -------------------------------------------------------------
def _area_sections(checks: list[Mapping[str, Any]]) -> list[str]:
    """One section per area that has checks, in the policy's area order; areas outside it last,
    so no check is hidden."""
    areas = [a for a in AREAS if any(c.get("area") == a for c in checks)]
    areas += list(dict.fromkeys(_str(c.get("area")) for c in checks if c.get("area") not in AREAS))
    return [_area_section(a, [c for c in checks if _str(c.get("area")) == a]) for a in areas]


def _area_section(area: str, checks: list[Mapping[str, Any]]) -> str:
    rows = "\n".join(_check_row(c) for c in checks)
    table = (
        "<table><thead><tr><th>check</th><th>metric</th><th>estimator</th><th>role</th>"
        "<th>candidate / baseline</th><th>Δ [interval]</th><th>threshold θ (margin)</th>"
        f"<th>outcome</th><th>why</th></tr></thead><tbody>\n{rows}\n</tbody></table>"
    )
    plotted = [c for c in checks if _forest_row(c) is not None]
    figure = ""
    if plotted:
        figure = (
            f"<figure>{_forest_svg(plotted)}<figcaption>Δ (dot) and its interval (bar) per check,"
            " each row on its own scale (ends labelled); dashed line: the check's threshold θ;"
            " grey line: 0. Colour: outcome.</figcaption></figure>"
        )
    return f"<section><h2>{_esc(area or '(no area)')}</h2>\n{table}\n{figure}</section>"


def _check_row(c: Mapping[str, Any]) -> str:
    comparison = _map(c.get("comparison"))
    role = _esc(c.get("role"))
    if c.get("severity") == "warn":
        role += ' <span class="muted">(warn only)</span>'
    if c.get("role") == "drift":
        delta = f"PSI {_fmt(c.get('candidate_value'), '.3f')}"
        threshold = f"fail at {_fmt(c.get('margin'), '.3g')}"
        values = DASH
    else:
        delta = _interval(comparison) if comparison else DASH
        threshold = f"{_fmt(comparison.get('threshold'))} ({_fmt(c.get('margin'), '.4g')})"
        values = f"{_fmt(c.get('candidate_value'), '.4g')} / {_fmt(c.get('baseline_value'), '.4g')}"
    return (
        f"<tr><td><b>{_esc(c.get('name'))}</b></td><td><code>{_esc(c.get('metric'))}</code></td>"
        f"<td>{_esc(c.get('estimator'))}</td><td>{role}</td><td class=num>{values}</td>"
        f"<td class=num>{delta}</td><td class=num>{threshold}</td>"
        f"<td>{_badge(c.get('outcome'))}</td><td>{_esc(c.get('sentence'))}</td></tr>"
    )


def _forest_row(c: Mapping[str, Any]) -> tuple[float, float, float, float | None] | None:
    """(Δ, low, high, θ) of a check with a finite comparison, else None."""
    comparison = _map(c.get("comparison"))
    delta, low, high = (_finite(comparison.get(k)) for k in ("delta", "ci_low", "ci_high"))
    if delta is None or low is None or high is None:
        return None
    return delta, low, high, _finite(comparison.get("threshold"))


def _forest_svg(checks: list[Mapping[str, Any]]) -> str:
    """A forest plot: one row per check, Δ's interval as a bar, Δ as a dot, θ dashed, 0 grey.
    Metrics of one area have different units (ms, rates), so every row has its own scale."""
    width, row_h, left, right = 900, 40, 190, 640
    rows = []
    for i, c in enumerate(checks):
        row = _forest_row(c)
        assert row is not None
        delta, low, high, threshold = row
        lo, hi = _domain([delta, low, high, 0.0] + ([threshold] if threshold is not None else []))
        x = _linear(lo, hi, left, right)

        y = i * row_h + 16
        colour = OUTCOME_COLOURS.get(_outcome(c.get("outcome")), "#6e7781")
        name = _str(c.get("name"))
        parts = [
            f"<g><title>{_esc(name)}: {_esc(c.get('sentence'))}</title>",
            f'<rect x="0" y="{y - 14}" width="{width}" height="{row_h}" '
            f'fill="{"#f6f8fa" if i % 2 else "#ffffff"}"/>',
            f'<text x="8" y="{y + 4}" font-size="13" font-weight="600">{_esc(_clip(name, 24))}'
            "</text>",
            f'<line x1="{left}" y1="{y}" x2="{right}" y2="{y}" stroke="#d0d7de"/>',
            f'<line x1="{x(0.0):.1f}" y1="{y - 12}" x2="{x(0.0):.1f}" y2="{y + 12}" '
            'stroke="#8c959f" stroke-width="1.5"/>',
        ]
        if threshold is not None:
            parts.append(
                f'<line x1="{x(threshold):.1f}" y1="{y - 13}" x2="{x(threshold):.1f}" '
                f'y2="{y + 13}" stroke="#1f2328" stroke-width="1.5" stroke-dasharray="4 3"/>'
            )
        parts += [
            f'<rect x="{x(low):.1f}" y="{y - 4}" width="{max(x(high) - x(low), 1.0):.1f}" '
            f'height="8" rx="2" fill="{colour}" fill-opacity="0.45"/>',
            f'<circle cx="{x(delta):.1f}" cy="{y}" r="5" fill="{colour}"/>',
            f'<text x="{left}" y="{y + 20}" font-size="9" fill="#57606a">{_fmt(lo)}</text>',
            f'<text x="{right}" y="{y + 20}" font-size="9" fill="#57606a" '
            f'text-anchor="end">{_fmt(hi)}</text>',
            f'<text x="{right + 14}" y="{y + 4}" font-size="12">'
            f"{_interval(_map(c.get('comparison')))} θ {_fmt(threshold)}</text></g>",
        ]
        rows.append("".join(parts))
    height = len(checks) * row_h + 4
    return (
        f'<svg viewBox="0 0 {width} {height}" width="{width}" height="{height}" role="img" '
        f'aria-label="forest plot of {len(checks)} checks">' + "\n".join(rows) + "</svg>"
    )


def _linear(lo: float, hi: float, left: float, right: float) -> Callable[[float], float]:
    """The map of [lo, hi] onto the pixels [left, right]."""
    return lambda v: left + (v - lo) / (hi - lo) * (right - left)


def _domain(values: list[float]) -> tuple[float, float]:
    """[min, max] of ``values`` padded by 8% of the span (1 when all values are equal)."""
    lo, hi = min(values), max(values)
    span = hi - lo or max(abs(hi), 1.0)
    return lo - 0.08 * span, hi + 0.08 * span


# ---- slices -----------------------------------------------------------------------------------
def _slice_section(checks: list[Mapping[str, Any]]) -> str:
    rows = []
    for c in checks:
        for s in (_map(s) for s in _list(c.get("slices"))):
            comparison = _map(s.get("comparison"))
            n = (
                f"{_fmt(comparison.get('n_candidate'), '.0f')} / "
                f"{_fmt(comparison.get('n_baseline'), '.0f')}"
                if comparison
                else DASH
            )
            rows.append(
                f"<tr><td>{_esc(c.get('name'))}</td>"
                f"<td><code>{_esc(s.get('key'))}={_esc(s.get('value'))}</code></td>"
                f"<td class=num>{n}</td>"
                f"<td class=num>{_interval(comparison) if comparison else DASH}</td>"
                f"<td class=num>{_fmt(s.get('p_adjusted'), '.3g')}</td>"
                f"<td>{_badge(s.get('outcome'))}</td><td>{_esc(s.get('sentence'))}</td></tr>"
            )
    if not rows:
        return ""
    return (
        "<section><h2>Slices</h2><table><thead><tr><th>check</th><th>slice</th>"
        "<th>n (candidate / baseline)</th><th>Δ [interval]</th><th>adjusted p</th>"
        "<th>outcome</th><th>why</th></tr></thead><tbody>\n"
        + "\n".join(rows)
        + "\n</tbody></table></section>"
    )


# ---- drift ------------------------------------------------------------------------------------
def _drift_section(checks: list[Mapping[str, Any]]) -> str:
    drift = [c for c in checks if c.get("role") == "drift"]
    if not drift:
        return ""
    parts = ["<section><h2>Drift</h2>"]
    for c in drift:
        records = _map(c.get("records"))
        candidate, baseline = _map(records.get("candidate")), _map(records.get("baseline"))
        parts.append(f"<h3>{_esc(c.get('name'))} {_badge(c.get('outcome'))}</h3>")
        parts.append(f"<p>{_esc(c.get('sentence'))}</p>")
        shares = _shares(baseline.get("distribution")), _shares(candidate.get("distribution"))
        if shares[0] and shares[1] and len(shares[0]) == len(shares[1]):
            names = _list(candidate.get("categories")) or _list(baseline.get("categories"))
            if len(names) != len(shares[0]):
                names = [str(i) for i in range(len(shares[0]))]
            parts.append(f"<figure>{_drift_svg([str(n) for n in names], *shares)}</figure>")
        else:
            parts.append('<p class="muted">No matching category shares in the records.</p>')
    parts.append("</section>")
    return "\n".join(parts)


def _shares(distribution: Any) -> list[float]:
    """Counts or shares as shares summing to 1; [] when any entry is not a finite number ≥ 0."""
    values = [_finite(v) for v in _list(distribution)]
    if not values or any(v is None or v < 0 for v in values):
        return []
    total = sum(v for v in values if v is not None)
    return [v / total for v in values if v is not None] if total > 0 else []


def _drift_svg(names: list[str], baseline: list[float], candidate: list[float]) -> str:
    """Grouped bars of baseline and candidate shares per category; past
    ``MAX_DRIFT_CATEGORIES`` categories, only the ones whose share moved most."""
    order = list(range(len(names)))
    if len(order) > MAX_DRIFT_CATEGORIES:
        moved = sorted(order, key=lambda i: -abs(candidate[i] - baseline[i]))
        order = sorted(moved[:MAX_DRIFT_CATEGORIES])
    top = max(max(baseline[i], candidate[i]) for i in order)
    y_max = min(1.0, max(0.1, math.ceil(top * 10) / 10))
    group = max(24.0, min(110.0, 820.0 / len(order)))
    left, plot_h, top_pad = 48, 200, 24
    width = int(left + group * len(order) + 16)
    height = top_pad + plot_h + 90

    def y(share: float) -> float:
        return top_pad + plot_h * (1 - share / y_max)

    parts = [
        f'<svg viewBox="0 0 {width} {height}" width="{width}" height="{height}" role="img" '
        f'aria-label="baseline and candidate shares of {len(order)} categories">',
        f'<rect x="{left}" y="4" width="10" height="10" fill="{BASELINE_COLOUR}"/>'
        f'<text x="{left + 14}" y="13" font-size="11">baseline</text>'
        f'<rect x="{left + 80}" y="4" width="10" height="10" fill="{CANDIDATE_COLOUR}"/>'
        f'<text x="{left + 94}" y="13" font-size="11">candidate</text>',
    ]
    step = next(s for s in (0.02, 0.05, 0.1, 0.2) if y_max / s <= 6)
    for k in range(round(y_max / step) + 1):
        share = k * step
        parts.append(
            f'<line x1="{left}" y1="{y(share):.1f}" x2="{width - 8}" y2="{y(share):.1f}" '
            f'stroke="#d0d7de"/><text x="{left - 4}" y="{y(share) + 4:.1f}" font-size="10" '
            f'text-anchor="end">{_fmt(share, ".0%")}</text>'
        )
    bar = group * 0.36
    for j, i in enumerate(order):
        x0 = left + j * group + group * 0.14
        label_x, label_y = left + (j + 0.5) * group, top_pad + plot_h + 12
        tip = f"{names[i]}: baseline {baseline[i]:.1%}, candidate {candidate[i]:.1%}"
        parts.append(
            f"<g><title>{_esc(tip)}</title>"
            f'<rect x="{x0:.1f}" y="{y(baseline[i]):.1f}" width="{bar:.1f}" '
            f'height="{plot_h * baseline[i] / y_max:.1f}" fill="{BASELINE_COLOUR}"/>'
            f'<rect x="{x0 + bar:.1f}" y="{y(candidate[i]):.1f}" width="{bar:.1f}" '
            f'height="{plot_h * candidate[i] / y_max:.1f}" fill="{CANDIDATE_COLOUR}"/>'
            f'<text x="{label_x:.1f}" y="{label_y:.1f}" font-size="11" text-anchor="end" '
            f'transform="rotate(-35 {label_x:.1f} {label_y:.1f})">{_esc(_clip(names[i], 20))}'
            "</text></g>"
        )
    parts.append("</svg>")
    return "\n".join(parts)


# ---- diagnostics and provenance ---------------------------------------------------------------
def _diagnostics_section(decision: Mapping[str, Any]) -> str:
    diagnostics = _list(decision.get("diagnostics"))
    body = f"<ul>{_items(diagnostics)}</ul>" if diagnostics else '<p class="muted">None.</p>'
    return f'<section id="diagnostics"><h2>Estimator diagnostics</h2>{body}</section>'


def _provenance_section(decision: Mapping[str, Any]) -> str:
    inputs = [_map(i) for i in _list(decision.get("inputs"))]
    rows = "".join(
        f"<tr><td>{_esc(i.get('name'))}</td>"
        f"<td><code class=wrap>{_esc(i.get('fingerprint'))}</code></td>"
        f"<td><code class=wrap>{_esc(i.get('path'))}</code></td></tr>"
        for i in inputs
    )
    table = (
        "<table><thead><tr><th>input</th><th>fingerprint</th><th>path</th></tr></thead>"
        f"<tbody>{rows}</tbody></table>"
        if rows
        else '<p class="muted">No inputs recorded.</p>'
    )
    return (
        "<section><h2>Inputs and policy</h2>"
        f"<p>Policy <b>{_esc(decision.get('policy_name'))}</b>, digest "
        f"<code class=wrap>{_esc(decision.get('policy_digest'))}</code>; decision format version "
        f"{_fmt(decision.get('version'), '.0f')}.</p>{table}</section>"
    )
