"""The reward functions the RL trainers (PPO, GRPO) combine, in TRL's GRPO shape.

A reward function is ``fn(prompts, completions, **columns) -> list[float | None]``: one value
per completion, ``None`` where it does not apply. The trainers pass keyword columns aligned with
the completions: ``answer`` (``str | None``), ``task_type``, ``prompt_id``, ``completion_ids``
(the completion's token ids, EOS included when emitted) and ``finished`` (ended with EOS).
Every function takes and ignores the columns it does not use (``**_``). ``combine_rewards``
forms Σ_f w_f·r_f over the functions that apply to each completion.
"""

from __future__ import annotations

import importlib
import math
import numbers
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from transformers import PreTrainedModel, PreTrainedTokenizerBase

from models.alignment.config import BUILTIN_REWARDS, RewardsConfig
from models.alignment.data import SkipReport, encode_examples
from models.alignment.factory import context_length
from models.alignment.trainers import gauged, score_examples
from models.alignment.verifier import ANSWER_MARKER, extract_final_answer, verify

RewardFunction = Callable[..., list[float | None]]
QUOTE_PAIRS = {"'": "'", '"': '"', "`": "`", "‘": "’", "“": "”"}


class RewardFunctionError(ValueError):
    """A reward function failed or returned something unusable while training."""


class RewardLoadError(ValueError):
    """A custom reward target that cannot be imported or called; the message names it."""


def verifier_reward(
    prompts: Sequence[str], completions: Sequence[str], *, answer: Sequence[str | None], **_: Any
) -> list[float | None]:
    """r_i = 1[verify(answer_i, completion_i)]: 1.0 when the completion commits to the reference
    answer, 0.0 otherwise, None where the prompt has no answer (None or blank)."""
    return [
        None if a is None or not a.strip() else float(verify(a, c))
        for a, c in zip(answer, completions, strict=True)
    ]


def _is_quoted(text: str) -> bool:
    return len(text) >= 2 and QUOTE_PAIRS.get(text[0]) == text[-1]


def format_reward(
    prompts: Sequence[str], completions: Sequence[str], **_: Any
) -> list[float | None]:
    """r_i = 1 when the verifier can read a final answer from completion_i in an accepted form,
    else 0 (correctness is ``verifier_reward``'s business).

    Accepted: the stripped completion is non-empty, and either it contains an "answer is"
    marker whose extracted answer (``extract_final_answer``) is non-empty, or it has no marker
    and is a single line; and that answer is not wrapped in a matching pair of quotes or
    backticks (' ' " " ` ` ‘ ’ “ ”), a form ``verify`` rejects. So "42", "The answer is 42." and
    "Let me see.\\nThe answer is 42." give 1; "", "'42'", "The answer is" and a two-line
    completion without the marker give 0.
    """
    rewards: list[float | None] = []
    for completion in completions:
        text = completion.strip()
        answer = extract_final_answer(text)
        readable = bool(answer) and (ANSWER_MARKER.search(text) is not None or "\n" not in text)
        rewards.append(float(readable and not _is_quoted(answer)))
    return rewards


def overlong_reward(
    completion_ids: Sequence[Sequence[int]], max_tokens: int, window: int
) -> list[float]:
    """DAPO's soft overlong punishment (Yu et al. 2025, eq. 13) with L = len(completion_ids_i)
    tokens, L_max = max_tokens and L_cache = window:

        r_i = 0                          if L ≤ L_max − L_cache
              ((L_max − L_cache) − L) / L_cache  if L_max − L_cache < L ≤ L_max
              −1                         if L > L_max
    """
    if window < 1:
        raise ValueError(f"overlong window must be at least 1 token, got {window}")
    start = max_tokens - window
    rewards = []
    for length in map(len, completion_ids):
        if length <= start:
            rewards.append(0.0)
        elif length <= max_tokens:
            rewards.append((start - length) / window)
        else:
            rewards.append(-1.0)
    return rewards


def make_overlong_reward(config: RewardsConfig) -> RewardFunction:
    """``overlong_reward`` as a reward function with ``config``'s overlong_tokens and window."""

    def overlong(
        prompts: Sequence[str],
        completions: Sequence[str],
        *,
        completion_ids: Sequence[Sequence[int]],
        **_: Any,
    ) -> list[float | None]:
        return overlong_reward(completion_ids, config.overlong_tokens, config.overlong_window)

    return overlong


class RewardModelReward:
    """The reward model's gauged score (r − offset)/scale of each prompt + completion, encoded
    as the trainers encode it (``encode_examples``, within the model's context); None for a
    completion that cannot be encoded (empty, or too long for the context)."""

    def __init__(
        self,
        model: PreTrainedModel,
        tokenizer: PreTrainedTokenizerBase,
        batch_size: int = 64,
        threads: int = 1,
    ) -> None:
        self.model = model
        self.tokenizer = tokenizer
        self.batch_size = batch_size
        self.threads = threads
        self.max_length = context_length(model)

    def __call__(
        self, prompts: Sequence[str], completions: Sequence[str], **_: Any
    ) -> list[float | None]:
        ids = [str(i) for i in range(len(completions))]
        examples, kept = encode_examples(
            self.tokenizer, prompts, completions, ids, self.max_length, SkipReport()
        )
        rewards: list[float | None] = [None] * len(completions)
        if examples:
            raw = score_examples(
                self.model, examples, self.tokenizer.pad_token_id, self.batch_size, self.threads
            )
            for i, score in zip(kept, gauged(self.model, raw).tolist(), strict=True):
                rewards[i] = score
        return rewards


def load_callable(target: str) -> RewardFunction:
    """The callable named by ``"module:function"`` (the module imported as Python would)."""
    module_name, _, attribute = target.partition(":")
    if not module_name or not attribute:
        raise RewardLoadError(f"reward function {target!r} is not 'module:function'")
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:
        raise RewardLoadError(
            f"reward function {target!r}: cannot import {module_name!r} "
            f"({type(exc).__name__}: {exc})"
        ) from None
    if not hasattr(module, attribute):
        raise RewardLoadError(f"reward function {target!r}: {module_name!r} has no {attribute!r}")
    function = getattr(module, attribute)
    if not callable(function):
        raise RewardLoadError(
            f"reward function {target!r} is a {type(function).__name__}, not callable"
        )
    return function


def build_reward_functions(
    weights: Mapping[str, float],
    config: RewardsConfig,
    reward_model: PreTrainedModel | None = None,
    tokenizer: PreTrainedTokenizerBase | None = None,
    threads: int = 1,
) -> dict[str, RewardFunction]:
    """The reward functions of the names with non-zero weight (built-in or ``config.custom``)."""
    functions: dict[str, RewardFunction] = {}
    for name, weight in weights.items():
        if weight == 0:
            continue
        if name == "reward_model":
            if reward_model is None or tokenizer is None:
                raise ValueError(
                    "reward 'reward_model' has a non-zero weight but no reward model (and "
                    "tokenizer) was given: train one with train_reward or drop it from rewards"
                )
            functions[name] = RewardModelReward(reward_model, tokenizer, threads=threads)
        elif name == "verifier":
            functions[name] = verifier_reward
        elif name == "format":
            functions[name] = format_reward
        elif name == "overlong":
            functions[name] = make_overlong_reward(config)
        elif name in config.custom:
            functions[name] = load_callable(config.custom[name])
        else:
            known = sorted(set(BUILTIN_REWARDS) | set(config.custom))
            raise ValueError(f"unknown reward {name!r}; known: {known}")
    return functions


@dataclass
class CombinedRewards:
    """``total`` [N]: Σ_f w_f·r_f,i over the functions that applied to completion i, NaN where
    none did; ``per_function`` [N] each: r_f,i, NaN where f returned None."""

    total: np.ndarray
    per_function: dict[str, np.ndarray]


def _as_rewards(name: str, values: Any, n: int) -> np.ndarray:
    """``values`` as float64 [n], None and NaN → NaN; ValueError naming ``name`` otherwise."""
    if isinstance(values, str | bytes) or not isinstance(values, Sequence | np.ndarray):
        raise ValueError(f"reward {name!r} returned a {type(values).__name__}, not a list")
    if len(values) != n:
        raise ValueError(f"reward {name!r} returned {len(values)} values for {n} completions")
    out = np.full(n, np.nan)
    for i, value in enumerate(values):
        if value is None:
            continue
        if not isinstance(value, numbers.Real):
            raise ValueError(f"reward {name!r}: value {i} is {value!r}, not a number")
        if math.isinf(value):
            raise ValueError(f"reward {name!r}: value {i} is {value}")
        out[i] = value
    return out


def combine_rewards(
    functions: Mapping[str, RewardFunction],
    weights: Mapping[str, float],
    prompts: Sequence[str],
    completions: Sequence[str],
    columns: Mapping[str, Sequence[Any]],
) -> CombinedRewards:
    """total_i = Σ_f w_f·r_f,i over the f with r_f,i not None (TRL's nansum), NaN when no
    function applied to completion i. [N]"""
    n = len(completions)
    if len(prompts) != n:
        raise ValueError(f"{len(prompts)} prompts for {n} completions")
    missing = sorted(set(functions) - set(weights))
    if missing:
        raise ValueError(f"rewards {missing} have no weight")
    per_function = {
        name: _as_rewards(name, fn(list(prompts), list(completions), **columns), n)
        for name, fn in functions.items()
    }
    if not per_function:
        return CombinedRewards(np.full(n, np.nan), per_function)
    weighted = np.stack([weights[name] * r for name, r in per_function.items()])
    applied = ~np.isnan(np.stack(list(per_function.values()))).all(axis=0)
    total = np.where(applied, np.nansum(weighted, axis=0), np.nan)
    return CombinedRewards(total, per_function)
