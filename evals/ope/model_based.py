"""Model-based OPE: learned dynamics and reward models, rolled out from real states.

An ensemble of E members, each an MLP fitted on its own bootstrap resample of the logged
transitions, predicts from (s, a) the change of the observation, the reward and the chance
the episode ends. The target policy's value is estimated from the evaluation episodes' real
first states ("trust locally": every rollout starts where the logs do, and runs no longer
than the longest logged episode by default), per member,

    V̂_m(s₀) = E[Σ_t γ^t Π_{k<t}(1 − p̂_m(s_k, a_k)) Σ_a π(a|s_t) r̂_m(s_t, a)],

the reward taken in expectation over the policy's actions (discrete) and the survival in
expectation over the predicted ends. The estimate is the mean over members and first states;
its interval resamples both (the ensemble's spread stands in for the model's error, the
bootstrap over first states for the sampling error); the members' disagreement on the next
state along the rollouts is the ``reliable`` diagnostic.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from evals.ope.config import ModelBasedConfig
from models.offline.data import ActionSpace, Transitions
from models.offline.networks import mlp
from models.offline.replay import ObsNormaliser, to_unit_box
from models.offline.runtime import torch_threads


class Dynamics(Protocol):
    """What a rollout needs: for E members, next observations [E, N, D], rewards [E, N] and end
    probabilities [E, N] of (obs [N, D], action [N] or [N, A])."""

    members: int

    def predict(
        self, obs: np.ndarray, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


@dataclass
class DynamicsEnsemble:
    """Fitted members (each [obs_norm, action] → [Δobs_norm (D), reward, end logit])."""

    networks: list[nn.Module]
    normaliser: ObsNormaliser
    space: ActionSpace

    @property
    def members(self) -> int:
        return len(self.networks)

    def _inputs(self, obs: np.ndarray, action: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(self.normaliser(obs))
        if self.space.discrete:
            a = F.one_hot(torch.as_tensor(action, dtype=torch.long), self.space.n).float()
        else:
            a = torch.from_numpy(to_unit_box(np.asarray(action, np.float32), self.space))
        return torch.cat([x, a], -1)

    @torch.no_grad()
    def predict(self, obs: np.ndarray, action: np.ndarray):
        x = self._inputs(obs, action)
        d = obs.shape[1]
        out = torch.stack([net(x) for net in self.networks]).double().numpy()  # [E, N, D + 2]
        std = self.normaliser.std.astype(np.float64)
        next_obs = np.asarray(obs, np.float64)[None] + out[..., :d] * std
        return next_obs, out[..., d], 1.0 / (1.0 + np.exp(-out[..., d + 1]))


def fit_dynamics(data: Transitions, config: ModelBasedConfig) -> DynamicsEnsemble:
    """Fit ``config.members`` members, each on a bootstrap resample of the transitions that
    have a next observation or end the episode (squared error on the normalised change of the
    observation and on the reward, cross-entropy on ending)."""
    rows = np.flatnonzero(data.has_next_obs | data.terminated)
    if rows.size == 0:
        raise ValueError("no transitions with a next observation to fit dynamics on")
    normaliser = ObsNormaliser.fit(data.obs)
    d = data.obs_dim
    a_dim = data.action_space.n if data.action_space.discrete else data.action_space.dim
    ensemble = DynamicsEnsemble([], normaliser, data.action_space)
    x_all = ensemble._inputs(data.obs[rows], data.action[rows])
    delta = (data.next_obs[rows] - data.obs[rows]) / normaliser.std
    delta[data.terminated[rows] & ~data.has_next_obs[rows]] = 0.0
    targets = torch.from_numpy(np.asarray(delta, np.float32))
    reward = torch.from_numpy(data.reward[rows].astype(np.float32))
    ended = torch.from_numpy(data.terminated[rows].astype(np.float32))
    has_next = torch.from_numpy(data.has_next_obs[rows].astype(np.float32))
    rng = np.random.default_rng(config.seed)
    with torch_threads(1):
        for member in range(config.members):
            torch.manual_seed(config.seed + member)
            net = mlp(d + a_dim, tuple(config.hidden_sizes), d + 2)
            optimizer = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
            sample = torch.from_numpy(rng.integers(0, rows.size, rows.size))
            generator = torch.Generator().manual_seed(config.seed + member)
            for _ in range(config.steps):
                i = sample[torch.randint(rows.size, (config.batch_size,), generator=generator)]
                out = net(x_all[i])
                loss = transition_loss(out, targets[i], reward[i], ended[i], has_next[i])
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
            ensemble.networks.append(net.eval())
    return ensemble


def transition_loss(
    out: torch.Tensor,
    delta: torch.Tensor,
    reward: torch.Tensor,
    ended: torch.Tensor,
    has_next: torch.Tensor,
) -> torch.Tensor:
    """mean_rows[has_next·‖Δ̂ − Δ‖²/D] + mean (r̂ − r)² + BCE(end logit, ended)."""
    d = delta.shape[1]
    state = ((out[:, :d] - delta).pow(2).mean(1) * has_next).sum() / has_next.sum().clamp(min=1)
    return (
        state
        + (out[:, d] - reward).pow(2).mean()
        + F.binary_cross_entropy_with_logits(out[:, d + 1], ended)
    )


@dataclass(frozen=True)
class ModelBasedEstimate:
    """Per-member, per-first-state values [E, n] and the mean disagreement of the members'
    next-state predictions along the rollouts (in data std units)."""

    values: np.ndarray
    disagreement: float

    @property
    def value(self) -> float:
        return float(self.values.mean())

    def interval(self, level: float, resamples: int, seed: int) -> tuple[float, float]:
        """Percentile interval over resamples of the members and of the first states."""
        rng = np.random.default_rng(seed)
        e, n = self.values.shape
        draws = np.empty(resamples)
        for b in range(resamples):
            members = rng.integers(0, e, e)
            starts = rng.integers(0, n, n)
            draws[b] = self.values[np.ix_(members, starts)].mean()
        tail = (1.0 - level) / 2.0
        low, high = np.quantile(draws, [tail, 1.0 - tail])
        return float(low), float(high)


def model_based_estimate(
    model: Dynamics,
    target: Any,
    start_obs: np.ndarray,
    space: ActionSpace,
    gamma: float,
    horizon: int,
    rollouts: int,
    seed: int,
    state_std: np.ndarray | None = None,
) -> ModelBasedEstimate:
    """Roll ``target`` through every member of ``model`` from each first state, ``rollouts``
    times; see the module docstring for the value. Disagreement is the std over members of the
    next state, divided by ``state_std`` (the data's, default 1), averaged over features, live
    rollouts and steps."""
    rng = np.random.default_rng(seed)
    n = len(start_obs)
    scale = np.ones(start_obs.shape[1]) if state_std is None else np.asarray(state_std)
    values = np.zeros((model.members, n))
    spread: list[float] = []
    for m in range(model.members):
        obs = np.repeat(np.asarray(start_obs, np.float64), rollouts, axis=0)
        alive = np.ones(len(obs))
        total = np.zeros(len(obs))
        for t in range(horizon):
            expected_reward, action = _reward_and_action(model, m, target, obs, space, rng)
            total += gamma**t * alive * expected_reward
            next_obs, _, end = model.predict(obs.astype(np.float32), action)
            spread.append(float((next_obs.std(0) / scale).mean(1) @ alive / max(alive.sum(), 1)))
            alive = alive * (1.0 - end[m])
            obs = next_obs[m]
        values[m] = total.reshape(n, rollouts).mean(1)
    return ModelBasedEstimate(values, float(np.mean(spread)) if spread else 0.0)


def _reward_and_action(model: Dynamics, m: int, target: Any, obs, space: ActionSpace, rng):
    """Σ_a π(a|s)·r̂_m(s, a) (discrete; the sampled action's r̂ for continuous) and a ∼ π."""
    obs32 = obs.astype(np.float32)
    if space.discrete:
        probs = np.asarray(target.action_probs(obs32), np.float64)
        rewards = np.stack(
            [model.predict(obs32, np.full(len(obs), a))[1][m] for a in range(space.n)], axis=1
        )
        cdf = probs.cumsum(1)
        action = (rng.random(len(obs))[:, None] > cdf).sum(1).clip(max=space.n - 1)
        return (probs * rewards).sum(1), action
    action = target.sample(obs32, seed=int(rng.integers(1 << 31)))
    return model.predict(obs32, action)[1][m], action
