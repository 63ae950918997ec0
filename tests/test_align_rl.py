"""PPO and GRPO: the losses against hand-worked values, rollouts against a fresh forward pass,
and the trainers against the closed-form optimum of a one-token language.

The one-token language: vocabulary {<pad>, <s>, </s>, q, a, b, c, d}, one prompt "q", one new
token per completion, and a known reward r(a) = 1, r(b) = 0.5, 0 otherwise. The optimum of
E_π[r] − β·KL(π‖πref) is π* ∝ πref·exp(r/β) (e.g. Rafailov et al. 2023, eq. 4), which the
reference's logits give exactly.
"""

from __future__ import annotations

import copy
import functools
import json
import math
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

from models.alignment.config import (
    GRPOConfig,
    LMLoopConfig,
    MonitorConfig,
    PPOConfig,
    SamplingConfig,
)
from models.alignment.data import encode_prompt
from models.alignment.grpo import train_grpo
from models.alignment.loop import KeptWeights
from models.alignment.losses import (
    aggregate_token_loss,
    clipped_surrogate,
    clipped_value_loss,
    generalized_advantages,
    group_advantages,
    kl_k1,
    kl_k3,
    whiten,
)
from models.alignment.monitor import over_budget, select_step, selection_metric
from models.alignment.ppo import (
    adaptive_kl_coef,
    explained_variance,
    ppo_token_rewards,
    train_ppo,
)
from models.alignment.rollout import PromptSet, generate_rollout, grouped_logps, policy_logps

VOCAB = ["<pad>", "<s>", "</s>", "q", "a", "b", "c", "d"]
REWARD = {"a": 1.0, "b": 0.5}


# ---- losses: hand-worked values ---------------------------------------------------------------
@pytest.mark.parametrize(
    ("advantage", "objective", "gradient"),
    [(0.8, 0.96, 0.0), (-0.8, -1.28, -1.28)],
)
def test_the_seeds_clipped_ratio_example(advantage, objective, gradient):
    """π_old = 0.20, πθ = 0.32: ρ = 1.6 > 1 + ε. With Â > 0 the clipped term 1.2·Â = 0.96 is
    the minimum and flat in θ; with Â < 0 the unclipped ρ·Â = −1.28 is, and its gradient with
    respect to log πθ is ρ·Â."""
    logp = torch.tensor(math.log(0.32), requires_grad=True)
    value = clipped_surrogate(logp, torch.tensor(math.log(0.20)), torch.tensor(advantage), 0.2)
    value.backward()
    assert float(value.detach()) == pytest.approx(objective, abs=1e-6)
    assert float(logp.grad) == pytest.approx(gradient, abs=1e-6)


def test_clip_higher_moves_only_the_upper_bound():
    ratio_logp = torch.tensor([math.log(1.25), math.log(0.7)])
    a = torch.tensor([1.0, -1.0])
    symmetric = clipped_surrogate(ratio_logp, torch.zeros(2), a, 0.2)
    higher = clipped_surrogate(ratio_logp, torch.zeros(2), a, 0.2, 0.28)
    assert symmetric.tolist() == pytest.approx([1.2, -0.8])
    assert higher.tolist() == pytest.approx([1.25, -0.8])  # 1.25 < 1.28: unclipped


def test_clipped_value_loss_takes_the_larger_error():
    """V_old = 0, V = 1, R = 1, ε = 0.2: the clipped value 0.2 misses by 0.8, so ½·0.64."""
    loss = clipped_value_loss(torch.tensor([1.0]), torch.tensor([0.0]), torch.tensor([1.0]), 0.2)
    assert float(loss) == pytest.approx(0.32)


def test_gae_by_hand_on_three_steps():
    """r = (0, 0, 1), V = (0.5, 0.6, 0.7), γ = 1, λ = 0.95: δ = (0.1, 0.1, 0.3), so
    Â₂ = 0.3, Â₁ = 0.1 + 0.95·0.3 = 0.385, Â₀ = 0.1 + 0.95·0.385 = 0.46575; a second row of
    two real tokens and one pad shows V = 0 after the last token."""
    rewards = torch.tensor([[0.0, 0.0, 1.0], [0.0, 2.0, 9.0]])
    values = torch.tensor([[0.5, 0.6, 0.7], [1.0, 1.5, 7.0]])
    mask = torch.tensor([[1, 1, 1], [1, 1, 0]], dtype=torch.bool)
    adv, returns = generalized_advantages(rewards, values, mask, 1.0, 0.95)
    assert adv[0].tolist() == pytest.approx([0.46575, 0.385, 0.3])
    # row 2: δ₁ = 2 − 1.5 = 0.5, δ₀ = 0 + 1.5 − 1 = 0.5; Â₀ = 0.5 + 0.95·0.5
    assert adv[1].tolist() == pytest.approx([0.975, 0.5, 0.0])
    assert returns[0].tolist() == pytest.approx([0.96575, 0.985, 1.0])


def test_gae_limits_are_the_td_error_and_the_monte_carlo_advantage():
    torch.manual_seed(0)
    rewards, values = torch.randn(3, 5), torch.randn(3, 5)
    mask = torch.ones(3, 5, dtype=torch.bool)
    gamma = 0.9
    td, _ = generalized_advantages(rewards, values, mask, gamma, 0.0)
    next_values = torch.cat([values[:, 1:], torch.zeros(3, 1)], 1)
    assert torch.allclose(td, rewards + gamma * next_values - values, atol=1e-6)
    mc, returns = generalized_advantages(rewards, values, mask, gamma, 1.0)
    discounts = gamma ** torch.arange(5.0)
    g = torch.stack([(rewards[:, t:] * discounts[: 5 - t]).sum(1) for t in range(5)], 1)
    assert torch.allclose(mc, g - values, atol=1e-5)
    assert torch.allclose(returns, g, atol=1e-5)


def test_group_advantages_on_hand_built_groups():
    """Group 1: (1, 0, 0, 1): mean ½, sample std √(1/3). Group 2: all equal → 0, no NaN.
    Group 3: (1, None, 0, 0): the None is left out (mean ⅓, std √(1/3)) and gets 0."""
    nan = float("nan")
    rewards = torch.tensor([1.0, 0.0, 0.0, 1.0, 0.3, 0.3, 0.3, 0.3, 1.0, nan, 0.0, 0.0])
    adv = group_advantages(rewards, 4)
    s = math.sqrt(1 / 3) + 1e-4
    expected = [0.5 / s, -0.5 / s, -0.5 / s, 0.5 / s, 0, 0, 0, 0, (2 / 3) / s, 0, -1 / 3 / s]
    assert adv.tolist() == pytest.approx([*expected, -1 / 3 / s], abs=1e-6)
    assert not torch.isnan(adv).any()
    assert group_advantages(rewards, 4, "none")[:4].tolist() == pytest.approx(
        [0.5, -0.5, -0.5, 0.5]
    )


def test_k1_and_k3_are_unbiased_for_the_exact_kl_and_k3_is_non_negative():
    """Under y ~ p: E[k1] = E[k3] = KL(p‖q) = Σ p log(p/q) exactly, and every k3 term ≥ 0."""
    p = torch.tensor([0.5, 0.25, 0.125, 0.125], dtype=torch.float64)
    q = torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float64)
    exact = float((p * (p / q).log()).sum())
    k1, k3 = kl_k1(p.log(), q.log()), kl_k3(p.log(), q.log())
    assert float((p * k1).sum()) == pytest.approx(exact, rel=1e-12)
    assert float((p * k3).sum()) == pytest.approx(exact, rel=1e-12)
    assert (k3 >= 0).all() and (k1 < 0).any()


def test_loss_aggregations_by_hand():
    """Rows with 1 and 3 real tokens of loss 1 and 2: sequence mean (1 + 2)/2, token mean
    (1 + 6)/4, constant length (1 + 6)/(2·4)."""
    loss = torch.tensor([[1.0, 9.0, 9.0], [2.0, 2.0, 2.0]])
    mask = torch.tensor([[1, 0, 0], [1, 1, 1]], dtype=torch.bool)
    assert float(aggregate_token_loss(loss, mask, "sequence_mean")) == pytest.approx(1.5)
    assert float(aggregate_token_loss(loss, mask, "token_mean")) == pytest.approx(1.75)
    assert float(aggregate_token_loss(loss, mask, "constant_length", 4)) == pytest.approx(0.875)


def test_whiten_and_explained_variance():
    x = torch.tensor([[1.0, 2.0, 3.0], [4.0, 0.0, 0.0]])
    mask = torch.tensor([[1, 1, 1], [1, 0, 0]], dtype=torch.bool)
    w = whiten(x, mask)
    real = w[mask]
    assert float(real.mean()) == pytest.approx(0.0, abs=1e-6)
    assert float(real.std()) == pytest.approx(1.0, abs=1e-4)
    assert w[1, 1] == 0
    assert explained_variance(x, x, mask) == pytest.approx(1.0)
    constant = torch.full_like(x, 2.5)
    assert explained_variance(constant, x, mask) == pytest.approx(0.0, abs=1e-9)


def test_ppo_token_rewards_put_the_score_on_the_last_token():
    kl = torch.tensor([[0.1, 0.2, 0.3], [0.5, 0.0, 0.0]])
    mask = torch.tensor([[1.0, 1.0, 1.0], [1.0, 0.0, 0.0]])
    rewards = ppo_token_rewards(torch.tensor([2.0, -1.0]), kl, mask, 0.5)
    assert rewards[0].tolist() == pytest.approx([-0.05, -0.1, 1.85])
    assert rewards[1].tolist() == pytest.approx([-1.25, 0.0, 0.0])


def test_adaptive_kl_controller_moves_beta_toward_the_target():
    """KL twice the target: error 1 clipped to 0.2, β·(1 + 0.2·n/H); half: −0.5 clipped to
    −0.2."""
    assert adaptive_kl_coef(0.1, 12.0, 6.0, 100, 1000) == pytest.approx(0.1 * 1.02)
    assert adaptive_kl_coef(0.1, 3.0, 6.0, 100, 1000) == pytest.approx(0.1 * (1 - 0.02))


# ---- the one-token language ------------------------------------------------------------------
def one_token_tokenizer() -> PreTrainedTokenizerFast:
    core = Tokenizer(WordLevel({t: i for i, t in enumerate(VOCAB)}, unk_token="<pad>"))
    core.pre_tokenizer = Whitespace()
    return PreTrainedTokenizerFast(
        tokenizer_object=core, bos_token="<s>", eos_token="</s>", pad_token="<pad>"
    )


def one_token_config() -> LlamaConfig:
    return LlamaConfig(
        vocab_size=len(VOCAB), hidden_size=16, intermediate_size=32, num_hidden_layers=1,
        num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=16,
        pad_token_id=0, bos_token_id=1, eos_token_id=2, tie_word_embeddings=False,
    )  # fmt: skip


def one_token_reward(prompts, completions, *, completion_ids, **_):
    return [REWARD.get(VOCAB[ids[0]], 0.0) for ids in completion_ids]


@pytest.fixture
def world():
    torch.manual_seed(0)
    policy = LlamaForCausalLM(one_token_config())
    tokenizer = one_token_tokenizer()
    assert encode_prompt(tokenizer, "q") == [1, 3]
    return policy, tokenizer, PromptSet(["q"] * 4, {"prompt_id": ["q"] * 4})


@torch.no_grad()
def next_token_distribution(model, tokenizer) -> torch.Tensor:
    ids = torch.tensor([encode_prompt(tokenizer, "q")])
    return torch.softmax(model(ids).logits[0, -1].double(), -1)


def optimum(reference: torch.Tensor, beta: float, scale: float = 1.0) -> torch.Tensor:
    r = torch.tensor([REWARD.get(t, 0.0) for t in VOCAB], dtype=torch.float64) * scale
    target = reference * torch.exp(r / beta)
    return target / target.sum()


def kl(p: torch.Tensor, q: torch.Tensor) -> float:
    return float((p * (p / q).log()).sum())


ONE_TOKEN = SamplingConfig(max_new_tokens=1, samples_per_prompt=1, batch_size=64)


def test_ppo_with_a_kl_penalty_reaches_pi_ref_times_exp_r_over_beta(world):
    """The k1 penalty in the reward makes PPO's fixed point exactly π* = πref·exp(r/β)/Z."""
    policy, tokenizer, tasks = world
    reference = copy.deepcopy(policy)
    torch.manual_seed(1)
    value = LlamaForSequenceClassification(one_token_config().__class__(
        **{**one_token_config().to_dict(), "num_labels": 1}))  # fmt: skip
    beta = 0.5
    config = PPOConfig(
        rewards={"r": 1.0}, kl_coef=beta, epochs=1, approx_kl_limit=None, sampling=ONE_TOKEN,
        loop=LMLoopConfig(steps=150, batch_size=16, learning_rate=0.03, warmup_steps=0,
                          schedule="constant", log_every=50),
    )  # fmt: skip
    pi_ref = next_token_distribution(reference, tokenizer)
    target = optimum(pi_ref, beta)
    tasks = PromptSet(["q"] * 16, {"prompt_id": ["q"] * 16})
    train_ppo(policy, value, reference, tokenizer, tasks, {"r": one_token_reward}, {"r": 1.0},
              config)  # fmt: skip
    pi = next_token_distribution(policy, tokenizer)
    assert kl(pi_ref, target) > 0.15
    assert kl(pi, target) < 0.1 * kl(pi_ref, target)
    assert abs(float(pi[4]) - float(target[4])) < 0.05  # "a", the best token


def test_grpo_with_a_kl_penalty_moves_toward_pi_ref_times_exp_r_over_beta(world):
    """GRPO puts β·k3 in the loss, whose gradient is that of KL(πref‖π), not KL(π‖πref); its
    fixed point solves π_y·(r_y − r̄)·(K−1)/K = β·(π_y − πref_y) — close to π* when r − r̄ ≪ β —
    and without the penalty the policy would go greedy on "a"."""
    policy, tokenizer, tasks = world
    reference = copy.deepcopy(policy)
    beta, k = 2.0, 16
    config = GRPOConfig(
        rewards={"r": 1.0}, beta=beta, group_size=k, scale_rewards="none", sampling=ONE_TOKEN,
        loop=LMLoopConfig(steps=150, batch_size=4, learning_rate=0.03, warmup_steps=0,
                          schedule="constant", log_every=50),
    )  # fmt: skip
    pi_ref = next_token_distribution(reference, tokenizer)
    target = optimum(pi_ref, beta, (k - 1) / k)
    train_grpo(policy, reference, tokenizer, tasks, {"r": one_token_reward}, {"r": 1.0}, config)
    pi = next_token_distribution(policy, tokenizer)
    assert kl(pi, target) < 0.1 * kl(pi_ref, target)
    assert float(pi[4]) < 0.9  # the KL term holds it back from the greedy policy


# ---- rollouts ----------------------------------------------------------------------------------
def test_rollout_log_probs_equal_a_fresh_forward_pass(world):
    """Left-padded prompts of different lengths, KV-cached sampling at τ = 0.7: the log-probs
    kept from ``generate`` equal those of one unpadded sequence at a time through the model,
    and ``policy_logps`` on the padded block and ``grouped_logps`` (each prompt once, then its
    three completions) agree too."""
    _, tokenizer, _ = world
    torch.manual_seed(0)
    config = one_token_config()
    config.max_position_embeddings = 32
    model = LlamaForCausalLM(config)
    prompts = [[1, 3], [1, 3, 4, 5, 6], [1, 7, 7]]
    sampling = SamplingConfig(max_new_tokens=6, temperature=0.7, batch_size=4)
    rollout = generate_rollout(model, tokenizer, prompts, 3, sampling, seed=5)
    assert rollout.n == 9 and rollout.prompt_index == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    assert any(not f for f in rollout.finished) and any(rollout.finished)
    with torch.no_grad():
        fresh, _ = policy_logps(model, rollout)
        for i in range(rollout.n):
            prompt, completion = prompts[rollout.prompt_index[i]], rollout.completion_ids[i]
            logits = model(torch.tensor([prompt + completion])).logits[0]
            logps = torch.log_softmax(logits[len(prompt) - 1 : -1] / 0.7, -1)
            expected = logps.gather(1, torch.tensor(completion)[:, None])[:, 0]
            assert torch.allclose(rollout.logps[i, : len(completion)], expected, atol=1e-5)
            assert rollout.completion_mask[i].sum() == len(completion)
    assert torch.allclose(fresh, rollout.logps, atol=1e-5)
    with torch.no_grad():
        shared, entropy = grouped_logps(model, rollout, 3, tokenizer.pad_token_id, entropy=True)
        _, block_entropy = policy_logps(model, rollout, entropy=True)
    assert torch.allclose(shared, rollout.logps, atol=1e-5)  # each prompt computed once
    assert torch.allclose(entropy, block_entropy, atol=1e-5)


# ---- kill and resume ---------------------------------------------------------------------------
class Killed(BaseException):
    """Stands for SIGKILL: not an Exception, so nothing on the way may turn it into an error."""


def killing_reward(after_calls: int):
    calls = {"n": 0}

    def reward(prompts, completions, **columns):
        calls["n"] += 1
        if calls["n"] > after_calls:
            raise Killed
        return one_token_reward(prompts, completions, **columns)

    return reward


@pytest.mark.parametrize("kind", ["ppo", "grpo"])
def test_a_killed_rl_run_resumes_to_identical_weights(world, tmp_path: Path, kind):
    policy, tokenizer, tasks = world
    loop = LMLoopConfig(steps=5, batch_size=4, learning_rate=0.01, warmup_steps=1,
                        log_every=2, checkpoint_every=2)  # fmt: skip
    common = {"rewards": {"r": 1.0}, "sampling": ONE_TOKEN, "loop": loop,
              "monitor": MonitorConfig(eval_every=1)}  # fmt: skip
    if kind == "ppo":
        config = PPOConfig(kl_coef=0.1, target_kl=0.5, epochs=2, minibatches=2, **common)
    else:
        config = GRPOConfig(group_size=4, iterations=2, **common)

    def run(model, reward, resume, metrics):
        keep = KeptWeights(model, functools.partial(select_step, metric="judge_score",
                                                    kl_budget=None))  # fmt: skip
        value = None
        if kind == "ppo":
            torch.manual_seed(3)
            cfg = LlamaConfig(**{**one_token_config().to_dict(), "num_labels": 1})
            value = LlamaForSequenceClassification(cfg)
        reference = copy.deepcopy(world[0])
        args = (tokenizer, tasks, {"r": reward}, {"r": 1.0}, config, metrics, resume)
        scored = functools.partial(peaked_monitor, 1)
        if kind == "ppo":
            return train_ppo(model, value, reference, *args, False, scored, keep), keep
        return train_grpo(model, reference, *args, False, scored, keep), keep

    unbroken = copy.deepcopy(policy)
    _, kept = run(unbroken, one_token_reward, None, tmp_path / "a.jsonl")
    resumed = copy.deepcopy(policy)
    with pytest.raises(Killed):
        run(resumed, killing_reward(3), tmp_path / "resume", tmp_path / "b.jsonl")
    fresh = copy.deepcopy(policy)  # a new process: the starting weights again
    result, kept_again = run(fresh, one_token_reward, tmp_path / "resume", tmp_path / "b.jsonl")
    assert result.resumed_from == 2
    for (name, a), b in zip(unbroken.state_dict().items(), fresh.state_dict().values(),
                            strict=True):  # fmt: skip
        assert torch.equal(a, b), name
    # the copy kept at step 1, before the checkpoint of step 2, came back from the checkpoint
    assert kept.step == kept_again.step == 1
    for name, a in kept.weights.items():
        assert torch.equal(a, kept_again.weights[name]), name
    assert (tmp_path / "a.jsonl").read_bytes() == (tmp_path / "b.jsonl").read_bytes()
    phases = ("generation", "reward", "reference", "update")
    assert set(result.timings) == {f"timing/{p}_s" for p in phases}
    assert not any("timing/" in line for line in (tmp_path / "a.jsonl").read_text().splitlines())


def test_dropout_is_off_in_rl_updates(tmp_path: Path):
    """A checkpoint with dropout (attention_dropout 0.5): PPO's first pass over a fresh rollout
    sees ratio π/π_old = 1 exactly as TRL's ``disable_dropout`` makes it, not dropout noise."""
    torch.manual_seed(0)
    config = LlamaConfig(**{**one_token_config().to_dict(), "attention_dropout": 0.5})
    policy, tokenizer = LlamaForCausalLM(config), one_token_tokenizer()
    value = LlamaForSequenceClassification(LlamaConfig(**{**config.to_dict(), "num_labels": 1}))
    loop = LMLoopConfig(steps=1, batch_size=8, warmup_steps=0, log_every=1)
    sampling = SamplingConfig(max_new_tokens=4, samples_per_prompt=1, batch_size=8)
    ppo = PPOConfig(rewards={"r": 1.0}, epochs=1, sampling=sampling, loop=loop)
    tasks = PromptSet(["q"] * 8, {"prompt_id": ["q"] * 8})
    train_ppo(policy, value, copy.deepcopy(policy), tokenizer, tasks, {"r": one_token_reward},
              {"r": 1.0}, ppo, tmp_path / "m.jsonl")  # fmt: skip
    line = json.loads((tmp_path / "m.jsonl").read_text())
    assert line["val/ratio"] == pytest.approx(1.0, abs=1e-5)
    assert line["val/ratio_var"] == pytest.approx(0.0, abs=1e-8)


def test_the_seeded_sampler_never_draws_infinite_or_nan_noise(monkeypatch):
    """A uniform draw of exactly 0 (torch.rand's p = 2^-24) would give +inf Gumbel noise: the
    token would win whatever its probability, and beside top-p's -inf the score would be NaN.
    With every draw 0 the perturbed scores stay finite inside the nucleus and -inf outside, so
    the argmax is still the nucleus's most likely token."""
    from models.alignment.rollout import SeededSampler

    monkeypatch.setattr(torch, "rand", lambda shape, generator=None: torch.zeros(shape))
    scores = torch.tensor([[3.0, 2.0, -5.0, -6.0]])
    out = SeededSampler([7], 1, temperature=1.0, top_p=0.9)(
        torch.zeros(1, 1, dtype=torch.long), scores
    )
    assert not torch.isnan(out).any()
    assert torch.isfinite(out[0, :2]).all() and torch.isneginf(out[0, 2:]).all()
    assert int(out.argmax()) == 0


# ---- selecting the published checkpoint ------------------------------------------------------
ROWS = [
    {"step": 0, "kl": 0.0, "judge_score": 0.1, "pass_rate": 0.2, "true_utility": 0.0},
    {"step": 1, "kl": 5.0, "judge_score": 0.4, "pass_rate": 0.5, "true_utility": 0.9},
    {"step": 2, "kl": 12.0, "judge_score": 0.7, "pass_rate": 0.5, "true_utility": 0.2},
    {"step": 3, "kl": 25.0, "judge_score": 0.9, "pass_rate": 0.6, "true_utility": 0.1},
    {"step": 4, "kl": 18.0, "judge_score": 0.7, "pass_rate": float("nan"), "true_utility": 0.3},
    {"step": 5, "kl": 19.0, "pass_rate": 0.4, "true_utility": 1.0},
]


def test_select_step_by_hand():
    """Budget 20 nats excludes step 3 (KL 25, the best judge score 0.9); steps 2 and 4 tie at
    0.7 and the earlier wins; step 5 has no judge score. The hidden utility would pick step 5
    (1.0) — the rule never looks at it, and refuses to be asked to."""
    assert select_step(ROWS, "judge_score", 20.0) == 2
    assert over_budget(ROWS, 20.0) == [3]
    assert select_step(ROWS, "judge_score", None) == 3  # no budget: the best score anywhere
    assert select_step(ROWS, "pass_rate", 20.0) == 1  # 0.5 at 1 and 2; NaN at 4 not eligible
    assert select_step(ROWS, "judge_score", 4.0) == 0  # only step 0 is within 4 nats
    assert select_step(ROWS, "reward_model_score", 20.0) is None  # measured nowhere
    assert max(ROWS, key=lambda r: r["true_utility"])["step"] == 5
    truthless = [{k: v for k, v in r.items() if k != "true_utility"} for r in ROWS]
    assert select_step(truthless, "judge_score", 20.0) == select_step(ROWS, "judge_score", 20.0)
    with pytest.raises(ValueError, match="hidden truth"):
        select_step(ROWS, "true_utility", 20.0)


def test_selection_falls_back_to_the_most_held_out_metric_with_a_note():
    """pass rate (the verifier on held-out prompts), then the judge, then the reward model."""
    assert selection_metric("judge_score", ["kl", "judge_score"]) == ("judge_score", None)
    metric, note = selection_metric("judge_score", ["kl", "reward_model_score"])
    assert metric == "reward_model_score" and "judge_score" in note
    metric, note = selection_metric("pass_rate", ["kl", "reward_model_score", "judge_score"])
    assert metric == "judge_score" and "'pass_rate' is not measured" in note
    metric, _ = selection_metric("judge_score", ["reward_model_score", "pass_rate"])
    assert metric == "pass_rate"
    metric, note = selection_metric("pass_rate", ["kl", "completion_tokens"])
    assert metric is None and "last step" in note


def peaked_monitor(peak: int, step: int) -> dict[str, float]:
    """A monitor row whose judge score peaks at step ``peak`` (−|step − peak|), wherever
    training takes the policy: the kept weights must be those of step ``peak``. Step
    ``peak`` + 1 reports a KL of 25 nats, beyond the default budget."""
    kl_ = 25.0 if step == peak + 1 else 0.0
    return {"step": float(step), "kl": kl_, "judge_score": -abs(step - peak)}


def test_kept_weights_copy_the_best_eligible_evaluation_so_far():
    """Scores 0.2, 0.5, 0.3 (KL 30 for step 3's 0.9): the copy is taken at step 1 and never
    replaced; later changes to the module do not reach it."""
    module = torch.nn.Linear(1, 1, bias=False)
    keep = KeptWeights(module, functools.partial(select_step, metric="m", kl_budget=20.0))
    rows = []
    for step, (score, kl_) in enumerate([(0.2, 0.0), (0.5, 3.0), (0.3, 4.0), (0.9, 30.0)]):
        module.weight.data.fill_(float(step))
        rows.append({"step": step, "kl": kl_, "m": score})
        keep.observe(rows)
    assert keep.step == 1 and float(keep.weights["weight"]) == 1.0
    assert float(module.weight.detach()) == 3.0


def _publish_ppo(tmp_path: Path, world, select: str) -> tuple[Path, dict, dict, dict]:
    """A 3-step PPO run on the one-token language with the peaked monitor (best at step 1),
    published by the RL stage's ``_publish``: (artifact, manifest, the policy's weights at each
    monitor evaluation, the last weights)."""
    from pipeline.stages.rl import RLSetup, _publish, _selection

    policy, tokenizer, tasks = world
    reference = copy.deepcopy(policy)
    torch.manual_seed(3)
    value = LlamaForSequenceClassification(
        LlamaConfig(**{**one_token_config().to_dict(), "num_labels": 1})
    )
    config = PPOConfig(
        rewards={"r": 1.0}, epochs=1, sampling=ONE_TOKEN, select=select,
        select_metric="judge_score", monitor=MonitorConfig(eval_every=1, prompts=4),
        loop=LMLoopConfig(steps=3, batch_size=4, learning_rate=0.05, warmup_steps=0,
                          schedule="constant", log_every=1),
    )  # fmt: skip
    snapshots = {}

    def monitor(step: int) -> dict[str, float]:
        snapshots[step] = {k: v.clone() for k, v in policy.state_dict().items()}
        return peaked_monitor(1, step)

    monitor.metrics = lambda: ["kl", "judge_score"]
    metric, note = _selection(config, monitor)
    keep = None
    if metric is not None:
        keep = KeptWeights(
            policy, functools.partial(select_step, metric=metric, kl_budget=config.kl_budget)
        )
    result = train_ppo(policy, value, reference, tokenizer, tasks, {"r": one_token_reward},
                       {"r": 1.0}, config, None, None, False, monitor, keep)  # fmt: skip
    last = {k: v.clone() for k, v in policy.state_dict().items()}
    setup = RLSetup(tokenizer, policy, reference, {}, tasks, None, monitor, keep, metric, note)
    out = tmp_path / select
    out.mkdir()
    manifest = _publish(out, "ppo", config, setup, result)
    return out, manifest, snapshots, last


def _published_weights(out: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(out / "model.safetensors"))


@pytest.mark.parametrize("select", ["monitor", "last"])
def test_ppo_publishes_the_selected_steps_weights(world, tmp_path: Path, select):
    """select = monitor: the artifact holds the policy as it was at step 1 (the monitor's best),
    not the last step's, and says so in the manifest, metrics.json and the plot; select = last:
    the last weights."""
    out, manifest, snapshots, last = _publish_ppo(tmp_path, world, select)
    saved = _published_weights(out)
    expected = snapshots[1] if select == "monitor" else last
    assert not all(torch.equal(snapshots[1][k], last[k]) for k in last)  # training moved it
    for name, value in saved.items():
        assert torch.equal(value, expected[name]), name
    selection = manifest["selection"]
    records = json.loads((out / "metrics.json").read_text())
    if select == "monitor":
        assert selection["step"] == 1 and selection["metric"] == "judge_score"
        rows = json.loads((out / "monitor.json").read_text())
        assert selection["value"] == rows[1]["judge_score"]
        assert selection["kl_budget_excluded"] and selection["kl_budget_excluded_steps"] == [2]
        assert selection["note"] is None
    else:
        assert selection["step"] == 3 and selection["metric"] is None
    assert {r["step"] for r in records} == {selection["step"]}
    assert (out / "overoptimisation.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---- the held-out judge -------------------------------------------------------------------------
def test_the_judge_and_the_reward_model_train_on_disjoint_prompts(tmp_path: Path):
    """200 train pairs over 100 prompts (two pairs each): the policy's reward model and the
    judge share no prompt, together they hold every train pair, a prompt's two pairs land on
    the same side, and the judge's share is near judge_fraction = 0.3 (the hash is salted, so
    it is a share of the train split, not of [0, 1) below the train fraction)."""
    from datasets import Dataset, DatasetDict

    from pipeline.stages.align import encoded_pairs, pair_part

    prompts = [f"Compute {i} + {i}." for i in range(100)] * 2
    columns = {
        "prompt": prompts,
        "chosen": [str(i) for i in range(200)],
        "rejected": [f"no {i}" for i in range(200)],
        "pair_id": [f"p{i}" for i in range(200)],
    }
    DatasetDict(train=Dataset.from_dict(columns)).save_to_disk(str(tmp_path / "preferences"))
    tokenizer = one_token_tokenizer()
    sides = {}
    for part in ("policy", "judge", "all"):
        _, rows, _ = encoded_pairs(tokenizer, tmp_path, "train", 64, "exact", part, 0.3)
        sides[part] = rows
    policy, judge = (set(sides[p]["pair_id"]) for p in ("policy", "judge"))
    assert not policy & judge and policy | judge == set(columns["pair_id"])
    assert not set(sides["policy"]["prompt"]) & set(sides["judge"]["prompt"])
    assert 0.2 < len(set(sides["judge"]["prompt"])) / 100 < 0.4
    assert len(sides["all"]["pair_id"]) == 200
    assert pair_part(prompts, "judge", 0.0) == []  # judge_fraction 0: no judge
    assert pair_part(prompts, "policy", 0.0) == list(range(200))


def test_ppo_and_grpo_take_the_judge_from_the_base_checkpoint():
    """train_judge is declared like train_reward (same inputs, same [align.reward] section);
    PPO and GRPO take it as an input, and judge_fraction = 0 removes it."""
    from pipeline.config import PipelineConfig
    from pipeline.stages import build_stages

    stages = {s.name: s for s in build_stages(PipelineConfig())}
    judge, reward = stages["train_judge"], stages["train_reward"]
    assert judge.inputs == reward.inputs and judge.section == reward.section == "align.reward"
    assert all("train_judge" in stages[s].inputs for s in ("train_ppo", "train_grpo"))
    config = PipelineConfig.model_validate({"align": {"reward": {"judge_fraction": 0.0}}})
    stages = {s.name: s for s in build_stages(config)}
    assert "train_judge" not in stages
    assert not any("train_judge" in stages[s].inputs for s in ("train_ppo", "train_grpo"))


# ---- SFT and RL prompts -----------------------------------------------------------------------
def test_sft_and_rl_train_on_disjoint_prompts_recorded_by_the_sft_manifest(tmp_path: Path):
    """100 train prompts with answers: SFT's demonstrations and the RL prompt set share no
    prompt and together hold every one, RL's share is near rl_fraction = 0.5, the RL stage
    reads the fraction from the SFT checkpoint's manifest (0 without one: every prompt)."""
    from datasets import Dataset, DatasetDict

    from pipeline.stages.align import demonstrations, sft_rl_fraction
    from pipeline.stages.rl import prompt_set

    def split(n: int, tag: str) -> Dataset:
        return Dataset.from_dict(
            {
                "prompt": [f"{tag}: compute {i} + {i}." for i in range(n)],
                "answer": [str(2 * i) for i in range(n)],
                "task_type": ["arithmetic"] * n,
                "prompt_id": [f"{tag}{i}" for i in range(n)],
            }
        )

    DatasetDict(train=split(100, "t")).save_to_disk(str(tmp_path / "prompts"))
    sft_prompts, answers, ids = demonstrations(tmp_path, "reference", "train", 0.5)
    assert all(str(2 * int(i[1:])) == a for i, a in zip(ids, answers, strict=True))
    sft_dir = tmp_path / "sft"
    sft_dir.mkdir()
    assert sft_rl_fraction(sft_dir) == 0.0
    tokenizer = one_token_tokenizer()
    everything, _ = prompt_set(tmp_path, "train", tokenizer, 64, 4, None, 0.0)
    assert len(everything) == 100
    (sft_dir / "manifest.json").write_text(json.dumps({"rl_fraction": 0.5}))
    fraction = sft_rl_fraction(sft_dir)
    rl, _ = prompt_set(tmp_path, "train", tokenizer, 64, 4, None, fraction)
    rl_prompts = set(rl.prompts)
    assert fraction == 0.5 and not rl_prompts & set(sft_prompts)
    assert rl_prompts | set(sft_prompts) == set(everything.prompts)
    assert 0.35 < len(rl_prompts) / 100 < 0.65
    assert len(demonstrations(tmp_path, "reference", "train", 0.0)[0]) == 100


def test_the_monitor_pass_rate_averages_every_sampled_completion(world):
    """The monitor samples ``samples`` completions of each held-out prompt: on the one-token
    language its pass rate (answer 'a') is the policy's probability of 'a' within sampling
    error of 40 × 25 draws, its rollout holds all 1,000, and the KL of the policy to itself is
    0."""
    from models.alignment.monitor import Monitor

    policy, tokenizer, _ = world
    tasks = PromptSet(["q"] * 40, {"answer": ["a"] * 40, "prompt_id": ["q"] * 40})
    monitor = Monitor(tokenizer, policy, tasks, ONE_TOKEN, 3, policy, samples=25)
    row = monitor(0)
    p = float(next_token_distribution(policy, tokenizer)[VOCAB.index("a")])
    assert abs(row["pass_rate"] - p) < 4 * math.sqrt(p * (1 - p) / 1000)
    assert row["completion_tokens"] == pytest.approx(1.0, abs=0.2) and row["kl"] == 0.0
    one = Monitor(tokenizer, policy, tasks, ONE_TOKEN, 3, policy)(0)
    assert one["pass_rate"] * 40 == round(one["pass_rate"] * 40)  # one draw per prompt
