"""Logged episodes as padded [n, H] arrays, the shape every OPE estimator works on.

Padding after an episode's end has reward 0, ratio 1 and Q̂ = V̂ = 0: an ended episode is an
absorbing state with no reward, so cumulative weights stay at their final value and every
estimator handles variable lengths without special cases.

An episode cut off before it ended (the log window closed, ``truncated``) has an unlogged rest.
``continuation`` holds the value model's estimate of it at the last logged step t,
γ·E V̂(s_{t+1}): γ·V̂(s_{t+1}) when s_{t+1} was logged, else Q̂(s_t, a_t) − r_t (whose mean
given (s_t, a_t) is the same quantity when Q̂ is right). Model-based estimators (DR, WDR) add it;
the IS family cannot, and treats a cut-off episode as ended.

``state_ratio`` holds ŵ_t ≈ d^π_t(s_t)/d^μ_t(s_t), the marginal state ratio that marginalised DR
uses in place of the cumulative weight w_{t−1} (``evals.ope.marginal``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Episodes:
    """reward, ratio (π(a_t|s_t)/μ(a_t|s_t)), q_hat (Q̂(s_t, a_t)), v_hat (E_{a∼π} Q̂(s_t, a)),
    continuation (model value of a cut-off episode's unlogged rest, at its last logged step; 0
    elsewhere), state_ratio (ŵ_t) and mask (valid steps), all [n, H]; the model arrays are None
    without a value model, state_ratio without a state-ratio model."""

    reward: np.ndarray
    ratio: np.ndarray
    mask: np.ndarray
    q_hat: np.ndarray | None = None
    v_hat: np.ndarray | None = None
    continuation: np.ndarray | None = None
    state_ratio: np.ndarray | None = None

    @property
    def n(self) -> int:
        return self.reward.shape[0]

    @property
    def horizon(self) -> int:
        return self.reward.shape[1]

    def cumulative_weights(self) -> np.ndarray:
        """w_t = Π_{k≤t} ρ_k, [n, H]."""
        return np.cumprod(self.ratio, axis=1)

    def discounts(self, gamma: float) -> np.ndarray:
        """γ^t, [H]."""
        return gamma ** np.arange(self.horizon)


def pad_episodes(
    episode: np.ndarray,
    reward: np.ndarray,
    ratio: np.ndarray,
    q_hat: np.ndarray | None = None,
    v_hat: np.ndarray | None = None,
    continuation: np.ndarray | None = None,
    state_ratio: np.ndarray | None = None,
) -> Episodes:
    """Flat per-step arrays (an episode's rows contiguous, in step order) → :class:`Episodes`."""
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    lengths = np.diff(np.r_[starts, len(episode)])
    n, horizon = len(starts), int(lengths.max(initial=0))
    row = np.repeat(np.arange(n), lengths)
    col = np.arange(len(episode)) - np.repeat(starts, lengths)

    def pad(values: np.ndarray | None, fill: float) -> np.ndarray | None:
        if values is None:
            return None
        out = np.full((n, horizon), fill, dtype=np.float64)
        out[row, col] = values
        return out

    mask = np.zeros((n, horizon), dtype=bool)
    mask[row, col] = True
    return Episodes(
        pad(reward, 0.0),
        pad(ratio, 1.0),
        mask,
        pad(q_hat, 0.0),
        pad(v_hat, 0.0),
        pad(continuation, 0.0),
        pad(state_ratio, 0.0),
    )


def continuation_values(
    truncated: np.ndarray,
    has_next_obs: np.ndarray,
    reward: np.ndarray,
    q_hat: np.ndarray,
    next_v_hat: np.ndarray,
    gamma: float,
) -> np.ndarray:
    """Per row: γ·V̂(s′) where a truncated row has its next obs, Q̂(s, a) − r where it has none,
    0 for every other row (see the module docstring)."""
    with_next = truncated & has_next_obs
    without_next = truncated & ~has_next_obs
    return np.where(with_next, gamma * next_v_hat, 0.0) + np.where(
        without_next, q_hat - reward, 0.0
    )
