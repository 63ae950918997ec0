"""Evaluate one target policy on logged data: FQE, every estimator, intervals, diagnostics.

The value model is fitted on the train split (validation for early stopping) and the estimates
are computed on the held-out test split, so DR's control variate never corrects the episodes it
was fitted on (cross-fitting with one held-out fold).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from evals.ope.diagnostics import support_violation, warnings_for, weight_diagnostics
from evals.ope.episodes import Episodes, pad_episodes
from evals.ope.estimators import (
    Estimate,
    clip_ratios,
    clipping_bias_bound,
    dm_estimate,
    dr_estimate,
    is_estimate,
    pdis_estimate,
    wdr_estimate,
    wis_estimate,
    wpdis_estimate,
)
from evals.ope.fqe import FQEConfig, FQEResult, fit_fqe
from evals.ope.intervals import bca_interval, bootstrap_values, percentile_interval
from models.offline.data import Transitions
from models.offline.replay import to_unit_box

PROB_FLOOR = 1e-12


class OPEConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    level: float = Field(0.95, gt=0.0, lt=1.0, description="Two-sided interval level.")
    resamples: int = Field(1000, ge=10, le=100_000, description="Bootstrap resamples.")
    max_weight: float | None = Field(
        None, gt=0.0, description="Clip cumulative importance weights at this (unset: no clip)."
    )
    seed: int = Field(0, ge=0, description="Seed of FQE and the bootstrap.")
    clone_steps: int = Field(
        2000, ge=1, description="BC steps to clone the current checkpoint from its own steps."
    )
    fqe: FQEConfig = Field(default_factory=FQEConfig)


ESTIMATORS = ("dm", "is", "wis", "pdis", "wpdis", "dr", "wdr")


@dataclass
class PolicyEvaluation:
    """Every estimate with its interval, per-episode values and the diagnostics."""

    estimates: dict[str, dict[str, Any]]
    per_episode: dict[str, np.ndarray]
    diagnostics: dict[str, Any]
    warnings: list[str] = field(default_factory=list)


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
) -> tuple[np.ndarray, np.ndarray]:
    """Q̂(s_t, a_t) and V̂(s_t) = E_{a∼π} Q̂(s_t, a) for every logged step."""
    space = data.action_space
    if space.discrete:
        q_all = fqe.q_values(data.obs)
        return q_all[np.arange(len(data)), data.action], (pi * q_all).sum(1)
    q_taken = fqe.q(data.obs, to_unit_box(data.action, space))
    draws = [
        fqe.q(data.obs, to_unit_box(target.sample(data.obs, seed=seed + k), space))
        for k in range(samples)
    ]
    return q_taken, np.mean(draws, axis=0)


def all_estimates(ep: Episodes, gamma: float) -> dict[str, Estimate]:
    return {
        "dm": dm_estimate(ep),
        "is": is_estimate(ep, gamma),
        "wis": wis_estimate(ep, gamma),
        "pdis": pdis_estimate(ep, gamma),
        "wpdis": wpdis_estimate(ep, gamma),
        "dr": dr_estimate(ep, gamma),
        "wdr": wdr_estimate(ep, gamma),
    }


def evaluate_target(
    target,
    train: Transitions,
    validation: Transitions,
    test: Transitions,
    config: OPEConfig,
    behaviour=None,
) -> PolicyEvaluation:
    """Fit FQE for ``target`` and estimate its value on ``test`` with every estimator."""
    fqe = fit_fqe(target, train, validation if len(validation) else None, config.fqe)
    ratio, pi, mu_all, source = step_ratios(target, test, behaviour)
    q_hat, v_hat = model_values(fqe, target, test, pi, config.fqe.next_action_samples, config.seed)
    ep = pad_episodes(test.episode, test.reward, ratio, q_hat, v_hat)
    diagnostics: dict[str, Any] = {
        **weight_diagnostics(ep),
        "behaviour_source": source,
        "fqe_validation_td_error": fqe.validation_td_error,
        "fqe_steps": fqe.steps,
        "fqe_validation_target_var": fqe.validation_target_var,
        "gamma": config.fqe.gamma,
    }
    if pi is not None and mu_all is not None:
        diagnostics["support_violation"] = support_violation(pi, mu_all)
    if config.max_weight is not None:
        diagnostics["clipping_bias_bound"] = clipping_bias_bound(
            ep, config.max_weight, float(np.abs(test.reward).max(initial=0.0)), config.fqe.gamma
        )
        ep = clip_ratios(ep, config.max_weight)
    estimates, per_episode = {}, {}
    for k, (name, est) in enumerate(all_estimates(ep, config.fqe.gamma).items()):
        boot = bootstrap_values(est, config.resamples, seed=config.seed + k)
        bca = bca_interval(est, boot, config.level)
        pct = percentile_interval(boot, config.level)
        estimates[name] = {
            "value": est.value,
            "ci_low": bca.low,
            "ci_high": bca.high,
            "percentile_low": pct.low,
            "percentile_high": pct.high,
            "bootstrap_se": float(boot.std(ddof=1)),
            "n": est.n,
        }
        per_episode[name] = est.per_episode()
    return PolicyEvaluation(estimates, per_episode, diagnostics, warnings_for(diagnostics))
