"""Confidence intervals and high-confidence lower bounds for OPE estimates.

The bootstrap resamples episodes by drawing n indices with replacement per resample and
re-evaluating the estimate's column sums on them (gathered, or as multinomial counts through
``Estimate.resampled``): no model is refitted and no Python loop runs per resample.
Lower bounds are one-sided at level 1 − δ and need a stated range [a, b] of the per-episode
values (for example the returns' bounds times the largest weight).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import norm

from evals.ope.estimators import Estimate, _safe_ratio

CHUNK_ELEMENTS = 1 << 22  # resampled indices held in memory at once (B_chunk × n)
GATHER_MAX_COLUMNS = 4  # above this many varying columns, counts × columns is faster


class ReturnBoundError(ValueError):
    """A stated bound of the returns does not hold for the data."""


@dataclass(frozen=True)
class Interval:
    low: float
    high: float
    level: float
    method: str


def bootstrap_draws(n: int, resamples: int, rng: np.random.Generator):
    """Yield blocks of resampled episode indices, [b, n] int64 (row r: n draws with replacement
    from range(n)), ``resamples`` rows in all."""
    block = max(1, min(resamples, CHUNK_ELEMENTS // max(n, 1)))
    done = 0
    while done < resamples:
        b = min(block, resamples - done)
        yield rng.integers(0, n, size=(b, n))
        done += b


def bootstrap_counts(n: int, resamples: int, rng: np.random.Generator):
    """Yield blocks of multinomial(n, 1/n) count vectors, [b, n] float64, ``resamples`` in all."""
    for draws in bootstrap_draws(n, resamples, rng):
        b = len(draws)
        flat = (draws + (np.arange(b) * n)[:, None]).ravel()
        yield np.bincount(flat, minlength=b * n).reshape(b, n).astype(np.float64)


def bootstrap_values(estimate: Estimate, resamples: int, seed: int) -> np.ndarray:
    """The estimate on ``resamples`` bootstrap resamples of the episodes, [resamples].

    With at most ``GATHER_MAX_COLUMNS`` non-constant numerator and denominator columns, each
    resample's column sums are gathered from its draws (Σ_j x[draw_j]; n·c for a constant
    column c); with more, they are counts times columns (``Estimate.resampled``). Both take the
    same draws from ``rng``, so they give the same resamples; gathering a few columns costs less
    than the bincount.
    """
    rng = np.random.default_rng(seed)
    n, k = estimate.n, estimate.numerator.shape[1]
    columns = np.ascontiguousarray(np.concatenate([estimate.numerator, estimate.denominator], 1).T)
    constant = (columns == columns[:, :1]).all(1)
    if n == 0 or (~constant).sum() > GATHER_MAX_COLUMNS:
        parts = [estimate.resampled(c) for c in bootstrap_counts(n, resamples, rng)]
        return np.concatenate(parts)
    parts = []
    for draws in bootstrap_draws(n, resamples, rng):
        sums = np.empty((len(columns), len(draws)))
        for c, column in enumerate(columns):
            sums[c] = n * column[0] if constant[c] else np.take(column, draws).sum(1)
        parts.append(_safe_ratio(sums[:k].T, sums[k:].T).sum(1))
    return np.concatenate(parts)


def percentile_interval(boot: np.ndarray, level: float) -> Interval:
    """Two-sided percentile interval: the (1−level)/2 and (1+level)/2 quantiles (Efron 1979)."""
    alpha = (1.0 - level) / 2.0
    low, high = np.quantile(boot, [alpha, 1.0 - alpha])
    return Interval(float(low), float(high), level, "bootstrap_percentile")


def normal_interval(estimate: Estimate, boot: np.ndarray, level: float) -> Interval:
    """θ̂ ± Φ⁻¹((1+level)/2)·ŝe with the bootstrap standard error ŝe = sd(θ*) (Efron &
    Tibshirani 1993, §13.2, the "standard" interval). Symmetric, so a resample's luck with the
    rare heavy-weight episodes moves its centre but not its shape: on importance-weighted OPE
    estimates it covers more reliably than the percentile or BCa intervals (bench/ope_accuracy)."""
    z = norm.ppf(0.5 + level / 2.0)
    se = float(boot.std(ddof=1)) if len(boot) > 1 else 0.0
    return Interval(estimate.value - z * se, estimate.value + z * se, level, "bootstrap_normal")


def tuned_dr_interval(value: float, own: Interval, dr_value: float) -> Interval:
    """Tuned DR's reported interval: its own bootstrap interval widened on both sides by the
    clipping bias it estimates, b = |DR_c − DR| (unclipped DR is unbiased):

        [own.low − b, own.high + b],  i.e. DR_c ± (z·se_c + b) for the normal interval.

    Its own bootstrap cannot see the bias the clipping buys (it covered the simulator's truth in
    as few as 3% of draws); widened by b, its 95% intervals covered 96% of 52 reliable records
    end to end (bench/ope_accuracy.py --refit, 32 draws), where the hull of its own and DR's
    interval, centred on its point, covered 100% at 1.8× the width."""
    bias = abs(value - dr_value)
    return Interval(own.low - bias, own.high + bias, own.level, own.method)


def bca_interval(estimate: Estimate, boot: np.ndarray, level: float) -> Interval:
    """Bias-corrected and accelerated percentile interval (Efron 1987; Efron & Tibshirani 1993,
    §14.3): bias z0 = Φ⁻¹(P(θ* < θ̂)), acceleration a from the jackknife
    a = Σ(θ̄ − θ_(i))³ / (6 [Σ(θ̄ − θ_(i))²]^{3/2}), quantiles Φ(z0 + (z0+z)/(1 − a(z0+z)))."""
    theta = estimate.value
    below = (boot < theta).mean() + 0.5 * (boot == theta).mean()
    z0 = norm.ppf(np.clip(below, 1e-10, 1 - 1e-10))
    jack = estimate.leave_one_out()
    d = jack.mean() - jack
    denom = 6.0 * (d @ d) ** 1.5
    accel = float((d**3).sum() / denom) if denom > 0 else 0.0
    alpha = (1.0 - level) / 2.0
    quantiles = []
    for z in (norm.ppf(alpha), norm.ppf(1.0 - alpha)):
        quantiles.append(norm.cdf(z0 + (z0 + z) / (1.0 - accel * (z0 + z))))
    low, high = np.quantile(boot, quantiles)
    return Interval(float(low), float(high), level, "bootstrap_bca")


def hoeffding_lower_bound(values: np.ndarray, delta: float, low: float, high: float) -> float:
    """P(μ ≥ x̄ − (b − a)·√(ln(1/δ) / 2n)) ≥ 1 − δ for i.i.d. values in [a, b] (Hoeffding 1963)."""
    _check_range(values, low, high)
    n = len(values)
    return float(values.mean() - (high - low) * math.sqrt(math.log(1.0 / delta) / (2.0 * n)))


def empirical_bernstein_lower_bound(
    values: np.ndarray, delta: float, low: float, high: float
) -> float:
    """x̄ − √(2 s² ln(2/δ)/n) − 7(b − a) ln(2/δ) / (3(n − 1)), s² the unbiased sample variance:
    holds with probability ≥ 1 − δ (Maurer & Pontil 2009, Theorem 4)."""
    _check_range(values, low, high)
    n = len(values)
    if n < 2:
        return float(low)
    log_term = math.log(2.0 / delta)
    s2 = values.var(ddof=1)
    width = math.sqrt(2.0 * s2 * log_term / n) + 7.0 * (high - low) * log_term / (3.0 * (n - 1))
    return float(values.mean() - width)


def truncated_lower_bound(values: np.ndarray, delta: float, threshold: float) -> float:
    """Thomas, Theocharous & Ghavamzadeh (2015), Theorem 1 with one threshold c: for values
    X ≥ 0, Y = min(X, c) has E[Y] ≤ E[X], and the empirical-Bernstein bound on Y ∈ [0, c] is a
    1 − δ lower bound on E[X]. Truncating heavy importance weights trades a little bias (down,
    so the bound stays valid) for a much smaller range term."""
    if (values < 0).any():
        raise ValueError("the truncated bound needs non-negative values (shift returns first)")
    return empirical_bernstein_lower_bound(np.minimum(values, threshold), delta, 0.0, threshold)


def best_truncation(values: np.ndarray, delta: float, n_final: int) -> float:
    """The threshold c that maximises the truncated bound predicted for ``n_final`` values,
    chosen on a separate split as Thomas et al. (2015, §4) do, so the final bound stays valid."""
    candidates = np.unique(np.quantile(values, np.linspace(0.5, 1.0, 51)))
    candidates = candidates[candidates > 0]
    if candidates.size == 0:
        return 1.0
    log_term = math.log(2.0 / delta)

    def predicted(c: float) -> float:
        y = np.minimum(values, c)
        return (
            y.mean()
            - math.sqrt(2.0 * y.var(ddof=1) * log_term / n_final)
            - 7.0 * c * log_term / (3.0 * (n_final - 1))
        )

    return float(max(candidates, key=predicted))


def truncated_is_lower_bound(
    weights: np.ndarray,
    returns: np.ndarray,
    return_low: float,
    confidence: float,
    choose: np.ndarray,
) -> float:
    """High-confidence lower bound on J(π) by trajectory importance sampling (Thomas,
    Theocharous & Ghavamzadeh 2015, "High confidence off-policy evaluation"):

        X_i = w_i·(G_i − G_lo) ≥ 0,   E_μ[X] ≤ J(π) − G_lo   (equality under full support),

    so G_lo + ``truncated_lower_bound`` of the X outside ``choose`` (episode mask [n]), its
    threshold c chosen on the X inside it, holds with probability ≥ ``confidence``. It needs a
    stated lower bound G_lo of every discounted return and no bound on the weights, and stays
    valid at any effective sample size (a support gap only makes it more conservative). It is
    never below the trivial bound G_lo (E[X] ≥ 0), which is what fewer than two episodes on
    either side of the split give.
    """
    weights, returns = np.asarray(weights, np.float64), np.asarray(returns, np.float64)
    if returns.min(initial=np.inf) < return_low:
        raise ReturnBoundError(
            f"an episode's discounted return {returns.min():.6g} is below the stated lower "
            f"bound {return_low:.6g}: the bound must hold for every episode"
        )
    x = weights * (returns - return_low)
    delta = 1.0 - confidence
    pre, post = x[choose], x[~choose]
    if len(pre) < 2 or len(post) < 2:
        return float(return_low)
    threshold = best_truncation(pre, delta, len(post))
    return float(return_low + max(0.0, truncated_lower_bound(post, delta, threshold)))


def _check_range(values: np.ndarray, low: float, high: float) -> None:
    if low >= high:
        raise ValueError(f"the stated range [{low}, {high}] is empty")
    if values.min() < low or values.max() > high:
        raise ValueError(
            f"values span [{values.min():.4g}, {values.max():.4g}], outside the stated bound "
            f"[{low}, {high}]: a concentration bound needs a true bound"
        )
