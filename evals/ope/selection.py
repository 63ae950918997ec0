"""Policy selection by off-policy evaluation: which training step of an offline learner to publish.

Offline RL has no held-out loss that tracks the policy's value (a critic's TD error keeps falling
while its greedy policy gets worse), so training keeps candidate snapshots and each is scored by
a direct-method estimate: a small FQE fit of Q̂^π on the logged transitions, then

    Ĵ(π) = (1/n) Σ_i Σ_a π(a|s₀ⁱ) Q̂^π(s₀ⁱ, a)

over the initial states s₀ⁱ of n held-out episodes (a mean over sampled a ∼ π for continuous
actions). Paine et al. 2020 ("Hyperparameter selection for offline reinforcement learning")
found FQE the most reliable such score for ranking checkpoints. The highest estimate wins.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from evals.ope.config import FQEConfig
from evals.ope.evaluate import model_values
from evals.ope.fqe import fit_fqe
from models.offline.data import Transitions


@dataclass(frozen=True)
class Selection:
    """The estimated value of every candidate by training step, and the step chosen."""

    curve: dict[int, float]
    selected: int
    n_episodes: int


def initial_rows(data: Transitions) -> np.ndarray:
    """Index of the first logged row of each episode (rows of an episode are in step order)."""
    _, first = np.unique(data.episode, return_index=True)
    return np.sort(first)


def direct_method_value(fqe, policy, initial: Transitions, samples: int, seed: int) -> float:
    """Ĵ(π) = mean over the rows of ``initial`` of V̂(s) = E_{a∼π} Q̂(s, a)."""
    pi = policy.action_probs(initial.obs) if initial.action_space.discrete else None
    return float(model_values(fqe, policy, initial, pi, samples, seed)[1].mean())


def best_step(curve: Mapping[int, float]) -> int:
    """The step of the highest estimate; on a tie, the earliest (fewest updates)."""
    if not curve:
        raise ValueError("no candidates to select from")
    return max(sorted(curve), key=lambda step: curve[step])


def select_by_fqe(
    candidates: Mapping[int, object],
    fit_on: Transitions,
    held_out: Transitions,
    config: FQEConfig,
    progress: bool = False,
) -> Selection:
    """Score each candidate policy (by training step) with FQE fitted on ``fit_on`` and the
    direct method on the initial states of ``held_out``'s episodes; keep the best.

    Every fit uses the same seed, so the candidates' estimates differ by the policies and not by
    the fits' sampling noise. ``progress`` shows a bar over the snapshots (one FQE fit each).
    """
    if len(held_out) == 0:
        raise ValueError("no held-out episodes to score the candidates on")
    initial = held_out.subset(initial_rows(held_out))
    curve = {}
    bar = tqdm(sorted(candidates.items()), desc="scoring snapshots (FQE)", unit="snapshot",
               disable=not progress)  # fmt: skip
    for step, policy in bar:
        fqe = fit_fqe(policy, fit_on, None, config)
        curve[step] = direct_method_value(
            fqe, policy, initial, config.next_action_samples, config.seed
        )
    return Selection(curve, best_step(curve), len(initial))
