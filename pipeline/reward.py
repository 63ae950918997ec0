"""The versioned reward: R = Σ_k λ_k·c_k − τ·shown (monograph §18.2).

Components are counts (or seconds, for latency) observed within the persistence window;
ingest and the simulator both turn components into rewards through this one function.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from pipeline.config import RewardSpec

COMPONENTS: tuple[str, ...] = (
    "shown",
    "accepted",
    "persisted",
    "reverted",
    "dissatisfied_followup",
    "tool_error",
    "latency_s",
)

# Whether more of each component is better, by what it counts: a property of the component,
# not of its weight (a weight of 0 removes a component from the reward, it does not turn a cost
# into a benefit).
HIGHER_IS_BETTER: dict[str, bool] = {
    "shown": False,
    "accepted": True,
    "persisted": True,
    "reverted": False,
    "dissatisfied_followup": False,
    "tool_error": False,
    "latency_s": False,
}


def reward_from_components(
    spec: RewardSpec, components: Mapping[str, np.ndarray | float]
) -> np.ndarray | float:
    """R = Σ_k λ_k·c_k − τ·shown; arrays broadcast, so one call scores a whole dataset.

    With the default weights, R(accepted) = 1 − τ, R(rejected) = −τ, R(silent) = 0 before the
    persistence, follow-up, tool-error and latency terms.
    """
    weights = spec.weights
    total = -spec.tau * components["shown"]
    for name in COMPONENTS[1:]:
        total = total + getattr(weights, name) * components[name]
    return total
