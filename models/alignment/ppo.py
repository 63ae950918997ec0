"""PPO-RLHF (Ziegler et al. 2019; Ouyang et al. 2022): a policy and a value model, KL in the reward.

``train_ppo`` runs ``ppo_step`` in ``run_steps``: per step one rollout of the current policy,
its scores, per-token rewards −β·KL with the score on the last token, GAE advantages (whitened)
and returns, then ``epochs`` passes of ``minibatches`` AdamW steps of the clipped surrogate
plus the clipped value loss; β adapts toward ``target_kl`` when one is set. Logged names follow
TRL: ``objective/kl``, ``objective/scores``, ``objective/rlhf_reward``, ``policy/*``,
``loss/*``, ``val/*``. Among W data-parallel workers each samples and scores its W-th of the
step's prompts; the KL controller, the logged means, the whitening and the explained variance
are the whole batch's, and each worker weights a minibatch's loss by its share of the tokens.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from transformers import PreTrainedModel, PreTrainedTokenizerBase

from models.alignment.config import PPOConfig
from models.alignment.loop import (
    KeptWeights,
    LoopResult,
    apply_gradients,
    make_optimizer,
    run_steps,
)
from models.alignment.losses import (
    clipped_surrogate,
    clipped_value_loss,
    generalized_advantages,
    kl_k1,
    kl_k3,
    whiten,
)
from models.alignment.rewards import RewardFunction
from models.alignment.rollout import (
    PromptSet,
    Rollout,
    encode_prompts,
    gathered,
    generate_rollout,
    micro_batches,
    policy_logps,
    rollout_columns,
    rollout_metrics,
    score_rollout,
    step_prompts,
    step_seed,
    summed,
    summed_values,
    token_values,
    worker_share,
)
from models.distributed import sum_gradients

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


@dataclass(frozen=True)
class PPOTargets:
    """What the updates of one rollout fit, per completion token ``[N, T]``: the whitened GAE
    advantages, the returns and the value model's estimates at sampling time."""

    advantages: torch.Tensor
    returns: torch.Tensor
    old_values: torch.Tensor

    def rows(self, rows: torch.Tensor, width: int) -> PPOTargets:
        """The targets of some rows, cut to ``width`` completion tokens (``Rollout.rows``)."""
        return PPOTargets(
            self.advantages[rows, :width], self.returns[rows, :width], self.old_values[rows, :width]
        )


@dataclass
class PPORun:
    """What every PPO step works on: the models, the prompts and rewards, the optimiser,
    this worker's positions in each step's batch (``share``) and the adaptive β (``state``,
    checkpointed by the loop)."""

    trainable: PolicyAndValue
    reference: PreTrainedModel
    tokenizer: PreTrainedTokenizerBase
    tasks: PromptSet
    prompt_ids: list[list[int]]
    rewards: dict[str, RewardFunction]
    weights: dict[str, float]
    config: PPOConfig
    params: list[torch.nn.Parameter]
    optimizer: torch.optim.Optimizer
    share: range
    state: dict[str, Any]


def ppo_step(run: PPORun, step: int) -> dict[str, float]:
    """Sample one completion per prompt of this worker's share, score it, build the KL-shaped
    token rewards and GAE targets, update (``_ppo_epochs``) and adapt β; the step's metrics."""
    config, policy = run.config, run.trainable.policy
    indices, seeds = step_prompts(step, len(run.tasks), config.loop, run.share)
    rollout = generate_rollout(
        policy, run.tokenizer, [run.prompt_ids[i] for i in indices], 1, config.sampling, seeds
    )
    start = time.perf_counter()
    scored = score_rollout(run.tasks.take(indices), rollout, run.rewards, run.weights)
    scores = torch.tensor(np.nan_to_num(scored.total, nan=0.0), dtype=torch.float32)
    if config.missing_eos_penalty is not None:
        scores -= config.missing_eos_penalty * (~torch.tensor(rollout.finished)).float()
    reward_s = time.perf_counter() - start
    mask = rollout.completion_mask
    start = time.perf_counter()
    with torch.no_grad():
        ref_logps = policy_logps(run.reference, rollout)[0]
        old_values = token_values(run.trainable.value, rollout)
    reference_s = time.perf_counter() - start
    kl_fn = kl_k1 if config.kl_estimator == "k1" else kl_k3
    kl = kl_fn(rollout.logps, ref_logps) * mask
    beta = run.state["kl_coef"]
    token_rewards = ppo_token_rewards(scores, kl, mask.float(), beta)
    advantages, returns = generalized_advantages(
        token_rewards, old_values, mask, config.gamma, config.lam
    )
    targets = PPOTargets(whiten(advantages, mask, total=summed), returns, old_values)
    columns = gathered({"score": scores, "kl": kl.sum(1), **rollout_columns(scored, rollout)})
    start = time.perf_counter()
    stats, epochs_run = _ppo_epochs(
        run, rollout, targets, step=step, lengths=torch.as_tensor(columns["length"])
    )
    update_s = time.perf_counter() - start
    batch_kl = torch.tensor(columns["kl"], dtype=torch.float32)
    batch_scores = torch.tensor(columns["score"], dtype=torch.float32)
    sequence_kl = float(batch_kl.mean())
    if config.target_kl is not None:
        run.state["kl_coef"] = adaptive_kl_coef(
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


def _ppo_epochs(
    run: PPORun, rollout: Rollout, targets: PPOTargets, *, step: int, lengths: torch.Tensor
) -> tuple[dict[str, float], int]:
    """``epochs`` passes of ``minibatches`` optimiser steps over one rollout batch, stopped
    early once a minibatch's approximate KL ½·E[(log π − log π_old)²] passes the limit; the
    mean stats of the updates and the number of epochs run.

    The minibatches are drawn over the whole batch (``lengths``: its N completion lengths);
    this worker's rollout holds rows ``run.share.start`` … of it and trains on those of each
    minibatch, each micro-batch weighted by its share of the minibatch's tokens, so the
    summed gradients and stats are the minibatch's (a worker with no rows adds zeros)."""
    config = run.config
    loop = config.loop
    generator = torch.Generator().manual_seed(step_seed(loop.seed, step))
    first_row = run.share.start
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
            for micro in micro_batches(len(mine), loop.grad_accum):
                rows = mine[micro]
                part = rollout.rows(rows)
                share = float(part.completion_mask.sum()) / mb_tokens
                loss, micro_stats = ppo_minibatch_loss(
                    run.trainable, part, targets.rows(rows, part.completion_mask.shape[1]), config
                )
                (loss * share).backward()
                for key, value in {"loss": float(loss.detach()), **micro_stats}.items():
                    stats[key] += value * share
            sum_gradients(run.params)
            stats = summed_values(stats)
            deviation = stats["val/ratio"] - 1.0
            spread = max(stats.pop(RATIO_MOMENT) - deviation**2, 0.0)
            stats["val/ratio_var"] = spread * mb_tokens / (mb_tokens - 1) if mb_tokens > 1 else 0.0
            stats["grad_norm"] = apply_gradients(run.params, run.optimizer, loop.max_grad_norm)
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
    trainable: PolicyAndValue, part: Rollout, targets: PPOTargets, config: PPOConfig
) -> tuple[torch.Tensor, dict[str, float]]:
    """Clipped surrogate + vf_coef·clipped value loss (token means) and PPO's health stats,
    token means too (``RATIO_MOMENT`` for the minibatch's ratio variance)."""
    mask = part.completion_mask.float()
    logps, entropy = policy_logps(trainable.policy, part, entropy=True)
    values = token_values(trainable.value, part)
    objective = clipped_surrogate(logps, part.logps, targets.advantages, config.clip_range)
    value_loss = clipped_value_loss(
        values, targets.old_values, targets.returns, config.clip_range_value
    )
    n = mask.sum().clamp(min=1.0)
    pg_loss = -(objective * mask).sum() / n
    vf_loss = (value_loss * mask).sum() / n
    loss = pg_loss + config.vf_coef * vf_loss
    with torch.no_grad():
        log_ratio = logps.detach() - part.logps
        ratio = log_ratio.exp()
        deviation = ratio[mask.bool()].double() - 1.0
        clipped = ((ratio - 1).abs() > config.clip_range).float()
        v_clipped = ((values.detach() - targets.old_values).abs() > config.clip_range_value).float()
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
    keep: KeptWeights | None = None,
) -> LoopResult:
    """PPO-RLHF from ``policy`` with ``value_model`` (both updated in place); ``keep`` (on
    ``policy``) copies the weights of the monitor evaluation it chooses, checkpointed too."""
    if not len(tasks):
        raise ValueError("ppo: no prompts to train on")
    loop = config.loop
    trainable = PolicyAndValue(policy, value_model)
    params = [p for p in trainable.parameters() if p.requires_grad]
    optimizer = make_optimizer(params, loop)
    run = PPORun(
        trainable=trainable,
        reference=reference,
        tokenizer=tokenizer,
        tasks=tasks,
        prompt_ids=encode_prompts(tokenizer, tasks),
        rewards=rewards,
        weights=weights,
        config=config,
        params=params,
        optimizer=optimizer,
        share=worker_share(loop.batch_size, "ppo"),
        state={"kl_coef": config.kl_coef},
    )
    trainable.eval()  # dropout off throughout (TRL's disable_dropout): π_old and πθ must agree
    return run_steps(
        functools.partial(ppo_step, run),
        loop,
        name="ppo",
        model=trainable,
        optimizer=optimizer,
        identity={"trainer": "ppo", **config.model_dump(mode="json"), "weights": weights},
        state=run.state,
        monitor=monitor,
        eval_every=config.monitor.eval_every,
        metrics_path=metrics_path,
        resume_dir=resume_dir,
        progress=progress,
        keep=keep,
    )
