"""The command line: help for every command and option, simulate, run/skip, inspect."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tomllib
from html.parser import HTMLParser
from pathlib import Path

import pytest

from pipeline.cli import EXIT_CONFIG, build_parser, main
from pipeline.config import PipelineConfig, SimulateConfig
from tests._lm import tiny_pipeline_toml

COMMANDS = (
    "simulate",
    "run",
    "demo",
    "inspect",
    "config",
    "ingest",
    "train",
    "build",
    "eval",
    "ope",
)


def _help(*argv: str) -> str:
    result = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", *argv, "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    return result.stdout


def test_top_level_help_lists_every_command():
    text = _help()
    for command in COMMANDS:
        assert command in text


@pytest.mark.parametrize("command", COMMANDS)
def test_every_option_of_every_command_has_help(command):
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices[command]
    assert sub.description
    for action in sub._actions:
        assert action.help, f"{command}: {action.option_strings or action.dest} has no help"


def test_simulate_help_documents_every_config_field():
    text = _help("simulate")
    for name, field in SimulateConfig.model_fields.items():
        if name == "faults":
            for sub in field.annotation.model_fields:
                assert f"--faults-{sub.replace('_', '-')}" in text
        else:
            assert f"--{name.replace('_', '-')}" in text, name


def test_simulate_writes_logs_and_summary(tmp_path, capsys):
    out = tmp_path / "logs"
    argv = [
        "simulate",
        "--out",
        str(out),
        "--sessions",
        "50",
        "--seed",
        "4",
        "--files",
        "2",
        "--format",
        "jsonl",
        "--prompts",
        "5",
        "--pairs",
        "10",
        "--quiet",
    ]
    assert main(argv) == 0
    text = capsys.readouterr().out
    manifest = json.loads((out / "simulation.json").read_text())
    assert manifest["config"]["simulate"]["sessions"] == 50
    assert manifest["config"]["simulate"]["seed"] == 4
    assert "sessions: 50" in text and "assist-v1" in text and "true value=" in text
    assert sorted(p.name for p in out.glob("*.jsonl")) == sorted(
        f"part-000{i}.{t}.jsonl"
        for i in range(2)
        for t in ("interaction.step", "interaction.outcome", "preference.pair", "task.prompt")
    )
    assert main(argv) == EXIT_CONFIG, "refuses to overwrite without --overwrite"
    assert main([*argv, "--overwrite"]) == 0
    assert not list(tmp_path.glob(".logs.partial-*"))


def test_run_then_rerun_skips(tiny_dag, tmp_path, capsys):
    shutil.copytree(tiny_dag.parent / "store", tmp_path / "store")
    config = tmp_path / "pipeline.toml"
    config.write_text(tiny_pipeline_toml(tmp_path / "store"))
    assert_run_report(tmp_path / "store")
    assert main(["run", "--config", str(config), "--dry-run"]) == 0
    plan = capsys.readouterr().out.splitlines()
    assert len(plan) == 17 and all(line.endswith("up to date") for line in plan)
    assert main(["run", "--config", str(config)]) == 0
    records = sorted((tmp_path / "store" / "runs").glob("*.json"))
    assert len(records) == 2
    changed = tmp_path / "changed.toml"
    changed.write_text(config.read_text().replace("resamples = 50", "resamples = 60"))
    assert main(["run", "--config", str(changed), "--dry-run"]) == 0
    plan = dict(line.split(None, 1) for line in capsys.readouterr().out.splitlines())
    assert plan["ope"].split(": ", 1)[1] == "config ope.resamples: 50 -> 60"
    assert plan["gate"].split(": ", 1)[1] == "input ope changed"
    downstream = ("ope", "gate")
    assert all(v.endswith("up to date") for k, v in plan.items() if k not in downstream)
    assert main(["run", "--config", str(changed), "--only", "gate"]) == 1
    assert "stage gate needs the ope artifact" in capsys.readouterr().err
    statuses = [json.loads(p.read_text())["stages"][0]["status"] for p in records]
    assert sorted(statuses) == ["completed", "skipped"]
    artifact = next((tmp_path / "store" / "simulate").iterdir())
    assert main(["inspect", str(artifact)]) == 0
    assert '"stage": "simulate"' in capsys.readouterr().out
    ingested = next((tmp_path / "store" / "ingest").iterdir())
    assert main(["inspect", str(ingested), "--rows", "2"]) == 0
    text = capsys.readouterr().out
    assert "records (read = written" in text and "transitions (train," in text
    assert main(["inspect", str(artifact / "logs")]) == 0
    assert "records per topic" in capsys.readouterr().out
    policy = next((tmp_path / "store" / "train_iql").iterdir())
    assert main(["inspect", str(policy)]) == 0
    text = capsys.readouterr().out
    assert "iql policy:" in text and "discrete actions" in text


def test_config_command_prints_valid_defaults(tmp_path, capsys):
    assert main(["config"]) == 0
    text = capsys.readouterr().out
    assert PipelineConfig.model_validate(tomllib.loads(text)) == PipelineConfig()
    path = tmp_path / "c.toml"
    path.write_text(text)
    assert main(["config", "--config", str(path)]) == 0


class Links(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.links, self.images, self.ids = [], [], []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "a" and "href" in attrs:
            self.links.append(attrs["href"])
        if tag == "img":
            self.images.append(attrs["src"])
        if "id" in attrs:
            self.ids.append(attrs["id"])


def assert_run_report(root: Path) -> None:
    """One self-contained page per run: a section per stage, every decision, the plots inline,
    and every link pointing at a file or directory that exists (or at a section of the page)."""
    (record_path,) = (root / "runs").glob("*.json")
    record = json.loads(record_path.read_text())
    page = record_path.with_suffix(".html")
    parser = Links()
    parser.feed(page.read_text())
    assert parser.ids == [s["name"] for s in record["stages"]]
    assert parser.images and all(src.startswith("data:image/png;base64,") for src in parser.images)
    for href in parser.links:
        assert not href.startswith(("http:", "https:", "//")), href
        if href.startswith("#"):
            assert href[1:] in parser.ids
        else:
            assert (page.parent / href).exists(), href
    decisions = json.loads(next((root / "gate").glob("*/decision.json")).read_text())
    text = page.read_text()
    for candidate, d in decisions["candidates"].items():
        assert f"<td>{candidate}</td><td><span class='badge" in text
        assert any(link.endswith(d["scorecard"]) for link in parser.links)


def test_a_direct_artifact_counts_each_input_by_its_manifest_or_its_files(tmp_path):
    """An input with a manifest enters a direct --out artifact's fingerprint as its
    fingerprint; a user's checkpoint without one as the sha256 of each file; a file input as
    its own sha256; a missing path adds nothing (its reader fails with its own message)."""
    import hashlib

    from pipeline.cli.common import input_identity

    store_dir, user = tmp_path / "made", tmp_path / "user"
    (user / "sub").mkdir(parents=True)
    store_dir.mkdir()
    (store_dir / "manifest.json").write_text('{"fingerprint": "abc123", "files": {}}')
    (user / "config.json").write_text("{}")
    (user / "sub" / "w.bin").write_bytes(b"\x00\x01")
    sha = {
        name: hashlib.sha256(data).hexdigest() for name, data in [("c", b"{}"), ("w", b"\x00\x01")]
    }
    assert input_identity("model", store_dir) == {"model": "abc123"}
    assert input_identity("model", user) == {
        "model/config.json": sha["c"],
        "model/sub/w.bin": sha["w"],
    }
    assert input_identity("simulation", user / "config.json") == {"simulation": sha["c"]}
    assert input_identity("model", tmp_path / "absent") == {}


def test_demo_truth_prints_every_guardrail_against_the_baseline(tiny_dag):
    """The demo's truth table: each learned policy's exact value (the same number as
    world.true_value, here derived from the exact component sums), and every reward component
    against the latest logged checkpoint; an always-silent control shows nothing, so each of
    its components is 0, −100% of the baseline's."""
    import io

    from models.offline.policy import OfflinePolicy
    from pipeline.cli.ope import print_policy_truth
    from pipeline.simulate.generate import world_from_manifest

    store = tiny_dag.parent / "store"
    sim = json.loads(next((store / "simulate").glob("*/manifest.json")).read_text())
    policies = {a: next((store / f"train_{a}").iterdir()) for a in ("cql",)}
    out = io.StringIO()
    print_policy_truth(sim, policies, file=out, constant_actions=[0])
    text = out.getvalue()
    world = world_from_manifest(sim)
    exact = world.true_value(OfflinePolicy.from_pretrained(policies["cql"]))
    learned = next(line for line in text.splitlines() if line.strip().startswith("learned cql"))
    assert learned.split()[2] == f"{exact:+.4f}"
    lines = text.split("reward components", 1)[1].splitlines()
    assert lines[1].split() == [
        "accepted", "↑", "persisted", "↑", "reverted", "↓", "dissatisfied", "↓",
        "tool_error", "↓", "latency_s", "↓",
    ]  # fmt: skip
    assert lines[2].split()[0] == world.checkpoints[-1].name
    silent = next(line for line in lines if line.strip().startswith("always silent"))
    assert silent.split()[2:] == ["0.0000", "-100%"] * 6
