"""The over-optimisation monitor of on-policy RL: the policy scored on fixed held-out prompts,
and the rule that picks the published checkpoint from its rows (``select_step``)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from transformers import PreTrainedModel, PreTrainedTokenizerBase

from models.alignment.config import SamplingConfig
from models.alignment.losses import kl_k1
from models.alignment.rewards import RewardFunction
from models.alignment.rollout import PromptSet, encode_prompts, generate_rollout, policy_logps
from models.alignment.verifier import verify

Utility = Callable[[str, str], float]  # (prompt_id, completion) -> hidden true utility
HIDDEN_TRUTH = "true_utility"  # scored on simulator data only; never a selection signal
# The monitor metrics a published step may be chosen by, most held out first: the verifier on
# held-out prompts (no policy trains against it there), the judge (a reward model on pairs the
# policy's reward model never saw), the policy's own reward model (what PPO maximises).
SELECTION_ORDER = ("pass_rate", "judge_score", "reward_model_score")


def select_step(
    rows: Sequence[dict[str, float]], metric: str, kl_budget: float | None
) -> int | None:
    """The step of the monitor row with the highest ``metric`` among the eligible rows — those
    holding a finite ``metric`` and, with a budget, ``kl`` ≤ ``kl_budget`` — the earliest on a
    tie (the least drift from the reference for the same score); None when no row is eligible.
    Only signals a user has may choose: ``metric`` may not be the hidden true utility."""
    if metric == HIDDEN_TRUTH:
        raise ValueError(f"{HIDDEN_TRUTH} is the simulator's hidden truth, not a selection signal")
    best: tuple[float, int] | None = None
    for row in rows:
        value = row.get(metric)
        if value is None or not math.isfinite(value):
            continue
        if kl_budget is not None and not row["kl"] <= kl_budget:
            continue
        if best is None or value > best[0]:
            best = (value, int(row["step"]))
    return None if best is None else best[1]


def over_budget(rows: Sequence[dict[str, float]], kl_budget: float | None) -> list[int]:
    """Steps of the rows the KL budget excludes from selection."""
    if kl_budget is None:
        return []
    return [int(r["step"]) for r in rows if not r["kl"] <= kl_budget]


def selection_metric(requested: str, available: Sequence[str]) -> tuple[str | None, str | None]:
    """(the metric to select by, a note when it is not the requested one): ``requested`` when
    the monitor measures it, else the first of ``SELECTION_ORDER`` it measures, else None
    (publish the last step)."""
    if requested in available:
        return requested, None
    for fallback in SELECTION_ORDER:
        if fallback in available:
            return fallback, (
                f"select_metric {requested!r} is not measured by the monitor; selected by "
                f"{fallback!r} instead"
            )
    return None, (
        f"neither select_metric {requested!r} nor any of {', '.join(SELECTION_ORDER)} is "
        "measured by the monitor; published the last step"
    )


@dataclass
class Monitor:
    """Scores the current policy on fixed held-out prompts (the same seed every time): mean KL
    from the reference (k1 on the policy's own samples, nats per completion), reward-model
    score, the held-out judge's score (a reward model trained on pairs the policy's reward
    model never saw, gauged the same way), pass rate and, on simulator data, the hidden true
    utility. Rows over training show where the reward model stops tracking the truth (Gao et
    al. 2023); the judge, the KL and the pass rate are what ``select_step`` may choose by."""

    tokenizer: PreTrainedTokenizerBase
    reference: PreTrainedModel
    tasks: PromptSet
    sampling: SamplingConfig
    seed: int
    policy: PreTrainedModel | None = None
    reward_model: RewardFunction | None = None
    truth: Utility | None = None
    judge: RewardFunction | None = None
    samples: int = 1

    def metrics(self) -> list[str]:
        """The names this monitor's rows can hold besides ``step``."""
        optional = {
            "pass_rate": "answer" in self.tasks.columns,
            "reward_model_score": self.reward_model is not None,
            "judge_score": self.judge is not None,
            HIDDEN_TRUTH: self.truth is not None,
        }
        return ["kl", "completion_tokens", *(k for k, on in optional.items() if on)]

    def __call__(self, step: int) -> dict[str, float]:
        prompt_ids = encode_prompts(self.tokenizer, self.tasks)
        k = self.samples
        sampling = self.sampling.model_copy(update={"samples_per_prompt": k})
        rollout = generate_rollout(self.policy, self.tokenizer, prompt_ids, k, sampling, self.seed)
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
        prompts = [self.tasks.prompts[i] for i in rollout.prompt_index]
        for name, score in (("reward_model_score", self.reward_model), ("judge_score", self.judge)):
            kept = [v for v in score(prompts, rollout.texts) if v is not None] if score else []
            if kept:
                row[name] = float(np.mean(kept))
        if self.truth is not None:
            ids = self.tasks.columns["prompt_id"]
            row[HIDDEN_TRUTH] = float(
                np.mean(
                    [
                        self.truth(ids[i], t)
                        for i, t in zip(rollout.prompt_index, rollout.texts, strict=True)
                    ]
                )
            )
        return row
