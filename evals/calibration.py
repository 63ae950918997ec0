"""How trustworthy a model's probabilities are: negative log-likelihood and calibration error."""

from __future__ import annotations

import numpy as np

PROB_FLOOR = 1e-12


def mean_nll(probs: np.ndarray, labels: np.ndarray) -> float:
    """−mean log p(y_i | x_i) for probabilities [N, K] and integer labels [N] (nats)."""
    p = probs[np.arange(len(labels)), labels]
    return float(-np.log(np.maximum(p, PROB_FLOOR)).mean())


def expected_calibration_error(probs: np.ndarray, labels: np.ndarray, n_bins: int = 15) -> float:
    """ECE = Σ_b (n_b / N)·|acc_b − conf_b| over equal-width bins of the top-class confidence
    (Guo et al. 2017, eq. 3): 0 for a perfectly calibrated classifier."""
    confidence = probs.max(1)
    correct = (probs.argmax(1) == labels).astype(np.float64)
    bins = np.minimum((confidence * n_bins).astype(np.int64), n_bins - 1)
    acc = np.bincount(bins, weights=correct, minlength=n_bins)
    conf = np.bincount(bins, weights=confidence, minlength=n_bins)
    return float(np.abs(acc - conf).sum() / max(len(labels), 1))


def fit_temperature(logits: np.ndarray, labels: np.ndarray) -> float:
    """The T > 0 minimising the NLL of softmax(logits / T) on held-out labels: temperature
    scaling (Guo et al. 2017, §4.2), which fixes over-confidence without changing the argmax."""
    from scipy.optimize import minimize_scalar

    logits = np.asarray(logits, np.float64)

    def nll(log_t: float) -> float:
        z = logits / np.exp(log_t)
        z = z - z.max(1, keepdims=True)
        log_probs = z - np.log(np.exp(z).sum(1, keepdims=True))
        return float(-log_probs[np.arange(len(labels)), labels].mean())

    result = minimize_scalar(nll, bounds=(np.log(0.05), np.log(20.0)), method="bounded")
    return float(np.exp(result.x))


def reliability_bins(
    probs: np.ndarray, labels: np.ndarray, n_bins: int = 10
) -> dict[str, np.ndarray]:
    """A reliability diagram over every (row, action) pair: equal-width bins of the predicted
    p(a | x); per bin the mean prediction, the observed frequency of a, and the count. A
    propensity model is calibrated when the two agree, which is what importance weights
    1/μ̂(a|x) need for every action, not only the top one."""
    n, k = probs.shape
    p = probs.ravel()
    hit = (labels[:, None] == np.arange(k)[None, :]).ravel().astype(np.float64)
    bins = np.minimum((p * n_bins).astype(np.int64), n_bins - 1)
    count = np.bincount(bins, minlength=n_bins).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        predicted = np.bincount(bins, weights=p, minlength=n_bins) / count
        observed = np.bincount(bins, weights=hit, minlength=n_bins) / count
    return {"predicted": predicted, "observed": observed, "count": count}


def classwise_calibration_error(bins: dict[str, np.ndarray]) -> float:
    """Σ_b (n_b / N)·|observed_b − predicted_b| over the bins of :func:`reliability_bins`."""
    count = bins["count"]
    seen = count > 0
    gap = np.abs(bins["observed"][seen] - bins["predicted"][seen])
    return float((count[seen] * gap).sum() / max(count.sum(), 1.0))
