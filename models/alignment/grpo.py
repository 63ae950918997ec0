"""GRPO (Shao et al. 2024): K completions per prompt, each advantage its reward against its group.

``train_grpo`` runs ``grpo_step`` in ``run_steps``: per step one rollout of the current policy
(``generate_rollout``), rewards from the configured functions, group advantages, then
``iterations`` AdamW updates of the clipped surrogate (plus β·k3 towards the reference when
β > 0). Logged names follow TRL: ``reward``, ``reward_std``, ``rewards/<fn>/mean``,
``frac_reward_zero_std``, ``completions/*``, ``kl``, ``clip_ratio/*``, ``entropy``. Among W
data-parallel workers each samples, scores and trains on whole groups of its W-th of the step's
prompts; the rewards are gathered first, so the advantages (the batch-scaled std) and every
logged mean are the whole batch's, and each worker weights its loss by its rows' share of it.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from transformers import PreTrainedModel, PreTrainedTokenizerBase

from models.alignment.config import GRPOConfig
from models.alignment.loop import (
    KeptWeights,
    LoopResult,
    apply_gradients,
    make_optimizer,
    run_steps,
)
from models.alignment.losses import (
    aggregate_token_loss,
    clipped_surrogate,
    group_advantages,
    kl_k3,
)
from models.alignment.rewards import RewardFunction
from models.alignment.rollout import (
    PromptSet,
    Rollout,
    encode_prompts,
    gathered,
    generate_rollout,
    grouped_is_cheaper,
    grouped_logps,
    micro_batches,
    policy_logps,
    rollout_columns,
    rollout_metrics,
    score_rollout,
    step_prompts,
    summed_values,
    worker_share,
)
from models.alignment.trainers import LAYOUT_TOLERANCE
from models.distributed import sum_gradients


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


@dataclass
class GRPORun:
    """What every GRPO step works on: the models, the prompts and rewards, the optimiser, and
    this worker's positions in each step's batch (``share``)."""

    policy: PreTrainedModel
    reference: PreTrainedModel | None
    tokenizer: PreTrainedTokenizerBase
    tasks: PromptSet
    prompt_ids: list[list[int]]
    rewards: dict[str, RewardFunction]
    weights: dict[str, float]
    config: GRPOConfig
    params: list[torch.nn.Parameter]
    optimizer: torch.optim.Optimizer
    scorer: RolloutScorer
    share: range

    @property
    def own_rows(self) -> slice:
        """This worker's completions among the batch's (K consecutive rows per prompt)."""
        k = self.config.group_size
        return slice(self.share.start * k, self.share.stop * k)


def grpo_step(run: GRPORun, step: int) -> dict[str, float]:
    """Sample K completions of this worker's prompts, score them, take the group advantages
    of the whole batch's rewards, then update (``_grpo_update``); the step's metrics."""
    config, k = run.config, run.config.group_size
    indices, seeds = step_prompts(step, len(run.tasks), config.loop, run.share)
    rollout = generate_rollout(
        run.policy, run.tokenizer, [run.prompt_ids[i] for i in indices], k, config.sampling, seeds
    )
    start = time.perf_counter()
    scored = score_rollout(run.tasks.take(indices), rollout, run.rewards, run.weights)
    reward_s = time.perf_counter() - start
    columns = gathered({"reward": scored.total, **rollout_columns(scored, rollout)})
    batch_rewards = torch.tensor(columns["reward"], dtype=torch.float32)
    advantages = group_advantages(batch_rewards, k, config.scale_rewards)[run.own_rows]
    start = time.perf_counter()
    ref_logps = None
    if config.beta:
        with torch.no_grad():
            ref_logps = run.scorer(run.reference, rollout)[0]
    reference_s = time.perf_counter() - start
    start = time.perf_counter()
    totals = _grpo_update(
        run,
        rollout,
        advantages=advantages,
        ref_logps=ref_logps,
        batch_rows=len(batch_rewards),
        batch_tokens=float(columns["length"].sum()),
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


def _grpo_update(
    run: GRPORun,
    rollout: Rollout,
    *,
    advantages: torch.Tensor,
    ref_logps: torch.Tensor | None,
    batch_rows: int,
    batch_tokens: float,
) -> dict[str, float]:
    """``iterations`` AdamW steps on this worker's rollout, whole groups per micro-batch, each
    micro-batch's loss weighted by its share of the batch's ``batch_rows`` completions (or
    ``batch_tokens`` tokens); the loss and TRL's diagnostics, averaged over the iterations."""
    config, k = run.config, run.config.group_size
    totals: dict[str, float] = {}
    for _ in range(config.iterations):
        sums: dict[str, float] = {}
        for groups in micro_batches(rollout.n // k, config.loop.grad_accum):
            chunk = (groups[:, None] * k + torch.arange(k)).reshape(-1)
            part = rollout.rows(chunk)
            logps, entropy = run.scorer(run.policy, part, entropy=True)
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
            weight = _loss_share(
                config.loss_aggregation, part.completion_mask, batch_rows, batch_tokens
            )
            loss = (
                aggregate_token_loss(
                    per_token,
                    part.completion_mask,
                    config.loss_aggregation,
                    config.sampling.max_new_tokens,
                )
                * weight
            )
            loss.backward()
            stats = _grpo_stats(logps, part, ref, entropy, advantages[chunk], config)
            for key, value in {"loss": float(loss.detach()), **stats}.items():
                sums[key] = sums.get(key, 0.0) + value
        sum_gradients(run.params)
        sums = summed_values(sums)
        n_tokens = sums.pop("tokens")
        means = {"loss": sums.pop("loss"), **{name: v / n_tokens for name, v in sums.items()}}
        for key, value in means.items():
            totals[key] = totals.get(key, 0.0) + value / config.iterations
        totals["grad_norm"] = (
            totals.get("grad_norm", 0.0)
            + apply_gradients(run.params, run.optimizer, config.loop.max_grad_norm)
            / config.iterations
        )
    return totals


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
    keep: KeptWeights | None = None,
) -> LoopResult:
    """GRPO from ``policy`` (updated in place); ``reference`` is needed when β > 0; ``keep``
    (on ``policy``) copies the weights of the monitor evaluation it chooses, checkpointed too."""
    if not len(tasks):
        raise ValueError("grpo: no prompts to train on")
    if config.beta and reference is None:
        raise ValueError("grpo: β > 0 needs a reference model")
    loop = config.loop
    params = [p for p in policy.parameters() if p.requires_grad]
    optimizer = make_optimizer(params, loop)
    run = GRPORun(
        policy=policy,
        reference=reference,
        tokenizer=tokenizer,
        tasks=tasks,
        prompt_ids=encode_prompts(tokenizer, tasks),
        rewards=rewards,
        weights=weights,
        config=config,
        params=params,
        optimizer=optimizer,
        scorer=RolloutScorer(config.group_size, tokenizer.pad_token_id),
        share=worker_share(loop.batch_size, "grpo"),
    )
    policy.eval()  # dropout off throughout (TRL's disable_dropout): π_old and πθ must agree
    return run_steps(
        functools.partial(grpo_step, run),
        loop,
        name="grpo",
        model=policy,
        optimizer=optimizer,
        identity={"trainer": "grpo", **config.model_dump(mode="json"), "weights": weights},
        state={},
        monitor=monitor,
        eval_every=config.monitor.eval_every,
        metrics_path=metrics_path,
        resume_dir=resume_dir,
        progress=progress,
        keep=keep,
    )
