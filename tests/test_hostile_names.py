"""Names from the logs are data, never paths or markup: checkpoint names with ``/``, ``..``,
``$``, markup, control characters, 300 characters or no ASCII at all go through OPE and the
gate, which write bounded ASCII file names inside their artifacts, plain-text plot labels,
escaped HTML and well-formed XML, and name the checkpoint exactly in their JSON."""

from __future__ import annotations

import html
import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest

from evals.names import file_slug, markdown_text, one_line
from evals.report.plots import estimates_plot, plot_label, weights_plot
from pipeline.cli import main
from pipeline.stages.gate import xml_chars

NAMES = [
    "team/assist-v3",
    "team:assist-v3",
    "assist-$\\nope{$",  # mathtext reads \\nope as an unknown symbol
    "assist-$\nope{$",
    "../../x",
    "<script>alert(1)</script>",
    "a\x01b",
    "v3-" + "é" * 297,
    "助手ассистент",
    "\udcff",  # what argv decoding makes of a byte that is not UTF-8
]
# The logs' schema allows checkpoint names up to 128 characters: one that has everything.
KITCHEN_SINK = "../team/assist-$\\nope{$\n$x$<script>alert(1)</script>\x01\x1b[31m助手"
SAFE_PART = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")
PNG = b"\x89PNG\r\n\x1a\n"


# ---- the slug ---------------------------------------------------------------------------------
CLOSE_NAMES = [
    "team/assist-v3",
    "team:assist-v3",
    "team_assist-v3",
    "team assist-v3",
    "team\\assist-v3",
    "Team/assist-v3",
    "team/assist-v3 ",
    "team_assist-v3--c2e4028127f9",  # what file_slug makes of team:assist-v3
    "iql",
    "IQL",
    "Iql",
    "iql.",
    "a_b",
    "a__b",
    "a-b",
    "a--b",
    "con",
    "CON",
    "x" * 40,
    "x" * 41,
    "x" * 300,
    "x" * 301,
    "助手",
    "助",
    "",
    ".",
    "..",
    "\udcff",
    "\udcfe",
]


def test_plain_names_keep_their_name_and_others_get_a_slug_and_a_hash():
    for plain in ("iql", "cql", "bc", "dpo", "assist-v3", "sft_lora-2"):
        assert file_slug(plain) == plain
    assert file_slug("team/assist-v3") == "team_assist-v3--843813e505b2"
    assert file_slug("team:assist-v3") == "team_assist-v3--c2e4028127f9"
    assert file_slug("current:assist-v3") == "current_assist-v3--833754178772"
    assert file_slug("../../x") == "x--9cdf6a50100a"
    assert file_slug("助手") == "name--e5ce5f6da7bd"


def test_close_names_never_share_a_slug_even_ignoring_case():
    slugs = [file_slug(name) for name in CLOSE_NAMES]
    assert len({s.lower() for s in slugs}) == len(CLOSE_NAMES)


def test_a_slug_is_a_bounded_ascii_file_name():
    for name in [*CLOSE_NAMES, *NAMES, KITCHEN_SINK, "-x", "_x", "x" * 10_000]:
        slug = file_slug(name)
        assert SAFE_PART.fullmatch(slug) and len(slug) <= 54, (name, slug)
        assert slug not in (".", "..") and not slug.endswith(".")


# ---- display text -----------------------------------------------------------------------------
def test_display_text_is_one_line_and_markdown_is_literal():
    assert one_line("assist-$\nope{$") == "assist-$\\nope{$"
    assert one_line("a\x01b\x1b[31m\t\udcff") == "a\\x01b\\x1b[31m\\t\\udcff"
    assert one_line("助手 ü") == "助手 ü"
    assert one_line("a\\nb") == "a\\\\nb" != one_line("a\nb")
    assert markdown_text("<script>a|b_c</script>") == "\\<script\\>a\\|b\\_c\\</script\\>"
    assert markdown_text("$x$\n") == "\\$x\\$\\\\n"


def test_plot_labels_are_plain_text_one_line_and_short():
    assert plot_label("assist-$\nope{$") == "assist-\\$\\nope{\\$"
    assert plot_label("assist-$\\nope{$") == "assist-\\$\\\\nope{\\$"
    assert plot_label("_hidden") == " _hidden"  # matplotlib leaves '_…' labels out of legends
    long = plot_label("v" * 300)
    assert len(long) == 40 and long.endswith("…")


@pytest.mark.filterwarnings("ignore:Glyph")  # no CJK in matplotlib's font: boxes, not a failure
def test_a_raw_mathtext_name_breaks_a_figure_and_plot_label_does_not(tmp_path):
    fig, ax = plt.subplots()
    ax.set_yticks([0], ["assist-$\\nope{$"])
    with pytest.raises(ValueError, match="Unknown symbol"):  # the crash the OPE stage died of
        fig.savefig(tmp_path / "raw.png")
    plt.close(fig)
    estimate = {"value": 0.1, "ci_low": 0.0, "ci_high": 0.2}
    estimates_plot({n: {"dr": estimate} for n in NAMES}, ("dr",), tmp_path / "e.png")
    weights_plot({n: np.array([0.5, 1.0, 2.0]) for n in NAMES}, tmp_path / "w.png")
    assert (tmp_path / "e.png").read_bytes()[:8] == PNG
    assert (tmp_path / "w.png").read_bytes()[:8] == PNG


# ---- through `rlpipe run`, `rlpipe ope` and `rlpipe gate` ------------------------------------
CONFIG = """
[align]
enabled = false
[offline]
algos = ["bc", "iql"]
[offline.loop]
steps = 20
log_every = 10
checkpoint_every = 10
[offline.bc]
hidden_sizes = [16]
[offline.iql]
hidden_sizes = [16]
[ope]
resamples = 50
clone_steps = 50
workers = 1
[ope.fqe]
hidden_sizes = [16]
steps = 50
min_steps = 0
[ope.state_ratio]
hidden_sizes = [16]
steps = 20
min_stage_steps = 1
"""


def files_under(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


def assert_safe_files(artifact: Path) -> None:
    """Every file below ``artifact`` is a plain file with bounded ASCII names inside it."""
    for path in files_under(artifact):
        assert not path.is_symlink() and path.resolve().is_relative_to(artifact.resolve())
        parts = path.relative_to(artifact).parts
        assert all(SAFE_PART.fullmatch(p) for p in parts), path


@pytest.fixture(scope="module")
def hostile_run(tmp_path_factory) -> Path:
    """``rlpipe run`` to the gate on simulated logs whose checkpoints are named
    ``a\\x01b`` and then (the current one) :data:`KITCHEN_SINK`."""
    root = tmp_path_factory.mktemp("hostile")
    logs = root / "logs"
    argv = ["simulate", "--out", str(logs), "--format", "jsonl", "--sessions", "40"]
    assert main([*argv, "--checkpoints", "2", "--prompts", "3", "--pairs", "6", "-q"]) == 0
    rename = {"assist-v1": "a\x01b", "assist-v2": KITCHEN_SINK}
    for path in logs.glob("*.interaction.step.jsonl"):
        steps = [json.loads(line) for line in path.read_text().splitlines()]
        for step in steps:
            step["checkpoint"] = rename[step["checkpoint"]]
        path.write_text("".join(json.dumps(s) + "\n" for s in steps))
    config = root / "pipeline.toml"
    store = root / "store"
    config.write_text(f'[run]\nroot = "{store}"\n[ingest]\nsources = ["{logs}"]\n' + CONFIG)
    before = files_under(root)
    assert main(["run", "--config", str(config), "gate"]) == 0
    assert all(p.is_relative_to(store) for p in files_under(root) - before)
    return config


def artifact(config: Path, stage: str) -> Path:
    (path,) = (config.parent / "store" / stage).iterdir()
    return path


def test_a_hostile_current_checkpoint_goes_through_ope_to_the_gate(hostile_run):
    ope, gate = artifact(hostile_run, "ope"), artifact(hostile_run, "gate")
    baseline = "current:" + KITCHEN_SINK
    for directory in (ope, gate):
        assert_safe_files(directory)
    records = json.loads((ope / "metrics.json").read_text())
    current = [r for r in records if r["target"] == baseline and r["samples"]]
    assert current and all((ope / r["samples"]).is_file() for r in current)
    assert {r["samples"] for r in current} <= {str(p.relative_to(ope)) for p in files_under(ope)}
    for plot in json.loads((ope / "ope_report.json").read_text())["plots"]:
        assert (ope / plot).read_bytes()[:8] == PNG
    assert f"## {markdown_text(baseline)}" in (ope / "report.md").read_text()

    summary = json.loads((gate / "decision.json").read_text())
    assert summary["baseline"] == baseline and list(summary["candidates"]) == ["iql"]
    decision = json.loads((gate / summary["candidates"]["iql"]["decision"]).read_text())
    assert decision["baseline"] == baseline and decision["candidate"] == "iql"
    page = (gate / summary["candidates"]["iql"]["scorecard"]).read_text(encoding="utf-8")
    assert html.escape(baseline, quote=True) in page and "<script>alert" not in page
    suite = ET.parse(gate / "junit" / "iql.xml").getroot()
    assert suite.get("name") == xml_chars(f"gate iql vs {baseline}")
    (run_page,) = (hostile_run.parent / "store" / "runs").glob("*.html")
    run_html = run_page.read_text(encoding="utf-8")
    assert html.escape(baseline, quote=True) in run_html and "<script>alert" not in run_html


@pytest.mark.filterwarnings("ignore:Glyph")
def test_every_hostile_name_goes_through_rlpipe_ope_and_rlpipe_gate(hostile_run, tmp_path, capsys):
    iql = artifact(hostile_run, "train_iql")
    ope_out, gate_out = tmp_path / "ope", tmp_path / "gate"
    argv = ["ope", "--config", str(hostile_run), "--data", str(artifact(hostile_run, "ingest"))]
    for name in NAMES:
        argv += ["--policy", f"{name}={iql}"]
    assert main([*argv, "--out", str(ope_out)]) == 0
    records = json.loads((ope_out / "metrics.json").read_text())
    samples = {r["target"]: set() for r in records}
    for r in records:
        if r["samples"]:
            samples[r["target"]].add(r["samples"])
    assert set(NAMES) <= set(samples)
    assert len({frozenset(s) for s in samples.values()}) == len(samples)  # no two share a file
    written = {str(p.relative_to(ope_out)) for p in files_under(ope_out / "per_unit")}
    assert set().union(*samples.values()) == written
    report = (ope_out / "report.md").read_text()
    assert all(f"## {markdown_text(name)}" in report for name in NAMES)
    manifest = json.loads((ope_out / "manifest.json").read_text())  # lone surrogates: \u escapes
    assert set(manifest["results"]) >= set(NAMES)
    assert {f"policy/{file_slug(n)}" for n in NAMES} <= set(manifest["inputs"])

    argv = ["gate", "--records", str(ope_out), "--baseline", "current:" + KITCHEN_SINK]
    for name in NAMES:
        argv += ["--candidate", name]
    code = main([*argv, "--out", str(gate_out)])
    assert files_under(tmp_path) == files_under(ope_out) | files_under(gate_out)
    for directory in (ope_out, gate_out):
        assert_safe_files(directory)
    summary = json.loads((gate_out / "decision.json").read_text())
    assert list(summary["candidates"]) == NAMES
    verdicts = {r["verdict"] for r in summary["candidates"].values()}
    assert code == (1 if "block" in verdicts else 2 if "inconclusive" in verdicts else 0)
    out = capsys.readouterr().out
    for name, result in summary["candidates"].items():
        decision = json.loads((gate_out / result["decision"]).read_text())
        assert decision["candidate"] == name
        page = (gate_out / result["scorecard"]).read_text(encoding="utf-8")
        shown = name.encode("utf-8", "replace").decode("utf-8")
        assert html.escape(shown, quote=True) in page
        suite = ET.parse(gate_out / result["junit"]).getroot()
        assert suite.get("name") == xml_chars(f"gate {name} vs current:{KITCHEN_SINK}")
        assert f"  {one_line(name)}" in out
    assert "<script>alert" not in "".join(
        p.read_text() for p in (gate_out / "scorecards").iterdir()
    )
