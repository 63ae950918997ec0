"""Implicit Q-learning (Kostrikov, Nair & Levine 2022) for discrete and continuous actions.

V(s) is the τ-expectile of min_i Q⁻_i(s, a_data); twin Q regress on r + γ(1−terminated)V(s′);
the policy maximises Σ min(exp(β·(Q⁻(s,a) − V(s))), cap)·log π(a|s). No step queries Q at an
action outside the data, so the same update serves a softmax policy (discrete) and a
tanh-squashed Gaussian (continuous).
"""

from __future__ import annotations

import torch

from models.offline.base import OfflineAlgorithm, optimise, polyak_update
from models.offline.config import IQLConfig
from models.offline.data import ActionSpace
from models.offline.losses import (
    awr_weights,
    expectile_loss,
    mse_td_loss,
    value_target,
    weighted_nll,
)
from models.offline.networks import (
    CategoricalPolicy,
    ContinuousQ,
    DiscreteQ,
    SquashedGaussianPolicy,
    ValueNet,
)
from models.offline.replay import Batch


class IQL(OfflineAlgorithm):
    name = "iql"
    policy_module = "actor"

    def __init__(
        self, obs_dim: int, space: ActionSpace, config: IQLConfig, generator: torch.Generator
    ) -> None:
        super().__init__(obs_dim, space, generator)
        self.cfg = config
        hidden = tuple(config.hidden_sizes)
        if space.discrete:
            q = DiscreteQ(obs_dim, space.n, hidden, members=2)
            actor = CategoricalPolicy(obs_dim, space.n, hidden)
        else:
            q = ContinuousQ(obs_dim, space.dim, hidden, members=2)
            actor = SquashedGaussianPolicy(obs_dim, space.dim, hidden)
        self.q = self.add_module("q", q)
        self.q_target = self.add_target("q_target", self.q)
        self.value = self.add_module("value", ValueNet(obs_dim, hidden))
        self.actor = self.add_module("actor", actor)
        self.add_optimizer("q", self.q.parameters(), config.critic_lr)
        self.add_optimizer("value", self.value.parameters(), config.critic_lr)
        self.add_optimizer("actor", self.actor.parameters(), config.actor_lr)

    def q_taken(self, net: torch.nn.Module, obs: torch.Tensor, action: torch.Tensor):
        """Q_i(s, a_data) for every ensemble member, [E, B]."""
        if self.space.discrete:
            q_all = net(obs)
            index = action.view(1, -1, 1).expand(q_all.shape[0], -1, 1)
            return q_all.gather(-1, index).squeeze(-1)
        return net(obs, action)

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if self.space.discrete:
            return self.actor.log_probs(obs).gather(-1, action.unsqueeze(-1)).squeeze(-1)
        return self.actor.log_prob(obs, action)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        with torch.no_grad():
            q_min = self.q_taken(self.q_target, batch.obs, batch.action).min(0).values
        v = self.value(batch.obs)
        value_loss = expectile_loss(q_min - v, cfg.expectile)
        optimise(self.optimizers["value"], value_loss)

        with torch.no_grad():
            target = value_target(
                batch.reward, cfg.gamma, batch.bootstrap, self.value(batch.next_obs)
            )
        q_data = self.q_taken(self.q, batch.obs, batch.action)
        td = mse_td_loss(q_data, target, batch.mask)
        optimise(self.optimizers["q"], td)

        advantage = q_min - v.detach()
        weight = awr_weights(advantage, cfg.beta, cfg.weight_cap)
        actor = weighted_nll(self.log_prob(batch.obs, batch.action), weight)
        optimise(self.optimizers["actor"], actor)
        polyak_update(self.q_target, self.q, cfg.tau)
        return {
            "losses/value": value_loss.detach(),
            "losses/td": td.detach(),
            "losses/actor": actor.detach(),
            "q/mean": q_data.detach().mean(),
            "v/mean": v.detach().mean(),
            "adv/mean": advantage.mean(),
            "adv/weight_mean": weight.mean(),
        }
