"""The losses of SFT, the Bradley–Terry reward model, DPO, PPO and GRPO, one small function each.

Shapes: B pairs (or sequences), T tokens. Log-probs are summed over completion tokens.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch.nn import functional as F

from models.offline.losses import masked_mean


def sft_loss(token_logps: torch.Tensor, completion_mask: torch.Tensor) -> torch.Tensor:
    """−Σ_{b,t} m_bt·log π(y_t | x, y_<t) / Σ m: next-token NLL over completion tokens only
    (prompt and padding masked out), averaged per token of the batch. [B, T] → scalar"""
    return -masked_mean(token_logps, completion_mask.float())


def bradley_terry_probability(r_a: torch.Tensor, r_b: torch.Tensor) -> torch.Tensor:
    """P(a ≻ b) = σ(r_a − r_b) (Bradley & Terry 1952); unchanged by adding a constant to every
    score, the gauge freedom the reward model's standardisation fixes. [B]"""
    return torch.sigmoid(r_a - r_b)


def bradley_terry_loss(
    r_chosen: torch.Tensor,
    r_rejected: torch.Tensor,
    margin: torch.Tensor | None = None,
    center_coef: float = 0.0,
) -> torch.Tensor:
    """mean −log σ(r_c − r_r − m) + c·mean (r_c + r_r)²: the BT negative log-likelihood of the
    labels, with an optional stated margin m (Touvron et al. 2023, eq. 2) and a centring term
    that pins the free offset of the scores (Eisenstein et al. 2023; TRL
    ``center_rewards_coefficient``). [B] → scalar"""
    delta = r_chosen - r_rejected - (0.0 if margin is None else margin)
    loss = -F.logsigmoid(delta).mean()
    if center_coef:
        loss = loss + center_coef * (r_chosen + r_rejected).pow(2).mean()
    return loss


def dpo_logits(
    policy_chosen: torch.Tensor,
    policy_rejected: torch.Tensor,
    reference_chosen: torch.Tensor,
    reference_rejected: torch.Tensor,
) -> torch.Tensor:
    """Δ = (log πθ(y_w|x) − log πref(y_w|x)) − (log πθ(y_l|x) − log πref(y_l|x)). [B]"""
    return (policy_chosen - reference_chosen) - (policy_rejected - reference_rejected)


def dpo_loss(
    policy_chosen: torch.Tensor,
    policy_rejected: torch.Tensor,
    reference_chosen: torch.Tensor,
    reference_rejected: torch.Tensor,
    beta: float,
    kind: str = "sigmoid",
    label_smoothing: float = 0.0,
) -> torch.Tensor:
    """Per-pair preference-optimisation loss on Δ (``dpo_logits``). [B] → [B]

    - sigmoid: −(1−ε)·log σ(β·Δ) − ε·log σ(−β·Δ) (DPO, Rafailov et al. 2023, eq. 7; ε > 0 is
      conservative DPO for labels flipped with probability ε);
    - ipo: (Δ − 1/(2β))² (Azar et al. 2023, eq. 17);
    - hinge: max(0, 1 − β·Δ) (SLiC-HF, Zhao et al. 2023).
    """
    delta = dpo_logits(policy_chosen, policy_rejected, reference_chosen, reference_rejected)
    if kind == "sigmoid":
        return -(1 - label_smoothing) * F.logsigmoid(beta * delta) - label_smoothing * (
            F.logsigmoid(-beta * delta)
        )
    if kind == "ipo":
        return (delta - 1 / (2 * beta)).pow(2)
    if kind == "hinge":
        return torch.relu(1 - beta * delta)
    raise ValueError(f"unknown DPO loss {kind!r}; choose sigmoid, ipo or hinge")


def implicit_reward(policy_logps: torch.Tensor, reference_logps: torch.Tensor, beta: float):
    """r̂(x, y) = β·(log πθ(y|x) − log πref(y|x)): DPO's implicit reward (TRL
    ``rewards/chosen``, ``rewards/rejected``). [B]"""
    return beta * (policy_logps - reference_logps)


def rpo_nll(chosen_logps: torch.Tensor, chosen_tokens: torch.Tensor) -> torch.Tensor:
    """−Σ_b log πθ(y_w,b|x_b) / Σ_b |y_w,b|: the token-mean NLL of the chosen completions that
    RPO adds to DPO (Pang et al. 2024, eq. 3; TRL ``rpo_alpha``) so that raising the margin
    cannot be done by lowering the chosen likelihood too. [B], [B] → scalar"""
    return -chosen_logps.sum() / chosen_tokens.sum().clamp(min=1.0)


# ---- policy-gradient RL (PPO, GRPO) -----------------------------------------------------------
def clipped_surrogate(
    logps: torch.Tensor,
    old_logps: torch.Tensor,
    advantages: torch.Tensor,
    epsilon_low: float,
    epsilon_high: float | None = None,
) -> torch.Tensor:
    """min(ρ·Â, clip(ρ, 1 − ε_low, 1 + ε_high)·Â) with ρ = exp(log πθ − log π_old): PPO's
    clipped objective per token, to be maximised (Schulman et al. 2017, eq. 7; separate ε_high
    is DAPO's clip-higher). Where the clip binds, the objective is flat in θ. [B, T] → [B, T]"""
    ratio = torch.exp(logps - old_logps)
    high = epsilon_low if epsilon_high is None else epsilon_high
    return torch.minimum(ratio * advantages, ratio.clamp(1 - epsilon_low, 1 + high) * advantages)


def clipped_value_loss(
    values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor, epsilon: float
) -> torch.Tensor:
    """½·max((V − R)², (V_old + clip(V − V_old, −ε, ε) − R)²): PPO's clipped value loss
    (OpenAI baselines ppo2; TRL ``cliprange_value``). [B, T] → [B, T]"""
    clipped = old_values + (values - old_values).clamp(-epsilon, epsilon)
    return 0.5 * torch.maximum((values - returns).pow(2), (clipped - returns).pow(2))


def generalized_advantages(
    rewards: torch.Tensor, values: torch.Tensor, mask: torch.Tensor, gamma: float, lam: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE (Schulman et al. 2016, eq. 16): δ_t = r_t + γ·V_{t+1} − V_t with V = 0 after the last
    real token, Â_t = Σ_l (γλ)^l·δ_{t+l}; returns R_t = Â_t + V_t. λ = 0 gives δ_t, λ = 1 gives
    G_t − V_t. Positions outside ``mask`` are 0. [B, T] each → ([B, T], [B, T])"""
    m = mask.to(rewards.dtype)
    values = values * m
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[:, 0])
    for t in reversed(range(rewards.shape[1])):
        next_value = values[:, t + 1] if t + 1 < rewards.shape[1] else torch.zeros_like(running)
        delta = rewards[:, t] + gamma * next_value - values[:, t]
        running = (delta + gamma * lam * running) * m[:, t]
        advantages[:, t] = running
    return advantages, (advantages + values) * m


def whiten(
    values: torch.Tensor,
    mask: torch.Tensor,
    shift_mean: bool = True,
    total: Callable[[torch.Tensor], torch.Tensor] = torch.sum,
) -> torch.Tensor:
    """(x − mean)/std over the masked entries (TRL ``masked_whiten``; unbiased variance),
    0 outside the mask. ``total`` reduces a tensor to its sum; data-parallel workers pass one
    that also sums over the workers, so the statistics are the whole batch's. [B, T] → [B, T]"""
    m = mask.to(values.dtype)
    n = total(m).clamp(min=1.0)
    mean = total(values * m) / n
    var = total((values - mean).pow(2) * m) / (n - 1).clamp(min=1.0)
    out = (values - mean) * torch.rsqrt(var + 1e-8)
    return (out if shift_mean else out + mean) * m


def group_advantages(
    rewards: torch.Tensor, group_size: int, scaling: str = "group", eps: float = 1e-4
) -> torch.Tensor:
    """GRPO's Â_i = (r_i − mean(r_group))/(std(r_group) + ε) for K = ``group_size`` consecutive
    completions of one prompt (Shao et al. 2024, §4.1.2); ``scaling`` "batch" divides by the
    batch's std instead (Liu et al. 2025 discuss the bias of per-group scaling), "none" not at
    all. NaN rewards (no reward function applied) are left out of the group's statistics and
    get Â = 0; a group of equal rewards gets Â = 0 (no signal, no NaN). [N] → [N]"""
    grouped = rewards.reshape(-1, group_size)
    valid = ~torch.isnan(grouped)
    r = torch.where(valid, grouped, 0.0)
    count = valid.sum(1, keepdim=True)
    mean = r.sum(1, keepdim=True) / count.clamp(min=1)
    centred = torch.where(valid, grouped - mean, 0.0)
    if scaling == "group":
        var = centred.pow(2).sum(1, keepdim=True) / (count - 1).clamp(min=1)
        centred = centred / (var.sqrt() + eps)
    elif scaling == "batch":
        flat = rewards[~torch.isnan(rewards)]
        centred = centred / ((flat.std() if flat.numel() > 1 else flat.new_tensor(0.0)) + eps)
    elif scaling != "none":
        raise ValueError(f"unknown reward scaling {scaling!r}; choose group, batch or none")
    return centred.reshape(-1)


def kl_k1(logps: torch.Tensor, ref_logps: torch.Tensor) -> torch.Tensor:
    """k1 = log π(y) − log πref(y) for y ~ π: unbiased for KL(π‖πref), can be negative
    (Schulman 2020, "Approximating KL divergence"). Elementwise."""
    return logps - ref_logps


def kl_k3(logps: torch.Tensor, ref_logps: torch.Tensor) -> torch.Tensor:
    """k3 = exp(log πref − log π) − (log πref − log π) − 1 for y ~ π: unbiased for KL(π‖πref)
    and ≥ 0 (Schulman 2020; GRPO's KL term). Elementwise."""
    log_ratio = ref_logps - logps
    return torch.exp(log_ratio) - log_ratio - 1


def aggregate_token_loss(
    per_token: torch.Tensor, mask: torch.Tensor, how: str, max_tokens: int | None = None
) -> torch.Tensor:
    """Reduce a per-token loss to a scalar: ``sequence_mean`` = mean_i (Σ_t ℓ_it m_it / |y_i|)
    (GRPO paper), ``token_mean`` = Σ ℓ·m / Σ m over the batch (TRL bnpo/DAPO), or
    ``constant_length`` = Σ ℓ·m / (N·max_tokens) (Dr. GRPO, Liu et al. 2025). [N, T] → scalar"""
    m = mask.to(per_token.dtype)
    if how == "sequence_mean":
        return ((per_token * m).sum(1) / m.sum(1).clamp(min=1.0)).mean()
    if how == "token_mean":
        return (per_token * m).sum() / m.sum().clamp(min=1.0)
    if how == "constant_length":
        if not max_tokens:
            raise ValueError("constant_length aggregation needs max_tokens")
        return (per_token * m).sum() / (per_token.shape[0] * max_tokens)
    raise ValueError(
        f"unknown loss aggregation {how!r}; choose sequence_mean, token_mean or constant_length"
    )
