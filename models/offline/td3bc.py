"""TD3+BC (Fujimoto & Gu 2021): TD3 with a behaviour-cloning term in the actor loss.

Twin critics regress on r + γ(1−terminated)·min_i Q⁻_i(s′, clip(π⁻(s′) + clip(ε))); every
``policy_freq`` steps the deterministic actor minimises −λ·Q₁(s, π(s)) + (π(s) − a)² with
λ = α / mean|Q₁(s, π(s))|, and the targets move by Polyak averaging. Continuous actions only.
"""

from __future__ import annotations

import torch

from models.offline.base import OfflineAlgorithm, optimise, polyak_update
from models.offline.config import TD3BCConfig
from models.offline.data import ActionSpace
from models.offline.losses import (
    mse_td_loss,
    smoothed_target_action,
    td3bc_actor_loss,
    value_target,
)
from models.offline.networks import ContinuousQ, DeterministicPolicy
from models.offline.replay import Batch


class TD3BC(OfflineAlgorithm):
    name = "td3bc"
    policy_module = "deterministic"
    policy_source = "actor"

    def __init__(
        self, obs_dim: int, space: ActionSpace, config: TD3BCConfig, generator: torch.Generator
    ) -> None:
        if space.discrete:
            raise ValueError(
                "td3bc is for continuous actions; for discrete ones use cql, iql or bcq"
            )
        super().__init__(obs_dim, space, generator)
        self.cfg = config
        hidden = tuple(config.hidden_sizes)
        actor = DeterministicPolicy(obs_dim, space.dim, hidden, config.exploration_std)
        self.actor = self.add_module("actor", actor)
        self.actor_target = self.add_target("actor_target", self.actor)
        self.q = self.add_module("q", ContinuousQ(obs_dim, space.dim, hidden, members=2))
        self.q_target = self.add_target("q_target", self.q)
        self.add_optimizer("actor", self.actor.parameters(), config.actor_lr)
        self.add_optimizer("q", self.q.parameters(), config.critic_lr)
        # updates so far and the last actor loss: training state, so a resumed run keeps the
        # actor's update phase and reports the same metrics
        self.state = self.add_module("state", torch.nn.Module())
        self.state.register_buffer("updates", torch.zeros((), dtype=torch.int64))
        self.state.register_buffer("actor_loss", torch.zeros(()))

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        with torch.no_grad():
            a_next = self.actor_target.mode(batch.next_obs)
            noise = torch.randn(a_next.shape, generator=self.generator) * cfg.policy_noise
            a_next = smoothed_target_action(a_next, noise, cfg.noise_clip)
            q_next = self.q_target(batch.next_obs, a_next).min(0).values
            target = value_target(batch.reward, cfg.gamma, batch.bootstrap, q_next)
        q_data = self.q(batch.obs, batch.action)
        td = mse_td_loss(q_data, target, batch.mask)
        optimise(self.optimizers["q"], td)

        self.state.updates += 1
        if int(self.state.updates) % cfg.policy_freq == 0:
            pi_action = self.actor.mode(batch.obs)
            q_pi = self.q.first(batch.obs, pi_action)
            actor = td3bc_actor_loss(q_pi, pi_action, batch.action, cfg.alpha)
            optimise(self.optimizers["actor"], actor)
            polyak_update(self.q_target, self.q, cfg.tau)
            polyak_update(self.actor_target, self.actor, cfg.tau)
            self.state.actor_loss = actor.detach()
        return {
            "losses/td": td.detach(),
            "losses/actor": self.state.actor_loss.clone(),
            "q/mean": q_data.detach().mean(),
        }
