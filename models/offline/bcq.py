"""Batch-constrained Q-learning: Q-learning over the actions a behaviour model finds likely.

Discrete (Fujimoto, Conti, Ghavamzadeh & Pineau 2019, "Benchmarking batch deep RL algorithms"):
a classifier G(a|s) of the logged actions and a Q network trained together; the Double DQN
target and the policy take argmax Q only over actions with G(a|s)/max_a′ G(a′|s) ≥ threshold.
Threshold 0 is Double DQN; threshold 1 imitates G's most likely action.

Continuous (Fujimoto, Meger & Precup 2019): a conditional VAE of the logged actions proposes
``n_action_samples`` actions per state, a perturbation model moves each by at most Φ, and the
policy takes the proposal the first critic values most. The twin critics regress on
r + γ·max_k [λ·min_i Q⁻_i + (1 − λ)·max_i Q⁻_i](s′, ã_k).
"""

from __future__ import annotations

import torch

from models.offline.base import OfflineAlgorithm, optimise, polyak_update
from models.offline.config import BCQConfig
from models.offline.data import ActionSpace
from models.offline.losses import (
    bcq_allowed,
    bcq_discrete_target,
    bcq_generator_loss,
    huber_td_loss,
    mse_td_loss,
    soft_clipped_double_q,
    vae_loss,
    value_target,
)
from models.offline.networks import LATENT_CLIP, BatchConstrainedActor, BatchConstrainedQ
from models.offline.replay import Batch


class DiscreteBCQ(OfflineAlgorithm):
    """The exported greedy policy reads the target network (a Polyak average of the online Q
    and behaviour model), as discrete CQL's does."""

    name = "bcq"
    policy_module = "bcq"
    policy_source = "net_target"

    def __init__(
        self, obs_dim: int, space: ActionSpace, config: BCQConfig, generator: torch.Generator
    ) -> None:
        super().__init__(obs_dim, space, generator)
        self.cfg = config
        hidden = tuple(config.hidden_sizes)
        net = BatchConstrainedQ(obs_dim, space.n, hidden, config.threshold)
        self.net = self.add_module("net", net)
        self.net_target = self.add_target("net_target", self.net)
        self.add_optimizer("q", self.net.q.parameters(), config.critic_lr)
        self.add_optimizer("behaviour", self.net.behaviour.parameters(), config.generator_lr)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        with torch.no_grad():
            allowed_next = bcq_allowed(self.net.behaviour.log_probs(batch.next_obs), cfg.threshold)
            target = bcq_discrete_target(
                batch.reward,
                cfg.gamma,
                batch.bootstrap,
                self.net.q(batch.next_obs)[0],
                self.net_target.q(batch.next_obs)[0],
                allowed_next,
            )
        q_all = self.net.q(batch.obs)[0]
        q_taken = q_all.gather(-1, batch.action.unsqueeze(-1)).squeeze(-1)
        td = huber_td_loss(q_taken, target, batch.mask)
        optimise(self.optimizers["q"], td)
        behaviour = bcq_generator_loss(self.net.behaviour(batch.obs), batch.action)
        optimise(self.optimizers["behaviour"], behaviour)
        polyak_update(self.net_target, self.net, cfg.tau)
        return {
            "losses/td": td.detach(),
            "losses/behaviour": behaviour.detach(),
            "q/mean": q_taken.detach().mean(),
            "bcq/allowed_actions": allowed_next.float().sum(-1).mean(),
        }


def latent_dim(config: BCQConfig, act_dim: int) -> int:
    return config.latent_dim if config.latent_dim is not None else 2 * act_dim


class ContinuousBCQ(OfflineAlgorithm):
    """The VAE, perturbation model and critics live in one ``BatchConstrainedActor``, the
    module the policy is exported from; the targets are Polyak copies of the perturbation
    model and the critics."""

    name = "bcq"
    policy_module = "bcq_actor"

    def __init__(
        self, obs_dim: int, space: ActionSpace, config: BCQConfig, generator: torch.Generator
    ) -> None:
        super().__init__(obs_dim, space, generator)
        self.cfg = config
        hidden, latent = tuple(config.hidden_sizes), latent_dim(config, space.dim)
        actor = BatchConstrainedActor(obs_dim, space.dim, hidden, latent, config.n_action_samples)
        with torch.no_grad():
            actor.perturbation.phi.fill_(config.perturbation)
            z = torch.randn(actor.latents.shape, generator=generator)
            actor.latents.copy_(z.clamp(-LATENT_CLIP, LATENT_CLIP))
        self.actor = self.add_module("bcq_actor", actor)
        self.perturbation_target = self.add_target("perturbation_target", actor.perturbation)
        self.q_target = self.add_target("q_target", actor.q)
        self.add_optimizer("vae", actor.vae.parameters(), config.generator_lr)
        self.add_optimizer("perturbation", actor.perturbation.parameters(), config.actor_lr)
        self.add_optimizer("q", actor.q.parameters(), config.critic_lr)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg, actor = self.cfg, self.actor
        reconstruction, mean, log_std = actor.vae(batch.obs, batch.action, self.generator)
        generative = vae_loss(reconstruction, batch.action, mean, log_std)
        optimise(self.optimizers["vae"], generative)

        k, b = cfg.n_action_samples, batch.obs.shape[0]
        with torch.no_grad():
            rows = batch.next_obs.repeat_interleave(k, 0)
            proposals = self.perturbation_target(rows, actor.vae.sample(rows, self.generator))
            q_next = soft_clipped_double_q(self.q_target(rows, proposals), cfg.clipped_double_q)
            next_value = q_next.view(b, k).max(-1).values
            target = value_target(batch.reward, cfg.gamma, batch.bootstrap, next_value)
        q_data = actor.q(batch.obs, batch.action)
        td = mse_td_loss(q_data, target, batch.mask)
        optimise(self.optimizers["q"], td)

        with torch.no_grad():
            sampled = actor.vae.sample(batch.obs, self.generator)
        perturbed = actor.perturbation(batch.obs, sampled)
        actor_loss = -actor.q.first(batch.obs, perturbed).mean()
        optimise(self.optimizers["perturbation"], actor_loss)
        polyak_update(self.q_target, actor.q, cfg.tau)
        polyak_update(self.perturbation_target, actor.perturbation, cfg.tau)
        return {
            "losses/vae": generative.detach(),
            "losses/td": td.detach(),
            "losses/actor": actor_loss.detach(),
            "q/mean": q_data.detach().mean(),
        }
