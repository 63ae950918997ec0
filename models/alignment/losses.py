"""The losses of SFT, the Bradley–Terry reward model and DPO, one small function each.

Shapes: B pairs (or sequences), T tokens. Log-probs are summed over completion tokens.
"""

from __future__ import annotations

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
