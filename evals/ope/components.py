"""Value models for the reward's components, so guardrails are estimated off-policy like the value.

A guardrail metric is the expected discounted sum of one reward component under the target,
J_k(π) = E_π[Σ_t γ^t c_k,t] (reverts, dissatisfied follow-ups, tool errors, latency, shows). The
importance weights and the state ratios do not depend on the reward, so they are the value's;
only the control variate Q̂_k of DR, WDR and MDR is new. It is fitted in closed form (LSTD-Q,
:func:`evals.ope.fqe.linear_fqe`) on features φ(s, a) = one-hot(a) ⊗ [x(s), 1] (discrete) or
[x(s), 1] ⊗ [u, u², 1] (continuous, u the action in the unit box), all components in one solve
and cross-fitted over the same folds as FQE. DR stays unbiased whatever Q̂_k is (exact
propensities) and MDR consistent when ŵ is right; a linear Q̂_k costs some variance, not bias.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evals.ope.episodes import continuation_values
from models.offline.data import ActionSpace, Transitions
from models.offline.replay import ObsNormaliser, to_unit_box

RIDGE = 1e-3  # relative to the mean diagonal of ΦᵀΦ: keeps rare actions' blocks solvable


def augmented(normaliser: ObsNormaliser, obs: np.ndarray) -> np.ndarray:
    """[x(s), 1] with the target's own observation normaliser, [N, D + 1]."""
    x = normaliser(obs).astype(np.float64)
    return np.concatenate([x, np.ones((len(x), 1))], axis=1)


def action_basis(action: np.ndarray, space: ActionSpace) -> np.ndarray:
    """one-hot(a) [N, A] (discrete) or [u, u², 1] [N, 2·dim + 1] (continuous, unit box)."""
    if space.discrete:
        return np.eye(space.n)[np.asarray(action, dtype=np.int64)]
    u = to_unit_box(np.asarray(action), space).astype(np.float64)
    return np.concatenate([u, u * u, np.ones((len(u), 1))], axis=1)


def features(state: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """φ = basis ⊗ state, row by row: [N, B·S]."""
    return (basis[:, :, None] * state[:, None, :]).reshape(len(state), -1)


@dataclass(frozen=True)
class LinearQ:
    """Q̂_k(s, a) = φ(s, a)·W[:, k] for K reward components at once."""

    weights: np.ndarray  # [F, K]
    normaliser: ObsNormaliser
    space: ActionSpace
    gamma: float

    def q(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Q̂(s, a) [N, K] at given actions."""
        state = augmented(self.normaliser, obs)
        return features(state, action_basis(action, self.space)) @ self.weights

    def v(self, target, obs: np.ndarray, pi: np.ndarray | None, samples: int, seed: int):
        """V̂(s) = E_{a∼π} Q̂(s, a) [N, K]: exact over actions (discrete), else a mean of
        ``samples`` draws."""
        state = augmented(self.normaliser, obs)
        return features(state, expected_basis(target, obs, pi, self.space, samples, seed)) @ (
            self.weights
        )


def expected_basis(target, obs, pi, space: ActionSpace, samples: int, seed: int) -> np.ndarray:
    """E_{a∼π(·|s)} basis(a): π(·|s) itself for discrete actions (φ is linear in it)."""
    if space.discrete:
        return target.action_probs(obs) if pi is None else pi
    draws = [action_basis(target.sample(obs, seed=seed + k), space) for k in range(samples)]
    return np.mean(draws, axis=0)


def fit_linear_q(
    target, data: Transitions, rewards: np.ndarray, gamma: float, samples: int, seed: int
) -> LinearQ:
    """LSTD-Q of every column of ``rewards`` [N, K] under ``target`` on ``data``'s rows that have
    a target (a next observation, or a terminal step)."""
    usable = data.has_next_obs | data.terminated
    rows = data.subset(np.flatnonzero(usable))
    r = np.asarray(rewards, np.float64)[usable]
    space = rows.action_space
    phi = features(augmented(target.normaliser, rows.obs), action_basis(rows.action, space))
    bootstrap = (~rows.terminated).astype(np.float64)
    nxt = np.zeros_like(phi)
    live = np.flatnonzero(rows.has_next_obs & ~rows.terminated)
    if live.size:
        obs = rows.next_obs[live]
        basis = expected_basis(target, obs, None, space, samples, seed)
        nxt[live] = features(augmented(target.normaliser, obs), basis)
    a = phi.T @ (phi - gamma * bootstrap[:, None] * nxt)
    a += RIDGE * max(float(np.trace(phi.T @ phi)) / phi.shape[1], 1e-12) * np.eye(phi.shape[1])
    weights = np.linalg.solve(a, phi.T @ r)
    return LinearQ(weights, target.normaliser, space, gamma)


def component_model_values(
    model: LinearQ, target, data: Transitions, rewards: np.ndarray, samples: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Q̂_k(s_t, a_t), V̂_k(s_t) and the continuation value of cut-off episodes, each [N, K]."""
    q = model.q(data.obs, data.action)
    v = model.v(target, data.obs, None, samples, seed)
    next_v = np.zeros_like(q)
    with_next = np.flatnonzero(data.truncated & data.has_next_obs)
    if with_next.size:
        next_v[with_next] = model.v(target, data.next_obs[with_next], None, samples, seed)
    continuation = np.stack(
        [
            continuation_values(
                data.truncated, data.has_next_obs, rewards[:, k], q[:, k], next_v[:, k], model.gamma
            )
            for k in range(q.shape[1])
        ],
        axis=1,
    )
    return q, v, continuation


def cross_fitted_component_values(
    target,
    data: Transitions,
    rewards: np.ndarray,
    fold: np.ndarray,
    evaluate: np.ndarray,
    gamma: float,
    samples: int,
    seed: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per evaluation row and component: Q̂_k, V̂_k and the continuation, each fold's from an
    LSTD-Q fitted on every row outside it (``fold`` as :func:`evals.ope.evaluate.cross_fit_folds`
    gives it: −1 for fit-only rows)."""
    eval_rows = np.flatnonzero(evaluate)
    shape = (len(eval_rows), rewards.shape[1])
    out = tuple(np.zeros(shape) for _ in range(3))
    for k in np.unique(fold[eval_rows]):
        model = fit_linear_q(
            target, data.subset(np.flatnonzero(fold != k)), rewards[fold != k], gamma, samples, seed
        )
        part = fold[eval_rows] == k
        rows = eval_rows[part]
        values = component_model_values(
            model, target, data.subset(rows), rewards[rows], samples, seed
        )
        for array, value in zip(out, values, strict=True):
            array[part] = value
    return out
