"""The language-model stages end to end on a small simulated world: build_lm → train_sft →
train_reward / train_dpo → eval_lm → the gate, checked against the simulator's hidden truth and
independent recomputation."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from datasets import load_from_disk

from models.alignment.data import (
    SkipReport,
    encode_pairs,
    encode_prompt,
    pad_examples,
    pair_sequences,
)
from models.alignment.factory import load_causal_lm, load_tokenizer
from models.alignment.sequences import completion_logps
from models.alignment.verifier import verify
from pipeline.cli import EXIT_CONFIG, main
from pipeline.simulate.generate import load_simulation_manifest, text_world_from_manifest
from pipeline.stages.gate import DEFAULT_LM_POLICY, GateGroup, run_gates
from tests._lm import TINY_ALIGN

SMALL = (
    "[simulate]\nsessions = 30\nprompts = 300\npairs = 300\nannotators = 5\n"
    "corpus_documents = 100\n"
    '[offline]\nalgos = ["bc"]\n' + TINY_ALIGN
)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("lm-store")
    config = root / "pipeline.toml"
    config.write_text(f'[run]\nroot = "{root / "store"}"\n' + SMALL)
    assert main(["run", "--config", str(config), "eval_lm"]) == 0
    return root / "store"


def artifact(store: Path, stage: str) -> Path:
    (path,) = list((store / stage).iterdir())
    return path


def world(store: Path):
    return text_world_from_manifest(load_simulation_manifest(artifact(store, "simulate") / "logs"))


def split(store: Path, dataset: str, name: str) -> dict[str, list]:
    return load_from_disk(str(artifact(store, "ingest") / dataset))[name].to_dict()


def test_every_lm_artifact_loads_with_plain_transformers(store):
    """A fresh interpreter that never imports rlpipe loads each checkpoint with the Auto
    classes; the reward model keeps its gauge in config.json."""
    dirs = {s: artifact(store, s) for s in ("build_lm", "train_sft", "train_dpo", "train_reward")}
    script = (
        "import sys, json\n"
        "from transformers import AutoModelForCausalLM, AutoModelForSequenceClassification, "
        "AutoTokenizer\n"
        "d = json.loads(sys.argv[1])\n"
        "assert not any(m.startswith(('pipeline', 'models', 'evals')) for m in sys.modules)\n"
        "for s in ('build_lm', 'train_sft', 'train_dpo'):\n"
        "    AutoModelForCausalLM.from_pretrained(d[s], local_files_only=True)\n"
        "    AutoTokenizer.from_pretrained(d[s], local_files_only=True)\n"
        "rm = AutoModelForSequenceClassification.from_pretrained(d['train_reward'], "
        "local_files_only=True)\n"
        "print(json.dumps(rm.config.rlpipe_reward_gauge))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script, json.dumps({k: str(v) for k, v in dirs.items()})],
        capture_output=True,
        text=True,
        cwd="/",
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    gauge = json.loads(out.stdout.strip().splitlines()[-1])
    manifest = json.loads((dirs["train_reward"] / "manifest.json").read_text())
    assert gauge["offset"] == manifest["gauge"]["offset"]
    assert gauge["scale"] == manifest["gauge"]["scale"] > 0


def test_bayes_optimal_accuracy_is_that_of_the_hidden_preference_model(store):
    """The reward model's ceiling record equals mean max(q, 1 − q) over the test pairs, q the
    pool-average hidden preference probability, computed here from the text world."""
    truth, test = world(store), split(store, "preferences", "test")
    reward = artifact(store, "train_reward")
    args = (test["prompt"], test["chosen"], test["rejected"], test["pair_id"])
    _, kept = encode_pairs(load_tokenizer(reward), *args, 160, SkipReport())
    test = {k: [v[i] for i in kept] for k, v in test.items()}
    q = np.array(
        [
            truth.preference_probability(p, c, r)
            for p, c, r in zip(test["prompt_id"], test["chosen"], test["rejected"], strict=True)
        ]
    )
    records = {r["name"]: r for r in json.loads((reward / "metrics.json").read_text())}
    assert records["bayes_optimal_accuracy"]["value"] == pytest.approx(np.maximum(q, 1 - q).mean())
    assert records["bayes_optimal_accuracy"]["n"] == len(q)
    assert 0.0 <= records["pairwise_accuracy"]["value"] <= 1.0
    calibration = json.loads((reward / "calibration.json").read_text())
    for scale in ("raw", "gauged"):  # both sides of every pair
        assert sum(calibration[scale]["reliability"]["count"]) == 2 * len(q)


def test_dpo_caches_the_reference_log_probs_of_the_sft_model(store):
    """reference_logps.parquet holds log πref(y|x) of every train pair under the SFT
    checkpoint, recomputed here with one padded row per sequence (no packing)."""
    sft = artifact(store, "train_sft")
    tokenizer, model = load_tokenizer(sft), load_causal_lm(sft)
    rows = split(store, "preferences", "train")
    pairs, kept = encode_pairs(
        tokenizer,
        rows["prompt"],
        rows["chosen"],
        rows["rejected"],
        rows["pair_id"],
        160,
        SkipReport(),
    )
    cached = pq.read_table(artifact(store, "train_dpo") / "reference_logps.parquet").to_pydict()
    assert cached["pair_id"] == [rows["pair_id"][i] for i in kept]
    with torch.no_grad():
        logps = completion_logps(model, pad_examples(pair_sequences(pairs[:8]), 0)).numpy()
    np.testing.assert_allclose(cached["chosen"][:8], logps[:8], atol=1e-4)
    np.testing.assert_allclose(cached["rejected"][:8], logps[8:], atol=1e-4)


def _records(store: Path) -> list[dict]:
    return json.loads((artifact(store, "eval_lm") / "metrics.json").read_text())


def test_eval_records_are_the_means_of_their_per_prompt_values(store):
    """Every overall record is the mean of its per-unit parquet (one row per held-out prompt,
    keyed by prompt_id, with task_type), and a slice record exists per task type."""
    out = artifact(store, "eval_lm")
    prompts = split(store, "prompts", "test")
    overall = [r for r in _records(store) if not r["slice"] and r["samples"]]
    assert {r["target"] for r in overall} == {"sft", "dpo", "ppo", "grpo"}
    for record in overall:
        table = pq.read_table(out / record["samples"]).to_pydict()
        assert sorted(table["prompt_id"]) == sorted(prompts["prompt_id"])
        assert record["value"] == pytest.approx(np.mean(table["value"]))
        assert record["n"] == len(prompts["prompt_id"])
        assert record["ci_low"] <= record["value"] <= record["ci_high"]
    sliced = {
        (r["target"], r["name"], r["slice"]["task_type"]) for r in _records(store) if r["slice"]
    }
    assert ("dpo", "pass_rate", "arithmetic") in sliced


def test_pass_rate_is_the_verifier_on_the_sampled_completions(store):
    """Recompute each policy's pass rate from samples.jsonl with the verifier."""
    out = artifact(store, "eval_lm")
    rows = split(store, "prompts", "test")
    answers = dict(zip(rows["prompt_id"], rows["answer"], strict=True))
    samples = [json.loads(line) for line in (out / "samples.jsonl").read_text().splitlines()]
    for policy in ("sft", "dpo"):
        mine = [s for s in samples if s["policy"] == policy]
        assert len(mine) == 2 * len(answers)
        passed = np.mean([verify(answers[s["prompt_id"]], s["completion"]) for s in mine])
        (record,) = [
            r
            for r in _records(store)
            if r["target"] == policy and r["name"] == "pass_rate" and not r["slice"]
        ]
        assert record["value"] == pytest.approx(passed)


def test_the_reference_has_zero_kl_and_an_even_win_rate_against_itself(store):
    """KL(πref‖πref) is exactly 0 per sample, and the hidden preference between a completion
    and itself is exactly ½."""
    by_name = {
        r["name"]: r["value"] for r in _records(store) if r["target"] == "sft" and not r["slice"]
    }
    assert by_name["kl_to_reference"] == 0.0
    assert by_name["kl_per_token"] == 0.0
    assert by_name["win_rate_vs_reference"] == 0.5
    truth = world(store)
    out = artifact(store, "eval_lm")
    samples = [json.loads(line) for line in (out / "samples.jsonl").read_text().splitlines()]
    utilities = [
        truth.utility(s["prompt_id"], s["completion"]) for s in samples if s["policy"] == "sft"
    ]
    assert by_name["true_utility"] == pytest.approx(np.mean(utilities))


def test_the_gate_decides_dpo_against_the_sft_reference(store, tmp_path):
    """With the default LM policy the gate pairs DPO and SFT on the same prompts: the KL check's
    Δ is DPO's mean per-prompt KL (SFT's is 0)."""
    out = artifact(store, "eval_lm")
    inputs = {"eval_lm": out.name}
    group = GateGroup(DEFAULT_LM_POLICY, "sft", ("dpo",))
    summary = run_gates([out], inputs, [group], tmp_path)
    assert summary["candidates"]["dpo"]["baseline"] == "sft"
    decision = json.loads((tmp_path / "decisions" / "dpo.json").read_text())
    (kl,) = [c for c in decision["checks"] if c["metric"] == "kl_to_reference"]
    per_unit = pq.read_table(out / "per_unit" / "dpo__kl_to_reference.parquet").to_pydict()
    assert kl["comparison"]["paired"]
    assert kl["comparison"]["delta"] == pytest.approx(np.mean(per_unit["value"]), abs=1e-9)
    assert kl["comparison"]["n_candidate"] == len(per_unit["value"])
    assert (tmp_path / "scorecards" / "dpo.html").is_file()


def test_cli_trains_sft_from_a_built_model_and_rejects_bad_paths(store, tmp_path, capsys):
    """`rlpipe train sft --data --model --out` writes a loadable checkpoint; a missing model
    directory or a missing --algo is one clear line and exit 2."""
    ingest, built = artifact(store, "ingest"), artifact(store, "build_lm")
    config = tmp_path / "c.toml"
    config.write_text(TINY_ALIGN)
    out = tmp_path / "sft"
    argv = ["train", "sft", "-c", str(config), "--data", str(ingest), "--model", str(built)]
    assert main([*argv, "--out", str(out), "--steps", "2"]) == 0
    assert "sft:" in capsys.readouterr().out
    load_causal_lm(out)
    assert json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])["step"] == 2
    missing = ["train", "dpo", "--data", str(ingest), "--model", str(tmp_path / "nope")]
    assert main([*missing, "--out", str(tmp_path / "x")]) == EXIT_CONFIG
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0] and "config.json" in err[0]
    offline = ["train", "offline", "--data", str(ingest), "--out", str(tmp_path / "y")]
    assert main(offline) == EXIT_CONFIG
    assert "--algo" in capsys.readouterr().err


def test_an_empty_preference_split_is_a_clear_error(tmp_path, capsys):
    """No preference pairs at all: SFT on the chosen side says the split is empty (exit 1 from
    the failed stage, one line naming it), never a traceback."""
    config = tmp_path / "pipeline.toml"
    config.write_text(
        f'[run]\nroot = "{tmp_path / "store"}"\n'
        "[simulate]\nsessions = 20\nprompts = 20\npairs = 0\ncorpus_documents = 100\n"
        + TINY_ALIGN
        + '[align.sft]\nsource = "chosen"\n'
    )
    assert main(["run", "--config", str(config), "train_sft"]) == 1
    err = capsys.readouterr().err
    assert "no usable 'chosen' demonstrations in the train split" in err
    assert "Traceback" not in err


def test_a_local_checkpoint_stands_in_for_the_factory(store, tmp_path, capsys):
    """[align.build].base_model = a local checkpoint directory: build_lm takes its tokenizer and
    weights as they are (identical logits), and a missing directory is one clear line."""
    ingest, built = artifact(store, "ingest"), artifact(store, "build_lm")
    config = tmp_path / "c.toml"
    config.write_text(f'[align.build]\nbase_model = "{built}"\n')
    out = tmp_path / "lm"
    assert main(["build", "lm", "-c", str(config), "--data", str(ingest), "--out", str(out)]) == 0
    assert json.loads((out / "config.json").read_text())["vocab_size"] == len(load_tokenizer(built))
    ids = torch.tensor([load_tokenizer(out)("Compute 2 + 3.\n")["input_ids"]])
    with torch.no_grad():
        assert torch.equal(load_causal_lm(out)(ids).logits, load_causal_lm(built)(ids).logits)
    assert "model:" in capsys.readouterr().out
    config.write_text(f'[align.build]\nbase_model = "{tmp_path / "absent"}"\n')
    argv = ["build", "lm", "-c", str(config), "--data", str(ingest), "--out", str(tmp_path / "x")]
    assert main(argv) == EXIT_CONFIG
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "absent" in err[0]


@pytest.mark.parametrize("stage", ["train_ppo", "train_grpo"])
def test_rl_monitor_rows_are_the_hidden_truth_of_the_policys_samples(store, stage):
    """At step 0 the policy is the SFT reference: its monitor row has KL 0 and the true utility
    and pass rate of the reference's own samples of the held-out prompts (regenerated here with
    the monitor's seed and scored by the simulator); later rows exist for every step, the last
    is published as metric records, and the plot is a PNG."""
    from models.alignment.config import AlignConfig
    from models.alignment.rollout import generate_rollout

    out, sft = artifact(store, stage), artifact(store, "train_sft")
    rows = pq.read_table(out / "monitor.parquet").to_pylist()
    assert [r["step"] for r in rows] == [0, 1, 2]
    assert rows[0]["kl"] == pytest.approx(0.0, abs=1e-5)
    kind = stage.removeprefix("train_")
    section = getattr(AlignConfig.model_validate(tomllib.loads(TINY_ALIGN)["align"]), kind)
    prompts = split(store, "prompts", section.monitor.split)
    tokenizer, model = load_tokenizer(sft), load_causal_lm(sft)
    ids = [encode_prompt(tokenizer, p) for p in prompts["prompt"][: section.monitor.prompts]]
    k = section.monitor.samples
    sampling = section.sampling.model_copy(update={"samples_per_prompt": k})
    rollout = generate_rollout(model, tokenizer, ids, k, sampling, section.monitor.seed)
    truth = world(store)
    pids, answers = prompts["prompt_id"], prompts["answer"]
    samples = list(zip(rollout.prompt_index, rollout.texts, strict=True))
    utility = [truth.utility(pids[i], t) for i, t in samples]
    passed = [verify(answers[i], t) for i, t in samples]
    assert rows[0]["true_utility"] == pytest.approx(np.mean(utility), abs=1e-9)
    assert rows[0]["pass_rate"] == pytest.approx(np.mean(passed), abs=1e-9)
    assert {"reward_model_score", "completion_tokens"} <= set(rows[0])
    records = {r["name"]: r for r in json.loads((out / "metrics.json").read_text())}
    manifest = json.loads((out / "manifest.json").read_text())
    published = next(r for r in rows if r["step"] == manifest["selection"]["step"])
    assert records["true_utility"]["value"] == pytest.approx(published["true_utility"])
    assert records["true_utility"]["step"] == published["step"]
    assert (out / "overoptimisation.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2]


@pytest.mark.parametrize("candidate", ["ppo", "grpo"])
def test_the_gate_decides_each_rl_policy_against_the_sft_reference(store, tmp_path, candidate):
    out = artifact(store, "eval_lm")
    group = GateGroup(DEFAULT_LM_POLICY, "sft", (candidate,))
    summary = run_gates([out], {"eval_lm": out.name}, [group], tmp_path)
    assert summary["candidates"][candidate]["baseline"] == "sft"
    decision = json.loads((tmp_path / "decisions" / f"{candidate}.json").read_text())
    (kl,) = [c for c in decision["checks"] if c["metric"] == "kl_to_reference"]
    per_unit = pq.read_table(out / "per_unit" / f"{candidate}__kl_to_reference.parquet")
    assert kl["comparison"]["delta"] == pytest.approx(np.mean(per_unit["value"]), abs=1e-9)


def test_cli_trains_grpo_on_explicit_artifacts_and_rejects_a_bad_custom_reward(
    store, tmp_path, capsys
):
    """`rlpipe train grpo --data --model --reward-model --out` with a custom reward function
    ('module:function') writes a loadable policy; an unimportable one is one line, exit 2; one
    returning the wrong number of values stops training with one line naming it, exit 1, and
    no output directory."""
    ingest, sft, rm = (artifact(store, s) for s in ("ingest", "train_sft", "train_reward"))
    module = tmp_path / "my_rewards.py"
    module.write_text(
        "def brevity(prompts, completions, **_):\n    return [-len(c) / 100 for c in completions]\n"
        "def short(prompts, completions, **_):\n    return [1.0]\n"
    )
    sys.path.insert(0, str(tmp_path))
    try:
        config = tmp_path / "c.toml"
        custom = '[align.rewards.custom]\nbrevity = "my_rewards:brevity"\n'
        weights = "[align.grpo.rewards]\nverifier = 1.0\nbrevity = 0.5\n"
        config.write_text(TINY_ALIGN + custom + weights)
        out = tmp_path / "grpo"
        argv = ["train", "grpo", "-c", str(config), "--data", str(ingest), "--model", str(sft)]
        argv += ["--reward-model", str(rm), "--steps", "1"]
        assert main([*argv, "--out", str(out)]) == 0
        assert "grpo:" in capsys.readouterr().out
        load_causal_lm(out)
        line = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
        assert {"rewards/verifier/mean", "rewards/brevity/mean", "reward", "kl"} <= set(line)
        assert "true_utility" not in pq.read_table(out / "monitor.parquet").column_names
        config.write_text(TINY_ALIGN + custom.replace("my_rewards", "no_such_module") + weights)
        assert main([*argv, "--out", str(tmp_path / "bad")]) == EXIT_CONFIG
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "no_such_module:brevity" in err[0]
        config.write_text(TINY_ALIGN + custom.replace(":brevity", ":short") + weights)
        assert main([*argv, "--out", str(tmp_path / "short")]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "brevity" in err[0] and "Traceback" not in err[0]
        assert not (tmp_path / "short").exists()
    finally:
        sys.path.remove(str(tmp_path))


def test_no_held_out_prompt_is_in_the_sft_data_or_the_corpus(store):
    """Pairs and prompts are split by the prompt text, so for every split the prompts it holds
    occur in no other split of either dataset; SFT's train demonstrations (every source) hold
    no validation or test prompt, and the pretraining corpus holds no logged prompt at all."""
    from pipeline.stages.align import demonstrations
    from pipeline.stages.simulate import CORPUS_FILE

    ingest = artifact(store, "ingest")
    prompts_of = {
        name: set(split(store, "prompts", name)["prompt"])
        | set(split(store, "preferences", name)["prompt"])
        for name in ("train", "validation", "test")
    }
    for a in prompts_of:
        for b in prompts_of:
            if a != b:
                assert not prompts_of[a] & prompts_of[b], (a, b)
    held_out = prompts_of["validation"] | prompts_of["test"]
    assert held_out
    from pipeline.stages.align import resolved_source

    assert resolved_source(ingest, "auto") == "reference"  # the simulator's prompts have answers
    assert resolved_source(ingest, "chosen") == "chosen"
    for source in ("auto", "chosen", "reference", "both"):
        train_prompts, _, _ = demonstrations(ingest, source, "train")
        assert train_prompts and not set(train_prompts) & held_out
    corpus = (artifact(store, "simulate_corpus") / CORPUS_FILE).read_text()
    logged = set().union(*prompts_of.values())
    assert not [p for p in logged if p in corpus]


def test_cli_artifacts_carry_manifests_that_eval_and_the_gate_read(store, tmp_path, capsys):
    """`train sft --out D` writes the store's manifest.json: the runner's fingerprint of the
    stage, its section, the run seed and its inputs' fingerprints, and every file's checksum;
    `--source reference` trains on the answers of the train prompts outside the RL part.
    `eval lm` records D's fingerprint as the policy's, and the gate reads the eval
    directory's. A second write into D names --force; its alias --overwrite replaces D;
    --source is for sft only."""
    from pipeline.artifacts import checked_manifest, file_sha256, fingerprint
    from pipeline.config import load_config
    from pipeline.version import code_version

    ingest, built = artifact(store, "ingest"), artifact(store, "build_lm")
    config = tmp_path / "c.toml"
    config.write_text(TINY_ALIGN)
    out = tmp_path / "sft"
    argv = ["train", "sft", "-c", str(config), "--data", str(ingest), "--model", str(built)]
    argv += ["--out", str(out), "--steps", "2", "--source", "reference"]
    assert main(argv) == 0
    manifest = checked_manifest(str(out), (out / "manifest.json").read_text())
    inputs = {"data": ingest.name, "model": built.name}  # store directories are fingerprints
    assert manifest["inputs"] == inputs and manifest["stage"] == "train_sft"
    cfg = load_config(config, {"align.sft.loop.steps": 2, "align.sft.source": "reference"})
    section = {"section": cfg.align.sft, "seed": cfg.run.seed}
    assert manifest["fingerprint"] == fingerprint("train_sft", section, inputs, code_version())
    assert manifest["files"]["model.safetensors"]["sha256"] == file_sha256(
        out / "model.safetensors"
    )
    assert manifest["source"] == manifest["config"]["source"] == "reference"
    from pipeline.stages.align import rl_part

    train_prompts = split(store, "prompts", "train")["prompt"]
    assert manifest["rl_fraction"] == cfg.align.sft.rl_fraction == 0.5
    assert manifest["train_examples"] == len(rl_part(train_prompts, 0.5, rl=False))
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".sft.partial")] == []
    capsys.readouterr()
    assert main(argv) == EXIT_CONFIG
    assert capsys.readouterr().err.strip().endswith("(pass --force to replace it)")
    assert main([*argv, "--overwrite"]) == 0
    dpo = ["train", "dpo", "--data", str(ingest), "--model", str(built), "--source", "both"]
    assert main([*dpo, "--out", str(tmp_path / "x")]) == EXIT_CONFIG
    assert capsys.readouterr().err.strip().splitlines() == [
        "rlpipe: train dpo: --source is only for 'train sft'"
    ]

    evaluated = tmp_path / "eval"
    evaluate = ["eval", "lm", "-c", str(config), "--data", str(ingest), "--split", "validation"]
    policies = ["--policy", str(out), "--policy", f"base={built}", "--reference", str(built)]
    assert main([*evaluate, *policies, "--out", str(evaluated)]) == 0
    eval_manifest = json.loads((evaluated / "manifest.json").read_text())
    assert eval_manifest["split"] == "validation" and eval_manifest["reference"] == "base"
    samples = (evaluated / "samples.jsonl").read_text().splitlines()
    assert {json.loads(line)["policy"] for line in samples} == {"sft", "base"}  # ref once
    records = json.loads((evaluated / "metrics.json").read_text())
    assert {r["split"] for r in records} == {"validation"}
    fingerprints = {r["target"]: r["policy"] for r in records}
    assert fingerprints == {"sft": manifest["fingerprint"], "base": built.name}
    assert eval_manifest["inputs"]["policy/sft"] == manifest["fingerprint"]
    gate_out = tmp_path / "gate"
    gate = ["gate", "--records", str(evaluated), "--candidate", "sft", "--baseline", "base"]
    assert main([*gate, "--policy", str(DEFAULT_LM_POLICY), "--out", str(gate_out)]) in (0, 1, 2)
    decision = json.loads((gate_out / "decisions" / "sft.json").read_text())
    assert [i["fingerprint"] for i in decision["inputs"]] == [eval_manifest["fingerprint"]]

    alone = tmp_path / "alone"  # the old form: one --policy, its own reference, named --name
    assert main([*evaluate, "--policy", str(out), "--name", "mine", "--out", str(alone)]) == 0
    assert json.loads((alone / "manifest.json").read_text())["reference"] == "mine"
    two = [*evaluate, *policies, "--name", "x", "--out", str(tmp_path / "y")]
    capsys.readouterr()
    assert main(two) == EXIT_CONFIG
    assert "--name names a lone --policy" in capsys.readouterr().err


def test_train_pretrain_on_a_named_corpus_writes_a_loadable_base(store, tmp_path, capsys):
    """`rlpipe train pretrain` continues training any checkpoint on a text corpus: the output
    loads with plain transformers, its held-out NLL is the NLL of the held-out documents
    recomputed here, and its manifest counts the corpus and the fingerprint's inputs."""
    from models.alignment.factory import load_causal_lm, load_tokenizer
    from models.alignment.pretrain import document_blocks, encode_document, is_held_out
    from models.alignment.trainers import completion_nll

    corpus = tmp_path / "corpus.txt"
    paragraphs = [f"Compute {i} + {i + 1}.\n{2 * i + 1}" for i in range(60)]
    corpus.write_text("\n\n".join(paragraphs) + "\n")
    out = tmp_path / "base"
    argv = ["train", "pretrain", "--model", str(artifact(store, "build_lm")), "--corpus"]
    argv += [str(corpus), "--steps", "3", "--out", str(out)]
    assert main(argv) == 0
    assert re.search(r"pretrained on .* tokens/s, MFU 0\.\d+", capsys.readouterr().out)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["corpus"]["documents"] == 60 and manifest["steps"] == 3
    assert manifest["fingerprint"]
    tokenizer, model = load_tokenizer(out), load_causal_lm(out)
    held = [p for p in paragraphs if is_held_out(p, 0.02)]
    blocks = [b for p in held for b in document_blocks(encode_document(tokenizer, p), 160)]
    records = {r["name"]: r for r in json.loads((out / "metrics.json").read_text())}
    if blocks:
        expected = completion_nll(model, blocks, tokenizer.pad_token_id)
        assert records["heldout_nll"]["value"] == pytest.approx(expected, rel=1e-6)
    assert "tokens_per_second" not in records  # measured: in the runtime, not the records
    assert "pass_at_1" not in records  # no --data: no prompts to verify
    again = [*argv[:2], "--model", str(out), "--steps", "1", "--out", str(tmp_path / "x")]
    assert main(again) == EXIT_CONFIG


def test_the_pretrain_stage_reports_the_bases_pass_at_k(store):
    records = {
        r["name"]: r for r in json.loads((artifact(store, "pretrain") / "metrics.json").read_text())
    }
    assert records["pass_at_1"]["n"] == 4 and records["pass_at_1"]["split"] == "validation"
    assert 0.0 <= records["pass_at_1"]["value"] <= records["pass_at_2"]["value"] <= 1.0
    manifest = json.loads((artifact(store, "train_sft") / "manifest.json").read_text())
    assert (
        manifest["inputs"]["pretrain"]
        == json.loads((artifact(store, "pretrain") / "manifest.json").read_text())["fingerprint"]
    )
