"""Conservative Q-learning (Kumar et al. 2020).

Discrete: Double-DQN Huber TD loss + α·E_s[logsumexp_a Q(s,a) − Q(s,a_data)]; the policy is
greedy in Q. With constraints (a CMDP), greedy in the Lagrangian Q_r − Σ μ_k Q_ck instead, the
multipliers set by dual ascent. Continuous: CQL(H) on a SAC backbone with twin critics, the
logsumexp estimated by importance sampling over uniform, π(·|s) and π(·|s′) actions, α fixed
or tuned by a Lagrangian towards a target gap.
"""

from __future__ import annotations

import math

import torch

from models.offline.base import OfflineAlgorithm, optimise, polyak_update
from models.offline.config import CQLConfig
from models.offline.data import ActionSpace
from models.offline.losses import (
    continuous_cql_penalty,
    discrete_cql_penalty,
    double_dqn_target,
    evaluation_target,
    huber_td_loss,
    lagrange_loss,
    lagrangian_scores,
    mse_td_loss,
    multiplier_step,
    sac_actor_loss,
    temperature_loss,
    value_target,
)
from models.offline.networks import ContinuousQ, DiscreteQ, LagrangianQ, SquashedGaussianPolicy
from models.offline.replay import Batch

LOG_ALPHA_MAX = math.log(1e6)


class DiscreteCQL(OfflineAlgorithm):
    """The exported greedy policy reads a Polyak average of the online network: the target
    network (the last ~1/τ iterates), or with ``export_tau`` a slower average of its own, whose
    argmax flips less between neighbouring steps than the online network's. In
    ``bench/offline_quality.py --datasets sim`` (3 seeds, 5,000 steps) exporting the target
    network took the last step from 88.7% to 90.1% of the way from the behaviour mixture to the
    optimum, and the snapshot selected by OPE from 88.0% to 89.2%."""

    name = "cql"
    policy_module = "q"
    policy_source = "q_target"

    def __init__(
        self, obs_dim: int, space: ActionSpace, config: CQLConfig, generator: torch.Generator
    ) -> None:
        super().__init__(obs_dim, space, generator)
        self.cfg = config
        self.alpha = config.resolved_alpha(discrete=True)
        self.q = self.add_module("q", DiscreteQ(obs_dim, space.n, tuple(config.hidden_sizes)))
        self.q_target = self.add_target("q_target", self.q)
        self.q_export = None
        if config.export_tau is not None:
            self.q_export = self.add_target("q_export", self.q)
            self.policy_source = "q_export"
        self.add_optimizer("q", self.q.parameters(), config.critic_lr)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        with torch.no_grad():
            target = double_dqn_target(
                batch.reward,
                cfg.gamma,
                batch.bootstrap,
                self.q(batch.next_obs)[0],
                self.q_target(batch.next_obs)[0],
            )
        q_all = self.q(batch.obs)[0]
        q_taken = q_all.gather(-1, batch.action.unsqueeze(-1)).squeeze(-1)
        td = huber_td_loss(q_taken, target, batch.mask)
        penalty = discrete_cql_penalty(q_all, batch.action)
        optimise(self.optimizers["q"], td + self.alpha * penalty)
        polyak_update(self.q_target, self.q, cfg.tau)
        if self.q_export is not None:
            polyak_update(self.q_export, self.q, cfg.export_tau)
        return {
            "losses/td": td.detach(),
            "losses/cql_penalty": penalty.detach(),
            "q/mean": q_taken.detach().mean(),
        }


class ContinuousCQL(OfflineAlgorithm):
    name = "cql"
    policy_module = "actor"

    def __init__(
        self, obs_dim: int, space: ActionSpace, config: CQLConfig, generator: torch.Generator
    ) -> None:
        super().__init__(obs_dim, space, generator)
        self.cfg = config
        hidden = tuple(config.hidden_sizes)
        self.actor = self.add_module("actor", SquashedGaussianPolicy(obs_dim, space.dim, hidden))
        self.q = self.add_module("q", ContinuousQ(obs_dim, space.dim, hidden, members=2))
        self.q_target = self.add_target("q_target", self.q)
        self.log_temperature = torch.nn.Parameter(
            torch.tensor(math.log(config.initial_temperature))
        )
        self.log_alpha = torch.nn.Parameter(torch.tensor(math.log(config.resolved_alpha(False))))
        self.add_module(
            "scalars",
            torch.nn.ParameterDict(
                {"log_temperature": self.log_temperature, "log_alpha": self.log_alpha}
            ),
        )
        self.target_entropy = (
            -float(space.dim) if config.target_entropy is None else config.target_entropy
        )
        self.add_optimizer("actor", self.actor.parameters(), config.actor_lr)
        self.add_optimizer("q", self.q.parameters(), config.critic_lr)
        self.add_optimizer("temperature", [self.log_temperature], config.temperature_lr)
        if config.lagrangian:
            self.add_optimizer("alpha", [self.log_alpha], config.alpha_lr)

    def _sampled_q(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """Q(s, a_k) [E, B, 3K] and log μ(a_k|s) [B, 3K] for a_k uniform, ~π(·|s), ~π(·|s′)."""
        k, (b, a_dim) = self.cfg.n_action_samples, batch.action.shape
        uniform = torch.rand((b, k, a_dim), generator=self.generator) * 2.0 - 1.0
        log_uniform = torch.full((b, k), -a_dim * math.log(2.0))
        with torch.no_grad():
            a_pi, logp_pi = self.actor.rsample(batch.obs, self.generator, n=k)
            a_next, logp_next = self.actor.rsample(batch.next_obs, self.generator, n=k)
        obs = batch.obs.repeat_interleave(k, 0)
        q = [self.q(obs, a.reshape(b * k, a_dim)).view(-1, b, k) for a in (uniform, a_pi, a_next)]
        return torch.cat(q, -1), torch.cat([log_uniform, logp_pi, logp_next], -1)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        temperature = self.log_temperature.exp()
        with torch.no_grad():
            a_next, logp_next = self.actor.rsample(batch.next_obs, self.generator)
            soft_next = self.q_target(batch.next_obs, a_next).min(0).values
            soft_next = soft_next - temperature * logp_next
            target = value_target(batch.reward, cfg.gamma, batch.bootstrap, soft_next)
        q_data = self.q(batch.obs, batch.action)
        td = mse_td_loss(q_data, target, batch.mask)
        q_sampled, log_density = self._sampled_q(batch)
        penalty = continuous_cql_penalty(q_sampled, log_density, q_data)  # [E]
        alpha = self.log_alpha.detach().clamp(max=LOG_ALPHA_MAX).exp()
        gap = cfg.target_gap if cfg.lagrangian else 0.0
        optimise(self.optimizers["q"], td + (alpha * (penalty - gap)).sum())
        if cfg.lagrangian:
            optimise(self.optimizers["alpha"], lagrange_loss(self.log_alpha, penalty, gap))

        action, log_prob = self.actor.rsample(batch.obs, self.generator)
        q_pi = self.q(batch.obs, action).min(0).values
        actor = sac_actor_loss(q_pi, log_prob, temperature)
        optimise(self.optimizers["actor"], actor)
        temp = temperature_loss(self.log_temperature, log_prob, self.target_entropy)
        optimise(self.optimizers["temperature"], temp)
        polyak_update(self.q_target, self.q, cfg.tau)
        return {
            "losses/td": td.detach(),
            "losses/cql_penalty": penalty.detach().mean(),
            "losses/actor": actor.detach(),
            "losses/temperature": temp.detach(),
            "q/mean": q_data.detach().mean(),
            "temperature": temperature.detach(),
            "cql/alpha": alpha,
            "entropy": -log_prob.detach().mean(),
        }


class ConstrainedDiscreteCQL(OfflineAlgorithm):
    """Discrete CQL in a constrained MDP (the seed's ch. 18.2): maximise J_r(π) subject to
    J_ck(π) ≤ d_k for chosen reward components, through the Lagrangian max_π min_μ≥0
    J_r − Σ μ_k (J_ck − d_k).

    Q_r and each Q_ck are trained on the greedy policy of the Lagrangian scores Q_r − Σ μ_k Q_ck
    (its action at s′ chosen by the online networks, valued by the targets, as in Double DQN),
    with CQL's penalty on Q_r only. The cost critics are plain policy evaluation on a squared
    loss: their value at the first steps is the constraint's estimate, which must be a mean. On
    the simulator's tool errors (rare: 0.04 per session) a CQL penalty on them read −0.037 per
    session and a Huber loss 0.002 (its minimiser is nearer the median, 0), against the
    policy's true 0.0575, so the constraint never engaged. After each step the
    multipliers take a projected dual-ascent step on Ĵ_ck − d_k, Ĵ_ck = the cost critic's
    value of the policy at the batch's first steps of sessions, an off-policy estimate on the
    training data. Costs arrive divided by the logs' own mean per session (``cost_scale``), so
    one ``multiplier_lr`` suits components of any size; the recorded estimates are in the
    components' own units."""

    name = "cql"
    policy_module = "lagrangian_q"
    policy_source = "q_target"

    def __init__(
        self,
        obs_dim: int,
        space: ActionSpace,
        config: CQLConfig,
        generator: torch.Generator,
        limits: torch.Tensor,
        cost_scale: torch.Tensor,
    ) -> None:
        super().__init__(obs_dim, space, generator)
        self.cfg = config
        self.alpha = config.resolved_alpha(discrete=True)
        self.names = list(config.constraints)
        self.limits, self.cost_scale = limits, cost_scale  # normalised limits; logs' means
        hidden = tuple(config.hidden_sizes)
        self.q = self.add_module("q", LagrangianQ(obs_dim, space.n, hidden, len(self.names)))
        self.q_target = self.add_target("q_target", self.q)
        self.add_optimizer("q", self.q.parameters(), config.critic_lr)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg, mu = self.cfg, self.q.multipliers
        with torch.no_grad():
            best = lagrangian_scores(*self.q.values(batch.next_obs), mu).argmax(-1)
            r_next, c_next = self.q_target.values(batch.next_obs)
            y_r = evaluation_target(
                batch.reward, cfg.gamma, batch.bootstrap, r_next.gather(-1, best[:, None])[:, 0]
            )
            c_at_best = c_next.gather(-1, best[:, None, None].expand(-1, c_next.shape[1], 1))
            y_c = evaluation_target(batch.cost, cfg.gamma, batch.bootstrap, c_at_best[..., 0])
        q_r, q_c = self.q.values(batch.obs)
        action = batch.action[:, None]
        td_r = huber_td_loss(q_r.gather(-1, action)[:, 0], y_r, batch.mask)
        q_c_taken = q_c.gather(-1, action[:, None].expand(-1, q_c.shape[1], 1))[..., 0]
        td_c = mse_td_loss(q_c_taken.T, y_c.T, batch.mask)  # summed over the costs
        penalty = discrete_cql_penalty(q_r, batch.action)
        optimise(self.optimizers["q"], td_r + td_c + self.alpha * penalty)

        with torch.no_grad():
            first = batch.first > 0
            estimate = self._cost_estimate(q_r[first], q_c[first])
            self.q.multipliers.copy_(multiplier_step(mu, estimate, self.limits, cfg.multiplier_lr))
        polyak_update(self.q_target, self.q, cfg.tau)
        self.q_target.multipliers.copy_(self.q.multipliers)
        metrics = {
            "losses/td": td_r.detach(),
            "losses/cost_td": td_c.detach(),
            "losses/cql_penalty": penalty.detach(),
            "q/mean": q_r.detach().gather(-1, action)[:, 0].mean(),
        }
        for k, name in enumerate(self.names):
            metrics[f"constraint/{name}/estimate"] = estimate[k] * self.cost_scale[k]
            metrics[f"constraint/{name}/limit"] = self.limits[k] * self.cost_scale[k]
            metrics[f"constraint/{name}/multiplier"] = self.q.multipliers[k].clone()
        return metrics

    def _cost_estimate(self, q_r: torch.Tensor, q_c: torch.Tensor) -> torch.Tensor:
        """Ĵ_ck: mean over first steps of Q_ck(s, π(s)), π greedy in the Lagrangian [K]
        (the current multipliers; the limits themselves when the batch has no first step)."""
        if q_r.shape[0] == 0:
            return self.limits.clone()
        best = lagrangian_scores(q_r, q_c, self.q.multipliers).argmax(-1)
        at_best = q_c.gather(-1, best[:, None, None].expand(-1, q_c.shape[1], 1))[..., 0]
        return at_best.mean(0)
