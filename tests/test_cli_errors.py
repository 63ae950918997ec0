"""How the command line fails: usage errors exit 2 writing nothing, expected failures print
their reason in a line or two without a traceback, ``--debug`` brings tracebacks back."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import pipeline.cli.data
from pipeline.artifacts import ArtifactStore
from pipeline.cli import EXIT_CONFIG, EXIT_FAILED, EXIT_INTERRUPTED, main
from pipeline.config import ConfigError, load_config
from pipeline.errors import ExpectedError
from pipeline.io.privacy import PrivacyError
from pipeline.runner import Runner, Stage, StageContext

SUFFIXES = ".jsonl.gz, .jsonl, .parquet, .mcap"


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    """A small valid simulated JSONL log directory (20 sessions)."""
    out = tmp_path_factory.mktemp("sim") / "logs"
    argv = ["simulate", "--out", str(out), "--sessions", "20", "--files", "1"]
    assert main([*argv, "--format", "jsonl", "--prompts", "2", "--pairs", "2", "--quiet"]) == 0
    return out


@pytest.fixture
def garbage(tmp_path) -> Path:
    """A directory whose only log file holds nothing but undecodable lines."""
    folder = tmp_path / "garbage"
    folder.mkdir()
    (folder / "x.interaction.step.jsonl").write_text("garbage\n{not json\n[1, 2\n")
    return folder


def _stderr_lines(capsys) -> list[str]:
    return capsys.readouterr().err.splitlines()


@pytest.mark.parametrize("kind", ["missing", "no_log_files"])
def test_ingest_of_a_source_without_log_files_is_a_usage_error(tmp_path, capsys, kind):
    source = tmp_path / "nonexistent"
    if kind == "no_log_files":
        source.mkdir()
        (source / "notes.txt").write_text("not a log\n")
    root = tmp_path / "store"
    assert main(["ingest", str(source), "--root", str(root)]) == EXIT_CONFIG
    assert _stderr_lines(capsys) == [
        f"rlpipe: ingest: log source '{source}' matches no {SUFFIXES} file"
    ]
    assert not root.exists()


def test_ingest_of_a_file_with_a_wrong_suffix_is_a_usage_error(tmp_path, capsys):
    wrong = tmp_path / "events.csv"
    wrong.write_text("a,b\n")
    root = tmp_path / "store"
    assert main(["ingest", str(wrong), "--root", str(root)]) == EXIT_CONFIG
    assert _stderr_lines(capsys) == [
        f"rlpipe: ingest: {wrong}: unsupported log file suffix; expected one of {SUFFIXES}"
    ]
    assert not root.exists()


@pytest.mark.parametrize("dry_run", [False, True], ids=["run", "dry-run"])
def test_run_with_bad_configured_sources_is_a_usage_error(tmp_path, capsys, dry_run):
    root = tmp_path / "store"
    config = tmp_path / "pipeline.toml"
    config.write_text(
        f'[run]\nroot = "{root}"\n[ingest]\nsources = ["{tmp_path}/nowhere/*.jsonl"]\n'
    )
    argv = ["run", "--config", str(config)] + (["--dry-run"] if dry_run else [])
    assert main(argv) == EXIT_CONFIG
    assert _stderr_lines(capsys) == [
        f"rlpipe: ingest: log source '{tmp_path}/nowhere/*.jsonl' matches no {SUFFIXES} file"
    ]
    assert not root.exists()


def test_ingest_without_anonymisation_key_fails_in_one_line_each(
    logs, tmp_path, capsys, monkeypatch
):
    monkeypatch.delenv("RLPIPE_ANON_KEY", raising=False)
    root = tmp_path / "store"
    assert main(["ingest", str(logs), "--root", str(root)]) == EXIT_FAILED
    lines = _stderr_lines(capsys)
    assert len(lines) == 2
    assert lines[0].startswith("[run] ingest ") and "failed in" in lines[0]
    assert lines[1] == (
        "rlpipe ingest: ingest refuses to run without an anonymisation key: set the environment "
        "variable RLPIPE_ANON_KEY or set `anonymise = false` in [ingest] explicitly"
    )
    assert not ArtifactStore(root).list("ingest")
    (record,) = (json.loads(p.read_text()) for p in (root / "runs").glob("*.json"))
    assert record["stages"][0]["error"].startswith("ingest refuses to run")


def test_debug_flag_prints_the_traceback_of_an_expected_failure(
    logs, tmp_path, capsys, monkeypatch
):
    monkeypatch.delenv("RLPIPE_ANON_KEY", raising=False)
    argv = ["--debug", "ingest", str(logs), "--root", str(tmp_path / "store")]
    assert main(argv) == EXIT_FAILED
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err
    assert "PrivacyError: ingest refuses to run" in err
    assert err.rstrip().endswith("in [ingest] explicitly")


def test_unusable_input_fails_with_one_clear_message(garbage, tmp_path, capsys):
    root = tmp_path / "store"
    assert main(["ingest", str(garbage), "--root", str(root)]) == EXIT_FAILED
    err = capsys.readouterr().err
    assert "Traceback" not in err
    reason = (
        "3 of the records read were quarantined (100.0%), more than "
        "max_quarantine_fraction = 5.0%; most common reasons: interaction.step:invalid_json=3"
    )
    assert err.splitlines()[-1] == f"rlpipe ingest: {reason}"
    assert err.count(reason) == 2
    assert not ArtifactStore(root).list("ingest")


def _runner(tmp_path: Path, error: Exception, log: list[str], debug: bool = False) -> Runner:
    def fail(ctx: StageContext) -> None:
        raise error

    return Runner(
        ArtifactStore(tmp_path), [Stage("a", "a", (), fail)], {"a": {}}, log=log.append, debug=debug
    )


def test_runner_logs_expected_failures_plainly_and_bugs_with_traceback(tmp_path):
    log: list[str] = []
    record = _runner(tmp_path / "expected", ExpectedError("input unusable"), log).run()
    assert record.stages[0].error == "input unusable"
    assert len(log) == 1 and log[0].endswith("input unusable")

    log = []
    record = _runner(tmp_path / "bug", KeyError("oops"), log).run()
    assert record.stages[0].error == "KeyError: 'oops'"
    assert len(log) == 2 and log[1].startswith("Traceback (most recent call last)")

    log = []
    record = _runner(tmp_path / "debug", ExpectedError("input unusable"), log, debug=True).run()
    assert record.stages[0].error == "input unusable"
    assert len(log) == 2 and log[1].startswith("Traceback (most recent call last)")


def test_expected_error_outside_a_stage_exits_1_without_traceback(capsys, monkeypatch):
    def refuse(args) -> int:
        raise PrivacyError("set RLPIPE_ANON_KEY")

    monkeypatch.setattr(pipeline.cli.data, "cmd_ingest", refuse)
    assert main(["ingest", "logs"]) == EXIT_FAILED
    assert capsys.readouterr().err == "rlpipe: set RLPIPE_ANON_KEY\n"


def test_interrupt_exits_130_with_one_line(capsys, monkeypatch):
    def interrupted(args) -> int:
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline.cli.data, "cmd_ingest", interrupted)
    assert main(["ingest", "logs"]) == EXIT_INTERRUPTED == 130
    assert capsys.readouterr().err == "rlpipe: ingest: interrupted\n"


def test_invalid_file_value_is_reported_even_when_a_flag_overrides_it(logs, tmp_path, capsys):
    config = tmp_path / "pipeline.toml"
    config.write_text('[ingest]\nworkers = "two"\n')
    root = tmp_path / "store"
    for flags in ([], ["--workers", "1"]):
        argv = ["ingest", "--config", str(config), *flags, str(logs), "--root", str(root)]
        assert main(argv) == EXIT_CONFIG, flags
        assert _stderr_lines(capsys) == [
            f"rlpipe: invalid configuration: {config}: ingest.workers: Input should be a valid "
            "integer (got 'two'); expected int >= 1 and <= 256",
        ]
    assert not root.exists()


def test_overrides_still_replace_valid_file_values_and_are_validated(tmp_path):
    config = tmp_path / "pipeline.toml"
    config.write_text("[ingest]\nworkers = 2\nbatch_size = 512\n")
    cfg = load_config(config, {"ingest.workers": 3})
    assert (cfg.ingest.workers, cfg.ingest.batch_size) == (3, 512)
    assert load_config(config).ingest.workers == 2
    with pytest.raises(ConfigError, match=r"pipeline.toml \+ overrides: ingest.workers"):
        load_config(config, {"ingest.workers": 0})


# ---- model directories without safetensors (issue 27, item 9) ------------------------------
PICKLE_ONLY = (
    "has only pytorch_model.bin (a pickle); rlpipe loads safetensors only: convert it with "
    "save_pretrained(..., safe_serialization=True)"
)


@pytest.fixture(scope="module")
def unsafe_models(tmp_path_factory) -> dict[str, Path]:
    """A tiny causal LM with its weights only as ``pytorch_model.bin`` (transformers 5 always
    writes safetensors, ignoring ``safe_serialization=False``, so the pickle is written with
    ``torch.save`` of the state dict, as transformers 4 did), one with no weights at all, and
    a fake ingest artifact (the model is loaded before any data is read)."""
    import torch

    from models.alignment.config import ModelConfig, TokenizerConfig
    from models.alignment.factory import build_causal_lm, build_tokenizer

    root = tmp_path_factory.mktemp("unsafe")
    tokenizer = build_tokenizer(["a tiny corpus"], TokenizerConfig(kind="char"))
    model = build_causal_lm(
        ModelConfig(hidden_size=16, layers=1, heads=2, context_length=32), tokenizer
    )
    for name in ("pickle", "no_weights"):
        model.config.save_pretrained(root / name)
        tokenizer.save_pretrained(root / name)
    torch.save(model.state_dict(), root / "pickle" / "pytorch_model.bin")
    (root / "data" / "preferences").mkdir(parents=True)
    (root / "data" / "manifest.json").write_text("{}")
    return {"root": root, "data": root / "data"}


@pytest.fixture
def nothing_loads(monkeypatch):
    """Any attempt to load weights (transformers or torch.load) fails the test."""
    import torch
    from transformers import AutoModelForCausalLM, AutoModelForSequenceClassification

    def refuse(*args, **kwargs):
        raise AssertionError("weights were loaded")

    for cls in (AutoModelForCausalLM, AutoModelForSequenceClassification):
        monkeypatch.setattr(cls, "from_pretrained", refuse)
    monkeypatch.setattr(torch, "load", refuse)


@pytest.mark.parametrize("weights", ["pickle", "no_weights"])
@pytest.mark.parametrize("command", ["train sft", "train reward", "build lm", "run build_lm"])
def test_a_model_dir_without_safetensors_is_refused_in_one_line_before_loading(
    unsafe_models, nothing_loads, tmp_path, capsys, command, weights
):
    model = unsafe_models["root"] / weights
    data, out, root = unsafe_models["data"], tmp_path / "out", tmp_path / "store"
    config = tmp_path / "pipeline.toml"
    config.write_text(f'[align.build]\nbase_model = "{model}"\n')
    argv = {
        "train sft": ["train", "sft", "--data", data, "--model", model, "--out", out],
        "train reward": ["train", "reward", "--data", data, "--model", model, "--out", out],
        "build lm": ["build", "lm", "--config", config, "--data", data, "--out", out],
        "run build_lm": ["run", "--config", config, "--root", root, "build_lm"],
    }[command]
    assert main([str(a) for a in argv]) == EXIT_CONFIG
    what = {
        "train sft": "causal LM checkpoint",
        "train reward": "model checkpoint",
        "build lm": "causal LM checkpoint",
        "run build_lm": "base model",
    }[command]
    problem = PICKLE_ONLY if weights == "pickle" else "has no weights (expected model.safetensors)"
    prefix = "[align.build].base_model: " if command == "run build_lm" else ""
    assert _stderr_lines(capsys) == [f"rlpipe: {prefix}{model}: the {what} {problem}"]
    assert not out.exists() and not root.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["pipeline.toml"]
