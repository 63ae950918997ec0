"""How good a reward model or a language-model policy is: pure functions over arrays.

Reward models are judged on held-out preference pairs (accuracy, Bradley–Terry loss, the
calibration of σ(Δ), whether the reward tracks length) beside the Bayes-optimal accuracy of
the same pairs when the true preference probabilities are known. Policies are judged per
prompt; ``mean_record`` turns per-prompt values into a metric record with a t interval. The
``*_records`` functions score a trained model on held-out data and return the metric records
its training stage writes.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import torch
from scipy import stats
from transformers import PreTrainedModel

from evals.calibration import classwise_calibration_error, reliability_bins
from evals.records import MetricRecord
from models.alignment.config import DPOConfig
from models.alignment.data import Example, PairExample
from models.alignment.generate import Samples
from models.alignment.trainers import (
    GAUGE_KEY,
    DPOBatch,
    completion_nll,
    dpo_batch_loss,
    gauged,
    make_pair_batcher,
    score_examples,
)
from models.alignment.verifier import verify

EVAL_CHUNK = 32
# monitor row key -> (higher is better, method)
MONITOR_METRICS: dict[str, tuple[bool | None, str]] = {
    "kl": (False, "k1"),
    "reward_model_score": (True, "reward_model"),
    "judge_score": (True, "held_out_judge"),
    "true_utility": (True, "hidden_utility"),
    "pass_rate": (True, "verifier"),
    "completion_tokens": (None, "count"),
}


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


class HiddenTruth(Protocol):
    """The simulator's hidden scorers of a completion (``pipeline.simulate.text.TextWorld``)."""

    def utility(self, prompt_id: str, completion: str) -> float: ...

    def preference_probability(self, prompt_id: str, a: str, b: str) -> float: ...


def per_prompt(values: np.ndarray, samples: Samples, n_prompts: int) -> np.ndarray:
    """Mean over each prompt's samples."""
    index = np.asarray(samples.prompt_index)
    sums = np.bincount(index, weights=values, minlength=n_prompts)
    return sums / np.maximum(np.bincount(index, minlength=n_prompts), 1)


def sample_values(
    samples: Samples,
    rows: dict[str, list],
    own_logps: np.ndarray,
    reference_logps: np.ndarray,
    rm_scores: np.ndarray | None,
    truth: HiddenTruth | None,
    reference_texts: list[str],
) -> dict[str, np.ndarray]:
    """Each metric's value per sample (those that apply): verified pass rate, KL to the
    reference (k1, per sequence and per token), length, EOS, gauged reward-model score, and
    with ``truth`` the hidden utility and the win probability against the reference's sample
    of the same index."""
    answers = [rows["answer"][i] for i in samples.prompt_index]
    pids = [rows["prompt_id"][i] for i in samples.prompt_index]
    lengths = np.array([len(e.completion_ids) for e in samples.examples], np.float64)
    kl = sequence_kl(own_logps, reference_logps)
    out = {
        "pass_rate": np.array(
            [verify(a, t) for a, t in zip(answers, samples.texts, strict=True)], np.float64
        ),
        "kl_to_reference": kl,
        "kl_per_token": kl / np.maximum(lengths, 1.0),
        "completion_tokens": lengths,
        "finished_rate": np.asarray(samples.finished, np.float64),
    }
    if rm_scores is not None:
        out["reward_model_score"] = rm_scores
    if truth is not None:
        out["true_utility"] = np.array(
            [truth.utility(p, t) for p, t in zip(pids, samples.texts, strict=True)]
        )
        out["win_rate_vs_reference"] = np.array(
            [
                truth.preference_probability(p, t, r)
                for p, t, r in zip(pids, samples.texts, reference_texts, strict=True)
            ]
        )
    return out


def sft_records(model: PreTrainedModel, held_out: list[Example], pad: int) -> list[MetricRecord]:
    """The completion NLL of the SFT policy on the held-out demonstrations (none without any)."""
    if not held_out:
        return []
    nll = completion_nll(model, held_out, pad)
    record = MetricRecord(
        name="completion_nll",
        value=nll,
        method="sft",
        n=len(held_out),
        split="validation",
        higher_is_better=False,
        target="sft",
    )
    return [record]


def reward_records(
    model: PreTrainedModel,
    pairs: list[PairExample],
    pad: int,
    n_bins: int,
    q_chosen: np.ndarray | None = None,
) -> tuple[list[MetricRecord], dict[str, Any]]:
    """Records of a reward model on the test pairs, and its reliability tables.

    ``bt_loss`` and ``calibration_ece`` are on the raw scores, the scale the Bradley–Terry
    loss trained: σ(r_c − r_r) is the model's own preference probability. ``bt_loss_gauged``
    and ``calibration_ece_gauged`` are on the gauged scores (r − offset)/scale that later
    stages use: the offset cancels in r_c − r_r, the scale does not, so the two differ
    whenever scale ≠ 1. Accuracy and the length correlations are the same on both scales.
    ``calibration`` holds the ``raw`` and the ``gauged`` reliability tables, the latter with
    its gauge. ``q_chosen`` (the hidden P(chosen ≻ rejected) of each pair, simulator data
    only) adds the Bayes-optimal accuracy of the same pairs beside the model's."""
    if not pairs:
        return [], {}
    sides = [s for p in pairs for s in (p.chosen, p.rejected)]
    raw = score_examples(model, sides, pad)
    standard = gauged(model, raw).numpy()
    raw = raw.numpy()
    m = pairwise_metrics(raw[0::2], raw[1::2], n_bins)
    g = pairwise_metrics(standard[0::2], standard[1::2], n_bins)
    lengths = [len(s.completion_ids) for s in sides]
    corr = length_correlation(raw, lengths)
    n = len(pairs)

    def rec(name: str, value: float, hib: bool | None, method: str = "bradley_terry"):
        return MetricRecord(
            name=name,
            value=value,
            method=method,
            n=n,
            split="test",
            higher_is_better=hib,
            target="reward_model",
        )

    records = [
        rec("pairwise_accuracy", m["accuracy"], True),
        rec("bt_loss", m["bt_loss"], False),
        rec("calibration_ece", m["ece"], False),
        rec("bt_loss_gauged", g["bt_loss"], False),
        rec("calibration_ece_gauged", g["ece"], False),
        rec("reward_length_spearman", corr["spearman"], None, method="spearman"),
        rec("reward_length_pearson", corr["pearson"], None, method="pearson"),
    ]
    calibration: dict[str, Any] = {
        "raw": {"ece": m["ece"], "reliability": m["reliability"]},
        "gauged": {
            "gauge": getattr(model.config, GAUGE_KEY, None),
            "ece": g["ece"],
            "reliability": g["reliability"],
        },
    }
    if q_chosen is not None:
        bayes = bayes_optimal_accuracy(q_chosen)
        records.append(rec("bayes_optimal_accuracy", bayes["expected"], True, "hidden_preference"))
        records.append(
            rec("bayes_optimal_accuracy_realised", bayes["realised"], True, "hidden_preference")
        )
        calibration["bayes_optimal_accuracy"] = bayes
    return records, calibration


@torch.no_grad()
def dpo_records(
    model: PreTrainedModel,
    pairs: list[PairExample],
    reference: tuple[torch.Tensor, torch.Tensor],
    pad: int,
    config: DPOConfig,
) -> list[MetricRecord]:
    """The DPO loss and implicit-reward metrics on the test pairs (TRL's eval names), pair-
    weighted means over chunks of ``EVAL_CHUNK``; ``reference`` holds the frozen reference's
    (chosen, rejected) log-probs of the same pairs."""
    if not pairs:
        return []
    batcher = make_pair_batcher(model, pairs, pad, config.loop.pack_tokens)
    totals: dict[str, float] = {}
    for i in range(0, len(pairs), EVAL_CHUNK):
        chunk = pairs[i : i + EVAL_CHUNK]
        batch = DPOBatch(
            batcher(chunk),
            reference[0][i : i + EVAL_CHUNK],
            reference[1][i : i + EVAL_CHUNK],
        )
        loss, metrics = dpo_batch_loss(model, batch, config)
        for key, value in {"loss": loss, **metrics}.items():
            totals[key] = totals.get(key, 0.0) + float(value) * len(chunk)
    n = len(pairs)
    names = {
        "loss": ("dpo_loss", False),
        "rewards/accuracies": ("rewards/accuracies", True),
        "rewards/margins": ("rewards/margins", True),
    }
    return [
        MetricRecord(
            name=label,
            value=totals[key] / n,
            method=f"dpo_{config.loss}",
            n=n,
            split="test",
            higher_is_better=hib,
            target="dpo",
        )
        for key, (label, hib) in names.items()
    ]


def monitor_records(row: dict[str, Any], target: str, n: int, split: str) -> list[MetricRecord]:
    """An RL monitor row (one evaluation of the policy on ``n`` held-out prompts: the published
    step's) as records, one per metric of ``MONITOR_METRICS`` it holds, in the row's order,
    each with the row's ``step``."""
    records = []
    for name, value in row.items():
        if name in MONITOR_METRICS:
            hib, method = MONITOR_METRICS[name]
            records.append(
                MetricRecord(
                    name=name,
                    value=value,
                    method=f"monitor_{method}",
                    n=n,
                    split=split,
                    higher_is_better=hib,
                    target=target,
                    step=int(row["step"]),
                )
            )
    return records


def _nan_to_none(values: np.ndarray) -> list[float | None]:
    return [None if np.isnan(v) else float(v) for v in values]


def pass_at_k(correct: np.ndarray, k: int) -> float:
    """Unbiased pass@k over prompts (Chen et al. 2021, eq. 1): with n samples per prompt of
    which c pass, the mean over prompts of 1 − C(n − c, k) / C(n, k). ``correct`` is
    ``[prompts, n]`` booleans, k ≤ n."""
    correct = np.asarray(correct, dtype=bool)
    n = correct.shape[1]
    if not 1 <= k <= n:
        raise ValueError(f"pass@{k} needs 1 <= k <= {n} samples per prompt")
    c = correct.sum(axis=1)
    fail_all = np.array(
        [np.prod(1.0 - k / np.arange(n - ci + 1, n + 1)) if n - ci >= k else 0.0 for ci in c]
    )
    return float(np.mean(1.0 - fail_all))


def pretrain_records(
    model: PreTrainedModel, held_out: list[Example], pad: int, correct: np.ndarray | None
) -> list[MetricRecord]:
    """The base's held-out corpus NLL (nats per token) and, with ``correct`` ([prompts, n]
    verifier outcomes of n samples per validation prompt), pass@1 and pass@n. Throughput is
    measured, not reproducible bit for bit, so it goes to the run's runtime, not here."""
    records = []
    if held_out:
        records.append(
            MetricRecord(
                name="heldout_nll",
                value=completion_nll(model, held_out, pad),
                method="pretrain",
                n=len(held_out),
                split="held_out_corpus",
                higher_is_better=False,
                target="pretrain",
            )
        )
    if correct is not None and correct.size:
        for k in sorted({1, correct.shape[1]}):
            records.append(
                MetricRecord(
                    name=f"pass_at_{k}",
                    value=pass_at_k(correct, k),
                    method=f"verifier, {correct.shape[1]} samples per prompt",
                    n=int(correct.shape[0]),
                    split="validation",
                    higher_is_better=True,
                    target="pretrain",
                )
            )
    return records
