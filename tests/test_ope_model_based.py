"""Model-based OPE against exact values: a perfect model of a tabular world, a fitted
ensemble on its logs, and the disagreement that marks extrapolation."""

from __future__ import annotations

import numpy as np
import pytest

from evals.ope.config import ModelBasedConfig
from evals.ope.model_based import fit_dynamics, model_based_estimate
from models.offline.data import ActionSpace, Transitions

GAMMA = 0.9
SPACE = ActionSpace("discrete", n=2)
# Four one-hot states s0..s3; a0 moves one state on, a1 two; reaching s3 ends the episode.
REWARD = np.array([[0.2, 1.0], [0.5, 0.1], [2.0, 0.3], [0.0, 0.0]])


def step(state: np.ndarray, action: np.ndarray):
    nxt = np.minimum(state + 1 + action, 3)
    return nxt, REWARD[state, action], nxt == 3


class PerfectModel:
    """The world itself, as ``members`` identical members."""

    members = 2

    def predict(self, obs, action):
        state = np.asarray(obs).argmax(1)
        nxt, reward, end = step(state, np.asarray(action))
        one_hot = np.eye(4)[nxt]
        return (
            np.repeat(one_hot[None], 2, 0),
            np.repeat(reward[None], 2, 0),
            np.repeat(end[None].astype(float), 2, 0),
        )


class Greedy:
    """a1 in s0, a0 elsewhere."""

    def action_probs(self, obs):
        state = np.asarray(obs).argmax(1)
        return np.eye(2)[np.where(state == 0, 1, 0)]


class Uniform:
    def action_probs(self, obs):
        return np.full((len(obs), 2), 0.5)


def exact_value(policy) -> float:
    """V(s0) by backward induction over the four states."""
    v = np.zeros(4)
    for s in (2, 1, 0):
        probs = policy.action_probs(np.eye(4)[[s]])[0]
        q = [REWARD[s, a] + (0 if min(s + 1 + a, 3) == 3 else GAMMA * v[s + 1 + a]) for a in (0, 1)]
        v[s] = probs @ q
    return float(v[0])


def test_a_perfect_model_gives_the_exact_value_of_a_deterministic_policy():
    """s0 —a1→ s2 —a0→ s3: 1.0 + 0.9·2.0 = 2.8, exactly, with one rollout."""
    found = model_based_estimate(
        PerfectModel(), Greedy(), np.eye(4)[[0, 0]], SPACE, GAMMA, 5, 1, seed=0
    )
    assert exact_value(Greedy()) == pytest.approx(2.8)
    assert found.values == pytest.approx(np.full((2, 2), 2.8))
    assert found.disagreement == 0.0
    assert found.interval(0.95, 200, seed=0) == pytest.approx((2.8, 2.8))


def test_a_perfect_model_values_a_stochastic_policy_within_monte_carlo_error():
    found = model_based_estimate(
        PerfectModel(), Uniform(), np.eye(4)[[0]], SPACE, GAMMA, 5, 4000, seed=1
    )
    assert found.value == pytest.approx(exact_value(Uniform()), abs=0.02)


def logs(n_episodes: int, seed: int = 0) -> Transitions:
    rng = np.random.default_rng(seed)
    rows = []
    for e in range(n_episodes):
        s = 0
        while s < 3:
            a = int(rng.integers(2))
            nxt, r, end = step(np.array([s]), np.array([a]))
            rows.append((e, s, a, float(r[0]), int(nxt[0]), bool(end[0])))
            s = int(nxt[0])
    ep, s, a, r, nxt, end = map(np.array, zip(*rows, strict=True))
    eye = np.eye(4, dtype=np.float32)
    return Transitions(
        obs=eye[s],
        action=a,
        reward=r.astype(np.float32),
        next_obs=eye[nxt],
        terminated=end,
        truncated=np.zeros(len(s), bool),
        has_next_obs=~end,
        episode=ep,
        action_space=SPACE,
    )


def test_a_fitted_ensemble_recovers_the_value_and_disagrees_off_the_data():
    """Fitted on 400 uniformly logged episodes, the ensemble values the greedy policy close to
    its exact 2.8, with a small disagreement on the logged states and a larger one from a
    state the logs never show (all features at 3)."""
    cfg = ModelBasedConfig(members=3, hidden_sizes=[32, 32], steps=1500, seed=0)
    ensemble = fit_dynamics(logs(400), cfg)
    found = model_based_estimate(
        ensemble, Greedy(), np.eye(4, dtype=np.float32)[[0]], SPACE, GAMMA, 4, 1, seed=0
    )
    assert found.value == pytest.approx(2.8, abs=0.1)
    low, high = found.interval(0.95, 200, seed=0)
    assert low <= found.value <= high
    far = model_based_estimate(
        ensemble, Greedy(), np.full((1, 4), 3.0, np.float32), SPACE, GAMMA, 1, 1, seed=0
    )
    assert far.disagreement > 3 * found.disagreement
