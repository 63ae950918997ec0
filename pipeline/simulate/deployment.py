"""A trained policy deployed in the simulated world, with the exploration it is served with."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.simulate.world import DiscretePolicy


@dataclass(frozen=True)
class ExploringPolicy:
    """π_served(a|x) = (1 − ε)·π(a|x) + ε/|A|: a policy served with an ε share of uniformly
    random actions, so that every action keeps a logged propensity of at least ε/|A| and the
    next round's logs can evaluate any candidate off-policy."""

    name: str
    policy: DiscretePolicy
    exploration: float

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        probs = np.asarray(self.policy.action_probs(obs), dtype=np.float64)
        return (1.0 - self.exploration) * probs + self.exploration / probs.shape[1]


def load_deployed(path: str | Path, name: str, exploration: float) -> ExploringPolicy:
    """The offline-RL checkpoint directory ``path`` as served under checkpoint ``name``."""
    from models.offline.policy import OfflinePolicy

    return ExploringPolicy(name, OfflinePolicy.from_pretrained(path), exploration)
