"""The over-optimisation monitor of on-policy RL: the policy scored on fixed held-out prompts."""

from __future__ import annotations

from collections.abc import Callable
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
