"""Point estimators of a target policy's value from logged episodes.

Every estimator is written as a sum of self-normalised columns,

    V̂ = Σ_k (Σ_i N_ik) / (Σ_i D_ik),

with one row per episode. Plain estimators (IS, PDIS, DR, DM) have a single column with
D_i = 1, so V̂ is a mean of per-episode values; weighted ones (WIS, WPDIS, WDR) normalise by the
summed weights, per time step where the estimator does. The same N and D give the bootstrap
(resample rows), the jackknife (drop a row) and per-episode values for paired comparisons,
without refitting anything.

Notation: w_t = Π_{k≤t} π(a_k|s_k)/μ(a_k|s_k), w_{−1} = 1; G = Σ_t γ^t r_t; c_t is the model
value of a cut-off episode's unlogged rest at its last logged step (0 elsewhere, see
``evals.ope.episodes``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from evals.ope.episodes import Episodes


@dataclass(frozen=True)
class Estimate:
    """V̂ = Σ_k Σ_i numerator[i, k] / Σ_i denominator[i, k]."""

    method: str
    numerator: np.ndarray
    denominator: np.ndarray

    @property
    def n(self) -> int:
        return self.numerator.shape[0]

    @property
    def value(self) -> float:
        return float(_safe_ratio(self.numerator.sum(0), self.denominator.sum(0)).sum())

    def per_episode(self) -> np.ndarray:
        """Per-episode contributions whose mean is :attr:`value` (for paired comparisons)."""
        return self.n * _safe_ratio(self.numerator, self.denominator.sum(0)).sum(1)

    def resampled(self, counts: np.ndarray) -> np.ndarray:
        """V̂ on resampled data: counts [B, n] of how often each episode is drawn → [B]."""
        return _safe_ratio(counts @ self.numerator, counts @ self.denominator).sum(1)

    def leave_one_out(self) -> np.ndarray:
        """V̂ without episode i, for every i → [n] (jackknife)."""
        num, den = self.numerator.sum(0), self.denominator.sum(0)
        return _safe_ratio(num - self.numerator, den - self.denominator).sum(1)


def _safe_ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """num/den, with 0 where a column carries no weight at all (den = 0)."""
    den = np.broadcast_to(den, np.broadcast_shapes(np.shape(num), np.shape(den)))
    return np.divide(num, den, out=np.zeros(den.shape), where=den != 0)


def _mean_of(method: str, values: np.ndarray) -> Estimate:
    return Estimate(method, values[:, None].astype(np.float64), np.ones((len(values), 1)))


def returns(ep: Episodes, gamma: float) -> np.ndarray:
    """G_i = Σ_t γ^t r_t, [n]."""
    return ep.reward @ ep.discounts(gamma)


def is_estimate(ep: Episodes, gamma: float) -> Estimate:
    """Trajectory-wise importance sampling: mean_i w_{T_i} G_i (Precup et al. 2000)."""
    return _mean_of("is", ep.cumulative_weights()[:, -1] * returns(ep, gamma))


def wis_estimate(ep: Episodes, gamma: float) -> Estimate:
    """Weighted IS: Σ_i w_{T_i} G_i / Σ_i w_{T_i}; biased, consistent, within the returns' range."""
    w = ep.cumulative_weights()[:, -1]
    return Estimate("wis", (w * returns(ep, gamma))[:, None], w[:, None])


def pdis_estimate(ep: Episodes, gamma: float) -> Estimate:
    """Per-decision IS: mean_i Σ_t γ^t w_t r_t — a reward is weighted only by the past."""
    return _mean_of("pdis", (ep.cumulative_weights() * ep.reward) @ ep.discounts(gamma))


def wpdis_estimate(ep: Episodes, gamma: float) -> Estimate:
    """Weighted PDIS: Σ_t γ^t Σ_i w_it r_it / Σ_i w_it."""
    w = ep.cumulative_weights()
    return Estimate("wpdis", w * ep.reward * ep.discounts(gamma), w)


def dm_estimate(ep: Episodes) -> Estimate:
    """Direct method: mean_i V̂(s_0^i) from a fitted Q (FQE) or reward model."""
    _need_model(ep)
    return _mean_of("dm", ep.v_hat[:, 0])


def dr_estimate(ep: Episodes, gamma: float) -> Estimate:
    """Per-decision doubly robust (Jiang & Li 2016, eq. 7 unrolled):

        V̂_DR = mean_i Σ_t γ^t [w_t (r_t + c_t − Q̂(s_t, a_t)) + w_{t−1} V̂(s_t)].

    Unbiased when the weights are right whatever Q̂ is; exact when Q̂ is the true Q^π.
    """
    _need_model(ep)
    w = ep.cumulative_weights()
    w_prev = _previous(w, 1.0)
    per_step = w * _residual(ep) + w_prev * ep.v_hat
    return _mean_of("dr", per_step @ ep.discounts(gamma))


def wdr_estimate(ep: Episodes, gamma: float) -> Estimate:
    """Weighted doubly robust (Thomas & Brunskill 2016, eq. 10): DR with w_t and w_{t−1}
    replaced by their self-normalised versions w_t/Σ_j w_jt and w_{t−1}/Σ_j w_{j,t−1}."""
    _need_model(ep)
    w = ep.cumulative_weights()
    w_prev = _previous(w, 1.0)
    g = ep.discounts(gamma)
    numerator = np.concatenate([w * _residual(ep) * g, w_prev * ep.v_hat * g], axis=1)
    return Estimate("wdr", numerator, np.concatenate([w, w_prev], axis=1))


def marginal_dr_estimate(ep: Episodes, gamma: float) -> Estimate:
    """Marginalised doubly robust (Kallus & Uehara 2020, "Double reinforcement learning",
    finite-horizon form): DR with the cumulative weight w_{t−1} replaced by the marginal state
    ratio ŵ_t(s_t) ≈ d^π_t(s_t)/d^μ_t(s_t),

        V̂_MDR = mean_i [V̂(s_0) + Σ_t γ^t ŵ_t ρ_t (r_t + c_t + γ V̂(s_{t+1}) − Q̂(s_t, a_t))],

    V̂(s_{t+1}) = 0 after an episode's last logged step (c_t completes a cut-off one). It is
    consistent when either ŵ or Q̂ is right, equals DR when ŵ_t = w_{t−1}, and its variance
    does not grow with the product of the per-step ratios.
    """
    _need_model(ep)
    if ep.state_ratio is None:
        raise ValueError("marginalised DR needs state_ratio from a state-ratio model")
    v_next = np.concatenate([ep.v_hat[:, 1:], np.zeros((ep.n, 1))], axis=1)
    correction = ep.state_ratio * ep.ratio * (_residual(ep) + gamma * v_next) * ep.mask
    return _mean_of("mdr", ep.v_hat[:, 0] + correction @ ep.discounts(gamma))


def tuned_dr_estimate(ep: Episodes, gamma: float, z: float = 2.0) -> tuple[Estimate, float]:
    """DR with its cumulative weights clipped at the threshold that minimises an estimate of
    its mean squared error, se_c² + b_c², over the grid c = 1, 2, 4, … up to the largest
    weight, then no clip. The bias b_c is estimated as MAGIC does (Thomas & Brunskill 2016,
    §6): the distance from DR_c to the interval DR ± z·se of unclipped (unbiased) DR, 0 inside
    it. Heavy weights are clipped when the variance they add is larger than the bias their
    clipping can be shown to cost. Returns the estimate (method 'dr_tuned') and the chosen
    threshold (inf: no clip). Its own bootstrap interval ignores the clipping bias (it covered
    the simulator's truth in as few as 3% of draws); ``evaluate_target`` reports
    :func:`evals.ope.intervals.tuned_dr_interval` instead: its own interval widened by the
    estimated clipping bias |DR_c − DR| on both sides."""
    top = float(ep.cumulative_weights().max(initial=1.0))
    grid = [2.0**k for k in range(int(np.ceil(np.log2(max(top, 1.0)))))] + [np.inf]
    candidates = [dr_estimate(ep if np.isinf(c) else clip_ratios(ep, c), gamma) for c in grid]
    best = _least_estimated_mse(candidates, z)
    chosen = candidates[best]
    return Estimate("dr_tuned", chosen.numerator, chosen.denominator), grid[best]


def switch_dr_estimate(ep: Episodes, tau: float) -> Estimate:
    """Switch doubly robust for single-step (bandit) episodes (Wang, Agarwal & Dudík 2017):

        V̂_Switch = mean_i [V̂(x_i) + 1{w_i ≤ τ}·w_i·(r_i + c_i − Q̂(x_i, a_i))],

    the DR correction kept where the weight is at most τ and dropped (the model's value alone)
    where it is larger. τ = ∞ is DR; τ below every weight is DM. The same definition as Open
    Bandit Pipeline's ``SwitchDoublyRobust`` with ``lambda_ = τ``.
    """
    _need_model(ep)
    if ep.horizon != 1:
        raise ValueError(
            f"Switch-DR is defined for single-step (bandit) episodes; these have up to "
            f"{ep.horizon} steps"
        )
    w = ep.ratio[:, 0]
    kept = np.where(w <= tau, w, 0.0)
    return _mean_of("switch_dr", ep.v_hat[:, 0] + kept * _residual(ep)[:, 0])


def tuned_switch_dr_estimate(ep: Episodes) -> tuple[Estimate, float]:
    """Switch-DR at the threshold τ with the least estimated MSE, se_τ² + b_τ², over τ = every
    distinct logged weight and ∞. The bias b_τ is estimated directly, as the mean of the
    corrections the switch drops, mean_i 1{w_i > τ}·w_i·(r_i − Q̂_i) = DR − Switch_τ (Open
    Bandit Pipeline's direct bias estimate; Wang et al. 2017 also choose τ by an MSE estimate).
    On 200- and 1,000-row logs of 5 actions this rule was never more than 8% worse than DR with a
    reward model biased by +0.15 or +0.3, and 21–32% better with an unbiased noisy one, where
    the tuned-DR rule (bias within 2 se of DR counted as none) was 85–140% worse under bias.
    Returns the estimate and τ (inf: no switch, i.e. DR)."""
    grid = [*np.unique(ep.ratio[:, 0]).tolist(), np.inf]
    candidates = [switch_dr_estimate(ep, tau) for tau in grid]
    best = _least_estimated_mse(candidates, z=0.0)
    return candidates[best], grid[best]


def _least_estimated_mse(candidates: list[Estimate], z: float) -> int:
    """Index of the candidate with the least se² + b², b = its distance from the interval
    V̂ ± z·se of the last candidate V̂, the unbiased one (z > 0: MAGIC's bias estimate)."""
    se = np.array([_standard_error(est.per_episode()) for est in candidates])
    values = np.array([est.value for est in candidates])
    bias = np.maximum(np.abs(values - values[-1]) - z * se[-1], 0.0)
    return int(np.argmin(se**2 + bias**2))


def _standard_error(values: np.ndarray) -> float:
    return float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else 0.0


def clip_ratios(ep: Episodes, max_weight: float) -> Episodes:
    """Episodes whose cumulative weights are capped at ``max_weight`` (per-step ratios rescaled
    so that w_t = min(w_t, c)). Lowers variance; the bias it buys is reported by
    :func:`clipping_bias_bound`."""
    w = ep.cumulative_weights()
    clipped = np.minimum(w, max_weight)
    prev = _previous(clipped, 1.0)
    ratio = np.divide(clipped, prev, out=np.ones_like(clipped), where=prev > 0)
    return dataclasses.replace(ep, ratio=ratio)


def clipping_bias_bound(ep: Episodes, max_weight: float, reward_bound: float, gamma: float):
    """An estimate of the largest bias clipping can add to PDIS: Σ_t γ^t R_max·mean_i (w_t − c)+,
    the weight mass removed times the largest reward it could have multiplied."""
    excess = np.maximum(ep.cumulative_weights() - max_weight, 0.0) * ep.mask
    return float(reward_bound * (excess.mean(0) @ ep.discounts(gamma)))


def _residual(ep: Episodes) -> np.ndarray:
    """r_t + c_t − Q̂(s_t, a_t)."""
    residual = ep.reward - ep.q_hat
    return residual if ep.continuation is None else residual + ep.continuation


def _previous(w: np.ndarray, first: float) -> np.ndarray:
    return np.concatenate([np.full((w.shape[0], 1), first), w[:, :-1]], axis=1)


def _need_model(ep: Episodes) -> None:
    if ep.q_hat is None or ep.v_hat is None:
        raise ValueError("this estimator needs q_hat and v_hat from a fitted value model (FQE)")
