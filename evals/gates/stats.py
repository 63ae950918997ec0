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
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike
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
        delta, se, sd, n, n, True, "paired_bootstrap_t", t_star, share, tail_ratio(share, n)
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
        delta, se, sd, n_c, n_b, False, "unpaired_bootstrap_t", t_star, share, ratio
    )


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
