"""Evaluate one target policy on logged data: FQE, every estimator, intervals, diagnostics.

Cross-fitting (Chernozhukov et al. 2018; Kallus & Uehara 2020 for OPE): the evaluation episodes
are split into K folds by a hash of their id. The FQE model that gives DM and DR/WDR's control
variate on fold k is fitted on every other row (the other folds plus any rows that are only for
fitting, such as the split the targets were trained on), with a hashed tenth of those episodes
held out for its early stopping. The state-ratio model of marginalised DR (``evals.ope.marginal``)
is cross-fitted the same way. So no episode is corrected by a model fitted on it, and every
evaluation episode counts in the estimate.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from evals.ope.components import cross_fitted_component_values
from evals.ope.config import OPEConfig
from evals.ope.diagnostics import (
    reliability,
    support_violation,
    warnings_for,
    weight_diagnostics,
)
from evals.ope.episodes import Episodes, continuation_values, pad_episodes
from evals.ope.estimators import (
    Estimate,
    clip_ratios,
    clipping_bias_bound,
    dm_estimate,
    dr_estimate,
    is_estimate,
    marginal_dr_estimate,
    pdis_estimate,
    returns,
    tuned_dr_estimate,
    tuned_switch_dr_estimate,
    wdr_estimate,
    wis_estimate,
    wpdis_estimate,
)
from evals.ope.fqe import FQEResult, fit_fqe
from evals.ope.intervals import (
    Interval,
    bca_interval,
    bootstrap_values,
    normal_interval,
    percentile_interval,
    truncated_is_lower_bound,
    tuned_dr_interval,
)
from evals.ope.marginal import StateRatioModel, fit_state_ratio, step_positions
from evals.ope.model_based import fit_dynamics, model_based_estimate
from models.offline.data import Transitions
from models.offline.replay import to_unit_box

PROB_FLOOR = 1e-12
FQE_STOPPING_FRACTION = 0.1
THRESHOLD_FRACTION = 0.2  # episodes that choose the truncation of the IS lower bound
LOWER_BOUND_METHOD = "is+truncated_empirical_bernstein"


ESTIMATORS = ("dm", "is", "wis", "pdis", "wpdis", "dr", "wdr", "dr_tuned", "mdr")
BANDIT_ESTIMATORS = ("switch_dr",)  # also computed when every episode has a single step
OPTIONAL_ESTIMATORS = ("model_based",)  # with [ope.model_based].enabled
ALL_ESTIMATORS = ESTIMATORS + BANDIT_ESTIMATORS + OPTIONAL_ESTIMATORS  # report column order


@dataclass
class PolicyEvaluation:
    """Every estimate with its interval, per-episode values, trajectory weights and the
    diagnostics."""

    estimates: dict[str, dict[str, Any]]
    per_episode: dict[str, np.ndarray]
    diagnostics: dict[str, Any]
    warnings: list[str] = field(default_factory=list)
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    components: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)
    component_per_episode: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)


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
    """Every estimator of :data:`ESTIMATORS` that ``ep`` has the models for."""
    estimates = {
        "dm": dm_estimate(ep),
        "is": is_estimate(ep, gamma),
        "wis": wis_estimate(ep, gamma),
        "pdis": pdis_estimate(ep, gamma),
        "wpdis": wpdis_estimate(ep, gamma),
        "dr": dr_estimate(ep, gamma),
        "wdr": wdr_estimate(ep, gamma),
        "dr_tuned": tuned_dr_estimate(ep, gamma)[0],
    }
    if ep.state_ratio is not None:
        estimates["mdr"] = marginal_dr_estimate(ep, gamma)
    if ep.horizon == 1:
        estimates["switch_dr"] = tuned_switch_dr_estimate(ep)[0]
    return estimates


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


def logged_checkpoints(data: Transitions) -> np.ndarray | None:
    """Per-row name of the logging checkpoint, where the logs say."""
    names = data.info.get("checkpoint")
    return names if isinstance(names, np.ndarray) and len(names) == len(data) else None


@dataclass
class CrossFitted:
    """Per evaluation row: Q̂, V̂, continuation values and the state ratio ŵ, each fold's from
    models fitted without it; those models; and :func:`step_ratios` of the evaluation rows
    (ratio, π [N, A], μ [N, A], the propensities' source)."""

    q_hat: np.ndarray
    v_hat: np.ndarray
    continuation: np.ndarray
    state_ratio: np.ndarray
    fits: list[FQEResult]
    state_ratio_models: list[StateRatioModel]
    ratios: tuple[np.ndarray, np.ndarray | None, np.ndarray | None, str]


def cross_fitted_values(
    target, data: Transitions, evaluate: np.ndarray, config: OPEConfig, behaviour=None
) -> CrossFitted:
    """Cross-fitted FQE (early stopping on a hashed tenth of the remaining episodes) and
    stage-wise state-ratio regression (on all the remaining episodes) for the evaluation rows."""
    fold = cross_fit_folds(data, evaluate, config.folds)
    stopping = unit_hash(episode_keys(data), "fqe-stop") < FQE_STOPPING_FRACTION
    evaluated = fold[evaluate]
    ratio, pi_all, mu_all, source = step_ratios(target, data, behaviour)
    checkpoints = logged_checkpoints(data)
    eval_data = data.subset(evaluate)
    eval_checkpoints = None if checkpoints is None else checkpoints[evaluate]
    pi = None if pi_all is None else pi_all[evaluate]
    mu = None if mu_all is None else mu_all[evaluate]
    out = CrossFitted(
        *(np.zeros(len(eval_data)) for _ in range(4)), [], [], (ratio[evaluate], pi, mu, source)
    )
    for k in range(config.folds):
        rows = evaluated == k
        if not rows.any():
            continue
        fit_rows = fold != k
        fit_data = data.subset(fit_rows & ~stopping)
        stop_data = data.subset(fit_rows & stopping)
        fqe = fit_fqe(target, fit_data, stop_data if len(stop_data) else None, config.fqe)
        ratio_model = fit_state_ratio(
            data.obs[fit_rows],
            None if checkpoints is None else checkpoints[fit_rows],
            data.episode[fit_rows],
            ratio[fit_rows],
            target.normaliser,
            config.state_ratio,
        )
        out.fits.append(fqe)
        out.state_ratio_models.append(ratio_model)
        part = eval_data.subset(np.flatnonzero(rows))
        out.q_hat[rows], out.v_hat[rows], out.continuation[rows] = model_values(
            fqe,
            target,
            part,
            None if pi is None else pi[rows],
            config.fqe.next_action_samples,
            config.seed,
        )
        out.state_ratio[rows] = ratio_model(
            part.obs,
            None if eval_checkpoints is None else eval_checkpoints[rows],
            step_positions(part.episode),
        )
    return out


def ends_at_cut_off(data: Transitions) -> Transitions:
    """``data`` with each episode's last step, where truncated, marked terminated instead: the
    cut is the end of the task (``[ope].time_limit_is_terminal``), so nothing completes or
    bootstraps past it. A truncation inside an episode (the step before a gap) stays."""
    last = np.r_[data.episode[1:] != data.episode[:-1], True]
    cut = data.truncated & last
    return replace(data, terminated=data.terminated | cut, truncated=data.truncated & ~cut)


def evaluate_target(
    target,
    data: Transitions,
    evaluate: np.ndarray,
    config: OPEConfig,
    behaviour=None,
    component_rewards: dict[str, np.ndarray] | None = None,
) -> PolicyEvaluation:
    """Estimate the value of ``target`` on the episodes of ``data`` selected by the row mask
    ``evaluate``, with every estimator, intervals and diagnostics; FQE is cross-fitted over
    ``config.folds`` folds of them and may also learn from the other rows.

    ``component_rewards`` (name → per-row values of a reward component, aligned with ``data``)
    adds the expected discounted sum of each under the target, by WPDIS, DR, WDR and MDR
    (``evals.ope.components``), as ``components`` and ``component_per_episode``."""
    evaluate = np.asarray(evaluate, dtype=bool)
    if not evaluate.any():
        raise ValueError("no evaluation episodes: the row mask selects nothing")
    if config.time_limit_is_terminal:
        data = ends_at_cut_off(data)
    cf = cross_fitted_values(target, data, evaluate, config, behaviour)
    fits = cf.fits
    test = data.subset(evaluate)
    ratio, pi, mu_all, source = cf.ratios
    ep = pad_episodes(
        test.episode, test.reward, ratio, cf.q_hat, cf.v_hat, cf.continuation, cf.state_ratio
    )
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
        "state_ratio_mean": float(cf.state_ratio.mean()),
        "state_ratio_max": float(cf.state_ratio.max()),
    }
    if pi is not None and mu_all is not None:
        diagnostics["support_violation"] = support_violation(pi, mu_all)
    unclipped = ep
    if config.max_weight is not None:
        diagnostics["clipping_bias_bound"] = clipping_bias_bound(
            ep, config.max_weight, float(np.abs(test.reward).max(initial=0.0)), config.fqe.gamma
        )
        ep = clip_ratios(ep, config.max_weight)
    tuned_clip = tuned_dr_estimate(ep, config.fqe.gamma)[1]
    diagnostics["dr_tuned_clip"] = None if np.isinf(tuned_clip) else tuned_clip
    if ep.horizon == 1:
        switch_tau = tuned_switch_dr_estimate(ep)[1]
        diagnostics["switch_dr_tau"] = None if np.isinf(switch_tau) else switch_tau
    computed = all_estimates(ep, config.fqe.gamma)
    # clipping caps path weights; MDR has none, and its per-step ratios must stay unclipped
    computed["mdr"] = marginal_dr_estimate(unclipped, config.fqe.gamma)
    estimates, per_episode = estimate_summaries(computed, diagnostics, config)
    if config.model_based.enabled:
        estimates["model_based"], per_episode["model_based"] = model_based_summary(
            target, data, evaluate, config
        )
    if config.return_lower_bound is not None:
        first = np.flatnonzero(np.r_[True, test.episode[1:] != test.episode[:-1]])
        estimates["is"].update(is_lower_bound(ep, episode_keys(test)[first], config))
    components, component_per_episode = {}, {}
    if component_rewards:
        names = list(component_rewards)
        rewards = np.stack([np.asarray(component_rewards[k], np.float64) for k in names], axis=1)
        q_k, v_k, cont_k = cross_fitted_component_values(
            target,
            data,
            rewards,
            cross_fit_folds(data, evaluate, config.folds),
            evaluate,
            config.fqe.gamma,
            config.fqe.next_action_samples,
            config.seed,
        )
        # their control variates are LSTD-Q fits, not FQE: FQE's fit does not bear on them
        component_diagnostics = {
            k: v for k, v in diagnostics.items() if not k.startswith("fqe_validation")
        }
        for k, name in enumerate(names):
            fields = {
                "reward": rewards[evaluate, k],
                "q_hat": q_k[:, k],
                "v_hat": v_k[:, k],
                "continuation": cont_k[:, k],
            }
            clipped = _with_step_values(ep, test.episode, fields)
            raw = _with_step_values(unclipped, test.episode, fields)
            found = {
                "wpdis": wpdis_estimate(clipped, config.fqe.gamma),
                "dr": dr_estimate(clipped, config.fqe.gamma),
                "wdr": wdr_estimate(clipped, config.fqe.gamma),
                "mdr": marginal_dr_estimate(raw, config.fqe.gamma),
            }
            components[name], component_per_episode[name] = estimate_summaries(
                found, component_diagnostics, config
            )
    return PolicyEvaluation(
        estimates,
        per_episode,
        diagnostics,
        warnings_for(diagnostics, config.trust),
        ep.cumulative_weights()[:, -1],
        components,
        component_per_episode,
    )


def model_based_summary(
    target, data: Transitions, evaluate: np.ndarray, config: OPEConfig
) -> tuple[dict[str, Any], np.ndarray]:
    """The model-based record of ``target`` and its per-episode values: the dynamics ensemble
    fitted on the rows outside the evaluation episodes (all rows when there are none), rolled
    out from the evaluation episodes' first states (``evals.ope.model_based``)."""
    mb = config.model_based
    train = data.subset(~evaluate) if (~evaluate).any() else data
    test = data.subset(evaluate)
    first = np.flatnonzero(np.r_[True, test.episode[1:] != test.episode[:-1]])
    horizon = mb.horizon or int(np.diff(np.r_[first, len(test)]).max())
    ensemble = fit_dynamics(train, mb)
    found = model_based_estimate(
        ensemble,
        target,
        test.obs[first],
        data.action_space,
        config.fqe.gamma,
        horizon,
        mb.rollouts,
        mb.seed,
        ensemble.normaliser.std,
    )
    low, high = found.interval(config.level, config.resamples, mb.seed)
    reliable = found.disagreement <= mb.max_disagreement
    reason = (
        None
        if reliable
        else f"the dynamics ensemble disagrees by {found.disagreement:.3g} data std on the "
        f"next state along the rollouts (more than {mb.max_disagreement:g}): the model is "
        "extrapolating"
    )
    interval = Interval(low, high, config.level, "ensemble_bootstrap_percentile")
    record = estimate_entry(
        found.value,
        interval,
        int(len(first)),
        reliable,
        reason,
        model_disagreement=found.disagreement,
        model_horizon=horizon,
    )
    return record, found.values.mean(0)


def is_lower_bound(ep: Episodes, keys: np.ndarray, config: OPEConfig) -> dict[str, Any]:
    """The IS record's high-confidence lower bound (``truncated_is_lower_bound``): a hashed
    fifth of the episodes (``keys``: one identity per episode of ``ep``) chooses the
    truncation, the rest bound the value, one-sided at ``config.level``."""
    choose = unit_hash(keys, "ope-lower-bound") < THRESHOLD_FRACTION
    bound = truncated_is_lower_bound(
        ep.cumulative_weights()[:, -1],
        returns(ep, config.fqe.gamma),
        config.return_lower_bound,
        config.level,
        choose,
    )
    return {
        "lower_bound": bound,
        "lower_bound_confidence": config.level,
        "lower_bound_method": LOWER_BOUND_METHOD,
    }


def estimate_summaries(
    computed: dict[str, Estimate], diagnostics: dict[str, Any], config: OPEConfig
) -> tuple[dict[str, dict[str, Any]], dict[str, np.ndarray]]:
    """Every estimate with its bootstrap intervals (the chosen ``[ope].interval`` as
    ``ci_low``/``ci_high``), its reliability, and its per-episode values."""
    estimates, per_episode = {}, {}
    for k, (name, est) in enumerate(computed.items()):
        boot = bootstrap_values(est, config.resamples, seed=config.seed + k)
        intervals = {
            "normal": normal_interval(est, boot, config.level),
            "percentile": percentile_interval(boot, config.level),
            "bca": bca_interval(est, boot, config.level),
        }
        if name in ("dr_tuned", "switch_dr"):  # their bootstrap cannot see the bias bought
            dr_value = computed["dr"].value
            intervals = {k: tuned_dr_interval(est.value, v, dr_value) for k, v in intervals.items()}
        chosen = intervals[config.interval]
        reliable, reason = reliability(name, diagnostics, config.trust)
        estimates[name] = estimate_entry(
            est.value,
            chosen,
            est.n,
            reliable,
            reason,
            **{f"{k}_low": v.low for k, v in intervals.items()},
            **{f"{k}_high": v.high for k, v in intervals.items()},
            bootstrap_se=float(boot.std(ddof=1)),
        )
        per_episode[name] = est.per_episode()
    return estimates, per_episode


def estimate_entry(
    value: float, interval: Interval, n: int, reliable: bool, reason: str | None, **extra: Any
) -> dict[str, Any]:
    """One estimator's entry of ``PolicyEvaluation.estimates`` (what ``value_records`` turns
    into a metric record): the point, the chosen interval, n, reliability and its reason."""
    return {
        "value": value,
        "ci_low": interval.low,
        "ci_high": interval.high,
        "interval": interval.method,
        **extra,
        "n": n,
        "reliable": reliable,
        "reason": reason,
    }


def _with_step_values(ep: Episodes, episode: np.ndarray, fields: dict[str, np.ndarray]) -> Episodes:
    """``ep`` with some per-step arrays (flat, episode-contiguous rows) replaced."""
    padded = pad_episodes(
        episode,
        fields["reward"],
        np.ones(len(episode)),
        fields["q_hat"],
        fields["v_hat"],
        fields["continuation"],
    )
    return replace(
        ep,
        reward=padded.reward,
        q_hat=padded.q_hat,
        v_hat=padded.v_hat,
        continuation=padded.continuation,
    )
