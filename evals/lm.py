"""How good a reward model or a language-model policy is: pure functions over arrays.

Reward models are judged on held-out preference pairs (accuracy, Bradley–Terry loss, the
calibration of σ(Δ), whether the reward tracks length) beside the Bayes-optimal accuracy of
the same pairs when the true preference probabilities are known. Policies are judged per
prompt; ``mean_record`` turns per-prompt values into a metric record with a t interval.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import stats

from evals.calibration import classwise_calibration_error, reliability_bins
from evals.records import MetricRecord


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, dtype=np.float64)))


def pairwise_metrics(
    r_chosen: np.ndarray, r_rejected: np.ndarray, n_bins: int = 10
) -> dict[str, Any]:
    """Accuracy 1[r_c > r_r] (ties count ½), BT loss mean −log σ(r_c − r_r), and the ECE of
    p = σ(r_c − r_r) read both ways (p for the chosen side, 1 − p for the rejected one), so a
    calibrated model has observed frequency = predicted probability in every bin."""
    delta = np.asarray(r_chosen, np.float64) - np.asarray(r_rejected, np.float64)
    p = sigmoid(delta)
    probs = np.stack([1.0 - p, p], axis=1)
    bins = reliability_bins(probs, np.ones(len(p), dtype=np.int64), n_bins)
    accuracy = (delta > 0) + 0.5 * (delta == 0)
    return {
        "accuracy": float(accuracy.mean()) if len(p) else float("nan"),
        "per_pair_correct": accuracy.astype(np.float64),
        "bt_loss": float(np.logaddexp(0.0, -delta).mean()) if len(p) else float("nan"),
        "ece": classwise_calibration_error(bins),
        "reliability": {
            "predicted": _nan_to_none(bins["predicted"]),
            "observed": _nan_to_none(bins["observed"]),
            "count": bins["count"].astype(int).tolist(),
        },
    }


def bayes_optimal_accuracy(q_chosen: np.ndarray) -> dict[str, float]:
    """Accuracy of the Bayes classifier that knows q = P(chosen ≻ rejected) for each pair (but
    not which annotator labelled it): it predicts the side with q > ½. ``expected`` is its mean
    accuracy over label draws, mean max(q, 1 − q); ``realised`` its accuracy on these labels,
    mean 1[q > ½] (½ for q = ½). No reward model can beat ``expected`` on average."""
    q = np.asarray(q_chosen, np.float64)
    realised = (q > 0.5) + 0.5 * (q == 0.5)
    return {"expected": float(np.maximum(q, 1 - q).mean()), "realised": float(realised.mean())}


def length_correlation(rewards: np.ndarray, lengths: np.ndarray) -> dict[str, float]:
    """Pearson and Spearman correlation of reward with completion length (NaN if constant)."""
    rewards, lengths = np.asarray(rewards, np.float64), np.asarray(lengths, np.float64)
    if len(rewards) < 3 or np.ptp(rewards) == 0 or np.ptp(lengths) == 0:
        return {"pearson": float("nan"), "spearman": float("nan")}
    return {
        "pearson": float(stats.pearsonr(rewards, lengths).statistic),
        "spearman": float(stats.spearmanr(rewards, lengths).statistic),
    }


def mean_interval(values: np.ndarray, level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): the Student-t interval mean ± t·s/√n of i.i.d. per-unit values."""
    values = np.asarray(values, np.float64)
    n = len(values)
    mean = float(values.mean()) if n else float("nan")
    if n < 2:
        return mean, float("nan"), float("nan")
    half = float(stats.t.ppf(0.5 + level / 2, n - 1) * values.std(ddof=1) / np.sqrt(n))
    return mean, mean - half, mean + half


def mean_record(
    name: str,
    values: np.ndarray,
    higher_is_better: bool | None,
    method: str,
    level: float = 0.95,
    **fields: Any,
) -> MetricRecord:
    """A metric record (DESIGN.md "Estimates are records") of the mean of per-unit values."""
    mean, low, high = mean_interval(values, level)
    return MetricRecord(
        name=name,
        value=mean,
        ci_low=low,
        ci_high=high,
        level=level,
        method=f"{method}+t_interval",
        n=len(values),
        higher_is_better=higher_is_better,
        **fields,
    )


def sequence_kl(policy_logps: np.ndarray, reference_logps: np.ndarray) -> np.ndarray:
    """k1 estimate of KL(π‖πref) per sampled sequence y ~ π: log π(y|x) − log πref(y|x)
    (unbiased for the sequence-level KL; its mean over samples is the KL)."""
    return np.asarray(policy_logps, np.float64) - np.asarray(reference_logps, np.float64)


def _nan_to_none(values: np.ndarray) -> list[float | None]:
    return [None if np.isnan(v) else float(v) for v in values]
