"""Held-out samples for evaluation: seeded, batched, KV cache, temperature/top-p, EOS."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from transformers import PreTrainedModel, PreTrainedTokenizerBase

from models.alignment.config import SamplingConfig
from models.alignment.data import Example, encode_prompt
from models.alignment.rollout import generate_rollout
from models.offline.runtime import torch_threads


@dataclass
class Samples:
    """Completions, ``samples_per_prompt`` per prompt in prompt order (prompt i's are at
    i·k … i·k + k − 1), with their token ids (EOS kept when the model emitted it)."""

    prompt_index: list[int]
    texts: list[str]
    examples: list[Example]
    finished: list[bool]  # ended with EOS within the budget
    seconds: float

    @property
    def new_tokens(self) -> int:
        return sum(len(e.completion_ids) for e in self.examples)


def sample_completions(
    model: PreTrainedModel,
    tokenizer: PreTrainedTokenizerBase,
    prompts: Sequence[str],
    config: SamplingConfig,
    threads: int = 1,
) -> Samples:
    """k = ``samples_per_prompt`` completions of each prompt (``generate_rollout`` with the
    config's seed), a pure function of the inputs and the config."""
    prompt_ids = [encode_prompt(tokenizer, p) for p in prompts]
    with torch_threads(threads):
        rollout = generate_rollout(
            model, tokenizer, prompt_ids, config.samples_per_prompt, config, config.seed
        )
    examples = [
        Example(prompt_ids[i], tokens)
        for i, tokens in zip(rollout.prompt_index, rollout.completion_ids, strict=True)
    ]
    return Samples(rollout.prompt_index, rollout.texts, examples, rollout.finished, rollout.seconds)
