"""The losses and targets of BC, CQL and IQL, one small function each, body = formula.

Shapes: B batch, A actions (discrete count or continuous dimension), K sampled actions.
``bootstrap`` is 1 − terminated: a truncated step bootstraps, a terminated one does not.
``mask`` weights rows in a TD loss (0 for rows with no next observation).
"""

from __future__ import annotations

import torch
from torch.nn import functional as F


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Σ mask·x / Σ mask over all elements, ``mask`` broadcast to x (plain mean when None)."""
    if mask is None:
        return x.mean()
    mask = mask.expand_as(x)
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


# ---- targets -----------------------------------------------------------------------------------
def vanilla_q_target(
    reward: torch.Tensor, gamma: float, bootstrap: torch.Tensor, q_next_online: torch.Tensor
) -> torch.Tensor:
    """y = r + γ·(1−d)·max_a′ Q_θ(s′, a′): bootstraps from the network being updated. [B]"""
    return reward + gamma * bootstrap * q_next_online.max(-1).values


def dqn_target(
    reward: torch.Tensor, gamma: float, bootstrap: torch.Tensor, q_next_target: torch.Tensor
) -> torch.Tensor:
    """y = r + γ·(1−d)·max_a′ Q_θ⁻(s′, a′) (Mnih et al. 2015). [B]"""
    return reward + gamma * bootstrap * q_next_target.max(-1).values


def double_dqn_target(
    reward: torch.Tensor,
    gamma: float,
    bootstrap: torch.Tensor,
    q_next_online: torch.Tensor,
    q_next_target: torch.Tensor,
) -> torch.Tensor:
    """y = r + γ·(1−d)·Q_θ⁻(s′, argmax_a′ Q_θ(s′, a′)) (van Hasselt et al. 2016). [B]"""
    best = q_next_online.argmax(-1, keepdim=True)
    return reward + gamma * bootstrap * q_next_target.gather(-1, best).squeeze(-1)


def value_target(
    reward: torch.Tensor, gamma: float, bootstrap: torch.Tensor, next_value: torch.Tensor
) -> torch.Tensor:
    """y = r + γ·(1−d)·V(s′): the IQL and SAC critic target. [B]"""
    return reward + gamma * bootstrap * next_value


# ---- critic losses -----------------------------------------------------------------------------
def huber_td_loss(
    q_taken: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """mean Huber(Q(s,a) − y), δ = 1. [..., B] → scalar"""
    return masked_mean(F.smooth_l1_loss(q_taken, target.detach(), reduction="none"), mask)


def mse_td_loss(
    q_taken: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """mean (Q(s,a) − y)². [..., B] → scalar (summed over ensemble members)."""
    sq = (q_taken - target.detach()).pow(2)
    return masked_mean(sq, mask) * (sq.shape[0] if sq.dim() > 1 else 1)


def discrete_cql_penalty(q_all: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """E_s[logsumexp_a Q(s, a) − Q(s, a_data)] (Kumar et al. 2020, eq. 4, CQL(H)). q_all [B, A]"""
    q_data = q_all.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    return (torch.logsumexp(q_all, dim=-1) - q_data).mean()


def continuous_cql_penalty(
    q_sampled: torch.Tensor, log_density: torch.Tensor, q_data: torch.Tensor
) -> torch.Tensor:
    """E_s[log Σ_k exp(Q(s, a_k) − log μ(a_k|s)) − Q(s, a_data)], per ensemble member.

    The a_k come from a uniform box, π(·|s) and π(·|s′); subtracting their log-density turns the
    logsumexp into an importance-sampled estimate of log ∫ exp Q(s, a) da (CQL(H), Kumar et al.
    2020, App. F). q_sampled [E, B, K], log_density [B, K], q_data [E, B] → [E]
    """
    return (torch.logsumexp(q_sampled - log_density, dim=-1) - q_data).mean(-1)


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """mean |τ − 1(u < 0)|·u², u = target − prediction (IQL, Kostrikov et al. 2022, eq. 5).

    At τ = 0.5 this is half the squared error; its minimiser is the τ-expectile of the target.
    """
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return (weight * diff.pow(2)).mean()


# ---- policy losses -----------------------------------------------------------------------------
def awr_weights(advantage: torch.Tensor, beta: float, cap: float) -> torch.Tensor:
    """w = min(exp(β·A), cap): advantage-weighted extraction weights (IQL eq. 7). [B]"""
    return torch.exp(beta * advantage.detach()).clamp(max=cap)


def weighted_nll(log_prob: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """−mean w·log π(a_data|s): behaviour cloning (w = 1) or advantage-weighted regression."""
    return -(log_prob if weight is None else weight * log_prob).mean()


def sac_actor_loss(q_pi: torch.Tensor, log_prob: torch.Tensor, temperature: torch.Tensor):
    """mean α·log π(a|s) − Q(s, a), a ~ π(·|s) reparameterised (SAC). [B] → scalar"""
    return (temperature.detach() * log_prob - q_pi).mean()


def temperature_loss(
    log_temperature: torch.Tensor, log_prob: torch.Tensor, target_entropy: float
) -> torch.Tensor:
    """−mean log α·(log π + H̄): drives the policy entropy towards H̄ (SAC v2)."""
    return -(log_temperature * (log_prob.detach() + target_entropy)).mean()


def lagrange_loss(
    log_alpha: torch.Tensor, penalty: torch.Tensor, target_gap: float
) -> torch.Tensor:
    """−α·(penalty − τ_gap): raises α while the CQL gap exceeds its target (CQL-Lagrange)."""
    return -(log_alpha.exp() * (penalty.detach() - target_gap)).mean()


# ---- TD3+BC ------------------------------------------------------------------------------------
def smoothed_target_action(
    action: torch.Tensor, noise: torch.Tensor, noise_clip: float
) -> torch.Tensor:
    """clip(π⁻(s′) + clip(ε, −c, c), −1, 1): TD3's target policy smoothing (Fujimoto et al.
    2018), in the normalised action box. [B, A]"""
    return (action + noise.clamp(-noise_clip, noise_clip)).clamp(-1.0, 1.0)


def td3bc_actor_loss(
    q_pi: torch.Tensor, pi_action: torch.Tensor, data_action: torch.Tensor, alpha: float
) -> torch.Tensor:
    """−λ·mean Q(s, π(s)) + mean (π(s) − a)², λ = α / mean|Q(s, π(s))| held constant
    (Fujimoto & Gu 2021, eq. 3): the Q term's scale is normalised away, so α alone sets the
    balance between improving on and staying near the data. q_pi [B], actions [B, A]"""
    lam = alpha / q_pi.abs().mean().detach().clamp(min=1e-8)
    return -lam * q_pi.mean() + (pi_action - data_action).pow(2).mean()


# ---- BCQ ---------------------------------------------------------------------------------------
def bcq_allowed(log_probs: torch.Tensor, threshold: float) -> torch.Tensor:
    """G(a|s)/max_a′ G(a′|s) ≥ threshold: the actions discrete BCQ may take (Fujimoto et al.
    2019b). The most likely action is always allowed. log_probs [..., A] → bool [..., A]"""
    ratio = (log_probs - log_probs.max(-1, keepdim=True).values).exp()
    return ratio >= threshold


def bcq_discrete_target(
    reward: torch.Tensor,
    gamma: float,
    bootstrap: torch.Tensor,
    q_next_online: torch.Tensor,
    q_next_target: torch.Tensor,
    allowed_next: torch.Tensor,
) -> torch.Tensor:
    """y = r + γ·(1−d)·Q_θ⁻(s′, argmax_{a′ allowed} Q_θ(s′, a′)): Double DQN over the allowed
    actions only. [B]"""
    masked = q_next_online.masked_fill(~allowed_next, float("-inf"))
    best = masked.argmax(-1, keepdim=True)
    return reward + gamma * bootstrap * q_next_target.gather(-1, best).squeeze(-1)


def bcq_generator_loss(logits: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """−mean log G(a_data|s) + 0.01·mean logits²: discrete BCQ's behaviour classifier, with the
    original's small penalty on the logits' size. logits [B, A]"""
    nll = F.cross_entropy(logits, action)
    return nll + 1e-2 * logits.pow(2).mean()


def soft_clipped_double_q(q_members: torch.Tensor, lam: float) -> torch.Tensor:
    """λ·min_i Q_i + (1 − λ)·max_i Q_i over the twin critics (continuous BCQ's target, eq. 13).
    q_members [2, ...] → [...]"""
    return lam * q_members.min(0).values + (1.0 - lam) * q_members.max(0).values


def vae_loss(
    reconstruction: torch.Tensor, action: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor
) -> torch.Tensor:
    """mean (â − a)² + ½·KL(N(μ, σ²) ‖ N(0, I)), KL = −½·mean(1 + log σ² − μ² − σ²): the
    conditional VAE of continuous BCQ's logged actions."""
    recon = (reconstruction - action).pow(2).mean()
    kl = -0.5 * (1.0 + 2.0 * log_std - mean.pow(2) - (2.0 * log_std).exp()).mean()
    return recon + 0.5 * kl


# ---- constrained (Lagrangian) training ---------------------------------------------------------
def lagrangian_scores(
    q_reward: torch.Tensor, q_cost: torch.Tensor, multipliers: torch.Tensor
) -> torch.Tensor:
    """Q_r(s, a) − Σ_k μ_k·Q_ck(s, a): the action scores of the CMDP's Lagrangian (seed ch. 18.2).
    q_reward [..., A], q_cost [..., K, A], multipliers [K] → [..., A]"""
    return q_reward - (multipliers[:, None] * q_cost).sum(-2)


def evaluation_target(
    reward: torch.Tensor, gamma: float, bootstrap: torch.Tensor, q_next_at_policy: torch.Tensor
) -> torch.Tensor:
    """y = r + γ·(1−d)·Q⁻(s′, π(s′)) for a reward or a cost vector: the value of the policy
    being trained, not of the best action. reward and q_next_at_policy [B] or [B, K]."""
    keep = bootstrap if reward.dim() == 1 else bootstrap[:, None]
    return reward + gamma * keep * q_next_at_policy


def multiplier_step(
    multipliers: torch.Tensor, estimate: torch.Tensor, limit: torch.Tensor, lr: float
) -> torch.Tensor:
    """μ ← max(0, μ + η·(Ĵ_c − d)): projected dual ascent. A constraint estimated above its
    limit raises its price; one below it lowers the price towards 0. [K]"""
    return (multipliers + lr * (estimate - limit)).clamp(min=0.0)
