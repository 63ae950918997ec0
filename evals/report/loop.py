"""The production loop's report: one self-contained HTML page of every round of ``rlpipe loop``
— the deployed checkpoint, each candidate's verdict with its reasons, the exact truth beside
it, and a plot of the true value per round (embedded, nothing fetched)."""

from __future__ import annotations

import base64
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from evals.names import html_text
from evals.report.plots import loop_plot
from evals.report.scorecard import STYLE


def _num(value: Any, spec: str = "+.4f") -> str:
    return format(value, spec) if isinstance(value, int | float) else "–"


def loop_plot_png(rounds: Sequence[Mapping[str, Any]]) -> bytes:
    """:func:`evals.report.plots.loop_plot` as PNG bytes."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "loop.png"
        loop_plot(list(rounds), path)
        return path.read_bytes()


def _round_rows(r: Mapping[str, Any]) -> str:
    d = r["deployed"]
    logs = r["logs"]
    rows = [
        f"<tr><td rowspan={1 + len(r['candidates'])}>{r['round']}</td>"
        f"<td>deployed: <b>{html_text(d['name'])}</b> (since round {d['since_round']})</td>"
        f"<td>—</td><td class=num>{_num(d['true_value_served'])}</td><td class=num>–</td>"
        f"<td>{logs['sessions']} sessions, {logs['staleness']:.0%} of steps by other "
        "checkpoints</td></tr>"
    ]
    for name, c in r["candidates"].items():
        reasons = "".join(f"<li>{html_text(x)}</li>" for x in c["reasons"])
        mark = " (deployed next)" if name == r["shipped"] else ""
        rows.append(
            f"<tr><td>{html_text(name)}{mark}</td>"
            f"<td class={html_text(c['verdict'])}>{html_text(c['verdict'].upper())}</td>"
            f"<td class=num>{_num(c['true_value_served'])}</td>"
            f"<td class=num>{_num(c['true_gain_served'])} "
            f"<span class=muted>({_num(c.get('true_gain'))} as judged)</span></td>"
            f"<td>{html_text(c['truth'] or '–')}<ul>{reasons}</ul></td></tr>"
        )
    return "".join(rows)


def render_loop_report(rounds: Sequence[Mapping[str, Any]], tolerance: float) -> str:
    """The page for a loop's round records (``pipeline.loop.run_round``)."""
    png = base64.b64encode(loop_plot_png(rounds)).decode("ascii")
    first, last = rounds[0]["deployed"]["true_value_served"], _last_deployed_value(rounds)
    optimum = rounds[0]["optimal"]
    share = (last - first) / (optimum - first) if optimum != first else float("nan")
    ships = sum(r["shipped"] is not None for r in rounds)
    false = sum(c["truth"] == "false ship" for r in rounds for c in r["candidates"].values())
    head = (
        f"<h1>rlpipe loop: {len(rounds)} round(s)</h1>"
        f"<p>{ships} round(s) shipped; {false} false ship(s) in the truth (a SHIP lowering the "
        f"served true value by more than {tolerance:g}). Deployed true value "
        f"{first:+.4f} → {last:+.4f}, optimum {optimum:+.4f}: {share:.0%} of the way.</p>"
        f"<img alt='exact true value per round' src='data:image/png;base64,{png}'>"
    )
    table = (
        "<table><tr><th>round</th><th>checkpoint</th><th>verdict</th><th>true value (served)"
        "</th><th>true Δ vs deployed</th><th>truth · reasons / logs</th></tr>"
        + "".join(_round_rows(r) for r in rounds)
        + "</table>"
    )
    return (
        "<!doctype html><html lang=en><head><meta charset=utf-8><title>rlpipe loop</title>"
        f"<style>{STYLE}</style></head><body>{head}{table}</body></html>\n"
    )


def _last_deployed_value(rounds: Sequence[Mapping[str, Any]]) -> float:
    """The served true value of what the last round deployed (its SHIP, else its deployed)."""
    last = rounds[-1]
    if last["shipped"] is None:
        return last["deployed"]["true_value_served"]
    return last["candidates"][last["shipped"]]["true_value_served"]
