"""PPO and GRPO on 2 Ray Train workers (DDP over gloo) against one process on the same global
batch: each worker samples and trains on its half of every step's prompts, with sampling seeded
per prompt so that the two halves together are the one-process rollout.

The world: a one-layer Llama over {<pad>, <s>, </s>, q, a, b, c, d}, prompts of 1 to 4 tokens
after <s>, up to 6 new tokens, and a reward of the share of "a" in the completion. Measured on
this machine, the 2-worker curves equal the one-process ones to 3e-7 (GRPO) and 2e-6 (PPO)
relative and the final weights to 2e-6 and 5e-6 absolute (float rounding: other padding widths
and micro-batches); the tests allow rel 1e-5 (abs 1e-6) on logged values and 5e-5 on weights,
while training moves the weights by 0.2 (GRPO) and 0.35 (PPO).
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
import torch
from tokenizers import Tokenizer
from tokenizers.models import WordLevel
from tokenizers.pre_tokenizers import Whitespace
from transformers import (
    LlamaConfig,
    LlamaForCausalLM,
    LlamaForSequenceClassification,
    PreTrainedTokenizerFast,
)

from models.alignment.config import GRPOConfig, LMLoopConfig, PPOConfig, SamplingConfig
from models.alignment.data import encode_prompt
from models.alignment.rollout import PromptSet, generate_rollout
from models.distributed import run_data_parallel
from pipeline.cli import main

ray = pytest.importorskip("ray")  # the optional `ray` extra

VOCAB = ["<pad>", "<s>", "</s>", "q", "a", "b", "c", "d"]
PROMPTS = ["q", "q a", "q b c", "q d d d", "q c", "q a b", "q d", "q b b a"]
SAMPLING = SamplingConfig(max_new_tokens=6, temperature=1.0, top_p=0.95, batch_size=64)


def tokenizer() -> PreTrainedTokenizerFast:
    core = Tokenizer(WordLevel({t: i for i, t in enumerate(VOCAB)}, unk_token="<pad>"))
    core.pre_tokenizer = Whitespace()
    return PreTrainedTokenizerFast(
        tokenizer_object=core, bos_token="<s>", eos_token="</s>", pad_token="<pad>"
    )


def model_config(**extra) -> LlamaConfig:
    return LlamaConfig(
        vocab_size=len(VOCAB), hidden_size=16, intermediate_size=32, num_hidden_layers=1,
        num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=32,
        pad_token_id=0, bos_token_id=1, eos_token_id=2, tie_word_embeddings=False, **extra,
    )  # fmt: skip


def share_of_a(prompts, completions, *, completion_ids, **_):
    return [sum(t == VOCAB.index("a") for t in ids) / len(ids) for ids in completion_ids]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> Path:
    """The tokenizer with the starting policy, and a value model (PPO), as HF directories."""
    root = tmp_path_factory.mktemp("rl-world")
    torch.manual_seed(0)
    LlamaForCausalLM(model_config()).save_pretrained(root / "policy")
    tokenizer().save_pretrained(root / "policy")
    torch.manual_seed(1)
    LlamaForSequenceClassification(model_config(num_labels=1)).save_pretrained(root / "value")
    return root


def killed_at(step: int):
    """``share_of_a`` that raises at the ``step``-th call (one call a step, on every worker):
    a kill of all workers at that step."""
    calls = {"n": 0}

    def reward(prompts, completions, **columns):
        calls["n"] += 1
        if calls["n"] == step:
            raise RuntimeError(f"killed at step {step}")
        return share_of_a(prompts, completions, **columns)

    return reward


def _train(job: dict, reward, resume: Path | None):
    """Train fresh models from the saved checkpoints (a new process's start); the modules and
    the step it resumed from."""
    from models.alignment.grpo import train_grpo
    from models.alignment.ppo import train_ppo

    root = Path(job["root"])
    tok = PreTrainedTokenizerFast.from_pretrained(root / "policy")
    policy = LlamaForCausalLM.from_pretrained(root / "policy")
    reference = LlamaForCausalLM.from_pretrained(root / "policy").requires_grad_(False)
    tasks = PromptSet(PROMPTS, {"prompt_id": PROMPTS})
    common = (tok, tasks, {"a": reward}, {"a": 1.0}, job["config"], job["metrics"], resume)
    if job["kind"] == "grpo":
        return {"policy": policy}, train_grpo(policy, reference, *common).resumed_from
    value = LlamaForSequenceClassification.from_pretrained(root / "value")
    result = train_ppo(policy, value, reference, *common)
    return {"policy": policy, "value": value}, result.resumed_from


def _rl_job(job: dict) -> None:
    """One worker (or the one process): train; with ``kill_at``, first a run killed at that
    step, then one resumed from its checkpoints. Rank 0 saves the weights (and the step the run
    resumed from). Everything comes by value (Ray workers cannot import the tests)."""
    from safetensors.torch import save_file

    from models.alignment.rewards import RewardFunctionError
    from models.distributed import world

    resume = None
    if job.get("kill_at"):
        resume = Path(job["resume"])
        with pytest.raises(RewardFunctionError, match=f"killed at step {job['kill_at']}"):
            _train(job, killed_at(job["kill_at"]), resume)
        if world()[1] > 1:
            torch.distributed.barrier()  # rank 0's step-2 checkpoint is written: all are down
        assert resume.is_dir() and not job["metrics"].exists()
    modules, resumed_from = _train(job, share_of_a, resume)
    if world()[0] == 0:
        weights = {f"{m}.{k}": v for m, mod in modules.items() for k, v in mod.state_dict().items()}
        weights = {k: v.contiguous() for k, v in weights.items()}
        save_file(weights, job["weights"], {"resumed_from": str(resumed_from)})


def single_and_parallel(kind: str, config, checkpoints: Path, tmp_path: Path, kill_at=None):
    """The metric logs and final weights of one process and of 2 Ray Train workers (with
    ``kill_at``: killed at that step and resumed), and the step each run resumed from."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    runs = {}
    for name in ("single", "ddp"):
        job = {
            "kind": kind,
            "root": str(checkpoints),
            "config": config,
            "metrics": tmp_path / f"{name}.jsonl",
            "weights": str(tmp_path / f"{name}.safetensors"),
        }
        if name == "single":
            _rl_job(job)
        else:
            job.update(kill_at=kill_at, resume=str(tmp_path / "resume"))
            ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
            run_data_parallel(_rl_job, job, 2, tmp_path / "ray")
        log = [json.loads(x) for x in (tmp_path / f"{name}.jsonl").read_text().splitlines()]
        weights = tmp_path / f"{name}.safetensors"
        with safe_open(weights, "pt") as f:
            resumed_from = int(f.metadata()["resumed_from"])
        runs[name] = (log, load_file(weights), resumed_from)
    return runs["single"], runs["ddp"]


def assert_same_curves(ours: list[dict], theirs: list[dict], keys: tuple[str, ...]) -> None:
    assert [x["step"] for x in theirs] == [x["step"] for x in ours]
    for a, b in zip(ours, theirs, strict=True):
        assert set(b) == set(a)
        for key in keys:
            assert b[key] == pytest.approx(a[key], rel=1e-5, abs=1e-6), (a["step"], key)


def assert_same_weights_that_moved(one: dict, two: dict, start: dict) -> None:
    assert set(two) == set(one)
    for name, value in two.items():
        assert torch.allclose(value, one[name], atol=5e-5), name
    moved = max(float((one[k] - start[k]).abs().max()) for k in start)
    assert moved > 0.1


def starting_weights(checkpoints: Path, kind: str) -> dict[str, torch.Tensor]:
    policy = LlamaForCausalLM.from_pretrained(checkpoints / "policy").state_dict()
    out = {f"policy.{k}": v for k, v in policy.items()}
    if kind == "ppo":
        value = LlamaForSequenceClassification.from_pretrained(checkpoints / "value")
        out |= {f"value.{k}": v for k, v in value.state_dict().items()}
    return out


def test_a_prompts_completions_do_not_depend_on_the_prompts_beside_it():
    """Per-prompt seeds: the completions of prompts sampled in one generation batch are those
    of the same prompts sampled one at a time (other padding widths, other batch mates), and
    the Gumbel-max sampler draws from softmax(z/τ): 4,000 one-token samples of one prompt have
    the model's next-token frequencies within 4 standard errors."""
    torch.manual_seed(0)
    model, tok = LlamaForCausalLM(model_config()), tokenizer()
    prompts = [encode_prompt(tok, p) for p in PROMPTS]
    seeds = list(range(100, 100 + len(prompts)))
    together = generate_rollout(model, tok, prompts, 3, SAMPLING, seeds)
    alone = SAMPLING.model_copy(update={"batch_size": 1})
    apart = [
        generate_rollout(model, tok, [p], 3, alone, [s])
        for p, s in zip(prompts, seeds, strict=True)
    ]
    assert together.completion_ids == [ids for r in apart for ids in r.completion_ids]
    assert len(set(map(tuple, together.completion_ids))) > len(prompts)  # samples differ
    one_token = SamplingConfig(max_new_tokens=1, temperature=0.7, batch_size=4000)
    n = 4000
    rollout = generate_rollout(model, tok, [prompts[0]] * n, 1, one_token, list(range(n)))
    counts = torch.bincount(torch.tensor([ids[0] for ids in rollout.completion_ids]), None, 8)
    with torch.no_grad():
        logits = model(torch.tensor([prompts[0]])).logits[0, -1].double()
    p = torch.softmax(logits / 0.7, -1)
    assert torch.all((counts / n - p).abs() <= 4 * (p * (1 - p) / n).sqrt())


def test_grpo_on_two_ray_train_workers_follows_the_single_process_run(
    ray_cluster, checkpoints, tmp_path
):
    """GRPO, 4 prompts × 4 completions a step (2 whole groups a worker), 2 micro-batches and 2
    iterations, β = 0.04, batch-scaled advantages (the batch's std is all-reduced) and token-mean
    aggregation (each worker's share of the batch's tokens): the log and the weights of one
    process."""
    loop = LMLoopConfig(steps=4, batch_size=4, grad_accum=2, learning_rate=0.03,
                        warmup_steps=0, schedule="constant", log_every=2)  # fmt: skip
    config = GRPOConfig(rewards={"a": 1.0}, group_size=4, iterations=2, scale_rewards="batch",
                        sampling=SAMPLING, loop=loop)  # fmt: skip
    (ours, one, _), (theirs, two, _) = single_and_parallel("grpo", config, checkpoints, tmp_path)
    assert [x["step"] for x in ours] == [2, 4]
    keys = ("loss", "reward", "reward_std", "frac_reward_zero_std", "kl", "entropy",
            "clip_ratio/region_mean", "grad_norm", "completions/mean_length",
            "completions/clipped_ratio", "rewards/a/mean")  # fmt: skip
    assert_same_curves(ours, theirs, keys)
    assert ours[-1]["kl"] > 0 and ours[-1]["reward_std"] > 0
    assert_same_weights_that_moved(one, two, starting_weights(checkpoints, "grpo"))


def test_ppo_on_two_ray_train_workers_follows_the_single_process_run(
    ray_cluster, checkpoints, tmp_path
):
    """PPO, 8 prompts a step (4 a worker), 2 epochs of 2 minibatches drawn over the whole batch
    (a worker trains on its rows of each), whitened advantages (mean and variance over every
    worker's tokens) and the adaptive KL controller (the batch's mean KL). The workers are
    killed at step 3 and start again from rank 0's step-2 checkpoint (weights, AdamW moments,
    β): the log, the KL coefficient and the policy and value weights of one unbroken
    process."""
    loop = LMLoopConfig(steps=4, batch_size=8, learning_rate=0.03, warmup_steps=0,
                        schedule="constant", log_every=2, checkpoint_every=2)  # fmt: skip
    config = PPOConfig(rewards={"a": 1.0}, kl_coef=0.1, target_kl=0.5, kl_horizon=100,
                       epochs=2, minibatches=2, approx_kl_limit=None, sampling=SAMPLING,
                       loop=loop)  # fmt: skip
    runs = single_and_parallel("ppo", config, checkpoints, tmp_path, kill_at=3)
    (ours, one, _), (theirs, two, resumed_from) = runs
    assert resumed_from == 2
    keys = ("loss", "loss/policy_avg", "loss/value_avg", "policy/approxkl_avg",
            "policy/entropy_avg", "val/ratio", "val/ratio_var", "val/explained_variance",
            "objective/kl", "objective/kl_coef", "objective/scores", "objective/rlhf_reward",
            "grad_norm", "completions/mean_length", "val/num_eos_tokens")  # fmt: skip
    assert_same_curves(ours, theirs, keys)
    assert ours[-1]["objective/kl_coef"] != pytest.approx(0.1)  # the controller moved β
    assert_same_weights_that_moved(one, two, starting_weights(checkpoints, "ppo"))


def test_the_grpo_stage_on_two_ray_train_workers_publishes_what_one_process_does(
    ray_cluster, tiny_dag, tmp_path, capsys
):
    """``[align.grpo.loop].workers = 2``: without the Ray engine a one-line config error (and
    so is a batch of 4 prompts on 3 workers); with it, the tiny DAG's one-process
    ``train_grpo`` artifact again (rank 0 writes it): the same files, log, monitor rows and
    weights, and nothing else (no scratch) left beside the store."""
    from safetensors.torch import load_file

    store = tmp_path / "store"
    shutil.copytree(tiny_dag.parent / "store", store)
    text = tiny_dag.read_text().replace(str(tiny_dag.parent / "store"), str(store))
    text = text.replace("[align.grpo.loop]\n", "[align.grpo.loop]\nworkers = 2\n", 1)
    config = tmp_path / "pipeline.toml"
    config.write_text(text)
    argv = ["run", "--config", str(config), "--only", "train_grpo"]
    assert main(argv) == 1  # the stage failed, in one line
    assert "[align.grpo.loop].workers = 2 trains on Ray Train" in capsys.readouterr().err
    text = text.replace("[run]\n", '[run]\nengine = "ray"\n', 1)
    config.write_text(text.replace("workers = 2", "workers = 3"))
    assert main(argv) == 1
    assert "batch_size = 4 prompts do not split evenly among workers = 3" in (
        capsys.readouterr().err
    )
    (single,) = (store / "train_grpo").iterdir()
    config.write_text(text)
    assert main(argv) == 0
    (parallel,) = set((store / "train_grpo").iterdir()) - {single}
    assert sorted(p.name for p in parallel.iterdir()) == sorted(p.name for p in single.iterdir())
    logs = [
        [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
        for d in (single, parallel)
    ]
    assert_same_curves(*logs, ("loss", "reward", "kl", "entropy", "grad_norm"))
    monitors = [json.loads((d / "monitor.json").read_text()) for d in (single, parallel)]
    assert_same_curves(*monitors, ("kl", "reward_model_score", "true_utility", "pass_rate"))
    one, two = (load_file(d / "model.safetensors") for d in (single, parallel))
    for name, value in two.items():
        assert torch.allclose(value, one[name], atol=5e-5), name
