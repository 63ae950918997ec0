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
