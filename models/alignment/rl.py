"""On-policy RL for language models: GRPO and PPO-RLHF, with the over-optimisation monitor.

Both trainers run ``rl_loop``: per step one rollout batch from the current policy
(``generate_rollout``: KV cache, temperature/top-p, EOS), rewards from the configured reward
functions, then one or more AdamW updates on that batch. The prompt order and every sampling
seed are pure functions of (seed, step), and every ``checkpoint_every`` steps the weights, the
AdamW moments, the adaptive KL coefficient and the monitor's table are written atomically, so
a run killed at any point and started again ends with the same weights. Logged names follow
TRL where the meaning is the same (GRPO: ``reward``, ``reward_std``, ``rewards/<fn>/mean``,
``frac_reward_zero_std``, ``completions/*``, ``kl``, ``clip_ratio/*``, ``entropy``; PPO:
``objective/kl``, ``objective/scores``, ``objective/rlhf_reward``, ``policy/*``, ``val/*``),
with ``timing/generation_s``, ``timing/reward_s``, ``timing/reference_s`` and
``timing/update_s`` per step. Those wall-clock figures are summed into ``RLResult.timings``
instead of ``metrics.jsonl``, so a resumed run writes the same bytes as an unbroken one.

Inside a torch.distributed process group of W workers (Ray Train, ``run_data_parallel``) each
worker samples, scores and trains on its W-th of every step's prompts (a contiguous block of
the step's batch; in GRPO whole groups, as the group advantages need every completion of a
prompt). The sampling seed of each prompt is a function of (seed, step, its position in the
batch) (``generate_rollout`` with one seed per prompt), so the workers together sample what one
process samples. Every statistic over the batch is the whole batch's: per-completion columns
(rewards, lengths, sequence KL) are gathered before the advantages (GRPO's batch-scaled std),
the adaptive KL controller and the logged means are computed; PPO's advantage whitening and
explained variance sum over every worker's tokens. Each worker weights its loss by its rows'
share of the whole (mini)batch and the gradients are summed, so every worker takes the update
one process takes; rank 0 alone runs the monitor, logs and checkpoints. The two follow each other
to float rounding (different padding and micro-batches), as long as no rounding flips a sample.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm
from transformers import PreTrainedModel, PreTrainedTokenizerBase

from evals.verifier import verify
from models.alignment.config import GRPOConfig, LMLoopConfig, PPOConfig, SamplingConfig
from models.alignment.data import encode_prompt
from models.alignment.loop import (
    LoopResult,
    batch_indices,
    check_divergence,
    learning_rate_at,
    load_checkpoint,
    save_checkpoint,
)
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
from models.alignment.rewards import RewardFunction, RewardFunctionError, combine_rewards
from models.alignment.rollout import (
    PromptSet,
    Rollout,
    generate_rollout,
    grouped_is_cheaper,
    grouped_logps,
    policy_logps,
    prompt_seed,
    token_values,
)
from models.alignment.trainers import LAYOUT_TOLERANCE
from models.distributed import gather, sum_gradients, total, world
from models.offline.runtime import keep_large_allocations, torch_threads
from models.state import MetricLog

StepFn = Callable[[int], dict[str, float]]
Utility = Callable[[str, str], float]  # (prompt_id, completion) -> hidden true utility


# ---- the shared loop --------------------------------------------------------------------------
TIMING_PREFIX = "timing/"


@dataclass
class RLResult(LoopResult):
    monitor: list[dict[str, float]]
    state: dict[str, Any]
    timings: dict[str, float]  # seconds summed over this process's steps, by phase


def apply_gradients(
    params: Sequence[torch.nn.Parameter], optimizer: torch.optim.Optimizer, max_norm: float
) -> float:
    """Clip the gradient norm, take one AdamW step, clear the gradients; the pre-clip norm."""
    norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    return float(norm)


def rl_loop(
    trainable: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    step_fn: StepFn,
    loop: LMLoopConfig,
    identity: dict[str, Any],
    name: str,
    state: dict[str, Any],
    monitor: Callable[[int], dict[str, float]] | None = None,
    eval_every: int = 10,
    metrics_path: Path | None = None,
    resume_dir: Path | None = None,
    progress: bool = False,
) -> RLResult:
    """Run ``step_fn(step)`` for steps 1..S (it samples, scores and updates, and returns its
    metrics, ``loss`` among them); log window means every ``log_every`` steps; run ``monitor``
    before step 1, every ``eval_every`` steps and after the last; checkpoint ``trainable``,
    ``optimizer`` and ``state`` (JSON: the trainer's mutable scalars and the monitor table).
    Among data-parallel workers rank 0 alone runs the monitor, logs and checkpoints."""
    keep_large_allocations()
    rank, _ = world()
    if rank:
        monitor, metrics_path = None, None
    trainable.eval()  # dropout off throughout (TRL's disable_dropout): π_old and πθ must agree
    with torch_threads(loop.threads):
        start, window, saved = (
            load_checkpoint(resume_dir, {"model": trainable}, {"optimizer": optimizer}, identity)
            if resume_dir
            else (0, {}, {})
        )
        state.update(saved)
        rows: list[dict[str, float]] = state.setdefault("monitor", [])
        if monitor is not None and start == 0:
            rows.append(monitor(0))
        log = MetricLog(metrics_path, start, resume_dir)
        last: dict[str, float] = {}
        timings: dict[str, float] = {}
        bar = tqdm(total=loop.steps, initial=start, desc=name, disable=not progress)
        for step in range(start + 1, loop.steps + 1):
            for group in optimizer.param_groups:
                group["lr"] = learning_rate_at(step, loop)
            metrics = step_fn(step)
            for key in [k for k in metrics if k.startswith(TIMING_PREFIX)]:
                timings[key] = timings.get(key, 0.0) + metrics.pop(key)
            check_divergence(name, step, metrics["loss"], loop.loss_limit)
            metrics["learning_rate"] = optimizer.param_groups[0]["lr"]
            for key, value in metrics.items():
                window.setdefault(key, []).append(value)
            if monitor is not None and (step % eval_every == 0 or step == loop.steps):
                rows.append(monitor(step))
            if step % loop.log_every == 0 or step == loop.steps:
                last = {k: sum(v) / len(v) for k, v in window.items()}
                window.clear()
                log.write(step, last)
                bar.set_postfix(loss=f"{last['loss']:.4g}")
            if rank == 0 and resume_dir and step % loop.checkpoint_every == 0 and step < loop.steps:
                save_checkpoint(
                    resume_dir,
                    {"model": trainable},
                    {"optimizer": optimizer},
                    step,
                    window,
                    identity,
                    state,
                )
            bar.update(1)
        bar.close()
        log.finish()
    trainable.eval()
    return RLResult(loop.steps, start, last, rows, state, timings)


def make_optimizer(params: Sequence[torch.nn.Parameter], loop: LMLoopConfig):
    return torch.optim.AdamW(
        params, lr=loop.learning_rate, weight_decay=loop.weight_decay, foreach=False
    )


def step_seed(seed: int, step: int) -> int:
    """The sampling seed of RL step ``step``: distinct per step, a pure function of both."""
    return seed * 1_000_003 + step


def worker_share(batch_size: int, name: str) -> range:
    """This worker's positions in every step's batch of ``batch_size`` prompts: the rank-th of
    W equal contiguous blocks (the whole batch in one process)."""
    rank, size = world()
    if batch_size % size:
        raise ValueError(
            f"{name}: a batch of {batch_size} prompts is not divisible by the {size} "
            "data-parallel workers"
        )
    per = batch_size // size
    return range(rank * per, (rank + 1) * per)


def step_prompts(step: int, n_tasks: int, loop: LMLoopConfig, share: range):
    """The task indices of this worker's prompts at ``step`` and their sampling seeds, one per
    position in the step's batch (so a prompt samples the same on any worker)."""
    indices = batch_indices(step, n_tasks, loop.batch_size, loop.seed)
    seed = step_seed(loop.seed, step)
    return [indices[p] for p in share], [prompt_seed(seed, p) for p in share]


def summed(t: torch.Tensor) -> torch.Tensor:
    """Σ of the entries of ``t`` over every worker (``t.sum()`` in one process)."""
    out = t.sum()
    total([out])
    return out


def summed_values(values: dict[str, float]) -> dict[str, float]:
    """Each value summed over the workers (every worker passes the same keys, in order)."""
    t = torch.tensor(list(values.values()), dtype=torch.float64)
    total([t])
    return dict(zip(values, t.tolist(), strict=True))


def gathered(columns: dict[str, Any]) -> dict[str, np.ndarray]:
    """Per-completion columns of the whole batch (float64): every worker's rows in rank order,
    which is the batch's order, so statistics of them are one process's."""
    names = list(columns)
    table = torch.stack(
        [torch.as_tensor(np.asarray(columns[n], dtype=np.float64)) for n in names], 1
    )
    table = gather(table).numpy()
    return {n: table[:, i] for i, n in enumerate(names)}


def reward_columns(tasks: PromptSet, rollout: Rollout) -> dict[str, list]:
    """The reward functions' columns, one entry per completion: the prompt's columns, the
    completion's token ids and whether it ended with EOS."""
    columns = {k: [v[i] for i in rollout.prompt_index] for k, v in tasks.columns.items()}
    return {**columns, "completion_ids": rollout.completion_ids, "finished": rollout.finished}


def score_rollout(
    tasks: PromptSet,
    rollout: Rollout,
    functions: dict[str, RewardFunction],
    weights: dict[str, float],
):
    """The weighted rewards of a rollout's completions; a reward function that raises or returns
    something unusable stops training with a ``RewardFunctionError`` saying which and why."""
    prompts = [tasks.prompts[i] for i in rollout.prompt_index]
    try:
        return combine_rewards(
            functions, weights, prompts, rollout.texts, reward_columns(tasks, rollout)
        )
    except Exception as exc:
        raise RewardFunctionError(f"reward functions failed: {type(exc).__name__}: {exc}") from exc


def encode_prompts(tokenizer: PreTrainedTokenizerBase, tasks: PromptSet) -> list[list[int]]:
    return [encode_prompt(tokenizer, p) for p in tasks.prompts]


def rollout_columns(scored, rollout: Rollout) -> dict[str, Any]:
    """The per-completion columns ``rollout_metrics`` reads: length, finished, each reward."""
    return {
        "length": rollout.lengths,
        "finished": rollout.finished,
        **{f"rewards/{name}": v for name, v in scored.per_function.items()},
    }


def rollout_metrics(
    columns: dict[str, np.ndarray],
    functions,
    generation_s: float,
    reward_s: float,
    reference_s: float,
    update_s: float,
) -> dict[str, float]:
    """What both trainers log of a step's rollout (the whole batch's ``gathered`` columns):
    each reward function's mean, completion lengths (and the share cut at the budget), and
    where this worker's step time went."""
    lengths = columns["length"]
    means = {}
    for name in functions:
        v = columns[f"rewards/{name}"]
        means[f"rewards/{name}/mean"] = float(np.nanmean(v)) if np.isfinite(v).any() else 0.0
    return {
        **means,
        "completions/mean_length": float(lengths.mean()),
        "completions/min_length": float(lengths.min()),
        "completions/max_length": float(lengths.max()),
        "completions/clipped_ratio": 1.0 - float(np.mean(columns["finished"])),
        "timing/generation_s": generation_s,
        "timing/reward_s": reward_s,
        "timing/reference_s": reference_s,
        "timing/update_s": update_s,
    }


def _chunks(n: int, parts: int) -> list[torch.Tensor]:
    return [c for c in torch.arange(n).chunk(parts) if c.numel()]


# ---- GRPO -------------------------------------------------------------------------------------
class RolloutScorer:
    """Token log-probs of a GRPO rollout under a model, each group's prompt computed once
    (``grouped_logps``) where ``layout_cost`` says that is cheaper and the model gives the same
    values that way as on the padded block (checked on the first rollout; padded otherwise)."""

    def __init__(self, k: int, pad_id: int) -> None:
        self.k, self.pad_id = k, pad_id
        self.shared_ok: bool | None = None

    def __call__(self, model: PreTrainedModel, rollout: Rollout, entropy: bool = False):
        if self.shared_ok is None:
            with torch.no_grad():
                block = policy_logps(model, rollout)[0]
                shared = grouped_logps(model, rollout, self.k, self.pad_id)[0]
            self.shared_ok = self.k > 1 and torch.allclose(block, shared, atol=LAYOUT_TOLERANCE)
        if self.shared_ok and grouped_is_cheaper(rollout, self.k):
            return grouped_logps(model, rollout, self.k, self.pad_id, entropy)
        return policy_logps(model, rollout, entropy)


def grpo_token_loss(
    logps: torch.Tensor,
    old_logps: torch.Tensor,
    ref_logps: torch.Tensor | None,
    advantages: torch.Tensor,
    beta: float,
    epsilon_low: float,
    epsilon_high: float,
) -> torch.Tensor:
    """ℓ_t = −min(ρ_t·Â, clip(ρ_t, 1 − ε_low, 1 + ε_high)·Â) + β·k3_t with ρ_t = π/π_old and
    one advantage per completion (Shao et al. 2024, eq. 3). [N, T], Â [N] → [N, T]"""
    loss = -clipped_surrogate(logps, old_logps, advantages[:, None], epsilon_low, epsilon_high)
    if beta and ref_logps is not None:
        loss = loss + beta * kl_k3(logps, ref_logps)
    return loss


def _loss_share(how: str, chunk: torch.Tensor, rows: int, tokens: float) -> float:
    """The weight of one micro-batch's aggregate in the whole batch's (``rows`` completions,
    ``tokens`` completion tokens): its share of the completions (sequence_mean,
    constant_length) or of the tokens (token_mean)."""
    if how == "token_mean":
        return float(chunk.sum()) / max(tokens, 1.0)
    return chunk.shape[0] / rows


def train_grpo(
    policy: PreTrainedModel,
    reference: PreTrainedModel | None,
    tokenizer: PreTrainedTokenizerBase,
    tasks: PromptSet,
    rewards: dict[str, RewardFunction],
    weights: dict[str, float],
    config: GRPOConfig,
    metrics_path: Path | None = None,
    resume_dir: Path | None = None,
    progress: bool = False,
    monitor: Callable[[int], dict[str, float]] | None = None,
) -> RLResult:
    """GRPO from ``policy`` (updated in place); ``reference`` is needed when β > 0."""
    if not len(tasks):
        raise ValueError("grpo: no prompts to train on")
    if config.beta and reference is None:
        raise ValueError("grpo: β > 0 needs a reference model")
    loop, k = config.loop, config.group_size
    prompt_ids = encode_prompts(tokenizer, tasks)
    params = [p for p in policy.parameters() if p.requires_grad]
    optimizer = make_optimizer(params, loop)
    sampling = config.sampling
    scorer = RolloutScorer(k, tokenizer.pad_token_id)
    share = worker_share(loop.batch_size, "grpo")
    own = slice(share.start * k, share.stop * k)

    def step_fn(step: int) -> dict[str, float]:
        indices, seeds = step_prompts(step, len(tasks), loop, share)
        rollout = generate_rollout(
            policy, tokenizer, [prompt_ids[i] for i in indices], k, sampling, seeds
        )
        start = time.perf_counter()
        scored = score_rollout(tasks.take(indices), rollout, rewards, weights)
        reward_s = time.perf_counter() - start
        columns = gathered({"reward": scored.total, **rollout_columns(scored, rollout)})
        batch_rewards = torch.tensor(columns["reward"], dtype=torch.float32)
        advantages = group_advantages(batch_rewards, k, config.scale_rewards)[own]
        rows, tokens = len(batch_rewards), float(columns["length"].sum())
        start = time.perf_counter()
        ref_logps = None
        if config.beta:
            with torch.no_grad():
                ref_logps = scorer(reference, rollout)[0]
        reference_s = time.perf_counter() - start
        start = time.perf_counter()
        totals: dict[str, float] = {}
        for _ in range(config.iterations):
            sums: dict[str, float] = {}
            for groups in _chunks(rollout.n // k, loop.grad_accum):
                chunk = (groups[:, None] * k + torch.arange(k)).reshape(-1)
                part = rollout.rows(chunk)
                logps, entropy = scorer(policy, part, entropy=True)
                ref = None if ref_logps is None else ref_logps[chunk, : part.logps.shape[1]]
                per_token = grpo_token_loss(
                    logps,
                    part.logps,
                    ref,
                    advantages[chunk],
                    config.beta,
                    config.epsilon_low,
                    config.epsilon_high,
                )
                weight = _loss_share(config.loss_aggregation, part.completion_mask, rows, tokens)
                loss = (
                    aggregate_token_loss(
                        per_token,
                        part.completion_mask,
                        config.loss_aggregation,
                        sampling.max_new_tokens,
                    )
                    * weight
                )
                loss.backward()
                stats = _grpo_stats(logps, part, ref, entropy, advantages[chunk], config)
                for key, value in {"loss": float(loss.detach()), **stats}.items():
                    sums[key] = sums.get(key, 0.0) + value
            sum_gradients(params)
            sums = summed_values(sums)
            n_tokens = sums.pop("tokens")
            means = {"loss": sums.pop("loss"), **{name: v / n_tokens for name, v in sums.items()}}
            for key, value in means.items():
                totals[key] = totals.get(key, 0.0) + value / config.iterations
            totals["grad_norm"] = (
                totals.get("grad_norm", 0.0)
                + apply_gradients(params, optimizer, loop.max_grad_norm) / config.iterations
            )
        update_s = time.perf_counter() - start
        group_std = torch.nan_to_num(batch_rewards.reshape(-1, k), nan=0.0).std(1)
        finite = np.isfinite(columns["reward"]).any()
        return {
            **totals,
            "reward": float(np.nanmean(columns["reward"])) if finite else 0.0,
            "reward_std": float(group_std.mean()),
            "frac_reward_zero_std": float((group_std < 1e-8).float().mean()),
            **rollout_metrics(
                columns, scored.per_function, rollout.seconds, reward_s, reference_s, update_s
            ),
        }

    identity = {"trainer": "grpo", **config.model_dump(mode="json"), "weights": weights}
    return rl_loop(
        policy,
        optimizer,
        step_fn,
        loop,
        identity,
        "grpo",
        {},
        monitor,
        config.monitor.eval_every,
        metrics_path,
        resume_dir,
        progress,
    )


@torch.no_grad()
def _grpo_stats(logps, part: Rollout, ref, entropy, advantages, config: GRPOConfig):
    """TRL's GRPO diagnostics for one micro-batch as sums over its completion tokens (and
    ``tokens``, their count): the step logs each sum over the batch over the batch's count."""
    mask = part.completion_mask.float()
    ratio = torch.exp(logps.detach() - part.logps)
    a = advantages[:, None]
    low = ((ratio < 1 - config.epsilon_low) & (a < 0)).float()
    high = ((ratio > 1 + config.epsilon_high) & (a > 0)).float()
    out = {
        "tokens": float(mask.sum()),
        "clip_ratio/low_mean": float((low * mask).sum()),
        "clip_ratio/high_mean": float((high * mask).sum()),
        "clip_ratio/region_mean": float(((low + high) * mask).sum()),
        "entropy": float((entropy * mask).sum()),
    }
    if ref is not None:
        out["kl"] = float((kl_k3(logps.detach(), ref) * mask).sum())
    return out


# ---- PPO --------------------------------------------------------------------------------------
class PolicyAndValue(torch.nn.Module):
    """The policy and the value model as one module: one AdamW, one clipped gradient norm and
    one checkpoint for both (TRL's ``PolicyAndValueWrapper``)."""

    def __init__(self, policy: PreTrainedModel, value: PreTrainedModel) -> None:
        super().__init__()
        self.policy = policy
        self.value = value


def ppo_token_rewards(
    scores: torch.Tensor, kl: torch.Tensor, mask: torch.Tensor, kl_coef: float
) -> torch.Tensor:
    """r_t = −β·KL_t on every completion token plus the sequence's score on its last token
    (Ziegler et al. 2019; Ouyang et al. 2022 eq. 2). scores [N], kl and mask [N, T] → [N, T]"""
    rewards = -kl_coef * kl * mask
    last = (mask.sum(1) - 1).clamp(min=0).long()
    return rewards.index_put((torch.arange(len(scores)), last), scores, accumulate=True)


def adaptive_kl_coef(kl_coef: float, kl: float, target: float, n: int, horizon: int) -> float:
    """β ← β·(1 + clip(KL/target − 1, −0.2, 0.2)·n/horizon) (Ziegler et al. 2019, §2.2)."""
    error = min(max(kl / target - 1.0, -0.2), 0.2)
    return kl_coef * (1.0 + error * n / horizon)


def explained_variance(
    values: torch.Tensor,
    returns: torch.Tensor,
    mask: torch.Tensor,
    total: Callable[[torch.Tensor], torch.Tensor] = torch.sum,
) -> float:
    """1 − Var(R − V)/Var(R) over the masked tokens (1: a perfect value model, 0: a constant);
    ``total`` reduces a tensor to its sum (over every worker's tokens too, see ``whiten``)."""
    m = mask.double()
    n = float(total(m))

    def variance(x: torch.Tensor) -> float:
        mean = total(x * m) / n
        return float(total((x - mean).pow(2) * m)) / (n - 1)

    r, v = returns.double(), values.double()
    var = variance(r) if n > 1 else 0.0
    return float("nan") if var == 0.0 else 1.0 - variance(r - v) / var


def train_ppo(
    policy: PreTrainedModel,
    value_model: PreTrainedModel,
    reference: PreTrainedModel,
    tokenizer: PreTrainedTokenizerBase,
    tasks: PromptSet,
    rewards: dict[str, RewardFunction],
    weights: dict[str, float],
    config: PPOConfig,
    metrics_path: Path | None = None,
    resume_dir: Path | None = None,
    progress: bool = False,
    monitor: Callable[[int], dict[str, float]] | None = None,
) -> RLResult:
    """PPO-RLHF from ``policy`` with ``value_model`` (both updated in place)."""
    if not len(tasks):
        raise ValueError("ppo: no prompts to train on")
    loop = config.loop
    prompt_ids = encode_prompts(tokenizer, tasks)
    trainable = PolicyAndValue(policy, value_model)
    params = [p for p in trainable.parameters() if p.requires_grad]
    optimizer = make_optimizer(params, loop)
    state: dict[str, Any] = {"kl_coef": config.kl_coef}
    kl_fn = kl_k1 if config.kl_estimator == "k1" else kl_k3
    share = worker_share(loop.batch_size, "ppo")

    def step_fn(step: int) -> dict[str, float]:
        indices, seeds = step_prompts(step, len(tasks), loop, share)
        rollout = generate_rollout(
            policy, tokenizer, [prompt_ids[i] for i in indices], 1, config.sampling, seeds
        )
        start = time.perf_counter()
        scored = score_rollout(tasks.take(indices), rollout, rewards, weights)
        scores = torch.tensor(np.nan_to_num(scored.total, nan=0.0), dtype=torch.float32)
        if config.missing_eos_penalty is not None:
            scores -= config.missing_eos_penalty * (~torch.tensor(rollout.finished)).float()
        reward_s = time.perf_counter() - start
        mask = rollout.completion_mask
        start = time.perf_counter()
        with torch.no_grad():
            ref_logps = policy_logps(reference, rollout)[0]
            old_values = token_values(value_model, rollout)
        reference_s = time.perf_counter() - start
        kl = kl_fn(rollout.logps, ref_logps) * mask
        beta = state["kl_coef"]
        token_rewards = ppo_token_rewards(scores, kl, mask.float(), beta)
        advantages, returns = generalized_advantages(
            token_rewards, old_values, mask, config.gamma, config.lam
        )
        advantages = whiten(advantages, mask, total=summed)
        columns = gathered({"score": scores, "kl": kl.sum(1), **rollout_columns(scored, rollout)})
        start = time.perf_counter()
        stats, epochs_run = _ppo_epochs(
            trainable,
            optimizer,
            params,
            rollout,
            (advantages, returns, old_values),
            config,
            step,
            share.start,
            torch.as_tensor(columns["length"]),
        )
        update_s = time.perf_counter() - start
        batch_kl = torch.tensor(columns["kl"], dtype=torch.float32)
        batch_scores = torch.tensor(columns["score"], dtype=torch.float32)
        sequence_kl = float(batch_kl.mean())
        if config.target_kl is not None:
            state["kl_coef"] = adaptive_kl_coef(
                beta, sequence_kl, config.target_kl, len(batch_kl), config.kl_horizon
            )
        non_score = float((-beta * batch_kl).mean())
        return {
            **stats,
            "objective/kl": sequence_kl,
            "objective/kl_coef": beta,
            "objective/scores": float(batch_scores.mean()),
            "objective/non_score_reward": non_score,
            "objective/rlhf_reward": float(batch_scores.mean()) + non_score,
            "val/explained_variance": explained_variance(old_values, returns, mask, summed),
            "val/num_eos_tokens": float(np.sum(columns["finished"])),
            "policy/epochs": float(epochs_run),
            **rollout_metrics(
                columns, scored.per_function, rollout.seconds, reward_s, reference_s, update_s
            ),
        }

    identity = {"trainer": "ppo", **config.model_dump(mode="json"), "weights": weights}
    return rl_loop(
        trainable,
        optimizer,
        step_fn,
        loop,
        identity,
        "ppo",
        state,
        monitor,
        config.monitor.eval_every,
        metrics_path,
        resume_dir,
        progress,
    )


RATIO_MOMENT = "val/ratio_second_moment"  # E[(ρ − 1)²], turned into val/ratio_var per minibatch
PPO_STATS = (
    "loss",
    "loss/policy_avg",
    "loss/value_avg",
    "policy/approxkl_avg",
    "policy/clipfrac_avg",
    "policy/entropy_avg",
    "val/clipfrac_avg",
    "val/ratio",
    RATIO_MOMENT,
)


def _ppo_epochs(trainable, optimizer, params, rollout, targets, config, step, first_row, lengths):
    """``epochs`` passes of ``minibatches`` optimiser steps over one rollout batch, stopped
    early once a minibatch's approximate KL ½·E[(log π − log π_old)²] passes the limit.

    The minibatches are drawn over the whole batch (``lengths``: its N completion lengths);
    this worker's rollout holds rows ``first_row`` … of it and trains on those of each
    minibatch, each micro-batch weighted by its share of the minibatch's tokens, so the
    summed gradients and stats are the minibatch's (a worker with no rows adds zeros)."""
    loop = config.loop
    advantages, returns, old_values = targets
    generator = torch.Generator().manual_seed(step_seed(loop.seed, step))
    last_row = first_row + rollout.n
    sums: dict[str, float] = {}
    updates = epochs = 0
    for _ in range(config.epochs):
        epochs += 1
        order = torch.randperm(len(lengths), generator=generator)
        stop = False
        for minibatch in order.chunk(config.minibatches):
            mb_tokens = max(float(lengths[minibatch].sum()), 1.0)
            mine = minibatch[(minibatch >= first_row) & (minibatch < last_row)] - first_row
            stats = dict.fromkeys(PPO_STATS, 0.0)
            for micro in _chunks(len(mine), loop.grad_accum):
                rows = mine[micro]
                part = rollout.rows(rows)
                width = part.completion_mask.shape[1]
                share = float(part.completion_mask.sum()) / mb_tokens
                loss, micro_stats = ppo_minibatch_loss(
                    trainable,
                    part,
                    advantages[rows, :width],
                    returns[rows, :width],
                    old_values[rows, :width],
                    config,
                )
                (loss * share).backward()
                for key, value in {"loss": float(loss.detach()), **micro_stats}.items():
                    stats[key] += value * share
            sum_gradients(params)
            stats = summed_values(stats)
            deviation = stats["val/ratio"] - 1.0
            spread = max(stats.pop(RATIO_MOMENT) - deviation**2, 0.0)
            stats["val/ratio_var"] = spread * mb_tokens / (mb_tokens - 1) if mb_tokens > 1 else 0.0
            stats["grad_norm"] = apply_gradients(params, optimizer, loop.max_grad_norm)
            for key, value in stats.items():
                sums[key] = sums.get(key, 0.0) + value
            updates += 1
            if config.approx_kl_limit is not None and stats["policy/approxkl_avg"] > (
                config.approx_kl_limit
            ):
                stop = True
                break
        if stop:
            break
    return {k: v / updates for k, v in sums.items()}, epochs


def ppo_minibatch_loss(
    trainable: PolicyAndValue, part: Rollout, advantages, returns, old_values, config: PPOConfig
):
    """Clipped surrogate + vf_coef·clipped value loss (token means) and PPO's health stats,
    token means too (``RATIO_MOMENT`` for the minibatch's ratio variance)."""
    mask = part.completion_mask.float()
    logps, entropy = policy_logps(trainable.policy, part, entropy=True)
    values = token_values(trainable.value, part)
    objective = clipped_surrogate(logps, part.logps, advantages, config.clip_range)
    value_loss = clipped_value_loss(values, old_values, returns, config.clip_range_value)
    n = mask.sum().clamp(min=1.0)
    pg_loss = -(objective * mask).sum() / n
    vf_loss = (value_loss * mask).sum() / n
    loss = pg_loss + config.vf_coef * vf_loss
    with torch.no_grad():
        log_ratio = logps.detach() - part.logps
        ratio = log_ratio.exp()
        deviation = ratio[mask.bool()].double() - 1.0
        clipped = ((ratio - 1).abs() > config.clip_range).float()
        v_clipped = ((values.detach() - old_values).abs() > config.clip_range_value).float()
        stats = {
            "loss/policy_avg": float(pg_loss.detach()),
            "loss/value_avg": float(vf_loss.detach()),
            "policy/approxkl_avg": float(0.5 * (log_ratio.pow(2) * mask).sum() / n),
            "policy/clipfrac_avg": float((clipped * mask).sum() / n),
            "policy/entropy_avg": float((entropy * mask).sum() / n),
            "val/clipfrac_avg": float((v_clipped * mask).sum() / n),
            "val/ratio": 1.0 + float(deviation.mean()),
            RATIO_MOMENT: float(deviation.pow(2).mean()),
        }
    return loss, stats


# ---- over-optimisation monitor ---------------------------------------------------------------
@dataclass
class Monitor:
    """Scores the current policy on fixed held-out prompts (the same seed every time): mean KL
    from the reference (k1 on the policy's own samples, nats per completion), reward-model
    score, pass rate and, on simulator data, the hidden true utility. Rows over training show
    where the reward model stops tracking the truth (Gao et al. 2023)."""

    tokenizer: PreTrainedTokenizerBase
    reference: PreTrainedModel
    tasks: PromptSet
    sampling: SamplingConfig
    seed: int
    policy: PreTrainedModel | None = None
    reward_model: RewardFunction | None = None
    truth: Utility | None = None

    def __call__(self, step: int) -> dict[str, float]:
        prompt_ids = encode_prompts(self.tokenizer, self.tasks)
        sampling = self.sampling.model_copy(update={"samples_per_prompt": 1})
        rollout = generate_rollout(self.policy, self.tokenizer, prompt_ids, 1, sampling, self.seed)
        with torch.no_grad():
            ref = policy_logps(self.reference, rollout)[0]
        row = {
            "step": float(step),
            "kl": float(kl_k1(rollout.logps, ref).sum(1).mean()),
            "completion_tokens": float(rollout.lengths.float().mean()),
        }
        answers = self.tasks.columns.get("answer")
        if answers is not None:
            row["pass_rate"] = float(
                np.mean(
                    [
                        verify(answers[i] or "", t)
                        for i, t in zip(rollout.prompt_index, rollout.texts, strict=True)
                    ]
                )
            )
        if self.reward_model is not None:
            values = self.reward_model(
                [self.tasks.prompts[i] for i in rollout.prompt_index], rollout.texts
            )
            kept = [v for v in values if v is not None]
            if kept:
                row["reward_model_score"] = float(np.mean(kept))
        if self.truth is not None:
            ids = self.tasks.columns["prompt_id"]
            row["true_utility"] = float(
                np.mean(
                    [
                        self.truth(ids[i], t)
                        for i, t in zip(rollout.prompt_index, rollout.texts, strict=True)
                    ]
                )
            )
        return row
