"""Fitted Q evaluation: Q^π of a fixed target policy π from logged transitions.

FQE iterates the Bellman *expectation* backup of π (Le, Voloshin & Yue 2019):

    y = r + γ·(1 − terminated)·E_{a′∼π(·|s′)} Q⁻(s′, a′),

with all actions weighted by π(a′|s′) for discrete actions and an average over sampled a′ ∼ π
for continuous ones — never the greedy action. The expectation is precomputed as weights over
candidate next actions, so each step is one regression. A Polyak target network; early stopping
when the validation TD error stops improving (after ``min_steps``), keeping the latest network:
the lowest TD error belongs to under-propagated early values, not to the best Q; and the
evaluated policy's own observation normaliser (so FQE and the policy see identical inputs).

``linear_fqe`` is the closed form on given features (LSTD-Q): the exact fixed point of the same
backup in the span of the features, a fast reference on small problems.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch

from evals.ope.config import FQEConfig
from models.offline.data import Transitions
from models.offline.networks import ContinuousQ, DiscreteQ
from models.offline.replay import ObsNormaliser, to_unit_box
from models.offline.runtime import torch_threads


@dataclass
class FQEResult:
    """The fitted Q^π as a function of (obs, action), and how the fit went."""

    network: torch.nn.Module
    normaliser: ObsNormaliser
    discrete: bool
    validation_td_error: float
    validation_target_var: float  # Var(y) of the same targets: TD error above it fits nothing
    steps: int
    gamma: float

    @torch.no_grad()
    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q̂(s, ·) [N, A] (discrete)."""
        return self.network(torch.from_numpy(self.normaliser(obs)))[0].double().numpy()

    @torch.no_grad()
    def q(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Q̂(s, a) [N] for logged actions (unit-box actions for continuous spaces)."""
        x = torch.from_numpy(self.normaliser(obs))
        if self.discrete:
            out = self.network(x)[0]
            return (
                out.gather(1, torch.as_tensor(action).long()[:, None]).squeeze(1).double().numpy()
            )
        return self.network(x, torch.as_tensor(action, dtype=torch.float32))[0].double().numpy()


def next_action_weights(policy, data: Transitions, samples: int, seed: int):
    """Candidate next actions and their weights under π: discrete → all actions with π(a′|s′)
    [N, A]; continuous → ``samples`` draws a′ ∼ π(·|s′) [N, K, A] in the unit box, weight 1/K."""
    if data.action_space.discrete:
        return None, policy.action_probs(data.next_obs)
    draws = [
        to_unit_box(policy.sample(data.next_obs, seed=seed + k), data.action_space)
        for k in range(samples)
    ]
    actions = np.stack(draws, axis=1)
    return actions, np.full(actions.shape[:2], 1.0 / samples)


def fit_fqe(
    policy, train: Transitions, validation: Transitions | None, config: FQEConfig
) -> FQEResult:
    """Fit Q^π on ``train``; stop when the validation TD error stops improving."""
    with torch_threads(config.threads):
        return _fit_fqe(policy, train, validation, config)


def _fit_fqe(
    policy, train: Transitions, validation: Transitions | None, config: FQEConfig
) -> FQEResult:
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    normaliser = policy.normaliser
    discrete = train.action_space.discrete
    hidden = tuple(config.hidden_sizes)
    if discrete:
        net = DiscreteQ(train.obs_dim, train.action_space.n, hidden)
    else:
        net = ContinuousQ(train.obs_dim, train.action_space.dim, hidden, members=1)
    target = copy.deepcopy(net).requires_grad_(False)
    optimiser = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    tr = _Tensors(policy, train, normaliser, config)
    va = _Tensors(policy, validation, normaliser, config) if validation is not None else tr
    best, since, step, error = np.inf, 0, 0, np.inf
    for step in range(1, config.steps + 1):
        rows = torch.randint(len(tr), (config.batch_size,), generator=generator)
        loss = tr.td_error(net, target, rows, config.gamma)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(target.parameters()), list(net.parameters()), config.tau)
        if step % config.eval_every == 0 or step == config.steps:
            with torch.no_grad():
                error = float(va.td_error(target, target, torch.arange(len(va)), config.gamma))
            if error < best:
                best, since = error, 0
            else:
                since += 1
                if since >= config.patience and step >= config.min_steps:
                    break
    with torch.no_grad():
        target_var = float(va.targets(target, config.gamma).var())
    return FQEResult(target.eval(), normaliser, discrete, error, target_var, step, config.gamma)


class _Tensors:
    """A split's FQE inputs as tensors: normalised obs/next_obs, actions, rewards, masks, and
    the π-weighted candidate next actions."""

    def __init__(self, policy, data: Transitions, normaliser: ObsNormaliser, cfg: FQEConfig):
        self.discrete = data.action_space.discrete
        self.obs = torch.from_numpy(normaliser(data.obs))
        self.next_obs = torch.from_numpy(normaliser(data.next_obs))
        act = data.action if self.discrete else to_unit_box(data.action, data.action_space)
        self.action = torch.as_tensor(act).long() if self.discrete else torch.from_numpy(act)
        self.reward = torch.from_numpy(data.reward.astype(np.float32))
        self.bootstrap = torch.from_numpy((~data.terminated).astype(np.float32))
        self.mask = torch.from_numpy((data.has_next_obs | data.terminated).astype(np.float32))
        actions, weights = next_action_weights(policy, data, cfg.next_action_samples, cfg.seed)
        self.next_actions = (
            None if actions is None else torch.from_numpy(actions.astype(np.float32))
        )
        self.next_weights = torch.from_numpy(weights.astype(np.float32))

    def __len__(self) -> int:
        return len(self.obs)

    def targets(self, target, gamma: float) -> torch.Tensor:
        """y for every row that has one."""
        rows = torch.arange(len(self))
        y = self.reward + gamma * self.bootstrap * self._expected_next(target, rows)
        return y[self.mask > 0]

    def td_error(self, net, target, rows: torch.Tensor, gamma: float) -> torch.Tensor:
        """Masked mean of (Q(s, a) − y)², y = r + γ(1 − d) Σ_a′ π(a′|s′) Q⁻(s′, a′)."""
        with torch.no_grad():
            next_value = self._expected_next(target, rows)
            y = self.reward[rows] + gamma * self.bootstrap[rows] * next_value
        q = self._q_taken(net, rows)
        mask = self.mask[rows]
        return ((q - y).pow(2) * mask).sum() / mask.sum().clamp(min=1.0)

    def _q_taken(self, net, rows):
        if self.discrete:
            return net(self.obs[rows])[0].gather(1, self.action[rows][:, None]).squeeze(1)
        return net(self.obs[rows], self.action[rows])[0]

    def _expected_next(self, target, rows):
        if self.discrete:
            return (target(self.next_obs[rows])[0] * self.next_weights[rows]).sum(1)
        actions = self.next_actions[rows]  # [B, K, A]
        b, k, a = actions.shape
        obs = self.next_obs[rows].repeat_interleave(k, 0)
        q = target(obs, actions.reshape(b * k, a))[0].view(b, k)
        return (q * self.next_weights[rows]).sum(1)


def linear_fqe(
    features: np.ndarray,
    next_features_pi: np.ndarray,
    reward: np.ndarray,
    bootstrap: np.ndarray,
    gamma: float,
    ridge: float = 1e-8,
) -> np.ndarray:
    """LSTD-Q weights w with Q̂(s, a) = φ(s, a)·w, the fixed point of the FQE backup in the
    features' span (Lagoudakis & Parr 2003):

        w = (Φᵀ(Φ − γ·diag(1 − d)·Φ̄′) + λI)⁻¹ Φᵀ r,   Φ̄′_i = Σ_a′ π(a′|s′_i) φ(s′_i, a′).

    features [N, F], next_features_pi [N, F], reward [N], bootstrap = 1 − terminated [N].
    """
    phi = np.asarray(features, np.float64)
    a = phi.T @ (phi - gamma * bootstrap[:, None] * next_features_pi)
    a += ridge * np.eye(phi.shape[1])
    return np.linalg.solve(a, phi.T @ np.asarray(reward, np.float64))
