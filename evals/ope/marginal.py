"""Marginal state ratios ŵ_t(s) ≈ d^π_t(s)/d^μ_t(s) for marginalised doubly robust OPE.

The ratio of the target's and the behaviour's state distributions at step t obeys a forward
recursion: in an MDP, with s′ the state after (s, a),

    w_0 = 1,    w_{t+1}(s′) = E_μ[w_t(s_t) · π(a_t|s_t)/μ(a_t|s_t) | s_{t+1} = s′]

(Xie, Ma & Wang 2019; Kallus & Uehara 2020, "Double reinforcement learning", §4). So ŵ is fitted
stage by stage, as finite-horizon FQE is but forward in time: at step t, a least-squares
regression of ŵ_{t−1}(s_{t−1})·ρ_{t−1} on s_t. Each regression target carries one step's ratio,
where regressing the logged cumulative weight w_{t−1} directly carries the product of t of them,
whose variance grows exponentially with t (on the simulator that made marginalised DR 4× noisier
for a greedy target). s_t is the observation plus, when the logs say which checkpoint acted, that
checkpoint: a session keeps its logging policy, so the ratio depends on it.

Each stage is a small MLP with a softplus output (ratios are ≥ 0), warm-started from the
previous stage and fitted by least squares, because the conditional mean is what the recursion
needs; cross-fitted over two halves of the episodes (see :func:`fit_state_ratio`). Two
rescalings keep the ratios from drifting over a long horizon: a stage's targets are divided by
the ŵ-weighted sample mean of the previous step's ratios, whose expectation is exactly 1
(E_μ[ρ | s] = 1) but whose sample value rare heavy ratios push far from it; and its predictions
are rescaled so that their mean over its rows is the mean of its targets (what a converged
least-squares fit with an intercept gives).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch

from evals.ope.config import StateRatioConfig
from models.offline.replay import ObsNormaliser
from models.offline.runtime import torch_threads


def step_positions(episode: np.ndarray) -> np.ndarray:
    """t of every row within its episode (rows of an episode contiguous, in step order)."""
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    lengths = np.diff(np.r_[starts, len(episode)])
    return np.arange(len(episode)) - np.repeat(starts, lengths)


@dataclass
class StateRatioModel:
    """ŵ_t(s, checkpoint): per step t ≥ 1 (ŵ_0 = 1; steps past the fitted horizon use the last
    stage) two networks, one per half of the episodes, and their output scales, averaged; the
    observation normaliser they read and the checkpoint names of their one-hot inputs (empty:
    the checkpoint is not an input)."""

    networks: list[tuple[torch.nn.Module, torch.nn.Module]]
    scales: list[tuple[float, float]]
    normaliser: ObsNormaliser
    checkpoints: tuple[str, ...]

    def features(self, obs: np.ndarray, checkpoint: np.ndarray | None) -> torch.Tensor:
        x = self.normaliser(obs)
        if self.checkpoints:
            if checkpoint is None:
                raise ValueError("this state-ratio model was fitted per checkpoint; pass them")
            names = np.array(self.checkpoints, dtype=object)
            onehot = np.asarray(checkpoint, dtype=object)[:, None] == names[None, :]
            x = np.concatenate([x, onehot.astype(np.float32)], axis=1)
        return torch.from_numpy(x)

    @torch.no_grad()
    def __call__(
        self, obs: np.ndarray, checkpoint: np.ndarray | None, step: np.ndarray
    ) -> np.ndarray:
        """ŵ [N] (float64) at the given steps."""
        x = self.features(obs, checkpoint)
        out = np.ones(len(obs))
        stage = np.minimum(step, len(self.networks))
        for t in np.unique(stage[stage > 0]):
            rows = np.flatnonzero(stage == t)
            out[rows] = np.mean(
                [
                    c * _predict(net, x[rows]).double().numpy()
                    for net, c in zip(self.networks[t - 1], self.scales[t - 1], strict=True)
                ],
                axis=0,
            )
        return out


def fit_state_ratio(
    obs: np.ndarray,
    checkpoint: np.ndarray | None,
    episode: np.ndarray,
    ratio: np.ndarray,
    normaliser: ObsNormaliser,
    config: StateRatioConfig,
) -> StateRatioModel:
    """Fit ŵ_1, ŵ_2, … in turn on logged rows (episodes contiguous, in step order): stage t
    regresses ŵ_{t−1}(s_{t−1})·ρ_{t−1} on the rows at step t.

    The episodes are split in two halves; each stage fits one network per half, stopped early
    on the other half's squared error, and a row's ŵ_t (and so the next stage's target) comes
    from the network that did not see it. A network that memorised its rows would otherwise
    hand each row back its own noisy target, and the recursion would rebuild the path products
    it is meant to replace (on 2,000 simulated sessions that made ŵ grow ×10⁴ over 18 steps).
    """
    names = () if checkpoint is None else tuple(sorted({str(c) for c in checkpoint}))
    names = names if len(names) > 1 else ()
    step = step_positions(episode)
    horizon = int(step.max(initial=0)) + 1
    _, episode_index = np.unique(episode, return_inverse=True)
    half = np.random.default_rng(config.seed).integers(2, size=episode_index.max(initial=0) + 1)
    half = half[episode_index]
    with torch_threads(config.threads):
        torch.manual_seed(config.seed)
        generator = torch.Generator().manual_seed(config.seed)
        model = StateRatioModel([], [], normaliser, names)
        x = model.features(obs, checkpoint if names else None)
        nets = [_mlp(x.shape[1], config.hidden_sizes) for _ in range(2)]
        current = np.ones(len(obs))  # out-of-half ŵ_t at each row, filled stage by stage
        per_stage = max(config.steps // max(horizon - 1, 1), config.min_stage_steps)
        for t in range(1, horizon):
            rows, before = np.flatnonzero(step == t), np.flatnonzero(step == t - 1)
            # E_μ[ρ | s] = 1, so E_μ[ŵ_{t−1} ρ_{t−1}] = E_μ[ŵ_{t−1}] over all step-(t−1) rows;
            # rare heavy ratios make the sample version drift (×1.49 per step on demo logs)
            mass, weighted = current[before].sum(), (current[before] * ratio[before]).sum()
            drift = weighted / mass if weighted > 0 and mass > 0 else 1.0
            y = torch.from_numpy((current[rows - 1] * ratio[rows - 1] / drift).astype(np.float32))
            stage_nets, stage_scales = [], []
            for h in (0, 1):
                fit, held = half[rows] == h, half[rows] != h
                if not fit.any() or not held.any():
                    fit = held = np.ones(len(rows), bool)
                train, check = (x[rows[fit]], y[fit]), (x[rows[held]], y[held])
                _fit_stage(nets[h], train, check, per_stage, config, generator)
                frozen = copy.deepcopy(nets[h]).eval().requires_grad_(False)
                with torch.no_grad():
                    fitted = _predict(frozen, x[rows[held]]).double().numpy()
                scale = float(y[held].double().mean()) / max(float(fitted.mean()), 1e-12)
                current[rows[held]] = scale * fitted
                stage_nets.append(frozen)
                stage_scales.append(scale)
            model.networks.append((stage_nets[0], stage_nets[1]))
            model.scales.append((stage_scales[0], stage_scales[1]))
    return model


def _fit_stage(net, train, held, steps: int, config: StateRatioConfig, generator) -> None:
    """Adam on the squared error of ``train`` = (x, y); keeps the weights with the least squared
    error on ``held`` (checked every ``config.eval_every`` steps, stopping after
    ``config.patience`` checks without improvement)."""
    (x, y), (x_held, y_held) = train, held
    optimiser = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    batch = min(config.batch_size, len(x))
    best, since = _held_out_error(net, x_held, y_held), 0
    best_state = copy.deepcopy(net.state_dict())
    for step in range(1, steps + 1):
        rows = torch.randint(len(x), (batch,), generator=generator)
        loss = (_predict(net, x[rows]) - y[rows]).pow(2).mean()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        if step % config.eval_every == 0 or step == steps:
            error = _held_out_error(net, x_held, y_held)
            if error < best:
                best, best_state, since = error, copy.deepcopy(net.state_dict()), 0
            else:
                since += 1
                if since >= config.patience:
                    break
    net.load_state_dict(best_state)


@torch.no_grad()
def _held_out_error(net, x, y) -> float:
    return float((_predict(net, x) - y).pow(2).mean())


def _predict(net: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.softplus(net(x).squeeze(1))


def _mlp(inputs: int, hidden: list[int]) -> torch.nn.Module:
    layers: list[torch.nn.Module] = []
    for width in hidden:
        layers += [torch.nn.Linear(inputs, width), torch.nn.ReLU()]
        inputs = width
    return torch.nn.Sequential(*layers, torch.nn.Linear(inputs, 1))
