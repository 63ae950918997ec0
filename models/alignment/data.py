"""Token sequences for prompt → completion examples: encoding, checks, padding.

A sequence is ``[<s>] + tokens(prompt + "\\n") + tokens(completion) + [</s>]``; prompt and
completion are tokenised separately (as TRL does) so the boundary is exact whatever the
tokenizer merges. Examples that cannot be used are skipped with a counted reason, never
truncated: ``empty_prompt``, ``empty_completion``, ``chosen_equals_rejected`` (the same string
on both sides; optionally also sides differing only in whitespace), ``too_long`` (prompt +
completion beyond the model's context).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import torch
from transformers import PreTrainedTokenizerBase

PROMPT_SEPARATOR = "\n"
PaddingSide = Literal["left", "right"]
PairEquality = Literal["exact", "whitespace"]
ATTENTION_WIDTH = 256


def prompt_text(prompt: str) -> str:
    """What the model is conditioned on: the prompt and a newline."""
    return prompt + PROMPT_SEPARATOR


def encode_prompt(tokenizer: PreTrainedTokenizerBase, prompt: str) -> list[int]:
    """``[<s>] + tokens(prompt + "\\n")`` (no ``<s>`` when the tokenizer has none)."""
    ids = tokenizer(prompt_text(prompt), add_special_tokens=False)["input_ids"]
    return ([tokenizer.bos_token_id] if tokenizer.bos_token_id is not None else []) + ids


def encode_completion(tokenizer: PreTrainedTokenizerBase, completion: str) -> list[int]:
    """``tokens(completion) + [</s>]``."""
    ids = tokenizer(completion, add_special_tokens=False)["input_ids"]
    return ids + [tokenizer.eos_token_id]


@dataclass
class SkipReport:
    """How many examples were skipped, by reason, with the first few ids of each."""

    counts: Counter = field(default_factory=Counter)
    examples: dict[str, list[str]] = field(default_factory=dict)

    def skip(self, reason: str, example_id: str) -> None:
        self.counts[reason] += 1
        kept = self.examples.setdefault(reason, [])
        if len(kept) < 5:
            kept.append(example_id)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def to_dict(self) -> dict[str, object]:
        return {"total": self.total, "by_reason": dict(self.counts), "examples": self.examples}


@dataclass(frozen=True)
class Example:
    """One encoded prompt → completion sequence."""

    prompt_ids: list[int]
    completion_ids: list[int]

    def __len__(self) -> int:
        return len(self.prompt_ids) + len(self.completion_ids)


def encode_examples(
    tokenizer: PreTrainedTokenizerBase,
    prompts: Sequence[str],
    completions: Sequence[str],
    ids: Sequence[str],
    max_length: int,
    report: SkipReport,
) -> tuple[list[Example], list[int]]:
    """Encoded examples and the indices they came from; the rest counted in ``report``."""
    examples, kept = [], []
    for i, (prompt, completion, example_id) in enumerate(
        zip(prompts, completions, ids, strict=True)
    ):
        if not prompt.strip():
            report.skip("empty_prompt", example_id)
            continue
        if not completion.strip():
            report.skip("empty_completion", example_id)
            continue
        example = Example(
            encode_prompt(tokenizer, prompt), encode_completion(tokenizer, completion)
        )
        if len(example) > max_length:
            report.skip("too_long", example_id)
            continue
        examples.append(example)
        kept.append(i)
    return examples, kept


def usable_prompts(
    tokenizer: PreTrainedTokenizerBase, rows: dict[str, list], limit: int, budget: int
) -> tuple[list[int], SkipReport]:
    """Indices of prompts that leave room for ``budget`` new tokens, and the skip report."""
    report, kept = SkipReport(), []
    for i, (prompt, pid) in enumerate(zip(rows["prompt"], rows["prompt_id"], strict=True)):
        if not prompt.strip():
            report.skip("empty_prompt", pid)
        elif len(encode_prompt(tokenizer, prompt)) + budget > limit:
            report.skip("too_long", pid)
        else:
            kept.append(i)
    return kept, report


@dataclass(frozen=True)
class PairExample:
    chosen: Example
    rejected: Example


def same_completion(chosen: str, rejected: str, equality: PairEquality = "exact") -> bool:
    """Whether a pair's sides count as one completion: ``exact`` compares the strings (the
    byte-level tokenizer keeps every whitespace character, so sides that differ only there
    are different token sequences and can carry a preference); ``whitespace`` compares them
    with every whitespace run collapsed to one space and the ends stripped."""
    if equality == "whitespace":
        return " ".join(chosen.split()) == " ".join(rejected.split())
    return chosen == rejected


def encode_pairs(
    tokenizer: PreTrainedTokenizerBase,
    prompts: Sequence[str],
    chosen: Sequence[str],
    rejected: Sequence[str],
    ids: Sequence[str],
    max_length: int,
    report: SkipReport,
    *,
    pair_equality: PairEquality = "exact",
) -> tuple[list[PairExample], list[int]]:
    """Encoded preference pairs and their indices; a pair whose chosen equals its rejected
    completion (``same_completion`` under ``pair_equality``, or the same tokens, as with a
    tokenizer that normalises whitespace) carries no preference and is skipped."""
    pairs, kept = [], []
    for i, (prompt, c, r, pair_id) in enumerate(zip(prompts, chosen, rejected, ids, strict=True)):
        if same_completion(c, r, pair_equality):
            report.skip("chosen_equals_rejected", pair_id)
            continue
        encoded, _ = encode_examples(
            tokenizer, [prompt, prompt], [c, r], [pair_id, pair_id], max_length, sub := SkipReport()
        )
        if sub.total:
            report.skip(next(iter(sub.counts)), pair_id)
            continue
        if encoded[0].completion_ids == encoded[1].completion_ids:
            report.skip("chosen_equals_rejected", pair_id)
            continue
        pairs.append(PairExample(*encoded))
        kept.append(i)
    return pairs, kept


@dataclass(frozen=True)
class SequenceBatch:
    """N sequences laid out in R rows of T tokens: padded (one sequence a row), packed (several
    a row, each restarting its positions at 0) or shared-prompt pairs (``pair_rows``).

    ``segment_ids[r, t]`` is the sequence a token belongs to (−1 for padding);
    ``completion_mask[r, t]`` is True where token t is a completion token (a prediction
    target); ``predictors[r, t]`` is the column whose logits predict token t (t − 1 except
    where a layout says otherwise; −1 for a sequence's first token); ``position_ids`` count
    each sequence's own tokens, so every layout gives the same outputs. ``attention_mask`` is
    [R, T] for padded rows, None for packed rows (transformers reads the sequence boundaries
    from the position resets) and a boolean [R, 1, T, T] for shared-prompt rows.
    """

    input_ids: torch.Tensor  # [R, T] int64
    attention_mask: torch.Tensor | None  # [R, T] int64, [R, 1, T, T] bool, or None when packed
    completion_mask: torch.Tensor  # [R, T] bool
    position_ids: torch.Tensor  # [R, T] int64
    segment_ids: torch.Tensor  # [R, T] int64
    predictors: torch.Tensor  # [R, T] int64
    n_sequences: int

    def __len__(self) -> int:
        return self.n_sequences


def _layout(
    rows: Sequence[Sequence[tuple[int, Example]]], pad_id: int, side: PaddingSide, packed: bool
) -> SequenceBatch:
    width = max(sum(len(e) for _, e in row) for row in rows)
    shape = (len(rows), width)
    ids = torch.full(shape, pad_id, dtype=torch.long)
    attention = torch.zeros(shape, dtype=torch.long)
    completion = torch.zeros(shape, dtype=torch.bool)
    positions = torch.zeros(shape, dtype=torch.long)
    segments = torch.full(shape, -1, dtype=torch.long)
    predictors = torch.full(shape, -1, dtype=torch.long)
    for r, row in enumerate(rows):
        used = sum(len(e) for _, e in row)
        t = 0 if side == "right" else width - used
        for index, e in row:
            n = len(e)
            ids[r, t : t + n] = torch.tensor(e.prompt_ids + e.completion_ids)
            attention[r, t : t + n] = 1
            completion[r, t + len(e.prompt_ids) : t + n] = True
            positions[r, t : t + n] = torch.arange(n)
            segments[r, t : t + n] = index
            predictors[r, t + 1 : t + n] = torch.arange(t, t + n - 1)
            t += n
    n_sequences = sum(len(row) for row in rows)
    mask = None if packed else attention
    return SequenceBatch(ids, mask, completion, positions, segments, predictors, n_sequences)


def shared_prompt_rows(
    groups: Sequence[tuple[Sequence[int], Sequence[Sequence[int]]]], pad_id: int
) -> SequenceBatch:
    """One row per prompt holding it once, then its K completions: prompt, c₁, …, c_K.

    Every completion's positions continue from the prompt and it attends to the prompt and to
    itself only, never to the other completions, so each is scored exactly as in its own
    sequence while the shared prompt is computed once (on the simulator's pairs and GRPO groups
    the prompt is most of each sequence). With G groups of K completions, sequence j·G + g is
    completion j of group g (its prompt tokens included): for preference pairs (K = 2) that
    is the chosen sides first, then the rejected ones, as in ``pair_sequences``.
    """
    k = len(groups[0][1])
    if any(len(c) != k for _, c in groups):
        raise ValueError("shared_prompt_rows needs the same number of completions per prompt")
    n = len(groups)
    width = max(len(p) + sum(len(c) for c in cs) for p, cs in groups)
    ids = torch.full((n, width), pad_id, dtype=torch.long)
    completion = torch.zeros((n, width), dtype=torch.bool)
    positions = torch.zeros((n, width), dtype=torch.long)
    segments = torch.full((n, width), -1, dtype=torch.long)
    predictors = torch.full((n, width), -1, dtype=torch.long)
    attention = torch.eye(width, dtype=torch.bool).repeat(n, 1, 1, 1)  # pads see themselves
    for g, (prompt, completions) in enumerate(groups):
        p = len(prompt)
        ids[g, :p] = torch.tensor(list(prompt), dtype=torch.long)
        positions[g, :p] = torch.arange(p)
        segments[g, :p] = g
        predictors[g, 1:p] = torch.arange(p - 1)
        attention[g, 0, :p, :p] = torch.tril(torch.ones(p, p, dtype=torch.bool))
        start = p
        for j, tokens in enumerate(completions):
            end = start + len(tokens)
            ids[g, start:end] = torch.tensor(list(tokens), dtype=torch.long)
            completion[g, start:end] = True
            positions[g, start:end] = torch.arange(p, p + len(tokens))
            segments[g, start:end] = j * n + g
            predictors[g, start] = p - 1
            predictors[g, start + 1 : end] = torch.arange(start, end - 1)
            attention[g, 0, start:end, :p] = True
            attention[g, 0, start:end, start:end] = torch.tril(
                torch.ones(end - start, end - start, dtype=torch.bool)
            )
            start = end
    return SequenceBatch(ids, attention, completion, positions, segments, predictors, k * n)


def pair_rows(pairs: Sequence[PairExample], pad_id: int) -> SequenceBatch:
    """``shared_prompt_rows`` of preference pairs: prompt, chosen, rejected. Requires both
    sides of a pair to share their prompt tokens."""
    if any(p.chosen.prompt_ids != p.rejected.prompt_ids for p in pairs):
        raise ValueError("pair_rows needs both sides of a pair to share the prompt tokens")
    groups = [
        (p.chosen.prompt_ids, [p.chosen.completion_ids, p.rejected.completion_ids]) for p in pairs
    ]
    return shared_prompt_rows(groups, pad_id)


def pad_examples(
    examples: Sequence[Example], pad_id: int, side: PaddingSide = "right"
) -> SequenceBatch:
    """One row per example, padded to the longest on ``side``."""
    return _layout([[(i, e)] for i, e in enumerate(examples)], pad_id, side, packed=False)


def pack_rows(lengths: Sequence[int], row_tokens: int) -> list[list[int]]:
    """Indices packed first-fit-decreasing into rows of at most ``row_tokens`` tokens (a longer
    sequence gets a row of its own)."""
    order = sorted(range(len(lengths)), key=lambda i: (-lengths[i], i))
    rows: list[list[int]] = []
    fill: list[int] = []
    for i in order:
        r = next((r for r, used in enumerate(fill) if used + lengths[i] <= row_tokens), None)
        if r is None:
            rows.append([])
            fill.append(0)
            r = len(rows) - 1
        rows[r].append(i)
        fill[r] += lengths[i]
    return rows


def pack_examples(examples: Sequence[Example], pad_id: int, row_tokens: int) -> SequenceBatch:
    """Examples packed into rows of at most ``row_tokens`` tokens (``pack_rows``): no compute
    spent on padding, and attention cost bounded by the row length."""
    rows = pack_rows([len(e) for e in examples], row_tokens)
    return _layout([[(i, examples[i]) for i in row] for row in rows], pad_id, "right", True)


def layout_cost(rows: int, width: int, attention_width: int = ATTENTION_WIDTH) -> float:
    """Relative cost of a forward/backward over ``rows`` × ``width`` token slots: linear in the
    slots for the matmuls plus the dense attention within a row, rows·width²/w; w ≈ 256 is
    where attention costs as much as the rest for the presets on CPU (measured, see
    bench/align_speed.py)."""
    return rows * width * (1.0 + width / attention_width)


def _sequence_plan(lengths: Sequence[int], row_tokens: int) -> tuple[float, list | None]:
    """The cost of the cheaper of padded and packed rows, and the packed rows if those."""
    padded = layout_cost(len(lengths), max(lengths))
    if row_tokens <= 0:
        return padded, None
    rows = pack_rows(lengths, row_tokens)
    packed = layout_cost(len(rows), max(sum(lengths[i] for i in row) for row in rows))
    return (packed, rows) if packed < padded else (padded, None)


def cheapest_layout(examples: Sequence[Example], pad_id: int, row_tokens: int) -> SequenceBatch:
    """Padded rows or packed rows (``row_tokens`` > 0), whichever ``layout_cost`` says is
    cheaper for this batch: packing wins when lengths vary (a few long sequences pad every
    row), padding when they are short and alike."""
    _, rows = _sequence_plan([len(e) for e in examples], row_tokens)
    if rows is None:
        return pad_examples(examples, pad_id)
    return _layout([[(i, examples[i]) for i in row] for row in rows], pad_id, "right", True)


def cheapest_pair_layout(
    pairs: Sequence[PairExample], pad_id: int, row_tokens: int, shared_prompt: bool
) -> SequenceBatch:
    """Shared-prompt rows (``pair_rows``, when allowed) or the cheapest layout of the pairs'
    sequences, by ``layout_cost``; chosen sides are sequences 0..B−1 either way."""
    sequences = pair_sequences(pairs)
    cost, _ = _sequence_plan([len(e) for e in sequences], row_tokens)
    if shared_prompt:
        width = max(len(p.chosen) + len(p.rejected.completion_ids) for p in pairs)
        if layout_cost(len(pairs), width) <= cost:
            return pair_rows(pairs, pad_id)
    return cheapest_layout(sequences, pad_id, row_tokens)


def pair_sequences(pairs: Sequence[PairExample]) -> list[Example]:
    """Chosen sequences first (0..B−1), then rejected ones (B..2B−1), so one forward pass
    scores both sides and ``.chunk(2)`` splits the result."""
    return [p.chosen for p in pairs] + [p.rejected for p in pairs]
