"""Behaviour cloning: maximum likelihood of the logged actions.

Also the behaviour-policy estimator of OPE when propensities are missing, so what it fits is a
probability model: a softmax classifier (discrete) or a tanh-squashed Gaussian (continuous),
trained on the plain negative log-likelihood and reported with NLL/ECE on held-out data.
"""

from __future__ import annotations

import torch

from models.offline.base import OfflineAlgorithm, optimise
from models.offline.config import BCConfig
from models.offline.data import ActionSpace
from models.offline.losses import weighted_nll
from models.offline.networks import CategoricalPolicy, SquashedGaussianPolicy
from models.offline.replay import Batch


class BC(OfflineAlgorithm):
    name = "bc"
    policy_module = "actor"

    def __init__(
        self, obs_dim: int, space: ActionSpace, config: BCConfig, generator: torch.Generator
    ) -> None:
        super().__init__(obs_dim, space, generator)
        hidden = tuple(config.hidden_sizes)
        actor = (
            CategoricalPolicy(obs_dim, space.n, hidden)
            if space.discrete
            else SquashedGaussianPolicy(obs_dim, space.dim, hidden)
        )
        self.actor = self.add_module("actor", actor)
        self.optimizers["actor"] = torch.optim.AdamW(
            self.actor.parameters(),
            lr=config.learning_rate,
            weight_decay=config.weight_decay,
            foreach=True,
        )

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log π̂(a|s) of the logged actions [B]."""
        if self.space.discrete:
            return self.actor.log_probs(obs).gather(-1, action.unsqueeze(-1)).squeeze(-1)
        return self.actor.log_prob(obs, action)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        loss = weighted_nll(self.log_prob(batch.obs, batch.action))
        optimise(self.optimizers["actor"], loss)
        return {"losses/actor": loss.detach()}
