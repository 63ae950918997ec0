"""Differences of a metric between a candidate and a baseline, with one-sided bounds.

A metric is the mean of per-unit values (one per held-out episode or prompt). Values are
sign-adjusted by the caller (multiplied by −1 where lower is better), so higher is better and

    Δ = mean(candidate) − mean(baseline).

Bounds are studentised bootstrap (bootstrap-t) bounds (Efron & Tibshirani 1993, §12.5; Hall
1992, ch. 3): with T* = (Δ̂* − Δ̂)/ŝe* over B resamples of the units, the one-sided (1 − α)
lower bound is Δ̂ − q_{1−α}(T*)·ŝe. The non-inferiority test of H0: Δ ≤ −ε against
H1: Δ > −ε (ε = 0: superiority) has p = (1 + #{T* ≥ (Δ̂ + ε)/ŝe}) / (1 + B) (Davison &
Hinkley 1997, §4.2), and the order statistic behind q is chosen so that p < α exactly when
the lower bound is above −ε.

When one unit carries so much of the variance that the bootstrap-t interval is no confidence
interval (importance-weighted episodes), the gate also needs a bound whose deviation does not
rest on the central limit theorem: Catoni's M-estimator of the mean (Catoni 2012), whose
influence function grows like log |x|, so no single unit can move it far, and whose deviation
is sub-Gaussian for any distribution with finite variance (:func:`catoni_lower_bound`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import brentq
from scipy.stats import norm

from evals.ope.intervals import bootstrap_draws

MIN_UNITS = 2  # the fewest units per side that have a sample standard deviation


@dataclass(frozen=True)
class DeltaEstimate:
    """Δ̂ with its standard error ŝe and the sorted bootstrap-t statistics T* (ascending, [B]).

    ``sd`` is the per-unit standard deviation behind ŝe: the sd of the differences d_i when
    paired (ŝe = sd/√n); when unpaired, sd = ŝe·√min(n_c, n_b), the sd a paired design with the
    smaller side's n would need for the same ŝe (sd² = var_c + var_b when n_c = n_b). ŝe = 0
    (no spread at all) stores T* = 0 for every resample: the bounds collapse to Δ̂.
    """

    delta: float
    se: float
    sd: float
    n_candidate: int
    n_baseline: int
    paired: bool
    method: str
    t_star: np.ndarray = field(compare=False, repr=False)
    largest_unit_share: float = 0.0  # the most any one unit contributes to ŝe²
    tail_ratio: float = 0.0  # max z² / (2 ln n) of the per-unit values: ≈ 1 for normal tails
    units: tuple[np.ndarray, ...] = field(default=(), compare=False, repr=False)
    # the per-unit values Δ̂ is the mean of: (d,) paired, (candidate, baseline) unpaired

    @property
    def resamples(self) -> int:
        return len(self.t_star)

    def lower_bound(self, alpha: float) -> float:
        """One-sided (1 − α) lower bound Δ̂ − T*_(B−m)·ŝe, with m the most exceedances
        #{T* ≥ t} that still give p < α (−∞ when no B resamples can reach that level)."""
        m = _exceedances_allowed(alpha, self.resamples)
        if m < 0:
            return -math.inf
        if self.se == 0.0:
            return self.delta
        return float(self.delta - self.t_star[self.resamples - m - 1] * self.se)

    def upper_bound(self, alpha: float) -> float:
        """One-sided (1 − α) upper bound Δ̂ − T*_(m+1)·ŝe (+∞ when B is too small for α), the
        mirror image of :meth:`lower_bound`: below ε exactly when
        (1 + #{T* ≤ (Δ̂ − ε)/ŝe}) / (1 + B) < α."""
        m = _exceedances_allowed(alpha, self.resamples)
        if m < 0:
            return math.inf
        if self.se == 0.0:
            return self.delta
        return float(self.delta - self.t_star[m] * self.se)

    def p_above(self, threshold: float) -> float:
        """p-value of H0: Δ ≤ θ against H1: Δ > θ, p = (1 + #{T* ≥ (Δ̂ − θ)/ŝe}) / (1 + B).

        Non-inferiority with margin ε is θ = −ε; superiority by δ is θ = +δ. With ŝe = 0,
        p = 1/(1 + B) when Δ̂ > θ and 1 otherwise (Δ̂ = θ sits in H0).
        """
        t = self._t(threshold)
        exceed = self.resamples - int(np.searchsorted(self.t_star, t, side="left"))
        return (1.0 + exceed) / (1.0 + self.resamples)

    def p_below(self, threshold: float) -> float:
        """p-value of H0: Δ ≥ θ against H1: Δ < θ, p = (1 + #{T* ≤ (Δ̂ − θ)/ŝe}) / (1 + B):
        below α exactly when :meth:`upper_bound` (α) < θ."""
        t = self._t(threshold)
        below = int(np.searchsorted(self.t_star, t, side="right"))
        return (1.0 + below) / (1.0 + self.resamples)

    def robust_lower_bound(self, alpha: float) -> float:
        """Catoni's one-sided (1 − α) lower bound of Δ: on d when paired; unpaired, the
        candidate's lower and the baseline's upper bound at α/2 each (a union bound)."""
        if len(self.units) == 1:
            return catoni_lower_bound(self.units[0], alpha)
        c, b = self._sides()
        return catoni_lower_bound(c, alpha / 2) - catoni_upper_bound(b, alpha / 2)

    def robust_upper_bound(self, alpha: float) -> float:
        """The mirror image of :meth:`robust_lower_bound`."""
        if len(self.units) == 1:
            return catoni_upper_bound(self.units[0], alpha)
        c, b = self._sides()
        return catoni_upper_bound(c, alpha / 2) - catoni_lower_bound(b, alpha / 2)

    def robust_p_above(self, threshold: float) -> float:
        """The smallest α at which :meth:`robust_lower_bound` is above θ (1 when none is)."""
        return _smallest_level(lambda a: self.robust_lower_bound(a) > threshold, self._n_min())

    def robust_p_below(self, threshold: float) -> float:
        """The smallest α at which :meth:`robust_upper_bound` is below θ (1 when none is)."""
        return _smallest_level(lambda a: self.robust_upper_bound(a) < threshold, self._n_min())

    def _sides(self) -> tuple[np.ndarray, np.ndarray]:
        if len(self.units) != 2:
            raise ValueError("this estimate kept no per-unit values; robust bounds need them")
        return self.units[0], self.units[1]

    def _n_min(self) -> int:
        if not self.units:
            raise ValueError("this estimate kept no per-unit values; robust bounds need them")
        return min(len(u) for u in self.units)

    def _t(self, threshold: float) -> float:
        if not math.isfinite(threshold):
            raise ValueError(f"the threshold must be finite, got {threshold}")
        gap = self.delta - threshold
        if self.se == 0.0:
            return math.inf if gap > 0.0 else (-math.inf if gap < 0.0 else 0.0)
        return gap / self.se


def paired_delta(
    candidate: ArrayLike, baseline: ArrayLike, *, resamples: int = 2000, seed: int = 0
) -> DeltaEstimate:
    """Paired bootstrap-t on d_i = c_i − b_i (units aligned by :func:`align_units`):

        Δ̂ = mean(d),  ŝe = sd(d)/√n,  T* = (mean(d*) − Δ̂) / (sd(d*)/√n),

    d* a resample of the n differences with replacement. A resample with sd(d*) = 0 has
    T* = ±∞ by the sign of mean(d*) − Δ̂ (0 when equal): such a draw widens the bounds
    instead of being dropped.
    """
    c = _units(candidate, "candidate")
    b = _units(baseline, "baseline")
    if len(c) != len(b):
        raise ValueError(
            f"a paired comparison needs aligned units: candidate has {len(c)} values, "
            f"baseline has {len(b)}"
        )
    _check_resamples(resamples)
    d = c - b
    n = len(d)
    delta = float(d.mean())
    sd = _sd(d)
    se = sd / math.sqrt(n)
    if se == 0.0:
        t_star = np.zeros(resamples)
    else:
        rng = np.random.default_rng(seed)
        means, variances = _resampled_moments(d, resamples, rng)
        t_star = _studentised(means - delta, variances / n)
    share = largest_share(d)
    return DeltaEstimate(
        delta, se, sd, n, n, True, "paired_bootstrap_t", t_star, share, tail_ratio(share, n), (d,)
    )


def unpaired_delta(
    candidate: ArrayLike, baseline: ArrayLike, *, resamples: int = 2000, seed: int = 0
) -> DeltaEstimate:
    """Unpaired (Welch) bootstrap-t, each side resampled on its own:

        Δ̂ = c̄ − b̄,  ŝe = √(s_c²/n_c + s_b²/n_b),
        T* = ((c̄* − b̄*) − Δ̂) / √(s_c*²/n_c + s_b*²/n_b).

    The sides may differ in size; see :class:`DeltaEstimate` for the sd reported.
    """
    c = _units(candidate, "candidate")
    b = _units(baseline, "baseline")
    _check_resamples(resamples)
    n_c, n_b = len(c), len(b)
    delta = float(c.mean() - b.mean())
    se = math.sqrt(_sd(c) ** 2 / n_c + _sd(b) ** 2 / n_b)
    if se == 0.0:
        t_star = np.zeros(resamples)
    else:
        rng = np.random.default_rng(seed)
        mean_c, var_c = _resampled_moments(c, resamples, rng)
        mean_b, var_b = _resampled_moments(b, resamples, rng)
        t_star = _studentised(mean_c - mean_b - delta, var_c / n_c + var_b / n_b)
    sd = se * math.sqrt(min(n_c, n_b))
    share, ratio = 0.0, 0.0
    if se > 0.0:
        sides = [(largest_share(x), len(x), _sd(x) ** 2 / len(x) / se**2) for x in (c, b)]
        share = max(s * w for s, _, w in sides)
        ratio = max(tail_ratio(s, n) * w for s, n, w in sides)
    return DeltaEstimate(
        delta, se, sd, n_c, n_b, False, "unpaired_bootstrap_t", t_star, share, ratio, (c, b)
    )


def catoni_psi(x: np.ndarray) -> np.ndarray:
    """Catoni's (2012) narrowest influence function ψ(x) = sign(x)·ln(1 + |x| + x²/2): like x
    near 0, like ln |x| far out."""
    return np.sign(x) * np.log1p(np.abs(x) + 0.5 * x * x)


def catoni_width(n: int, delta: float, variance: float) -> float:
    """√(2v·L / (n − 2L)), L = ln(1/δ): with probability ≥ 1 − δ the Catoni estimate is at most
    this far above the mean (and, separately, at most this far below it) for any distribution
    of variance ≤ v (Catoni 2012, Prop. 2.4; Devroye et al. 2016, Thm. 3.1). ∞ when n ≤ 2L."""
    log_term = math.log(1.0 / delta)
    if n <= 2.0 * log_term:
        return math.inf
    return math.sqrt(2.0 * variance * log_term / (n - 2.0 * log_term))


def catoni_mean(values: ArrayLike, delta: float, variance: float) -> float:
    """Catoni's M-estimate of the mean: the θ with Σ_i ψ(s·(x_i − θ)) = 0, with the scale
    s = √(2L / (n·v·(1 + 2L/(n − 2L)))), L = ln(1/δ), tuned to the level its bound is for.

    Each unit's pull on θ grows only like ln |x_i − θ|, so one extreme unit cannot carry the
    estimate the way it carries the sample mean; for light tails it is the mean to first order.
    """
    x = np.asarray(values, dtype=np.float64)
    n, log_term = len(x), math.log(1.0 / delta)
    low, high = float(x.min()), float(x.max())
    if variance <= 0.0 or low == high:
        return float(x.mean())
    if n <= 2.0 * log_term:
        raise ValueError(f"Catoni's bound at δ = {delta:g} needs > {2 * log_term:.1f} units")
    spread = n * variance * (1.0 + 2.0 * log_term / (n - 2.0 * log_term))
    scale = math.sqrt(2.0 * log_term / spread)
    return float(brentq(lambda t: catoni_psi(scale * (x - t)).sum(), low, high, xtol=1e-12))


def catoni_lower_bound(values: ArrayLike, alpha: float, variance: float | None = None) -> float:
    """One-sided (1 − α) lower bound of the mean, θ̂_Catoni − :func:`catoni_width`, guaranteed
    for any distribution whose variance is at most ``variance``. Without it the sample variance
    stands in (−∞ for fewer than 2L units): then the bound is no longer guaranteed in finite
    samples, but it keeps the estimator's bounded influence, and its error rate on heavy-tailed
    importance-weighted values is measured in ``bench/gate_calibration.py``."""
    x = np.asarray(values, dtype=np.float64)
    v = _sd(x) ** 2 if variance is None else float(variance)
    width = catoni_width(len(x), alpha, v)
    if not math.isfinite(width):
        return -math.inf
    return catoni_mean(x, alpha, v) - width


def catoni_upper_bound(values: ArrayLike, alpha: float, variance: float | None = None) -> float:
    """One-sided (1 − α) upper bound of the mean: −(lower bound of −x)."""
    return -catoni_lower_bound(-np.asarray(values, dtype=np.float64), alpha, variance)


def _smallest_level(holds: Callable[[float], bool], n: int, iterations: int = 60) -> float:
    """The smallest α in (0, 1) at which ``holds(α)`` (monotone: true for every larger α), by
    bisection on ln α; 1 when it fails at α → 1. The p-value of a bound family."""
    top = 1.0 - 1e-12
    if not holds(top):
        return 1.0
    lowest = max(math.exp(-n / 2.0) * (1.0 + 1e-9), 1e-300)
    if holds(lowest):
        return lowest
    lo, hi = math.log(lowest), math.log(top)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if holds(math.exp(mid)) else (mid, hi)
    return math.exp(hi)


def tail_ratio(share: float, n: int) -> float:
    """max z² / (2 ln n) from the largest unit's share of the sum of squares, z its distance
    from the mean in standard deviations (max z² = share·(n − 1)). The largest of n normal
    draws has z² ≈ 2 ln n, so the ratio is about 1 for normal tails at any n and grows with
    heavier ones; with importance-weighted episodes it reached tens (bench/gate_calibration)."""
    return share * (n - 1) / (2.0 * math.log(n)) if n > 2 else 0.0


def largest_share(values: np.ndarray) -> float:
    """max_i (x_i − x̄)² / Σ_j (x_j − x̄)²: the share of the sample variance one unit carries.

    A bootstrap-t interval leans on the central limit theorem; when one unit carries a large
    share (heavy-tailed per-unit values, such as importance-weighted episodes), the interval
    is far too narrow in a typical draw and its error rate is not the stated one (the gate's
    calibration, bench/gate_calibration.py); see :func:`tail_ratio`. 0 for constant values."""
    dev = np.asarray(values, dtype=np.float64) - float(np.mean(values))
    total = float(dev @ dev)
    return float((dev * dev).max() / total) if total > 0.0 else 0.0


def align_units(
    candidate_keys: Sequence[str],
    candidate_values: ArrayLike,
    baseline_keys: Sequence[str],
    baseline_values: ArrayLike,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Both sides' values in the candidate's key order, or None when the key sets differ (the
    comparison is then unpaired). A key seen twice on one side is a ValueError."""
    c_index = _key_index(candidate_keys, candidate_values, "candidate")
    b_index = _key_index(baseline_keys, baseline_values, "baseline")
    if c_index.keys() != b_index.keys():
        return None
    c = np.asarray(candidate_values, dtype=np.float64)
    b = np.asarray(baseline_values, dtype=np.float64)
    order = np.fromiter((b_index[k] for k in candidate_keys), dtype=np.int64, count=len(c))
    return c, b[order]


def units_to_decide(estimate: DeltaEstimate, threshold: float, alpha: float) -> int | None:
    """Units (pairs, or units per side) at which the one-sided normal test of Δ against θ would
    decide at the observed sd and Δ̂: the smallest n with z_{1−α}·sd/√n < |Δ̂ − θ|, i.e.
    n = ⌊(z_{1−α}·sd / (Δ̂ − θ))²⌋ + 1, at least 2. None when Δ̂ = θ: no n decides."""
    _check_alpha(alpha)
    gap = estimate.delta - threshold
    if gap == 0.0:
        return None
    ratio = norm.ppf(1.0 - alpha) * estimate.sd / gap
    return max(math.floor(ratio * ratio) + 1, MIN_UNITS)


def robust_units_to_decide(estimate: DeltaEstimate, threshold: float, alpha: float) -> int | None:
    """Units at which Catoni's bound would decide Δ against θ at the observed sd and Δ̂: the
    smallest n with √(2·sd²·L/(n − 2L)) < |Δ̂ − θ|, L = ln(1/α), i.e.
    n = ⌊2L·(1 + sd²/(Δ̂ − θ)²)⌋ + 1 (paired; per side, at α/2, unpaired). None when Δ̂ = θ."""
    _check_alpha(alpha)
    gap = estimate.delta - threshold
    if gap == 0.0:
        return None
    level = alpha if estimate.paired else alpha / 2
    log_term = math.log(1.0 / level)
    spread = estimate.sd if estimate.paired else estimate.sd * math.sqrt(2.0)
    return max(math.floor(2.0 * log_term * (1.0 + (spread / gap) ** 2)) + 1, MIN_UNITS)


def holm(p_values: Sequence[float]) -> np.ndarray:
    """Holm (1979) step-down adjusted p-values, in input order: with p_(1) ≤ … ≤ p_(m),

        p̃_(i) = max_{j ≤ i} min(1, (m − j + 1)·p_(j)).

    Controls the family-wise error rate under any dependence between the tests.
    """
    p = _p_values(p_values)
    m = len(p)
    order = np.argsort(p, kind="stable")
    scaled = (m - np.arange(m)) * p[order]
    adjusted = np.empty(m)
    adjusted[order] = np.minimum(np.maximum.accumulate(scaled), 1.0)
    return adjusted


def benjamini_hochberg(p_values: Sequence[float]) -> np.ndarray:
    """Benjamini & Hochberg (1995) step-up adjusted p-values (q-values), in input order:

        p̃_(i) = min_{j ≥ i} min(1, m·p_(j) / j).

    Controls the false discovery rate for independent or positively dependent tests.
    """
    p = _p_values(p_values)
    m = len(p)
    order = np.argsort(p, kind="stable")
    scaled = m * p[order] / np.arange(1, m + 1)
    adjusted = np.empty(m)
    adjusted[order] = np.minimum(np.minimum.accumulate(scaled[::-1])[::-1], 1.0)
    return adjusted


def _resampled_moments(
    values: np.ndarray, resamples: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sample variance of each of ``resamples`` bootstrap resamples, [B] each.

    Values are centred on their own mean first, so the one-pass Σy² − nȳ² keeps its digits;
    draws come in blocks of bounded size (``bootstrap_draws``)."""
    n = len(values)
    centre = values.mean()
    y = values - centre
    means, variances = [], []
    for draws in bootstrap_draws(n, resamples, rng):
        drawn = y[draws]
        total = drawn.sum(1)
        squares = np.einsum("ij,ij->i", drawn, drawn)
        means.append(centre + total / n)
        variances.append(np.maximum(squares - total * total / n, 0.0) / (n - 1))
    return np.concatenate(means), np.concatenate(variances)


def _studentised(shift: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """Sorted T* = shift/√variance; ±∞ by the sign of shift where variance = 0 (0 if both)."""
    t = np.where(shift > 0, np.inf, np.where(shift < 0, -np.inf, 0.0))
    np.divide(shift, np.sqrt(variance), out=t, where=variance > 0)
    return np.sort(t)


def _exceedances_allowed(alpha: float, resamples: int) -> int:
    """The largest m with (1 + m)/(1 + B) < α, −1 when none (evaluated as p is, so that the
    bound and the p-value never disagree through rounding)."""
    _check_alpha(alpha)
    m = min(max(math.ceil(alpha * (resamples + 1)) - 2, -1), resamples)
    while m < resamples and (m + 2) / (resamples + 1) < alpha:
        m += 1
    while m >= 0 and not (m + 1) / (resamples + 1) < alpha:
        m -= 1
    return m


def _sd(values: np.ndarray) -> float:
    """Sample sd (ddof = 1); exactly 0 when all values are equal."""
    if (values == values[0]).all():
        return 0.0
    return float(values.std(ddof=1))


def _units(values: ArrayLike, side: str) -> np.ndarray:
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"{side} values must be one-dimensional, got shape {x.shape}")
    if len(x) < MIN_UNITS:
        what = "is empty" if len(x) == 0 else f"has {len(x)} value"
        raise ValueError(f"{side} {what}: a standard error needs at least {MIN_UNITS} units")
    bad = ~np.isfinite(x)
    if bad.any():
        first = int(np.argmax(bad))
        raise ValueError(
            f"{side} has {int(bad.sum())} non-finite values (first at index {first}: {x[first]})"
        )
    return x


def _key_index(keys: Sequence[str], values: ArrayLike, side: str) -> dict[str, int]:
    n_values = len(np.asarray(values))
    if len(keys) != n_values:
        raise ValueError(f"{side} has {len(keys)} keys but {n_values} values")
    index: dict[str, int] = {}
    for i, key in enumerate(keys):
        if key in index:
            raise ValueError(f"{side} has key {key!r} twice (positions {index[key]} and {i})")
        index[key] = i
    return index


def _p_values(p_values: Sequence[float]) -> np.ndarray:
    p = np.asarray(p_values, dtype=np.float64)
    if p.ndim != 1:
        raise ValueError(f"p-values must be one-dimensional, got shape {p.shape}")
    if np.isnan(p).any() or (p < 0).any() or (p > 1).any():
        raise ValueError(f"p-values must lie in [0, 1], got {p.tolist()}")
    return p


def _check_alpha(alpha: float) -> None:
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha}")


def _check_resamples(resamples: int) -> None:
    if resamples < 1:
        raise ValueError(f"resamples must be ≥ 1, got {resamples}")
