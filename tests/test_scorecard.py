"""The gate's HTML scorecard: what it shows, that it is one self-contained file, and that logged
text cannot run in it, checked on the HTML text and in headless Chromium."""

from __future__ import annotations

import html
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from evals.gates.decide import Measurement, UnitValues, decide
from evals.gates.policy import GateCheck, GatePolicy
from evals.records import MetricRecord
from evals.report.scorecard import render_scorecard, write_scorecard

N = 200
BLOCK_RED = (207, 34, 46)

# Payloads whose *effect* differs from their text: they write PWNED into the DOM only if they run.
SCRIPT = "<script>document.body.setAttribute('data-s','PW'+'NED')</script>"
IMG = "\"><img src=x onerror=\"document.body.setAttribute('data-i','PW'+'NED')\">"
SVG_BREAK = "</svg><script>document.body.setAttribute('data-v','PW'+'NED')</script>"
EFFECTS = (SCRIPT, IMG, SVG_BREAK)
# The classic ones; not for the browser, where a running alert() would hang headless Chromium.
ALERTS = ("<script>alert(1)</script>", '"><img src=x onerror=alert(1)>', "</svg><script>")


# ---- decisions ---------------------------------------------------------------------------------
def measurement(values, *, higher=True, **slices) -> Measurement:
    values = np.asarray(values, dtype=np.float64)
    keys = np.array([f"u{i}" for i in range(len(values))])
    record = MetricRecord(
        name="m", value=values.mean(), method="test", n=len(values), higher_is_better=higher
    )
    return Measurement(
        record, UnitValues(keys, values, {k: np.asarray(v) for k, v in slices.items()})
    )


def drift_record(shares, categories) -> Measurement:
    record = MetricRecord(
        name="action_distribution",
        value=0.0,
        method="mean_action_probs",
        n=100,
        categories=list(categories),
        distribution=shares,
    )
    return Measurement(record)


def gate(
    latency_factor: float,
    *,
    names: tuple[str, ...] = ("reward", "latency", "actions"),
    metric: str = "reward",
    slice_values: tuple[str, str] = ("python", "rust"),
    categories: tuple[str, ...] = ("silent", "show:concise", "show:verbose"),
    candidate: str = "cand",
    baseline: str = "base",
    warnings: tuple[str, ...] = (),
    drop_latency: bool = False,
) -> dict[str, Any]:
    """A decision on 200 paired sessions: reward +2% on every session (sliced by language),
    p95 latency ×``latency_factor`` against a 10% guardrail, and an action distribution."""
    rng = np.random.default_rng(0)
    reward = rng.normal(1.0, 0.3, N)
    latency = rng.lognormal(np.log(800.0), 0.2, N)
    language = np.where(np.arange(N) % 3 == 0, *slice_values)
    checks = [
        GateCheck(name=names[0], metric=metric, role="success", slices=["language"]),
        GateCheck(
            name=names[1],
            metric="latency_p95_ms",
            role="guardrail",
            area="Systems",
            higher_is_better=False,
            margin=0.1,
            margin_kind="relative",
        ),
        GateCheck(name=names[2], metric="action_distribution", role="drift", area="Behaviour"),
    ]
    table = {
        (candidate, metric): measurement(
            reward * 1.02 + rng.normal(0, 0.002, N), language=language
        ),
        (baseline, metric): measurement(reward, language=language),
        (candidate, "latency_p95_ms"): measurement(latency * latency_factor, higher=False),
        (baseline, "latency_p95_ms"): measurement(latency, higher=False),
        (candidate, "action_distribution"): drift_record([0.2, 0.5, 0.3], categories),
        (baseline, "action_distribution"): drift_record([0.4, 0.4, 0.2], categories),
    }
    if drop_latency:
        del table[(candidate, "latency_p95_ms")]
    policy = GatePolicy(checks=checks, resamples=200)
    decision = decide(
        policy, lambda t, c: table.get((t, c.metric)), candidate, baseline, warnings=warnings
    )
    return decision.to_dict()


@pytest.fixture(scope="module")
def block() -> dict[str, Any]:
    decision = gate(1.3)
    decision["inputs"] = [
        {"name": "metrics", "fingerprint": "sha256:" + "ab" * 32, "path": "runs/r1/metrics.json"}
    ]
    decision["diagnostics"] = ["effective sample size 3.0 is below 10% of 400 episodes"]
    return decision


def hostile(a: str, b: str, c: str) -> dict[str, Any]:
    """Every logged string the page shows carries one of the payloads: check names, the metric
    (so the sentences and reasons), slice values, category names, both targets, warnings,
    diagnostics and inputs."""
    decision = gate(
        1.3,
        names=(a, b, c),
        metric="reward" + b,
        slice_values=(a, c),
        categories=(c, b, a),
        candidate="cand" + a,
        baseline="base" + b,
        warnings=(c,),
    )
    decision["diagnostics"] = [a, b]
    decision["inputs"] = [{"name": b, "fingerprint": a, "path": "runs/" + c}]
    return decision


# ---- the HTML text -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("latency_factor", "drop_latency", "word"),
    [(1.0, False, "SHIP"), (1.3, False, "BLOCK"), (1.0, True, "INCONCLUSIVE")],
)
def test_the_decision_word_comes_first_and_every_check_is_shown(latency_factor, drop_latency, word):
    decision = gate(latency_factor, drop_latency=drop_latency)
    assert decision["verdict"] == word.lower()
    page = render_scorecard(decision)
    assert f'<div class="word">{word}</div>' in page
    assert page.index(word) < page.index("<h2>")
    for check in decision["checks"]:
        assert f"<b>{check['name']}</b>" in page
    for reason in decision["reasons"]:
        assert html.escape(reason) in page


def test_the_page_is_self_contained_and_script_free(block):
    page = render_scorecard(block)
    assert "<script" not in page.lower()
    assert not re.search(r"https?://", page)
    assert not re.search(r"<link|<iframe|<object|<embed|@import|url\(|src=", page, re.I)
    assert all(h.startswith("#") for h in re.findall(r'href="([^"]*)"', page))
    assert "Content-Security-Policy" in page and "default-src 'none'" in page


def test_areas_follow_the_policy_order_and_each_has_a_forest_plot(block):
    """Reward, Systems, Behaviour (Quality and the others have no checks, so no section); the
    reward and latency checks have intervals, so each gets a forest row with θ dashed."""
    page = render_scorecard(block)
    headings = re.findall(r"<h2>([^<]*)</h2>", page)
    assert headings == [
        "Reward", "Systems", "Behaviour", "Slices", "Drift",
        "Estimator diagnostics", "Inputs and policy",
    ]  # fmt: skip
    assert page.count('aria-label="forest plot of 1 checks"') == 2
    assert page.count('stroke-dasharray="4 3"') == 2


def test_slices_drift_diagnostics_and_inputs_are_listed(block):
    page = render_scorecard(block)
    assert "language=python" in page and "language=rust" in page
    assert "holm-adjusted p" in page
    assert page.count('fill="#8c959f"/>') == 4  # the legend's and one per category
    assert "silent: baseline 40.0%, candidate 20.0%" in page
    assert "effective sample size 3.0 is below 10% of 400 episodes" in page
    assert "runs/r1/metrics.json" in page and block["policy_digest"] in page


def test_missing_and_non_finite_numbers_show_a_dash():
    decision = gate(1.3)
    comparison = decision["checks"][1]["comparison"]
    comparison.update(delta=float("nan"), ci_low=None, threshold=float("inf"))
    page = render_scorecard(decision)
    assert "— [—, " in page and "nan" not in page.lower() and ">inf" not in page
    assert page.count('aria-label="forest plot of 1 checks"') == 1  # latency left out


@pytest.mark.parametrize("payloads", [ALERTS, EFFECTS], ids=["alerts", "effects"])
def test_logged_payloads_are_escaped_wherever_they_land(payloads):
    page = render_scorecard(hostile(*payloads))
    for payload in payloads:
        assert payload not in page
        assert html.escape(payload, quote=True) in page
    assert "<script" not in page.lower() and "<img" not in page.lower()


def test_write_scorecard_writes_the_page_as_utf8(tmp_path, block):
    path = write_scorecard(block, tmp_path / "gate" / "scorecard.html")
    assert path.read_text(encoding="utf-8") == render_scorecard(block)
    assert "→" in path.read_text(encoding="utf-8")


@pytest.mark.parametrize(
    "name",
    ["team/assist-v3", "assist-$\\nope{$", "../../x", "a\x01b\x1b[31m", "助手", "v" * 300],
)
def test_checkpoint_names_from_the_logs_are_escaped_text(name):
    page = render_scorecard(gate(1.3, candidate="current:" + name, baseline=name + "<b>"))
    assert html.escape("current:" + name, quote=True) in page
    assert html.escape(name + "<b>", quote=True) in page and name + "<b>" not in page


def test_a_lone_surrogate_in_a_name_is_written_as_a_question_mark(tmp_path):
    """UTF-8 cannot encode one (JSON and argv can carry one); the page is written all the same."""
    path = write_scorecard(gate(1.3, candidate="cand\udcff"), tmp_path / "scorecard.html")
    assert "<b>cand?</b>" in path.read_text(encoding="utf-8")


# ---- in a real browser -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def chromium() -> str:
    binary = shutil.which("chromium") or shutil.which("chromium-browser")
    if binary is None:
        if os.environ.get("RLPIPE_SKIP_BROWSER") == "1":
            pytest.skip("RLPIPE_SKIP_BROWSER=1: the headless-browser checks are skipped")
        pytest.fail(
            "no chromium on PATH: install Debian's `chromium` "
            "(apt-get install -y --no-install-recommends chromium; `make test` does it), "
            "or set RLPIPE_SKIP_BROWSER=1 to skip the browser checks"
        )
    return binary


def run_chromium(binary: str, page: Path, *args: str) -> subprocess.CompletedProcess[str]:
    profile = tempfile.mkdtemp(dir=page.parent)
    result = subprocess.run(
        [
            binary, "--headless", "--no-sandbox", "--disable-gpu",
            "--disable-background-networking", "--disable-dev-shm-usage",
            "--disable-extensions", "--disable-sync", "--disable-component-update",
            "--no-first-run", "--hide-scrollbars", "--mute-audio",
            f"--user-data-dir={profile}", *args, page.resolve().as_uri(),
        ],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    return result


def dump_dom(binary: str, page: Path) -> str:
    return run_chromium(binary, page, "--dump-dom").stdout


def test_chromium_draws_the_page(chromium, tmp_path, block):
    page = write_scorecard(block, tmp_path / "scorecard.html")
    png = tmp_path / "scorecard.png"
    run_chromium(chromium, page, f"--screenshot={png}", "--window-size=1280,2000")
    assert png.exists() and png.stat().st_size > 10_000
    try:
        from PIL import Image
    except ImportError:
        return
    image = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert image.shape == (2000, 1280, 3)
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 50
    red = (np.abs(image - BLOCK_RED).max(axis=2) <= 8).sum()
    assert red > 20_000  # the BLOCK banner, about 1200 × 110 px


def test_a_positive_control_shows_the_browser_check_detects_execution(chromium, tmp_path):
    """The same payloads, written unescaped: they run (PWNED in the DOM). With the page's CSP,
    they do not: the policy is a second, independent layer."""
    raw = (
        f'<!DOCTYPE html><html><body><p>{SCRIPT}</p><p title="{IMG}"></p>{SVG_BREAK}</body></html>'
    )
    (tmp_path / "raw.html").write_text(raw, encoding="utf-8")
    dom = dump_dom(chromium, tmp_path / "raw.html")
    assert all(f'data-{k}="PWNED"' in dom for k in "siv"), dom[:500]
    csp = '<meta http-equiv="Content-Security-Policy" content="default-src \'none\'">'
    (tmp_path / "raw_csp.html").write_text(raw.replace("<html>", f"<html><head>{csp}</head>"))
    assert "PWNED" not in dump_dom(chromium, tmp_path / "raw_csp.html")


def test_logged_payloads_do_not_run_in_chromium_even_without_the_csp(chromium, tmp_path):
    """The scorecard as written, and with its CSP removed, so escaping alone is what is tested."""
    page = write_scorecard(hostile(*EFFECTS), tmp_path / "scorecard.html")
    text = page.read_text(encoding="utf-8")
    bare = re.sub(r"<meta http-equiv=\"Content-Security-Policy\"[^>]*>", "", text)
    assert bare != text
    (tmp_path / "no_csp.html").write_text(bare, encoding="utf-8")
    for path in (page, tmp_path / "no_csp.html"):
        dom = dump_dom(chromium, path)
        assert "BLOCK" in dom and "Estimator diagnostics" in dom
        assert "PWNED" not in dom
        assert "PW'+'NED" in dom  # the payloads are there, as text


def test_outcome_classes_are_ours_and_not_applicable_has_its_own():
    """A check the policy marks when_present and neither side measured renders as
    not_applicable (grey, like skipped), and a logged string never becomes a CSS class."""
    from evals.report.scorecard import OUTCOME_COLOURS, _outcome

    assert _outcome("not_applicable") == "not_applicable"
    assert OUTCOME_COLOURS["not_applicable"] == OUTCOME_COLOURS["skipped"]
    assert _outcome('pass" onclick="x') == "unknown"
