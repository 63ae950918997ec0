"""Committed bases (``pipeline.io.bases``): a run whose pretraining inputs are exactly those a
committed base was made from starts from it, with the same artifact as training would give;
any other run trains; and the simulator's committed base is what the default run trains."""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.numpy import save_file

import pipeline.io.bases as bases
from models.alignment import trainers
from models.alignment.config import PretrainConfig
from models.alignment.factory import load_causal_lm, load_tokenizer
from models.alignment.pretrain import split_corpus
from pipeline.cli import main
from pipeline.config import ConfigError
from pipeline.io.corpus import read_corpus
from pipeline.stages.pretrain import capped_loop
from tests._lm import TINY_ALIGN

TINY = "[simulate]\nsessions = 30\nprompts = 40\npairs = 60\ncorpus_documents = 200\n" + TINY_ALIGN


def test_the_documents_digest_sees_order_and_boundaries():
    """Each document is length-prefixed, so ["ab", "c"] and ["a", "bc"] differ."""
    one = hashlib.sha256((1).to_bytes(8, "little") + b"a").hexdigest()
    assert bases.documents_digest(["a"]) == one
    digests = {bases.documents_digest(d) for d in (["ab", "c"], ["a", "bc"], ["c", "ab"])}
    assert len(digests) == 3


def test_only_settings_that_change_the_weights_are_compared():
    base = bases.weight_settings(PretrainConfig())
    measured = PretrainConfig(eval_prompts=3, use_committed_base=False, corpus=["x.txt"])
    assert bases.weight_settings(measured) == base
    threads = PretrainConfig(loop=PretrainConfig().loop.model_copy(update={"threads": 2}))
    assert bases.weight_settings(threads) == base
    longer = PretrainConfig(loop=PretrainConfig().loop.model_copy(update={"steps": 7}))
    assert bases.weight_settings(longer) != base
    assert bases.weight_settings(PretrainConfig(max_epochs=2.0)) != base


def test_initial_weights_match_to_float_rounding_and_no_further(tmp_path):
    """torch's init differs in the last bit between CPU instruction sets, so weights one ulp
    apart have the same signature; weights of another draw do not."""
    rng = np.random.default_rng(0)
    weights = {"w": (0.02 * rng.standard_normal((64, 32))).astype(np.float32)}
    weights["b"] = np.ones(32, dtype=np.float32)
    one_ulp = {k: np.nextafter(v, np.float32(np.inf)) for k, v in weights.items()}
    redrawn = {**weights, "w": (0.02 * rng.standard_normal((64, 32))).astype(np.float32)}
    signatures = {}
    for name, tensors in (("a", weights), ("ulp", one_ulp), ("redrawn", redrawn)):
        save_file(tensors, tmp_path / f"{name}.safetensors")
        signatures[name] = bases.weights_signature(tmp_path / f"{name}.safetensors")
    assert bases.same_weights(signatures["a"], signatures["ulp"])
    assert not bases.same_weights(signatures["a"], signatures["redrawn"])
    reshaped = {**weights, "w": weights["w"].reshape(32, 64)}
    save_file(reshaped, tmp_path / "reshaped.safetensors")
    assert not bases.same_weights(
        signatures["a"], bases.weights_signature(tmp_path / "reshaped.safetensors")
    )


def test_max_epochs_shortens_training_on_a_small_corpus():
    """100 blocks in batches of 64 for at most 8 passes: ceil(8 * 100 / 64) = 13 steps."""
    config = PretrainConfig(max_epochs=8.0)
    assert capped_loop(config, 100).steps == 13
    assert capped_loop(config, 10_000_000).steps == config.loop.steps
    assert capped_loop(PretrainConfig(max_epochs=None), 100).steps == config.loop.steps


def _pretrain(root: Path, extra: str = "", target: str = "pretrain") -> tuple[int, Path]:
    """Run the stages up to pretrain at test size in ``root``'s store; ``extra`` lines go
    into [align.pretrain]; the published pretrain artifact of this config."""
    config = root / f"pipeline-{hashlib.sha256(extra.encode()).hexdigest()[:8]}.toml"
    tiny = TINY.replace("[align.pretrain]\n", "[align.pretrain]\n" + extra)
    config.write_text(f'[run]\nroot = "{root / "store"}"\n' + tiny)
    code = main(["run", "--config", str(config), *target.split()])
    newest = max(
        (root / "store" / "pretrain").glob("*/manifest.json"), key=lambda p: p.stat().st_mtime
    )
    return code, newest.parent


def test_a_run_with_the_committed_inputs_starts_from_the_base(tmp_path, monkeypatch, capsys):
    """Commit a trained artifact; a run with the same config gives byte-identical weights,
    records and training log without a training step; another setting trains; a base whose
    weights were altered is refused by name."""
    monkeypatch.setattr(bases, "BASES_DIR", tmp_path / "bases")
    code, trained = _pretrain(tmp_path)
    assert (
        code == 0 and json.loads((trained / "manifest.json").read_text())["committed_base"] is None
    )
    assert bases.main([str(trained), str(tmp_path / "bases" / "tiny")]) == 0

    calls = itertools.count()
    real = trainers.sft_batch_loss
    monkeypatch.setattr(trainers, "sft_batch_loss", lambda *a: (next(calls), real(*a))[1])
    code, reused = _pretrain(tmp_path)  # a new fingerprint: the committed base enters it
    assert code == 0 and reused != trained and next(calls) == 0  # no training step
    manifest = json.loads((reused / "manifest.json").read_text())
    assert manifest["committed_base"] == "datasets/bases/tiny"
    for name in ("model.safetensors", "metrics.json", "metrics.jsonl"):
        assert (reused / name).read_bytes() == (trained / name).read_bytes(), name
    assert bases.main([str(reused), str(tmp_path / "bases" / "again")]) == 2
    assert "reused the committed base" in capsys.readouterr().err

    code, other = _pretrain(tmp_path, "held_out_fraction = 0.1\n")
    assert code == 0 and next(calls) > 0
    assert json.loads((other / "manifest.json").read_text())["committed_base"] is None

    weights = tmp_path / "bases" / "tiny" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-1] + b"\0")
    code, _ = _pretrain(tmp_path, "", "--force --only pretrain")
    assert code == 1  # the stage failed
    assert f"{weights}: does not match the sha256" in capsys.readouterr().err


@pytest.fixture(scope="module")
def default_inputs(tmp_path_factory):
    """build_lm's output and the simulator's corpus at the default [simulate] and
    [align.build] (the session count does not enter either)."""
    root = tmp_path_factory.mktemp("default-base")
    (root / "pipeline.toml").write_text(
        f'[run]\nroot = "{root / "store"}"\n'
        "[simulate]\nsessions = 30\n[ingest]\nanonymise = false\n"
    )
    assert (
        main(["run", "--config", str(root / "pipeline.toml"), "build_lm", "simulate_corpus"]) == 0
    )
    (build,) = (root / "store" / "build_lm").iterdir()
    (corpus,) = (root / "store" / "simulate_corpus").glob("*/corpus/corpus.jsonl")
    return build, read_corpus([corpus], "text").documents


def test_the_simulators_committed_base_is_what_the_default_run_trains(default_inputs, tmp_path):
    """The default config's inputs find datasets/bases/sim-tiny, also with initial weights
    drawn by torch's scalar kernels (last bits differ from the vectorised ones), and
    retraining from them reproduces its training log (first 25 steps: same data order,
    initial weights and schedule), so `make base` would remake it."""
    build, documents = default_inputs
    config = PretrainConfig()
    inputs_base = bases.find_base(bases.base_inputs(build, documents, config))
    assert inputs_base == bases.BASES_DIR / "sim-tiny"

    script = (
        "import sys\n"
        "from models.alignment.config import ModelConfig\n"
        "from models.alignment.factory import build_causal_lm, load_tokenizer\n"
        "build_causal_lm(ModelConfig(), load_tokenizer(sys.argv[1])).save_pretrained(sys.argv[2])\n"
    )
    other = tmp_path / "initial-default-isa"  # the scalar kernels: other last bits (measured)
    env = {**os.environ, "ATEN_CPU_CAPABILITY": "default", "HF_HUB_OFFLINE": "1"}
    subprocess.run([sys.executable, "-c", script, str(build), str(other)], env=env, check=True)
    if torch.backends.cpu.get_cpu_capability() != "DEFAULT":
        differ = (other / "model.safetensors").read_bytes() != (
            build / "model.safetensors"
        ).read_bytes()
        assert differ
    shutil.copy(build / "tokenizer.json", other / "tokenizer.json")
    assert bases.find_base(bases.base_inputs(other, documents, config)) == inputs_base

    tokenizer, model = load_tokenizer(build), load_causal_lm(build)
    split = split_corpus(tokenizer, documents, config.block_tokens, config.held_out_fraction)
    steps = 25
    calls = itertools.count(1)
    real = trainers.sft_batch_loss

    class Stop(Exception):
        pass

    def stop_after(*args):
        if next(calls) > steps:
            raise Stop
        return real(*args)

    log = tmp_path / "metrics.jsonl"
    trainers_patch = pytest.MonkeyPatch()
    trainers_patch.setattr(trainers, "sft_batch_loss", stop_after)
    try:
        with pytest.raises(Stop):
            trainers.train_sft(model, split.train, tokenizer.pad_token_id, config.loop, log)
    finally:
        trainers_patch.undo()
    ours = json.loads(log.read_text().splitlines()[0])
    committed = bases.BASES_DIR / "sim-tiny" / bases.TRAINING_LOG
    theirs = json.loads(committed.read_text().splitlines()[0])
    assert ours["step"] == theirs["step"] == steps
    for key in ("loss", "grad_norm", "mean_token_accuracy", "learning_rate"):
        assert ours[key] == pytest.approx(theirs[key], rel=1e-3), key


def test_a_base_description_that_is_not_json_is_named(tmp_path):
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "base.json").write_text("{")
    inputs = {"tokenizer_sha256": "a", "initial_weights": {}}
    with pytest.raises(ConfigError, match=r"bad/base\.json: not a committed base description"):
        bases.find_base(inputs, tmp_path)
