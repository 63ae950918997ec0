"""Evaluate one target policy on logged data: FQE, every estimator, intervals, diagnostics.

Cross-fitting (Chernozhukov et al. 2018; Kallus & Uehara 2020 for OPE): the evaluation episodes
are split into K folds by a hash of their id. The FQE model that gives DM and DR/WDR's control
variate on fold k is fitted on every other row (the other folds plus any rows that are only for
fitting, such as the split the targets were trained on), with a hashed tenth of those episodes
held out for its early stopping. So no episode is corrected by a model fitted on it, and every
evaluation episode counts in the estimate.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from evals.ope.config import OPEConfig
from evals.ope.diagnostics import support_violation, warnings_for, weight_diagnostics
from evals.ope.episodes import Episodes, continuation_values, pad_episodes
from evals.ope.estimators import (
    Estimate,
    clip_ratios,
    clipping_bias_bound,
    dm_estimate,
    dr_estimate,
    is_estimate,
    pdis_estimate,
    tuned_dr_estimate,
    wdr_estimate,
    wis_estimate,
    wpdis_estimate,
)
from evals.ope.fqe import FQEResult, fit_fqe
from evals.ope.intervals import (
    Interval,
    bca_interval,
    bootstrap_values,
    interval_hull,
    normal_interval,
    percentile_interval,
)
from models.offline.data import Transitions
from models.offline.replay import to_unit_box

PROB_FLOOR = 1e-12
FQE_STOPPING_FRACTION = 0.1


ESTIMATORS = ("dm", "is", "wis", "pdis", "wpdis", "dr", "wdr", "dr_tuned")


@dataclass
class PolicyEvaluation:
    """Every estimate with its interval, per-episode values, trajectory weights and the
    diagnostics."""

    estimates: dict[str, dict[str, Any]]
    per_episode: dict[str, np.ndarray]
    diagnostics: dict[str, Any]
    warnings: list[str] = field(default_factory=list)
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0))


def step_ratios(
    target, data: Transitions, behaviour=None
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, str]:
    """π(a|s)/μ(a|s) per logged step, the target's probabilities [N, A] (discrete), the
    behaviour's [N, A] when known, and where μ came from ('logged' or 'bc_estimate')."""
    space = data.action_space
    logged = data.propensity
    use_logged = logged is not None and np.isfinite(logged).all() and (logged > 0).all()
    if space.discrete:
        pi = target.action_probs(data.obs)
        pi_taken = pi[np.arange(len(data)), data.action]
        if use_logged:
            mu = logged
            mu_all = data.action_probs
        else:
            if behaviour is None:
                raise ValueError("no logged propensities and no behaviour model (BC) given")
            mu_all = behaviour.action_probs(data.obs)
            mu = mu_all[np.arange(len(data)), data.action]
        source = "logged" if use_logged else "bc_estimate"
        return pi_taken / np.maximum(mu, PROB_FLOOR), pi, mu_all, source
    log_pi = target.log_prob(data.obs, data.action)
    if use_logged:
        log_mu, source = np.log(logged), "logged"
    else:
        if behaviour is None:
            raise ValueError("no logged propensities and no behaviour model (BC) given")
        log_mu, source = behaviour.log_prob(data.obs, data.action), "bc_estimate"
    return np.exp(log_pi - log_mu), None, None, source


def model_values(
    fqe: FQEResult, target, data: Transitions, pi: np.ndarray | None, samples: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Q̂(s_t, a_t), V̂(s_t) = E_{a∼π} Q̂(s_t, a) and the continuation value of cut-off episodes
    (:func:`evals.ope.episodes.continuation_values`) for every logged step."""
    q_taken, v = _q_and_v(fqe, target, data.obs, data.action, pi, data.action_space, samples, seed)
    with_next = np.flatnonzero(data.truncated & data.has_next_obs)
    next_v = np.zeros(len(data))
    if with_next.size:
        obs = data.next_obs[with_next]
        pi_next = target.action_probs(obs) if data.action_space.discrete else None
        next_v[with_next] = _q_and_v(
            fqe, target, obs, None, pi_next, data.action_space, samples, seed
        )[1]
    continuation = continuation_values(
        data.truncated, data.has_next_obs, data.reward, q_taken, next_v, fqe.gamma
    )
    return q_taken, v, continuation


def _q_and_v(fqe, target, obs, action, pi, space, samples: int, seed: int):
    """(Q̂(s, a) or None without actions, E_{a∼π} Q̂(s, a))."""
    if space.discrete:
        q_all = fqe.q_values(obs)
        taken = None if action is None else q_all[np.arange(len(obs)), action]
        return taken, (pi * q_all).sum(1)
    taken = None if action is None else fqe.q(obs, to_unit_box(action, space))
    draws = [
        fqe.q(obs, to_unit_box(target.sample(obs, seed=seed + k), space)) for k in range(samples)
    ]
    return taken, np.mean(draws, axis=0)


def all_estimates(ep: Episodes, gamma: float) -> dict[str, Estimate]:
    return {
        "dm": dm_estimate(ep),
        "is": is_estimate(ep, gamma),
        "wis": wis_estimate(ep, gamma),
        "pdis": pdis_estimate(ep, gamma),
        "wpdis": wpdis_estimate(ep, gamma),
        "dr": dr_estimate(ep, gamma),
        "wdr": wdr_estimate(ep, gamma),
        "dr_tuned": tuned_dr_estimate(ep, gamma)[0],
    }


def unit_hash(keys: np.ndarray, salt: str) -> np.ndarray:
    """A stable pseudo-uniform number in [0, 1) per key (blake2b of salt and key), so that fold
    membership does not change when rows are reordered or new episodes are added."""
    unique, inverse = np.unique(keys.astype(str), return_inverse=True)
    digests = [
        int.from_bytes(hashlib.blake2b(f"{salt}:{k}".encode(), digest_size=8).digest(), "big")
        for k in unique
    ]
    return (np.array(digests, dtype=np.float64) / 2.0**64)[inverse]


def episode_keys(data: Transitions) -> np.ndarray:
    """Per-row episode identity: the logged ``episode_id`` where known, else the episode index."""
    ids = data.info.get("episode_id")
    return ids if isinstance(ids, np.ndarray) and len(ids) == len(data) else data.episode


def cross_fit_folds(data: Transitions, evaluate: np.ndarray, folds: int) -> np.ndarray:
    """Fold in [0, K) of every evaluation row (whole episodes together); −1 for fit-only rows."""
    fold = np.floor(unit_hash(episode_keys(data), "ope-fold") * folds).astype(np.int64)
    return np.where(evaluate, fold, -1)


def cross_fitted_values(
    target, data: Transitions, evaluate: np.ndarray, config: OPEConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[FQEResult]]:
    """Q̂, V̂ and continuation values for the evaluation rows, each fold's from an FQE fitted
    without it (early stopping on a hashed tenth of the remaining episodes); and the K fits."""
    fold = cross_fit_folds(data, evaluate, config.folds)
    stopping = unit_hash(episode_keys(data), "fqe-stop") < FQE_STOPPING_FRACTION
    evaluated = fold[evaluate]
    eval_data = data.subset(evaluate)
    pi = target.action_probs(eval_data.obs) if data.action_space.discrete else None
    q_hat, v_hat, continuation = (np.zeros(len(eval_data)) for _ in range(3))
    fits = []
    for k in range(config.folds):
        rows = evaluated == k
        if not rows.any():
            continue
        fit_rows = fold != k
        fit_data = data.subset(fit_rows & ~stopping)
        stop_data = data.subset(fit_rows & stopping)
        fqe = fit_fqe(target, fit_data, stop_data if len(stop_data) else None, config.fqe)
        fits.append(fqe)
        part = eval_data.subset(np.flatnonzero(rows))
        q_hat[rows], v_hat[rows], continuation[rows] = model_values(
            fqe,
            target,
            part,
            None if pi is None else pi[rows],
            config.fqe.next_action_samples,
            config.seed,
        )
    return q_hat, v_hat, continuation, fits


def evaluate_target(
    target,
    data: Transitions,
    evaluate: np.ndarray,
    config: OPEConfig,
    behaviour=None,
) -> PolicyEvaluation:
    """Estimate the value of ``target`` on the episodes of ``data`` selected by the row mask
    ``evaluate``, with every estimator, intervals and diagnostics; FQE is cross-fitted over
    ``config.folds`` folds of them and may also learn from the other rows."""
    evaluate = np.asarray(evaluate, dtype=bool)
    if not evaluate.any():
        raise ValueError("no evaluation episodes: the row mask selects nothing")
    q_hat, v_hat, continuation, fits = cross_fitted_values(target, data, evaluate, config)
    test = data.subset(evaluate)
    ratio, pi, mu_all, source = step_ratios(target, test, behaviour)
    ep = pad_episodes(test.episode, test.reward, ratio, q_hat, v_hat, continuation)
    n_cut = int(test.truncated.sum())
    diagnostics: dict[str, Any] = {
        **weight_diagnostics(ep),
        "behaviour_source": source,
        "folds": len(fits),
        "fqe_validation_td_error": float(np.mean([f.validation_td_error for f in fits])),
        "fqe_steps": int(np.mean([f.steps for f in fits])),
        "fqe_validation_target_var": float(np.mean([f.validation_target_var for f in fits])),
        "cut_off_episodes": n_cut,
        "cut_off_fraction": n_cut / ep.n,
        "gamma": config.fqe.gamma,
    }
    if pi is not None and mu_all is not None:
        diagnostics["support_violation"] = support_violation(pi, mu_all)
    if config.max_weight is not None:
        diagnostics["clipping_bias_bound"] = clipping_bias_bound(
            ep, config.max_weight, float(np.abs(test.reward).max(initial=0.0)), config.fqe.gamma
        )
        ep = clip_ratios(ep, config.max_weight)
    tuned_clip = tuned_dr_estimate(ep, config.fqe.gamma)[1]
    diagnostics["dr_tuned_clip"] = None if np.isinf(tuned_clip) else tuned_clip
    estimates, per_episode = {}, {}
    dr_intervals: dict[str, Interval] = {}
    for k, (name, est) in enumerate(all_estimates(ep, config.fqe.gamma).items()):
        boot = bootstrap_values(est, config.resamples, seed=config.seed + k)
        intervals = {
            "normal": normal_interval(est, boot, config.level),
            "percentile": percentile_interval(boot, config.level),
            "bca": bca_interval(est, boot, config.level),
        }
        if name == "dr":
            dr_intervals.update(intervals)
        if name == "dr_tuned":  # its bootstrap cannot see the clipping's bias: widen to DR's
            intervals = {k: interval_hull(v, dr_intervals[k]) for k, v in intervals.items()}
        chosen = intervals[config.interval]
        estimates[name] = {
            "value": est.value,
            "ci_low": chosen.low,
            "ci_high": chosen.high,
            "interval": chosen.method,
            **{f"{k}_low": v.low for k, v in intervals.items()},
            **{f"{k}_high": v.high for k, v in intervals.items()},
            "bootstrap_se": float(boot.std(ddof=1)),
            "n": est.n,
        }
        per_episode[name] = est.per_episode()
    return PolicyEvaluation(
        estimates,
        per_episode,
        diagnostics,
        warnings_for(diagnostics),
        ep.cumulative_weights()[:, -1],
    )
