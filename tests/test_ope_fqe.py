"""FQE and linear FQE recover V^π = (I − γP^π)⁻¹R^π on a tabular MDP with full coverage."""

from __future__ import annotations

import numpy as np
import pytest

from evals.ope.config import FQEConfig
from evals.ope.fqe import fit_fqe, linear_fqe
from models.offline.data import ActionSpace, Transitions
from models.offline.replay import ObsNormaliser

N_STATES, N_ACTIONS, GAMMA = 4, 2, 0.8


class TabularTarget:
    """π(a|s) given as a table over one-hot observations."""

    def __init__(self, table: np.ndarray) -> None:
        self.table = table
        self.normaliser = ObsNormaliser(
            np.zeros(N_STATES, np.float32), np.ones(N_STATES, np.float32)
        )

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        return self.table[obs.argmax(1)]


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(0)
    p = rng.dirichlet(np.ones(N_STATES), size=(N_STATES, N_ACTIONS))
    r = rng.uniform(0.0, 1.0, size=(N_STATES, N_ACTIONS))
    pi = rng.dirichlet(np.ones(N_ACTIONS), size=N_STATES)
    samples = 300
    s = np.repeat(np.arange(N_STATES), N_ACTIONS * samples)
    a = np.tile(np.repeat(np.arange(N_ACTIONS), samples), N_STATES)
    s2 = (rng.random(len(s))[:, None] > p[s, a].cumsum(1)).sum(1)
    eye = np.eye(N_STATES, dtype=np.float32)
    n = len(s)
    data = Transitions(
        obs=eye[s],
        action=a,
        reward=r[s, a].astype(np.float32),
        next_obs=eye[s2],
        terminated=np.zeros(n, bool),
        truncated=np.zeros(n, bool),
        has_next_obs=np.ones(n, bool),
        episode=np.arange(n),
        action_space=ActionSpace("discrete", n=N_ACTIONS),
    )
    counts = np.zeros((N_STATES, N_ACTIONS, N_STATES))
    np.add.at(counts, (s, a, s2), 1.0)
    p_hat = counts / counts.sum(-1, keepdims=True)
    return data, p, p_hat, r, pi


def exact_q(p: np.ndarray, r: np.ndarray, pi: np.ndarray) -> np.ndarray:
    """Q^π = R + γ P V^π with V^π = (I − γ P^π)⁻¹ R^π."""
    p_pi = np.einsum("sa,sat->st", pi, p)
    v = np.linalg.solve(np.eye(N_STATES) - GAMMA * p_pi, (pi * r).sum(1))
    return r + GAMMA * p @ v


def one_hot_sa(s: np.ndarray, a: np.ndarray) -> np.ndarray:
    return np.eye(N_STATES * N_ACTIONS)[s * N_ACTIONS + a]


def test_linear_fqe_is_the_exact_value_of_the_empirical_mdp(problem):
    data, p, p_hat, r, pi = problem
    s, s2 = data.obs.argmax(1), data.next_obs.argmax(1)
    phi = one_hot_sa(s, data.action)
    phi_next = sum(
        pi[s2, b][:, None] * one_hot_sa(s2, np.full(len(s2), b)) for b in range(N_ACTIONS)
    )
    w = linear_fqe(phi, phi_next, data.reward, np.ones(len(s)), GAMMA)
    q = w.reshape(N_STATES, N_ACTIONS)
    assert q == pytest.approx(exact_q(p_hat, r, pi), abs=1e-6)
    assert q == pytest.approx(exact_q(p, r, pi), abs=0.1)


def test_fqe_with_tabular_features_recovers_v_pi(problem):
    data, p, p_hat, r, pi = problem
    target = TabularTarget(pi)
    config = FQEConfig(
        gamma=GAMMA,
        hidden_sizes=[],
        learning_rate=0.02,
        batch_size=512,
        steps=3000,
        tau=0.05,
        patience=100,
    )
    result = fit_fqe(target, data, None, config)
    q = result.q_values(np.eye(N_STATES, dtype=np.float32))
    assert q == pytest.approx(exact_q(p_hat, r, pi), abs=0.05)
    v = (pi * q).sum(1)
    v_true = (pi * exact_q(p, r, pi)).sum(1)
    assert v == pytest.approx(v_true, abs=0.15)
    assert result.validation_td_error < 0.2


def test_fqe_uses_the_policy_expectation_not_the_greedy_action(problem):
    """Two targets that agree on the greedy action but not on their probabilities get different
    values: FQE backs up E_π Q, so it sees the difference."""
    data, p, p_hat, r, pi = problem
    greedy = np.eye(N_ACTIONS)[pi.argmax(1)]
    soft = 0.5 * greedy + 0.5 / N_ACTIONS
    config = FQEConfig(
        gamma=GAMMA,
        hidden_sizes=[],
        learning_rate=0.02,
        batch_size=512,
        steps=3000,
        tau=0.05,
        patience=100,
    )
    q_greedy = fit_fqe(TabularTarget(greedy), data, None, config).q_values(
        np.eye(N_STATES, dtype=np.float32)
    )
    q_soft = fit_fqe(TabularTarget(soft), data, None, config).q_values(
        np.eye(N_STATES, dtype=np.float32)
    )
    assert q_greedy == pytest.approx(exact_q(p_hat, r, greedy), abs=0.05)
    assert q_soft == pytest.approx(exact_q(p_hat, r, soft), abs=0.05)
    assert np.abs(exact_q(p_hat, r, greedy) - exact_q(p_hat, r, soft)).max() > 0.1
