"""Distribution shift between a baseline's and a candidate's behaviour.

Divergences of binned shares (PSI, Jensen–Shannon), the two-sample Kolmogorov–Smirnov test on
raw values, quantile bins for continuous values, and the drift of a policy's action
distribution over the same held-out contexts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy.stats import ks_2samp

ROW_SUM_TOLERANCE = 1e-3  # how far a row of action probabilities may sum from 1


def population_stability_index(
    expected: ArrayLike, actual: ArrayLike, *, eps: float = 1e-6
) -> float:
    """PSI = Σ_k (a_k − e_k)·ln(a_k / e_k) over bin shares (Siddiqi 2006, "Credit Risk
    Scorecards", ch. 8; Yurdakul 2018): the symmetrised KL divergence KL(a‖e) + KL(e‖a).

    Counts or shares are normalised to shares; a share of 0 (where the log is undefined) is
    floored at ``eps`` and the shares renormalised, so an empty bin costs a large finite amount.
    """
    e = _floored(_shares(expected, "expected"), eps)
    a = _floored(_shares(actual, "actual"), eps)
    _same_bins(e, a)
    return float(((a - e) * np.log(a / e)).sum())


def jensen_shannon_divergence(p: ArrayLike, q: ArrayLike, *, base: float = 2.0) -> float:
    """JS(p‖q) = ½KL(p‖m) + ½KL(q‖m), m = ½(p + q), with 0·log 0 = 0 (Lin 1991); in bits by
    default, then 0 ≤ JS ≤ 1. The square of ``scipy.spatial.distance.jensenshannon``."""
    p_shares = _shares(p, "p")
    q_shares = _shares(q, "q")
    _same_bins(p_shares, q_shares)
    return float(_js_rows(p_shares, q_shares, base))


def ks_statistic(x: ArrayLike, y: ArrayLike) -> tuple[float, float]:
    """Two-sample Kolmogorov–Smirnov D = sup_t |F_x(t) − F_y(t)| and its two-sided p-value
    (Smirnov 1948; ``scipy.stats.ks_2samp``, exact for small samples)."""
    result = ks_2samp(_sample(x, "x"), _sample(y, "y"))
    return float(result.statistic), float(result.pvalue)


def quantile_bins(reference: ArrayLike, bins: int = 10) -> np.ndarray:
    """Bin edges [−∞, q_{1/k}, …, q_{(k−1)/k}, +∞] from the reference sample's quantiles, repeated
    quantiles (ties) merged, so every value falls in a bin and the reference fills each bin
    about equally. Bin j is [edges[j], edges[j+1])."""
    if bins < 1:
        raise ValueError(f"bins must be ≥ 1, got {bins}")
    values = _sample(reference, "reference")
    inner = np.unique(np.quantile(values, np.linspace(0.0, 1.0, bins + 1)[1:-1]))
    return np.concatenate([[-np.inf], inner, [np.inf]])


def histogram_shares(values: ArrayLike, edges: np.ndarray) -> np.ndarray:
    """Share of ``values`` in each bin [edges[j], edges[j+1]), [len(edges) − 1]."""
    x = _sample(values, "values")
    edges = np.asarray(edges, dtype=np.float64)
    if edges.ndim != 1 or len(edges) < 2 or (np.diff(edges) <= 0).any():
        raise ValueError(f"edges must be at least two increasing numbers, got {edges.tolist()}")
    index = np.searchsorted(edges, x, side="right") - 1
    if (index < 0).any() or (index >= len(edges) - 1).any():
        raise ValueError(f"values outside the edges [{edges[0]}, {edges[-1]})")
    return np.bincount(index, minlength=len(edges) - 1) / len(x)


def psi_continuous(
    baseline_values: ArrayLike, candidate_values: ArrayLike, bins: int = 10
) -> float:
    """PSI of the candidate's values against the baseline's, over the baseline's quantile bins."""
    edges = quantile_bins(baseline_values, bins)
    return population_stability_index(
        histogram_shares(baseline_values, edges), histogram_shares(candidate_values, edges)
    )


def mean_action_distribution(probs: ArrayLike) -> np.ndarray:
    """π̄(a) = (1/N) Σ_i π(a | x_i): the policy averaged over N held-out contexts, [N, A] → [A]."""
    return _policy(probs, "probs").mean(0)


def action_drift(baseline_probs: ArrayLike, candidate_probs: ArrayLike) -> dict[str, float]:
    """How far the candidate's actions moved from the baseline's on the same contexts, [N, A]:

        psi, js:          PSI and JS (bits) of the mean action distributions π̄_b and π̄_c;
        mean_context_js:  (1/N) Σ_i JS(π_b(·|x_i) ‖ π_c(·|x_i)).

    The means can agree while every context changes (two policies that swap actions between
    contexts): mean_context_js sees that, psi and js do not.
    """
    b = _policy(baseline_probs, "baseline_probs")
    c = _policy(candidate_probs, "candidate_probs")
    if b.shape != c.shape:
        raise ValueError(
            f"baseline_probs has shape {b.shape}, candidate_probs {c.shape}: the same contexts "
            "and actions are needed"
        )
    mean_b, mean_c = b.mean(0), c.mean(0)
    return {
        "psi": population_stability_index(mean_b, mean_c),
        "js": float(_js_rows(mean_b, mean_c, 2.0)),
        "mean_context_js": float(_js_rows(b, c, 2.0).mean()),
    }


@dataclass(frozen=True)
class DriftThresholds:
    """Drift at or above ``warn`` warns, at or above ``fail`` fails. The defaults are the PSI
    rule of thumb (< 0.1 stable, 0.1–0.25 some shift, ≥ 0.25 major shift; Siddiqi 2006)."""

    warn: float = 0.1
    fail: float = 0.25

    def __post_init__(self) -> None:
        if not 0.0 <= self.warn <= self.fail:
            raise ValueError(f"need 0 ≤ warn ≤ fail, got warn={self.warn}, fail={self.fail}")


def drift_outcome(
    value: float, thresholds: DriftThresholds = DriftThresholds()
) -> Literal["pass", "warn", "fail"]:
    """'fail' when value ≥ fail, 'warn' when value ≥ warn, else 'pass'."""
    if math.isnan(value):
        raise ValueError("the drift value is NaN")
    if value >= thresholds.fail:
        return "fail"
    if value >= thresholds.warn:
        return "warn"
    return "pass"


def _js_rows(p: np.ndarray, q: np.ndarray, base: float) -> np.ndarray:
    """JS along the last axis of share arrays of equal shape (one value per row)."""
    m = 0.5 * (p + q)
    return 0.5 * (_kl_terms(p, m) + _kl_terms(q, m)).sum(-1) / math.log(base)


def _kl_terms(p: np.ndarray, m: np.ndarray) -> np.ndarray:
    """p·ln(p/m), 0 where p = 0 (m > 0 wherever p > 0)."""
    ratio = np.divide(p, m, out=np.ones_like(p), where=p > 0)
    return p * np.log(ratio)


def _shares(x: ArrayLike, name: str) -> np.ndarray:
    s = np.asarray(x, dtype=np.float64)
    if s.ndim != 1 or len(s) == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array of counts or shares")
    if not np.isfinite(s).all() or (s < 0).any():
        raise ValueError(f"{name} must be finite and non-negative, got {s.tolist()}")
    total = s.sum()
    if total <= 0:
        raise ValueError(f"{name} sums to 0: no mass to compare")
    return s / total


def _floored(shares: np.ndarray, eps: float) -> np.ndarray:
    if not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps}")
    floored = np.maximum(shares, eps)
    return floored / floored.sum()


def _same_bins(a: np.ndarray, b: np.ndarray) -> None:
    if len(a) != len(b):
        raise ValueError(f"the distributions have {len(a)} and {len(b)} bins")


def _sample(x: ArrayLike, name: str) -> np.ndarray:
    s = np.asarray(x, dtype=np.float64)
    if s.ndim != 1 or len(s) == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array, got shape {s.shape}")
    if not np.isfinite(s).all():
        raise ValueError(f"{name} has {int((~np.isfinite(s)).sum())} non-finite values")
    return s


def _policy(probs: ArrayLike, name: str) -> np.ndarray:
    """Rows of action probabilities, [N, A], renormalised to sum to exactly 1."""
    p = np.asarray(probs, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] == 0 or p.shape[1] == 0:
        raise ValueError(f"{name} must be a non-empty [N, A] array, got shape {p.shape}")
    if not np.isfinite(p).all() or (p < 0).any():
        raise ValueError(f"{name} must be finite and non-negative probabilities")
    sums = p.sum(1)
    bad = np.abs(sums - 1.0) > ROW_SUM_TOLERANCE
    if bad.any():
        row = int(np.argmax(bad))
        raise ValueError(f"{name} row {row} sums to {sums[row]:.6g}, not 1")
    return p / sums[:, None]
