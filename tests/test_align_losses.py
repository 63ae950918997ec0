"""The alignment losses against closed forms and hand-worked numbers (no transformer needed).

Bradley–Terry probabilities and loss, the margin and centring terms, the DPO family, the SFT
token mean, and DPO's optimum on a one-step "language" of four completions, where the answer
π* ∝ π_ref·exp(r/β) is known exactly.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models.alignment.losses import (
    bradley_terry_loss,
    bradley_terry_probability,
    dpo_logits,
    dpo_loss,
    implicit_reward,
    sft_loss,
)


def t(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def softplus(x: float) -> float:
    """log(1 + eˣ) = −log σ(−x)."""
    return math.log1p(math.exp(x))


# ---- Bradley–Terry ---------------------------------------------------------------------------
R_A, R_B, R_C = 2.0, 1.0, -0.5


def test_bradley_terry_seed_example_probabilities():
    """r = (2, 1, −0.5): P(A≻B) = σ(1) ≈ 0.731, P(A≻C) = σ(2.5) ≈ 0.924, P(B≻C) = σ(1.5) ≈ 0.818."""
    p = bradley_terry_probability(t(R_A, R_A, R_B), t(R_B, R_C, R_C))
    assert p.tolist() == pytest.approx([0.7311, 0.9241, 0.8176], abs=1e-4)
    # and the closed form itself, to machine precision
    expected = [1 / (1 + math.exp(-d)) for d in (1.0, 2.5, 1.5)]
    assert p.tolist() == pytest.approx(expected, rel=1e-12)
    # P(b ≻ a) = 1 − P(a ≻ b)
    reverse = bradley_terry_probability(t(R_B, R_C, R_C), t(R_A, R_A, R_B))
    assert (p + reverse).tolist() == pytest.approx([1.0, 1.0, 1.0], abs=1e-12)


def test_upset_loss_and_its_gradient():
    """B chosen over A is an upset: loss = −log σ(1 − 2) = log(1 + e) ≈ 1.313, and its gradient
    pushes r_A down by σ(r_A − r_B) ≈ 0.731 and r_B up by the same amount."""
    r_a = torch.tensor([R_A], dtype=torch.float64, requires_grad=True)
    r_b = torch.tensor([R_B], dtype=torch.float64, requires_grad=True)
    loss = bradley_terry_loss(r_b, r_a)  # chosen = B, rejected = A
    assert loss.item() == pytest.approx(1.3133, abs=1e-4)
    assert loss.item() == pytest.approx(softplus(1.0), rel=1e-12)
    loss.backward()
    sigma = 1 / (1 + math.exp(-1.0))
    assert r_a.grad.item() == pytest.approx(+sigma, rel=1e-12)  # ≈ +0.731
    assert r_b.grad.item() == pytest.approx(-sigma, rel=1e-12)  # ≈ −0.731
    assert r_a.grad.item() == pytest.approx(0.731, abs=1e-3)


def test_adding_a_constant_to_every_score_changes_nothing():
    """BT depends on differences only: r + 10 gives the same probabilities and loss."""
    chosen, rejected = t(R_A, R_A, R_B, R_B), t(R_B, R_C, R_C, R_A)
    p0 = bradley_terry_probability(chosen, rejected)
    p1 = bradley_terry_probability(chosen + 10, rejected + 10)
    assert torch.allclose(p0, p1, atol=1e-12)
    l0, l1 = bradley_terry_loss(chosen, rejected), bradley_terry_loss(chosen + 10, rejected + 10)
    assert l1.item() == pytest.approx(l0.item(), abs=1e-12)
    # the batch loss is the mean of the per-pair −log σ(Δ)
    deltas = [1.0, 2.5, 1.5, -1.0]
    assert l0.item() == pytest.approx(np.mean([softplus(-d) for d in deltas]), rel=1e-12)


def test_margin_is_subtracted_inside_the_sigmoid():
    """With margin m the loss is −log σ(Δ − m): Δ = 1, m = 0.5 gives log(1 + e^{−0.5})."""
    loss = bradley_terry_loss(t(R_A), t(R_B), margin=t(0.5))
    assert loss.item() == pytest.approx(softplus(-0.5), rel=1e-12)
    deltas, margins = [1.0, 2.5, -1.0], [0.5, 3.0, 0.0]
    loss = bradley_terry_loss(t(R_A, R_A, R_B), t(R_B, R_C, R_A), margin=t(*margins))
    expected = np.mean([softplus(-(d - m)) for d, m in zip(deltas, margins, strict=True)])
    assert loss.item() == pytest.approx(expected, rel=1e-12)
    # a margin larger than the gap makes a correctly ordered pair cost more than log 2
    assert bradley_terry_loss(t(1.0), t(0.0), margin=t(2.0)).item() > math.log(2)


def test_centring_term_adds_exactly_c_times_mean_squared_sum():
    """center_coef c adds c·mean((r_c + r_r)²): here sums (3, 1.5, 0.5) → c·(9 + 2.25 + 0.25)/3;
    it is the one term that does see a shift of the scores."""
    chosen, rejected = t(R_A, R_A, R_B), t(R_B, R_C, R_C)
    plain = bradley_terry_loss(chosen, rejected)
    centred = bradley_terry_loss(chosen, rejected, center_coef=0.01)
    assert (centred - plain).item() == pytest.approx(0.01 * (9 + 2.25 + 0.25) / 3, rel=1e-12)
    shifted = bradley_terry_loss(chosen + 10, rejected + 10, center_coef=0.01)
    assert shifted.item() > centred.item() + 1.0
    # gradient at r_c = r_r = 1: −σ(0) = −0.5 from BT plus d/dr_c c·(r_c + r_r)² = 2c·2 = 2
    r_c = torch.tensor([1.0], dtype=torch.float64, requires_grad=True)
    bradley_terry_loss(r_c, t(1.0), center_coef=0.5).backward()
    assert r_c.grad.item() == pytest.approx(-0.5 + 2.0, abs=1e-12)


# ---- DPO -------------------------------------------------------------------------------------
# policy chosen −10, rejected −12; reference −11, −11: Δ = (−10 + 11) − (−12 + 11) = 2
PC, PR, RC, RR = t(-10.0), t(-12.0), t(-11.0), t(-11.0)


def test_dpo_sigmoid_hand_example():
    """β = 0.1, Δ = 2: loss = −log σ(0.2) = log(1 + e^{−0.2}) ≈ 0.5981."""
    assert dpo_logits(PC, PR, RC, RR).item() == pytest.approx(2.0, abs=1e-12)
    loss = dpo_loss(PC, PR, RC, RR, beta=0.1, kind="sigmoid")
    assert loss.item() == pytest.approx(math.log1p(math.exp(-0.2)), rel=1e-12)
    assert loss.item() == pytest.approx(0.5981, abs=1e-4)
    # the policy equal to the reference (Δ = 0) costs log 2 whatever β
    assert dpo_loss(RC, RR, RC, RR, beta=3.0).item() == pytest.approx(math.log(2), rel=1e-12)


def test_dpo_is_per_pair_and_only_sees_the_log_ratio_difference():
    """Shapes [B] → [B]; adding the same constant to both policy log-probs changes nothing."""
    pc, pr, rc, rr = t(-10.0, -3.0), t(-12.0, -1.0), t(-11.0, -2.0), t(-11.0, -2.0)
    loss = dpo_loss(pc, pr, rc, rr, beta=0.5)
    assert loss.shape == (2,)
    # second pair: Δ = (−3 + 2) − (−1 + 2) = −2 → log(1 + e^{1})
    assert loss.tolist() == pytest.approx([softplus(-1.0), softplus(1.0)], rel=1e-12)
    assert torch.allclose(dpo_loss(pc + 5, pr + 5, rc, rr, beta=0.5), loss, atol=1e-12)


def test_implicit_reward_is_beta_times_log_ratio():
    """r̂ = β·(log πθ − log πref): chosen 0.1·(−10 + 11) = 0.1, rejected 0.1·(−12 + 11) = −0.1;
    their difference is β·Δ, the argument of the sigmoid."""
    chosen, rejected = implicit_reward(PC, RC, 0.1), implicit_reward(PR, RR, 0.1)
    assert chosen.item() == pytest.approx(0.1, abs=1e-12)
    assert rejected.item() == pytest.approx(-0.1, abs=1e-12)
    assert (chosen - rejected).item() == pytest.approx(0.1 * 2.0, abs=1e-12)


def test_ipo_is_squared_distance_to_one_over_two_beta():
    """IPO: (Δ − 1/(2β))² = (2 − 5)² = 9 at β = 0.1; zero (and flat) at Δ = 5."""
    assert dpo_loss(PC, PR, RC, RR, beta=0.1, kind="ipo").item() == pytest.approx(9.0, rel=1e-12)
    pc = torch.tensor([-7.0], dtype=torch.float64, requires_grad=True)  # Δ = 4 + 1 = 5
    loss = dpo_loss(pc, PR, RC, RR, beta=0.1, kind="ipo")
    loss.backward()
    assert loss.item() == pytest.approx(0.0, abs=1e-12)
    assert pc.grad.item() == pytest.approx(0.0, abs=1e-12)
    # unlike the sigmoid, IPO penalises overshooting: Δ = 8 costs (8 − 5)² = 9 again
    assert dpo_loss(t(-4.0), PR, RC, RR, 0.1, "ipo").item() == pytest.approx(9.0, rel=1e-12)


def test_hinge_is_max_zero_one_minus_beta_delta():
    """SLiC hinge: max(0, 1 − βΔ) = 0.8 at βΔ = 0.2, and 0 once βΔ ≥ 1 (Δ = 20 → 1 − 2 < 0)."""
    assert dpo_loss(PC, PR, RC, RR, 0.1, "hinge").item() == pytest.approx(0.8, rel=1e-12)
    assert dpo_loss(t(8.0), PR, RC, RR, 0.1, "hinge").item() == 0.0  # Δ = 19 + 1 = 20
    # a wrong-way pair costs more than 1: Δ = −2 → 1.2
    assert dpo_loss(PR, PC, RR, RC, 0.1, "hinge").item() == pytest.approx(1.2, rel=1e-12)


def test_label_smoothing_is_the_conservative_dpo_mixture():
    """ε = 0.2: −0.8·log σ(0.2) − 0.2·log σ(−0.2) = 0.8·0.598139 + 0.2·0.798139 = 0.638139
    (= log(1 + e^{−0.2}) + ε·βΔ, since softplus(x) − softplus(−x) = x)."""
    loss = dpo_loss(PC, PR, RC, RR, beta=0.1, kind="sigmoid", label_smoothing=0.2)
    expected = 0.8 * softplus(-0.2) + 0.2 * softplus(0.2)
    assert loss.item() == pytest.approx(expected, rel=1e-12)
    assert loss.item() == pytest.approx(0.638139, abs=1e-6)
    assert loss.item() == pytest.approx(softplus(-0.2) + 0.2 * 0.2, rel=1e-12)
    # ε = 0.5 would make the loss symmetric in the labels (hence the config's ε < 0.5)
    half = dpo_loss(PC, PR, RC, RR, 0.1, "sigmoid", 0.5)
    swapped = dpo_loss(PR, PC, RR, RC, 0.1, "sigmoid", 0.5)
    assert half.item() == pytest.approx(swapped.item(), rel=1e-12)


def test_unknown_dpo_kind_raises_value_error():
    """A typo in the loss name is an error that lists the valid names, not a silent default."""
    with pytest.raises(ValueError, match="sigmoid, ipo or hinge"):
        dpo_loss(PC, PR, RC, RR, beta=0.1, kind="kto")


# ---- SFT -------------------------------------------------------------------------------------
def test_sft_loss_is_the_token_mean_over_masked_positions():
    """log-probs [[−1, −2, −3], [−4, −5, −6]] with prompt/padding masked out of the first row's
    first token and the second row's last two: (2 + 3 + 4) / 3 = 3."""
    logps = t(-1, -2, -3, -4, -5, -6).reshape(2, 3)
    mask = torch.tensor([[False, True, True], [True, False, False]])
    assert sft_loss(logps, mask).item() == pytest.approx(3.0, rel=1e-12)
    # a masked position's value is irrelevant, however extreme
    assert sft_loss(logps.masked_fill(~mask, -1e6), mask).item() == pytest.approx(3.0, rel=1e-12)


# ---- DPO on an enumerable one-step language --------------------------------------------------
# Four completions y ∈ {0, 1, 2, 3} of one prompt, a non-uniform reference and known rewards.
PI_REF = np.array([0.4, 0.3, 0.2, 0.1])
REWARD = np.array([1.0, 0.5, 0.0, -0.5])
BETA = 0.5


def kl_optimum() -> np.ndarray:
    """π* = argmax E_π[r] − β·KL(π‖π_ref) = π_ref·exp(r/β) / Z (Rafailov et al. 2023, eq. 4)."""
    p = PI_REF * np.exp(REWARD / BETA)
    return p / p.sum()


def fit_free_policy(chosen, rejected, weights) -> np.ndarray:
    """π = softmax θ minimising the weighted mean DPO (sigmoid) loss, by full-batch L-BFGS."""
    log_ref = torch.log(torch.tensor(PI_REF))
    theta = log_ref.clone().requires_grad_(True)  # start at the reference, as DPO does
    c, r = torch.as_tensor(chosen), torch.as_tensor(rejected)
    w = torch.as_tensor(weights, dtype=torch.float64)
    opt = torch.optim.LBFGS(
        [theta],
        lr=1.0,
        max_iter=500,
        tolerance_grad=1e-12,
        tolerance_change=1e-15,
        line_search_fn="strong_wolfe",
    )

    def closure():
        opt.zero_grad()
        logp = torch.log_softmax(theta, 0)
        losses = dpo_loss(logp[c], logp[r], log_ref[c], log_ref[r], beta=BETA)
        loss = (w * losses).sum() / w.sum()
        loss.backward()
        return loss

    for _ in range(3):
        opt.step(closure)
    assert theta.grad.abs().max().item() < 1e-7, "L-BFGS did not converge"
    return torch.softmax(theta, 0).detach().numpy()


def total_variation(p: np.ndarray, q: np.ndarray) -> float:
    return 0.5 * float(np.abs(p - q).sum())


def test_dpo_population_optimum_is_the_kl_regularised_policy():
    """With the exact pair distribution (every ordered pair a ≠ b weighted by
    π_ref(a)·π_ref(b)·σ(r_a − r_b) as "a chosen"), DPO's minimiser is π* itself."""
    chosen, rejected, weights = [], [], []
    for a in range(4):
        for b in range(4):
            if a != b:
                chosen.append(a)
                rejected.append(b)
                weights.append(PI_REF[a] * PI_REF[b] / (1 + np.exp(-(REWARD[a] - REWARD[b]))))
    pi = fit_free_policy(chosen, rejected, weights)
    star = kl_optimum()
    assert star.tolist() == pytest.approx([0.7375, 0.2035, 0.0499, 0.0092], abs=1e-4)
    assert np.allclose(pi, star, atol=1e-6)
    assert total_variation(PI_REF, star) > 0.3  # the answer is far from where DPO started


def test_dpo_on_sampled_preferences_recovers_the_kl_regularised_policy():
    """50 000 pairs (a, b) ~ π_ref × π_ref with a ≠ b, "a chosen" with probability σ(r_a − r_b):
    the DPO fit is within total variation 0.03 of π* = π_ref·exp(r/β)/Z.

    The gap is sampling error of the implied Bradley–Terry fit. Over 100 seeds at this size
    the TV had mean 0.0042, s.d. 0.0029 and maximum 0.0145, so 0.03 is about 9 s.d. out: it
    fails only if DPO converges somewhere else (e.g. π_ref, or rewards scaled by 1/β wrongly,
    which lands at TV > 0.3)."""
    rng = np.random.default_rng(20240611)
    n = 50_000
    a = rng.choice(4, size=2 * n, p=PI_REF)
    b = rng.choice(4, size=2 * n, p=PI_REF)
    distinct = a != b  # P(a ≠ b) = 1 − Σπ² = 0.7, so 2n draws leave more than n pairs
    a, b = a[distinct][:n], b[distinct][:n]
    assert len(a) == n
    a_wins = rng.random(n) < 1 / (1 + np.exp(-(REWARD[a] - REWARD[b])))
    chosen, rejected = np.where(a_wins, a, b), np.where(a_wins, b, a)
    pi = fit_free_policy(chosen, rejected, np.ones(n))
    star = kl_optimum()
    assert total_variation(pi, star) < 0.03
    assert np.argsort(pi).tolist() == np.argsort(star).tolist()
    # a wrong temperature misses: π_ref·exp(r/(2β)) is further than the tolerance
    wrong = PI_REF * np.exp(REWARD / (2 * BETA))
    assert total_variation(pi, wrong / wrong.sum()) > 0.1


def test_rpo_term_is_the_token_mean_nll_of_the_chosen_completions():
    """Chosen log-probs −4 (2 tokens) and −6 (3 tokens): NLL per chosen token = 10 / 5 = 2."""
    from models.alignment.losses import rpo_nll

    value = rpo_nll(torch.tensor([-4.0, -6.0]), torch.tensor([2.0, 3.0]))
    assert value.item() == pytest.approx(2.0)
