"""Rollouts for on-policy RL (PPO, GRPO): sampled completions with their token log-probs.

A rollout is one left-padded block ``[pad … | prompt | completion | pad …]`` of N rows (width
P for prompts, T for completions). Sampling uses ``generate`` with the KV cache, temperature,
top-p and EOS; the log-probs of the sampled tokens under the sampling policy come from the
logits ``generate`` already computed (no second forward pass). The policy is the model's softmax
at the sampling temperature, π(y_t) = softmax(z_t / τ)[y_t], before top-p truncation (as TRL
does), so the same function of the logits serves the rollout, the training forward pass and the
reference.

Sampling is seeded in one of two ways. One integer seed (evaluation, the RL monitor) seeds
torch's global generator before ``generate`` samples, so a completion depends on the other
prompts of its generation batch. One seed per prompt (RL training) gives each prompt its own
generator and samples by the Gumbel-max trick (``SeededSampler``): a completion is then a pure
function of its prompt, its seed and the weights, whichever prompts share its batch, which lets
data-parallel workers each sample their share of a batch and get what one process samples.

The helpers at the end are what GRPO's and PPO's steps share: the worker's prompts of a step
and their seeds, the rewards of a rollout, and statistics over every worker's rows.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from transformers import PreTrainedModel, PreTrainedTokenizerBase
from transformers.generation import LogitsProcessor, LogitsProcessorList, TopPLogitsWarper

from models.alignment.config import LMLoopConfig, SamplingConfig
from models.alignment.data import encode_prompt, layout_cost, shared_prompt_rows
from models.alignment.loop import batch_indices
from models.alignment.rewards import (
    CombinedRewards,
    RewardFunction,
    RewardFunctionError,
    combine_rewards,
)
from models.alignment.sequences import token_logits
from models.distributed import gather, total, world


@dataclass
class PromptSet:
    """Prompts to roll out and their columns for the reward functions (``answer``,
    ``task_type``, ``prompt_id``, …), one entry per prompt."""

    prompts: list[str]
    columns: dict[str, list] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.prompts)

    def take(self, indices: Sequence[int]) -> PromptSet:
        return PromptSet(
            [self.prompts[i] for i in indices],
            {k: [v[i] for i in indices] for k, v in self.columns.items()},
        )


@dataclass
class Rollout:
    """N sampled completions (K consecutive rows per prompt) in one left-padded block."""

    input_ids: torch.Tensor  # [N, P + T]
    attention_mask: torch.Tensor  # [N, P + T]
    prompt_width: int  # P
    completion_mask: torch.Tensor  # [N, T] bool: sampled tokens up to and including EOS
    logps: torch.Tensor  # [N, T] log π_old(y_t | x, y_<t) at the sampling temperature
    prompt_index: list[int]  # prompt of each row
    completion_ids: list[list[int]]
    texts: list[str]
    finished: list[bool]  # ended with EOS within the budget
    temperature: float
    seconds: float = 0.0

    @property
    def n(self) -> int:
        return self.input_ids.shape[0]

    @property
    def completion_ids_tensor(self) -> torch.Tensor:
        return self.input_ids[:, self.prompt_width :]

    @property
    def lengths(self) -> torch.Tensor:
        return self.completion_mask.sum(1)

    def rows(self, index: torch.Tensor | Sequence[int]) -> Rollout:
        """The sub-rollout of some rows (minibatches), trimmed of all-pad columns."""
        index = torch.as_tensor(index, dtype=torch.long)
        mask = self.completion_mask[index]
        width = int(mask.sum(1).max()) if mask.numel() else 0
        keep = self.prompt_width + width
        rows = index.tolist()
        return Rollout(
            self.input_ids[index, :keep],
            self.attention_mask[index, :keep],
            self.prompt_width,
            mask[:, :width],
            self.logps[index, :width],
            [self.prompt_index[i] for i in rows],
            [self.completion_ids[i] for i in rows],
            [self.texts[i] for i in rows],
            [self.finished[i] for i in rows],
            self.temperature,
        )


def left_padded(prompt_ids: Sequence[Sequence[int]], pad_id: int):
    """Prompts right-aligned in one ``[B, P]`` block and its attention mask."""
    width = max(len(ids) for ids in prompt_ids)
    input_ids = torch.full((len(prompt_ids), width), pad_id, dtype=torch.long)
    attention = torch.zeros_like(input_ids)
    for row, ids in enumerate(prompt_ids):
        input_ids[row, width - len(ids) :] = torch.tensor(ids, dtype=torch.long)
        attention[row, width - len(ids) :] = 1
    return input_ids, attention


def sampled_logps(logits: torch.Tensor, tokens: torch.Tensor, temperature: float) -> torch.Tensor:
    """log softmax(z / τ)[y] of each sampled token: logits ``[N, T, V]``, tokens ``[N, T]``."""
    logps = torch.log_softmax(logits.float() / temperature, dim=-1)
    return logps.gather(-1, tokens.unsqueeze(-1)).squeeze(-1)


def token_entropy(logits: torch.Tensor, temperature: float) -> torch.Tensor:
    """H(π(· | x, y_<t)) of each position's softmax(z / τ): ``[N, T, V]`` → ``[N, T]``."""
    logps = torch.log_softmax(logits.float() / temperature, dim=-1)
    return -(logps.exp() * logps).sum(-1)


class SeededSampler(LogitsProcessor):
    """Greedy decoding over Gumbel-perturbed scores: argmax_y(z_y/τ + G_y) over the top-p
    nucleus, G_y ~ Gumbel(0, 1) i.i.d., is a draw from softmax(z/τ) truncated to the nucleus
    (the Gumbel-max trick; Maddison et al. 2014). Each prompt's k rows draw their noise from the
    prompt's own generator, one ``[k, V]`` block per new token, so a row's sample does not
    depend on the rows beside it."""

    def __init__(self, seeds: Sequence[int], k: int, temperature: float, top_p: float) -> None:
        self.generators = [torch.Generator().manual_seed(s) for s in seeds]
        self.k, self.temperature = k, temperature
        self.top_p = TopPLogitsWarper(top_p) if top_p < 1.0 else None

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        scores = scores / self.temperature
        if self.top_p is not None:
            scores = self.top_p(input_ids, scores)
        shape = (self.k, scores.shape[-1])
        uniform = torch.cat([torch.rand(shape, generator=g) for g in self.generators])
        # torch.rand can return 0 (p = 2^-24 a draw): its Gumbel noise would be +inf and pick
        # the token whatever its probability, or NaN beside a top-p mask's -inf.
        uniform = uniform.clamp_(min=torch.finfo(uniform.dtype).tiny)
        return scores - torch.log(-torch.log(uniform))


def prompt_seed(step_seed: int, position: int) -> int:
    """The sampling seed of the prompt at ``position`` of a step's batch (64-bit)."""
    return (step_seed * 100_003 + position) % 2**63


@torch.no_grad()
def generate_rollout(
    model: PreTrainedModel,
    tokenizer: PreTrainedTokenizerBase,
    prompt_ids: Sequence[Sequence[int]],
    samples_per_prompt: int,
    sampling: SamplingConfig,
    seed: int | Sequence[int],
) -> Rollout:
    """``samples_per_prompt`` completions of each prompt, ``sampling.batch_size`` prompts per
    generation batch, with their log-probs; a pure function of its inputs. ``seed``: one seed
    for torch's global generator, or one per prompt (``SeededSampler``: each prompt's
    completions independent of the other prompts)."""
    was_training = model.training
    model.eval()
    start = time.perf_counter()
    eos, pad = tokenizer.eos_token_id, tokenizer.pad_token_id
    k = samples_per_prompt
    per_batch = sampling.batch_size
    per_prompt = not isinstance(seed, int)
    if per_prompt and len(seed) != len(prompt_ids):
        raise ValueError(f"{len(seed)} sampling seeds for {len(prompt_ids)} prompts")
    parts = []
    if not per_prompt:
        torch.manual_seed(seed)
    for first in range(0, len(prompt_ids), per_batch):
        input_ids, attention = left_padded(prompt_ids[first : first + per_batch], pad)
        if per_prompt:
            input_ids, attention = (
                input_ids.repeat_interleave(k, 0),
                attention.repeat_interleave(k, 0),
            )
            sampler = SeededSampler(
                seed[first : first + per_batch], k, sampling.temperature, sampling.top_p
            )
            how = {"do_sample": False, "logits_processor": LogitsProcessorList([sampler])}
        else:
            how = {
                "do_sample": True,
                "temperature": sampling.temperature,
                "top_p": sampling.top_p,
                "top_k": 0,
                "num_return_sequences": k,
            }
        out = model.generate(
            input_ids=input_ids,
            attention_mask=attention,
            max_new_tokens=sampling.max_new_tokens,
            eos_token_id=eos,
            pad_token_id=pad,
            use_cache=True,
            output_logits=True,
            return_dict_in_generate=True,
            **how,
        )
        width = input_ids.shape[1]
        tokens = out.sequences[:, width:]
        logits = torch.stack(out.logits, dim=1)
        prompt_attention = attention if per_prompt else attention.repeat_interleave(k, 0)
        parts.append((out.sequences, prompt_attention, width, tokens, logits))
    model.train(was_training)
    rollout = _assemble(parts, tokenizer, eos, pad, k, sampling.temperature)
    rollout.seconds = time.perf_counter() - start
    return rollout


def _assemble(parts, tokenizer, eos: int, pad: int, k: int, temperature: float) -> Rollout:
    """One block from the generation batches (prompts re-aligned to the widest batch)."""
    prompt_width = max(p[2] for p in parts)
    new = max(p[3].shape[1] for p in parts)
    n = sum(p[0].shape[0] for p in parts)
    input_ids = torch.full((n, prompt_width + new), pad, dtype=torch.long)
    attention = torch.zeros_like(input_ids)
    completion_mask = torch.zeros((n, new), dtype=torch.bool)
    logps = torch.zeros((n, new))
    ids, texts, finished = [], [], []
    row = 0
    for sequences, prompt_attention, width, tokens, logits in parts:
        b, t = tokens.shape
        shift = prompt_width - width
        input_ids[row : row + b, shift:prompt_width] = sequences[:, :width]
        attention[row : row + b, shift:prompt_width] = prompt_attention
        input_ids[row : row + b, prompt_width : prompt_width + t] = tokens
        step_logps = sampled_logps(logits, tokens, temperature)
        for i, seq in enumerate(tokens.tolist()):
            length = seq.index(eos) + 1 if eos in seq else t
            completion_mask[row + i, :length] = True
            attention[row + i, prompt_width : prompt_width + length] = 1
            logps[row + i, :length] = step_logps[i, :length]
            ids.append(seq[:length])
            texts.append(tokenizer.decode(seq[:length], skip_special_tokens=True))
            finished.append(eos in seq)
        input_ids[row : row + b, prompt_width:] = torch.where(
            completion_mask[row : row + b], input_ids[row : row + b, prompt_width:], pad
        )
        row += b
    prompt_index = [i // k for i in range(n)]
    return Rollout(
        input_ids,
        attention,
        prompt_width,
        completion_mask,
        logps * completion_mask,
        prompt_index,
        ids,
        texts,
        finished,
        temperature,
    )


def _positions(attention: torch.Tensor) -> torch.Tensor:
    """Position ids of a left-padded block: 0 at each row's first real token."""
    return (attention.cumsum(1) - 1).clamp(min=0)


def completion_hidden_logits(model: PreTrainedModel, rollout: Rollout) -> torch.Tensor:
    """The logits that predict each completion token (positions P − 1 … P + T − 2): ``[N, T, V]``.
    Only those T positions go through the LM head (``logits_to_keep``)."""
    width = rollout.completion_mask.shape[1]
    logits = model(
        input_ids=rollout.input_ids,
        attention_mask=rollout.attention_mask,
        position_ids=_positions(rollout.attention_mask),
        use_cache=False,
        logits_to_keep=width + 1,
    ).logits
    return logits[:, :-1]


def policy_logps(
    model: PreTrainedModel, rollout: Rollout, entropy: bool = False
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """log π(y_t | x, y_<t) of every completion token (0 on padding) under ``model`` at the
    rollout's temperature, and optionally each position's entropy: ``[N, T]`` each."""
    logits = completion_hidden_logits(model, rollout)
    tokens = rollout.completion_ids_tensor
    mask = rollout.completion_mask
    logps = sampled_logps(logits, tokens, rollout.temperature) * mask
    if not entropy:
        return logps, None
    return logps, token_entropy(logits.detach(), rollout.temperature) * mask


def prompt_tokens(rollout: Rollout, row: int) -> list[int]:
    """The unpadded prompt of one row of the block."""
    ids = rollout.input_ids[row, : rollout.prompt_width]
    return ids[rollout.attention_mask[row, : rollout.prompt_width].bool()].tolist()


def grouped_logps(
    model: PreTrainedModel, rollout: Rollout, k: int, pad_id: int, entropy: bool = False
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``policy_logps`` computed with each group's prompt once (``shared_prompt_rows``: one row
    per prompt followed by its k completions) instead of k times: the same ``[N, T]`` values,
    on the GRPO shape (k = 8 completions of prompts longer than them) a fraction of the
    token slots. Rows g·k … g·k + k − 1 must be the completions of one prompt."""
    n_groups = rollout.n // k
    groups = [
        (prompt_tokens(rollout, g * k), [rollout.completion_ids[g * k + j] for j in range(k)])
        for g in range(n_groups)
    ]
    batch = shared_prompt_rows(groups, pad_id)
    logits = token_logits(model, batch)
    real = batch.completion_mask
    rows = torch.arange(real.shape[0]).unsqueeze(1).expand_as(real)[real]
    scores = logits[rows, batch.predictors[real]].float() / rollout.temperature
    logps_all = torch.log_softmax(scores, dim=-1)
    picked = logps_all.gather(-1, batch.input_ids[real].unsqueeze(-1)).squeeze(-1)
    segments = batch.segment_ids[real]
    target_rows = (segments % n_groups) * k + segments // n_groups
    prompt_lengths = torch.tensor([len(p) for p, _ in groups])
    steps = batch.position_ids[real] - prompt_lengths[rows]
    shape = rollout.completion_mask.shape
    out = torch.zeros(shape, dtype=picked.dtype).index_put((target_rows, steps), picked)
    if not entropy:
        return out, None
    h = -(logps_all.detach().exp() * logps_all.detach()).sum(-1)
    return out, torch.zeros(shape, dtype=h.dtype).index_put((target_rows, steps), h)


def grouped_is_cheaper(rollout: Rollout, k: int) -> bool:
    """Does ``layout_cost`` favour one shared-prompt row per group over the padded block?"""
    if k < 2:
        return False
    block = layout_cost(rollout.n, rollout.input_ids.shape[1])
    lengths = (
        rollout.lengths.reshape(-1, k).sum(1)
        + rollout.attention_mask[:, : rollout.prompt_width].sum(1)[::k]
    )
    return layout_cost(len(lengths), int(lengths.max())) < block


def token_values(value_model: PreTrainedModel, rollout: Rollout) -> torch.Tensor:
    """V(x, y_<t): a one-output token scorer (a sequence classifier's backbone and score
    head) read at the position before each completion token: ``[N, T]``, 0 on padding."""
    width = rollout.completion_mask.shape[1]
    hidden = value_model.base_model(
        input_ids=rollout.input_ids,
        attention_mask=rollout.attention_mask,
        position_ids=_positions(rollout.attention_mask),
        use_cache=False,
    ).last_hidden_state
    start = rollout.prompt_width - 1
    values = value_model.score(hidden[:, start : start + width])[..., 0].float()
    return values * rollout.completion_mask


# ---- one RL step's batch over the workers ------------------------------------------------------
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


def step_prompts(
    step: int, n_tasks: int, loop: LMLoopConfig, share: range
) -> tuple[list[int], list[int]]:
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
) -> CombinedRewards:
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
    """The token ids of every prompt of ``tasks`` as the policy sees it."""
    return [encode_prompt(tokenizer, p) for p in tasks.prompts]


def rollout_columns(scored: CombinedRewards, rollout: Rollout) -> dict[str, Any]:
    """The per-completion columns ``rollout_metrics`` reads: length, finished, each reward."""
    return {
        "length": rollout.lengths,
        "finished": rollout.finished,
        **{f"rewards/{name}": v for name, v in scored.per_function.items()},
    }


def rollout_metrics(
    columns: dict[str, np.ndarray],
    functions: Sequence[str],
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


def micro_batches(n: int, parts: int) -> list[torch.Tensor]:
    """Positions 0..n−1 in at most ``parts`` contiguous, non-empty chunks."""
    return [c for c in torch.arange(n).chunk(parts) if c.numel()]
