"""Sampling completions from a causal LM: seeded, batched, KV cache, temperature/top-p, EOS."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from transformers import PreTrainedModel, PreTrainedTokenizerBase

from models.alignment.config import SamplingConfig
from models.alignment.data import Example, encode_prompt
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


@torch.no_grad()
def sample_completions(
    model: PreTrainedModel,
    tokenizer: PreTrainedTokenizerBase,
    prompts: Sequence[str],
    config: SamplingConfig,
    threads: int = 1,
) -> Samples:
    """k = ``samples_per_prompt`` completions of each prompt. Batch b is seeded with
    ``seed + b``, so the result is a pure function of the inputs and the config."""
    model.eval()
    eos, pad = tokenizer.eos_token_id, tokenizer.pad_token_id
    k = config.samples_per_prompt
    out = Samples([], [], [], [], 0.0)
    start = time.perf_counter()
    with torch_threads(threads):
        for b, first in enumerate(range(0, len(prompts), config.batch_size)):
            batch = [
                encode_prompt(tokenizer, p) for p in prompts[first : first + config.batch_size]
            ]
            width = max(len(ids) for ids in batch)
            input_ids = torch.full((len(batch), width), pad, dtype=torch.long)
            attention = torch.zeros_like(input_ids)
            for row, ids in enumerate(batch):
                input_ids[row, width - len(ids) :] = torch.tensor(ids)
                attention[row, width - len(ids) :] = 1
            torch.manual_seed(config.seed + b)
            generated = model.generate(
                input_ids=input_ids,
                attention_mask=attention,
                do_sample=True,
                temperature=config.temperature,
                top_p=config.top_p,
                top_k=0,
                max_new_tokens=config.max_new_tokens,
                num_return_sequences=k,
                eos_token_id=eos,
                pad_token_id=pad,
                use_cache=True,
            )[:, width:]
            for row, tokens in enumerate(generated.tolist()):
                ended = eos in tokens
                tokens = tokens[: tokens.index(eos) + 1] if ended else tokens
                prompt_ids = batch[row // k]
                out.prompt_index.append(first + row // k)
                out.examples.append(Example(prompt_ids, tokens))
                out.texts.append(tokenizer.decode(tokens, skip_special_tokens=True))
                out.finished.append(ended)
    out.seconds = time.perf_counter() - start
    return out
