"""The offline-RL losses against hand-worked values (monograph §6 and §16, the papers)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from evals.calibration import (
    classwise_calibration_error,
    expected_calibration_error,
    mean_nll,
    reliability_bins,
)
from models.offline.losses import (
    awr_weights,
    bcq_allowed,
    bcq_discrete_target,
    bcq_generator_loss,
    continuous_cql_penalty,
    discrete_cql_penalty,
    double_dqn_target,
    dqn_target,
    evaluation_target,
    expectile_loss,
    huber_td_loss,
    lagrangian_scores,
    multiplier_step,
    smoothed_target_action,
    soft_clipped_double_q,
    td3bc_actor_loss,
    vae_loss,
    value_target,
    vanilla_q_target,
)
from models.offline.networks import SquashedGaussianPolicy

# The monograph's worked transition: r = 0.5, γ = 0.99, Q_θ(s′,·) and Q_θ⁻(s′,·).
R, GAMMA = torch.tensor([0.5]), 0.99
Q_ONLINE = torch.tensor([[1.2, 2.1, 1.9]])
Q_TARGET = torch.tensor([[1.4, 1.6, 2.0]])
CONTINUES = torch.tensor([1.0])


def test_worked_transition_targets():
    """Vanilla bootstraps from the online max (2.1), DQN from the target max (2.0), Double DQN
    evaluates the online argmax (action 2) with the target net (1.6)."""
    vanilla = vanilla_q_target(R, GAMMA, CONTINUES, Q_ONLINE)
    dqn = dqn_target(R, GAMMA, CONTINUES, Q_TARGET)
    double = double_dqn_target(R, GAMMA, CONTINUES, Q_ONLINE, Q_TARGET)
    assert vanilla.item() == pytest.approx(2.579, abs=1e-6)
    assert dqn.item() == pytest.approx(2.480, abs=1e-6)
    assert double.item() == pytest.approx(2.084, abs=1e-6)


def test_terminated_rows_do_not_bootstrap_truncated_rows_do():
    """Same transition twice: once terminated (y = r), once truncated (y = r + γ·Q⁻(s′, a*))."""
    reward = torch.tensor([0.5, 0.5])
    bootstrap = torch.tensor([0.0, 1.0])  # 1 − terminated
    online, target = Q_ONLINE.repeat(2, 1), Q_TARGET.repeat(2, 1)
    y = double_dqn_target(reward, GAMMA, bootstrap, online, target)
    assert y.tolist() == pytest.approx([0.5, 2.084])
    v = value_target(reward, GAMMA, bootstrap, torch.tensor([3.0, 3.0]))
    assert v.tolist() == pytest.approx([0.5, 0.5 + 0.99 * 3.0])


def test_td_mask_drops_rows_without_next_observation():
    q, y = torch.tensor([1.0, 2.0, 5.0]), torch.tensor([1.5, 2.0, -5.0])
    masked = huber_td_loss(q, y, torch.tensor([1.0, 1.0, 0.0]))
    assert masked.item() == pytest.approx(0.5 * 0.5**2 / 2)


def test_discrete_cql_penalty_is_logsumexp_minus_data_q():
    q = torch.tensor([[0.5, 0.3, 0.9]])
    expected = math.log(math.exp(0.5) + math.exp(0.3) + math.exp(0.9)) - 0.5
    assert discrete_cql_penalty(q, torch.tensor([0])).item() == pytest.approx(expected)


def test_continuous_cql_penalty_importance_weights_uniform_samples():
    """With Q ≡ c and K uniform samples on [-1, 1]^A (density 2^-A) the estimate of
    log ∫exp Q da = c + A·log 2 is logsumexp(c + A·log 2) = c + A·log 2 + log K."""
    c, k, a = 1.5, 10, 3
    q_sampled = torch.full((2, 4, k), c)
    log_density = torch.full((4, k), -a * math.log(2.0))
    penalty = continuous_cql_penalty(q_sampled, log_density, torch.full((2, 4), c))
    assert penalty.tolist() == pytest.approx([a * math.log(2.0) + math.log(k)] * 2)


def test_expectile_half_is_half_squared_error():
    diff = torch.tensor([-2.0, -0.5, 0.0, 1.0, 3.0])
    assert expectile_loss(diff, 0.5).item() == pytest.approx(0.5 * diff.pow(2).mean().item())


@pytest.mark.parametrize("tau", [0.5, 0.7, 0.9])
def test_expectile_fit_converges_to_the_expectile(tau):
    """Minimising the expectile loss over samples of Exp(1) recovers the τ-expectile, the root of
    τ·E[(X − m)+] = (1 − τ)·E[(m − X)+]; for Exp(1), E[(X − m)+] = e^−m."""
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.exponential(1.0, 50_000)).float()
    m = torch.zeros((), requires_grad=True)
    opt = torch.optim.Adam([m], lr=0.05)
    for step in range(800):
        for group in opt.param_groups:
            group["lr"] = 0.05 * (1 - step / 800) + 1e-4
        loss = expectile_loss(x - m, tau)
        opt.zero_grad()
        loss.backward()
        opt.step()

    def gap(mu: float) -> float:  # E[(m − X)+] = m − 1 + e^−m for Exp(1)
        upper = math.exp(-mu)
        lower = mu - 1 + math.exp(-mu)
        return tau * upper - (1 - tau) * lower

    lo, hi = 0.0, 10.0
    for _ in range(100):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if gap(mid) > 0 else (lo, mid)
    sample_root = _sample_expectile(x.double().numpy(), tau)
    assert m.item() == pytest.approx(sample_root, abs=2e-3)
    assert sample_root == pytest.approx(lo, abs=0.02)
    if tau == 0.5:
        assert lo == pytest.approx(1.0, abs=1e-6)


def _sample_expectile(x: np.ndarray, tau: float) -> float:
    lo, hi = float(x.min()), float(x.max())
    for _ in range(100):
        m = (lo + hi) / 2
        g = tau * np.maximum(x - m, 0).mean() - (1 - tau) * np.maximum(m - x, 0).mean()
        lo, hi = (m, hi) if g > 0 else (lo, m)
    return lo


def test_awr_weights_are_clipped_at_the_cap():
    w = awr_weights(torch.tensor([-1.0, 0.0, 1.0, 10.0]), beta=3.0, cap=100.0)
    assert w.tolist() == pytest.approx([math.exp(-3.0), 1.0, math.exp(3.0), 100.0])


def test_squashed_gaussian_density_integrates_to_one_and_matches_samples():
    torch.manual_seed(0)
    policy = SquashedGaussianPolicy(2, 1, (16,))
    obs = torch.tensor([[0.3, -1.0]])
    grid = torch.linspace(-0.999999, 0.999999, 100_001).unsqueeze(1)
    density = policy.log_prob(obs.expand(len(grid), -1), grid).exp()
    integral = torch.trapezoid(density, grid.squeeze(1)).item()
    assert integral == pytest.approx(1.0, abs=2e-3)
    generator = torch.Generator().manual_seed(1)
    action, logp = policy.rsample(obs.expand(5, -1), generator)
    assert logp.detach().numpy() == pytest.approx(
        policy.log_prob(obs.expand(5, -1), action).detach().numpy(), abs=1e-4
    )


def test_calibration_metrics_on_a_hand_example():
    """Four predictions at confidence 0.8 of which 3 are right: |0.75 − 0.8| = 0.05."""
    probs = np.array([[0.8, 0.2], [0.8, 0.2], [0.2, 0.8], [0.2, 0.8]])
    labels = np.array([0, 0, 1, 0])
    assert expected_calibration_error(probs, labels, n_bins=10) == pytest.approx(0.05)
    assert mean_nll(probs, labels) == pytest.approx(-(3 * math.log(0.8) + math.log(0.2)) / 4)


def test_reliability_bins_count_every_action_of_every_row():
    """The same four rows as (row, action) pairs: four predictions of 0.8, of which 3 happened,
    and four of 0.2, of which 1 happened, so both bins are off by 0.05."""
    probs = np.array([[0.8, 0.2], [0.8, 0.2], [0.2, 0.8], [0.2, 0.8]])
    labels = np.array([0, 0, 1, 0])
    bins = reliability_bins(probs, labels, n_bins=10)
    assert bins["count"][8] == 4 and bins["count"][2] == 4 and bins["count"].sum() == 8
    assert bins["predicted"][8] == pytest.approx(0.8) and bins["observed"][8] == 0.75
    assert bins["predicted"][2] == pytest.approx(0.2) and bins["observed"][2] == 0.25
    assert classwise_calibration_error(bins) == pytest.approx(0.05)


# ---- TD3+BC and BCQ -----------------------------------------------------------------------------
def test_td3bc_actor_loss_normalises_the_q_scale_away():
    """q = (1, −3): mean|Q| = 2, λ = 2.5/2 = 1.25, −λ·mean Q = 1.25; BC term mean (π − a)² =
    ((0.5−0)² + (−0.5−0.5)²)/2 = 0.625. Multiplying Q by 10 leaves the loss as it was."""
    q = torch.tensor([1.0, -3.0])
    pi, a = torch.tensor([[0.5], [-0.5]]), torch.tensor([[0.0], [0.5]])
    assert td3bc_actor_loss(q, pi, a, alpha=2.5).item() == pytest.approx(1.25 + 0.625)
    assert td3bc_actor_loss(10 * q, pi, a, 2.5).item() == pytest.approx(1.875)
    # λ is a constant: the gradient through Q is −λ/B per row, not the derivative of 1/mean|Q|
    q_var = q.clone().requires_grad_(True)
    td3bc_actor_loss(q_var, pi, a, 2.5).backward()
    assert q_var.grad.tolist() == pytest.approx([-0.625, -0.625])


def test_target_smoothing_clips_the_noise_and_the_action():
    action = torch.tensor([[0.9, 0.0, -0.2]])
    noise = torch.tensor([[0.3, -0.8, 0.1]])
    out = smoothed_target_action(action, noise, noise_clip=0.5)
    assert out[0].tolist() == pytest.approx([1.0, -0.5, -0.1])


def test_bcq_filter_on_a_hand_built_distribution():
    """G = (0.5, 0.2, 0.1, 0.2): ratios to the largest (1, 0.4, 0.2, 0.4). At 0.3 the third
    action is out; at 0 all are in; at 1 only the most likely is."""
    log_g = torch.log(torch.tensor([[0.5, 0.2, 0.1, 0.2]]))
    assert bcq_allowed(log_g, 0.3).tolist() == [[True, True, False, True]]
    assert bcq_allowed(log_g, 0.0).all()
    assert bcq_allowed(log_g, 1.0).tolist() == [[True, False, False, False]]
    assert bcq_allowed(log_g, 0.41).tolist() == [[True, False, False, False]]


def test_bcq_target_takes_the_argmax_over_allowed_actions_only():
    """The worked transition: with action 1 (the online argmax, 2.1) excluded, the best allowed
    online action is 2 (1.9), valued by the target net at 2.0: y = 0.5 + 0.99·2.0 = 2.48.
    With every action allowed it is Double DQN's 2.084."""
    excluded = torch.tensor([[True, False, True]])
    y = bcq_discrete_target(R, GAMMA, CONTINUES, Q_ONLINE, Q_TARGET, excluded)
    assert y.item() == pytest.approx(2.48, abs=1e-6)
    every = torch.ones(1, 3, dtype=torch.bool)
    y_all = bcq_discrete_target(R, GAMMA, CONTINUES, Q_ONLINE, Q_TARGET, every)
    assert y_all.item() == pytest.approx(double_dqn_target(R, GAMMA, CONTINUES, Q_ONLINE, Q_TARGET))


def test_bcq_generator_loss_is_cross_entropy_plus_a_small_logit_penalty():
    logits = torch.tensor([[2.0, 0.0]])
    nll = math.log(1 + math.exp(-2.0))
    assert bcq_generator_loss(logits, torch.tensor([0])).item() == pytest.approx(nll + 0.02)


def test_soft_clipped_double_q_and_vae_loss_by_hand():
    members = torch.tensor([[1.0, 4.0], [3.0, 2.0]])  # [2 critics, 2 rows]
    assert soft_clipped_double_q(members, 0.75).tolist() == pytest.approx([1.5, 2.5])
    recon, action = torch.tensor([[0.5, 0.0]]), torch.tensor([[0.0, 0.0]])
    zero, ones = torch.zeros(1, 2), torch.ones(1, 2)
    assert vae_loss(recon, action, zero, zero).item() == pytest.approx(0.125)  # KL = 0
    # μ = 1, σ = 1: KL per dimension −½(1 + 0 − 1 − 1) = ½, so the loss gains ½·½
    assert vae_loss(recon, action, ones, zero).item() == pytest.approx(0.125 + 0.25)


# ---- constrained training ----------------------------------------------------------------------
def test_lagrangian_scores_evaluation_target_and_dual_step_by_hand():
    """Q_r = (1, 0.9), two costs Q_c = ((1, 0), (0.5, 0.5)), μ = (0.2, 1): scores
    (1 − 0.2 − 0.5, 0.9 − 0 − 0.5) = (0.3, 0.4). The dual step raises the violated price and
    clips the slack one at 0."""
    q_r, q_c = torch.tensor([[1.0, 0.9]]), torch.tensor([[[1.0, 0.0], [0.5, 0.5]]])
    mu = torch.tensor([0.2, 1.0])
    assert lagrangian_scores(q_r, q_c, mu)[0].tolist() == pytest.approx([0.3, 0.4])
    y = evaluation_target(torch.tensor([[0.0, 1.0]]), 0.9, torch.tensor([1.0]), q_c[:, :, 1])
    assert y[0].tolist() == pytest.approx([0.0, 1.45])
    stepped = multiplier_step(mu, torch.tensor([0.7, 0.1]), torch.tensor([0.5, 0.5]), lr=1.0)
    assert stepped.tolist() == pytest.approx([0.4, 0.6])
    slack = multiplier_step(mu, torch.tensor([0.0, 0.0]), torch.tensor([0.5, 2.0]), 1.0)
    assert slack.tolist() == [0.0, 0.0]
