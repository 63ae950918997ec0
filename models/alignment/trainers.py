"""SFT, the Bradley–Terry reward model and DPO: each a loss over a batch, run by ``train_loop``.

Every ``*_batch_loss`` is what one micro-batch costs and what it logs, under TRL's names where
the meaning is the same (``mean_token_accuracy``; ``accuracy``; ``rewards/chosen``,
``rewards/rejected``, ``rewards/margins``, ``rewards/accuracies``, ``logps/chosen``,
``logps/rejected``). DPO never holds a reference model: ``reference_logps`` runs once, before
training, and its output is passed in (and cached in the artifact by the stage).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from transformers import PreTrainedModel

from models.alignment.config import PACK_TOKENS, DPOConfig, LMLoopConfig, RewardConfig
from models.alignment.data import (
    Example,
    PairExample,
    SequenceBatch,
    cheapest_layout,
    cheapest_pair_layout,
    pack_examples,
    pad_examples,
    pair_rows,
    pair_sequences,
)
from models.alignment.loop import LoopResult, train_loop
from models.alignment.losses import (
    bradley_terry_loss,
    dpo_loss,
    implicit_reward,
    rpo_nll,
    sft_loss,
)
from models.alignment.sequences import (
    completion_logps,
    per_sequence_sum,
    predicted_tokens,
    sequence_scores,
    target_logps,
    token_logits,
)
from models.offline.runtime import torch_threads

GAUGE_KEY = "rlpipe_reward_gauge"


Batcher = Callable[[Sequence[Example]], SequenceBatch]
PairBatcher = Callable[[Sequence[PairExample]], SequenceBatch]
LAYOUT_TOLERANCE = 1e-3


@torch.no_grad()
def _same_outputs(model: PreTrainedModel, a: SequenceBatch, b: SequenceBatch) -> bool:
    """Does ``model`` give the same completion log-probs (or scores) for two layouts?"""
    was_training = model.training
    model.eval()
    measure = completion_logps if model.get_output_embeddings() is not None else sequence_scores
    same = torch.allclose(measure(model, a), measure(model, b), atol=LAYOUT_TOLERANCE, rtol=1e-4)
    model.train(was_training)
    return same


def make_batcher(
    model: PreTrainedModel, probe: Sequence[Example], pad_id: int, pack_tokens: int
) -> Batcher:
    """Per batch the cheaper of packed rows of ``pack_tokens`` and padded rows
    (``cheapest_layout``) when the model gives the same outputs for ``probe`` packed as padded
    (transformers' Llama, GPT-2 and most decoders do); one padded row per sequence otherwise,
    or when ``pack_tokens`` is 0."""
    probe = list(probe[:4])
    packs = pack_tokens > 0 and len(probe) >= 2
    if packs and not _same_outputs(
        model, pack_examples(probe, pad_id, pack_tokens), pad_examples(probe, pad_id)
    ):
        packs = False
    row_tokens = pack_tokens if packs else 0
    return lambda examples: cheapest_layout(examples, pad_id, row_tokens)


def make_pair_batcher(
    model: PreTrainedModel, probe: Sequence[PairExample], pad_id: int, pack_tokens: int
) -> PairBatcher:
    """Like ``make_batcher`` for preference pairs, with shared-prompt rows (``pair_rows``) as a
    third layout, used when the model gives the same outputs for them as for padded rows and
    ``layout_cost`` says they are cheaper."""
    probe = list(probe[:2])
    sequences = pair_sequences(probe)
    packs = bool(probe) and pack_tokens > 0
    packs = packs and _same_outputs(
        model, pack_examples(sequences, pad_id, pack_tokens), pad_examples(sequences, pad_id)
    )
    shared = bool(probe) and _same_outputs(
        model, pair_rows(probe, pad_id), pad_examples(sequences, pad_id)
    )
    row_tokens = pack_tokens if packs else 0
    return lambda pairs: cheapest_pair_layout(pairs, pad_id, row_tokens, shared)


# ---- SFT -------------------------------------------------------------------------------------
def sft_batch_loss(model: PreTrainedModel, batch: SequenceBatch):
    """Token-mean NLL of the completion tokens, and how often the argmax is the next token."""
    logits = token_logits(model, batch)
    picked, mask = target_logps(logits, batch)
    hits = (predicted_tokens(logits, batch) == batch.input_ids) & mask
    accuracy = hits.sum() / mask.sum().clamp(min=1)
    return sft_loss(picked, mask), {"mean_token_accuracy": accuracy.detach()}


def train_sft(
    model: PreTrainedModel,
    examples: Sequence[Example],
    pad_id: int,
    loop: LMLoopConfig,
    metrics_path: Path | None = None,
    resume_dir: Path | None = None,
    progress: bool = False,
    name: str = "sft",
) -> LoopResult:
    """Next-token NLL on the completion tokens of ``examples``: supervised fine-tuning, and
    pretraining (``name="pretrain"``) on corpus blocks whose completion is the whole block."""
    batcher = make_batcher(model, examples, pad_id, loop.pack_tokens)
    return train_loop(
        model,
        n_examples=len(examples),
        make_batch=lambda idx: batcher([examples[i] for i in idx]),
        loss_fn=lambda batch: sft_batch_loss(model, batch),
        config=loop,
        name=name,
        metrics_path=metrics_path,
        resume_dir=resume_dir,
        progress=progress,
    )


# ---- reward model ----------------------------------------------------------------------------
@dataclass(frozen=True)
class PairBatch:
    sequences: SequenceBatch  # chosen rows first, then rejected
    margin: torch.Tensor | None  # [B]


def reward_batch_loss(model: PreTrainedModel, batch: PairBatch, config: RewardConfig):
    """Bradley–Terry loss of one batch of pairs, its accuracy and mean score gap."""
    scores = sequence_scores(model, batch.sequences)
    chosen, rejected = scores.chunk(2)
    loss = bradley_terry_loss(chosen, rejected, batch.margin, config.center_coef)
    metrics = {
        "accuracy": (chosen > rejected).float().mean().detach(),
        "rewards/margins": (chosen - rejected).mean().detach(),
    }
    return loss, metrics


def train_reward_model(
    model: PreTrainedModel,
    pairs: Sequence[PairExample],
    margins: Sequence[float] | None,
    pad_id: int,
    config: RewardConfig,
    metrics_path: Path | None = None,
    resume_dir: Path | None = None,
    progress: bool = False,
) -> LoopResult:
    """Fit a one-output sequence classifier to the preferences; ``margins`` are used only with
    ``config.margin``."""
    use = torch.tensor(list(margins), dtype=torch.float32) if config.margin and margins else None

    batcher = make_pair_batcher(model, pairs, pad_id, config.loop.pack_tokens)

    def make_batch(idx: list[int]) -> PairBatch:
        sequences = batcher([pairs[i] for i in idx])
        return PairBatch(sequences, None if use is None else use[idx])

    return train_loop(
        model,
        n_examples=len(pairs),
        make_batch=make_batch,
        loss_fn=lambda batch: reward_batch_loss(model, batch, config),
        config=config.loop,
        name="reward",
        metrics_path=metrics_path,
        resume_dir=resume_dir,
        progress=progress,
    )


@torch.no_grad()
def _per_sequence(
    measure: Callable[[PreTrainedModel, SequenceBatch], torch.Tensor],
    model: PreTrainedModel,
    examples: Sequence[Example],
    pad_id: int,
    batch_size: int,
    threads: int,
    pack_tokens: int,
) -> torch.Tensor:
    """``measure`` of every example, ``batch_size`` at a time in the cheapest layout: ``[N]``."""
    model.eval()
    batcher = make_batcher(model, examples, pad_id, pack_tokens)
    with torch_threads(threads):
        parts = [
            measure(model, batcher(examples[i : i + batch_size]))
            for i in range(0, len(examples), batch_size)
        ]
    return torch.cat(parts) if parts else torch.zeros(0)


def score_examples(
    model: PreTrainedModel,
    examples: Sequence[Example],
    pad_id: int,
    batch_size: int = 64,
    threads: int = 1,
    pack_tokens: int = PACK_TOKENS,
) -> torch.Tensor:
    """The raw reward of each example (before the gauge): ``[N]``."""
    return _per_sequence(sequence_scores, model, examples, pad_id, batch_size, threads, pack_tokens)


def sequence_logps(
    model: PreTrainedModel,
    examples: Sequence[Example],
    pad_id: int,
    batch_size: int = 64,
    threads: int = 1,
    pack_tokens: int = PACK_TOKENS,
) -> torch.Tensor:
    """log π(y | x) of each example's completion under ``model``: ``[N]``."""
    return _per_sequence(
        completion_logps, model, examples, pad_id, batch_size, threads, pack_tokens
    )


@torch.no_grad()
def completion_nll(model: PreTrainedModel, examples: Sequence[Example], pad_id: int) -> float:
    """−Σ log π(y_t | x, y_<t) / Σ |y| over all completion tokens (nats per token)."""
    tokens = sum(len(e.completion_ids) for e in examples)
    return float(-sequence_logps(model, examples, pad_id).double().sum()) / max(tokens, 1)


def fit_gauge(raw_scores: torch.Tensor) -> dict[str, float]:
    """offset = mean, scale = std of the raw rewards on a reference set: a BT reward is defined
    only up to a shift (and its scale is arbitrary across runs), so standardised rewards
    (r − offset)/scale are what downstream stages compare and combine."""
    scale = float(raw_scores.std()) if raw_scores.numel() > 1 else 1.0
    return {"offset": float(raw_scores.mean()), "scale": scale if scale > 1e-8 else 1.0}


def set_gauge(model: PreTrainedModel, gauge: dict[str, float], reference: str) -> None:
    """Record the gauge in the model's config (saved in config.json by ``save_pretrained``)."""
    setattr(model.config, GAUGE_KEY, {**gauge, "reference": reference})


def gauged(model: PreTrainedModel, raw_scores: torch.Tensor) -> torch.Tensor:
    """Standardised rewards (r − offset)/scale under the model's recorded gauge (identity when
    none is recorded)."""
    gauge = getattr(model.config, GAUGE_KEY, None) or {"offset": 0.0, "scale": 1.0}
    return (raw_scores - gauge["offset"]) / gauge["scale"]


# ---- DPO -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DPOBatch:
    sequences: SequenceBatch  # chosen rows first, then rejected
    reference_chosen: torch.Tensor  # [B]
    reference_rejected: torch.Tensor  # [B]


@torch.no_grad()
def reference_logps(
    model: PreTrainedModel,
    pairs: Sequence[PairExample],
    pad_id: int,
    batch_size: int = 32,
    threads: int = 1,
    pack_tokens: int = PACK_TOKENS,
) -> tuple[torch.Tensor, torch.Tensor]:
    """log πref(y_w|x) and log πref(y_l|x) of every pair, ``[N]`` each, for the reference
    ``model`` (in DPO: the policy before its first step)."""
    model.eval()
    batcher = make_pair_batcher(model, pairs, pad_id, pack_tokens)
    chosen, rejected = [], []
    with torch_threads(threads):
        for i in range(0, len(pairs), batch_size):
            logps = completion_logps(model, batcher(pairs[i : i + batch_size]))
            c, r = logps.chunk(2)
            chosen.append(c)
            rejected.append(r)
    return torch.cat(chosen), torch.cat(rejected)


def dpo_batch_loss(model: PreTrainedModel, batch: DPOBatch, config: DPOConfig):
    """The DPO loss of one batch (chosen and rejected in one forward pass) and TRL's metrics;
    with ``rpo_alpha`` > 0 plus α times the token-mean NLL of the chosen completions (RPO)."""
    picked, mask = target_logps(token_logits(model, batch.sequences), batch.sequences)
    chosen, rejected = per_sequence_sum(picked, mask, batch.sequences).chunk(2)
    losses = dpo_loss(
        chosen,
        rejected,
        batch.reference_chosen,
        batch.reference_rejected,
        config.beta,
        config.loss,
        config.label_smoothing,
    )
    reward_chosen = implicit_reward(chosen, batch.reference_chosen, config.beta).detach()
    reward_rejected = implicit_reward(rejected, batch.reference_rejected, config.beta).detach()
    metrics = {
        "rewards/chosen": reward_chosen.mean(),
        "rewards/rejected": reward_rejected.mean(),
        "rewards/margins": (reward_chosen - reward_rejected).mean(),
        "rewards/accuracies": (reward_chosen > reward_rejected).float().mean(),
        "logps/chosen": chosen.detach().mean(),
        "logps/rejected": rejected.detach().mean(),
    }
    loss = losses.mean()
    if config.rpo_alpha:
        chosen_tokens = per_sequence_sum(mask.float(), mask, batch.sequences).chunk(2)[0]
        nll = rpo_nll(chosen, chosen_tokens)
        metrics["nll_loss"] = nll.detach()
        loss = loss + config.rpo_alpha * nll
    return loss, metrics


def train_dpo(
    model: PreTrainedModel,
    pairs: Sequence[PairExample],
    reference: tuple[torch.Tensor, torch.Tensor],
    pad_id: int,
    config: DPOConfig,
    metrics_path: Path | None = None,
    resume_dir: Path | None = None,
    progress: bool = False,
) -> LoopResult:
    """DPO from ``model`` (the reference's weights) with the cached reference log-probs."""
    ref_chosen, ref_rejected = reference

    batcher = make_pair_batcher(model, pairs, pad_id, config.loop.pack_tokens)

    def make_batch(idx: list[int]) -> DPOBatch:
        sequences = batcher([pairs[i] for i in idx])
        return DPOBatch(sequences, ref_chosen[idx], ref_rejected[idx])

    return train_loop(
        model,
        n_examples=len(pairs),
        make_batch=make_batch,
        loss_fn=lambda batch: dpo_batch_loss(model, batch, config),
        config=config.loop,
        name="dpo",
        metrics_path=metrics_path,
        resume_dir=resume_dir,
        progress=progress,
    )
