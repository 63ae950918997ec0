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
    continuous_cql_penalty,
    discrete_cql_penalty,
    double_dqn_target,
    dqn_target,
    expectile_loss,
    huber_td_loss,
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
