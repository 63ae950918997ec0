"""Typed configs of FQE and of an OPE run (pydantic only, so importing them is cheap)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from models.offline.config import MAX_BATCH, MAX_PATIENCE, MAX_STEPS, HiddenSizes
from models.strict import StrictConfig

MAX_ACTIONS = 100_000  # a discrete action index; the data's own count is checked at run time


class FQEConfig(StrictConfig):
    gamma: float = Field(0.95, gt=0.0, le=1.0, description="Discount of the evaluated value.")
    hidden_sizes: HiddenSizes = Field([256, 256], description="Q-network hidden widths.")
    learning_rate: float = Field(3e-4, gt=0.0, description="Adam learning rate.")
    batch_size: int = Field(256, ge=1, le=MAX_BATCH, description="Transitions per step.")
    steps: int = Field(4000, ge=1, le=MAX_STEPS, description="Maximum gradient steps.")
    min_steps: int = Field(
        1000,
        ge=0,
        le=MAX_STEPS,
        description="Steps before early stopping may end the fit: values must first propagate "
        "over the horizon, while longer fits let greedy targets' rarely logged actions drift "
        "up (DM on the simulator: CQL +15% at 2000 steps, +24% at 6000, +7% at 1250).",
    )
    tau: float = Field(
        0.05,
        gt=0.0,
        le=1.0,
        description="Polyak rate of the target network (0.005 propagates "
        "values too slowly for a few thousand steps).",
    )
    eval_every: int = Field(
        250, ge=1, le=MAX_STEPS, description="Steps between validation TD checks."
    )
    patience: int = Field(
        4, ge=1, le=MAX_PATIENCE, description="Checks without improvement before stopping."
    )
    next_action_samples: int = Field(10, ge=1, le=256, description="Sampled a′ ∼ π (continuous).")
    seed: int = Field(0, ge=0, description="Seed.")
    threads: int = Field(
        1,
        ge=1,
        le=256,
        description="torch intra-op threads (as [offline.loop].threads: small networks fit "
        "fastest on one, and a busy machine makes more threads much slower).",
    )


class StateRatioConfig(StrictConfig):
    """The stage-wise regression of marginal state ratios behind marginalised DR
    (``evals.ope.marginal``)."""

    hidden_sizes: HiddenSizes = Field([128, 128], description="MLP hidden widths.")
    learning_rate: float = Field(1e-3, gt=0.0, description="Adam learning rate.")
    batch_size: int = Field(1024, ge=1, le=MAX_BATCH, description="Rows per step.")
    steps: int = Field(
        4000,
        ge=1,
        le=MAX_STEPS,
        description="Gradient steps over all stages (one stage per step t ≥ 1).",
    )
    min_stage_steps: int = Field(
        100,
        ge=1,
        le=MAX_STEPS,
        description="Most gradient steps of a stage are at least this, whatever the horizon.",
    )
    eval_every: int = Field(
        25,
        ge=1,
        le=MAX_STEPS,
        description="Steps between checks of a stage's held-out squared error.",
    )
    patience: int = Field(
        4, ge=1, le=MAX_PATIENCE, description="Checks without improvement before a stage stops."
    )
    seed: int = Field(0, ge=0, description="Seed.")
    threads: int = Field(1, ge=1, le=256, description="torch intra-op threads.")


class TrustConfig(StrictConfig):
    """When an estimator's own diagnostics say its interval cannot be trusted: its record then
    carries ``reliable = false`` and the reason, and the report warns."""

    min_ess_fraction: float = Field(
        0.1,
        ge=0.0,
        le=1.0,
        description="Least effective sample size of the trajectory weights, as a fraction of "
        "the episodes, for the estimators that weight whole paths (IS, WIS, PDIS, WPDIS, DR, "
        "WDR, DR_TUNED).",
    )
    max_weight_share: float = Field(
        0.2,
        gt=0.0,
        le=1.0,
        description="Largest share of the total trajectory weight one episode may carry.",
    )
    max_support_violation: float = Field(
        0.01,
        ge=0.0,
        le=1.0,
        description="Largest fraction of logged states where the target may put mass on an "
        "action the behaviour never takes (every estimator with importance ratios).",
    )
    max_cut_off_fraction: float = Field(
        0.01,
        ge=0.0,
        le=1.0,
        description="Largest fraction of cut-off episodes for IS, WIS, PDIS and WPDIS, which "
        "count only the logged rewards of a cut-off episode.",
    )


class ModelBasedConfig(StrictConfig):
    """Model-based OPE (``evals.ope.model_based``): an ensemble of learned dynamics and reward
    models, each fitted on a bootstrap resample of the transitions, rolled out from the
    evaluation episodes' real first states."""

    enabled: bool = Field(
        False, description="Add the 'model_based' estimate to every target's records."
    )
    members: int = Field(5, ge=2, le=64, description="Ensemble members.")
    hidden_sizes: HiddenSizes = Field([128, 128], description="Each member's MLP widths.")
    learning_rate: float = Field(1e-3, gt=0.0, description="Adam learning rate.")
    batch_size: int = Field(256, ge=1, le=MAX_BATCH, description="Transitions per step.")
    steps: int = Field(3000, ge=1, le=MAX_STEPS, description="Gradient steps per member.")
    rollouts: int = Field(8, ge=1, le=1024, description="Rollouts per first state and member.")
    horizon: int | None = Field(
        None,
        ge=1,
        le=100_000,
        description="Steps per rollout (default: the longest logged episode, so a rollout "
        "covers what the logs do and no more).",
    )
    max_disagreement: float = Field(
        0.5,
        gt=0.0,
        description="The estimate is reliable while the members' mean disagreement on the "
        "next state along the rollouts (their std, in units of the data's own std per "
        "feature) stays at or below this. Not calibrated end to end yet.",
    )
    seed: int = Field(0, ge=0, description="Seed of the fits, resamples and rollouts.")


class OPEConfig(StrictConfig):
    level: float = Field(0.95, gt=0.0, lt=1.0, description="Two-sided interval level.")
    interval: Literal["normal", "percentile", "bca"] = Field(
        "normal",
        description="The interval in the metric records: 'normal' (estimate ± z·bootstrap SE), "
        "'percentile' or 'bca'; all three are in ope_report.json. 'normal' covered the truth "
        "best under heavy importance weights in bench/ope_accuracy.py.",
    )
    resamples: int = Field(1000, ge=10, le=100_000, description="Bootstrap resamples.")
    max_weight: float | None = Field(
        None, gt=0.0, description="Clip cumulative importance weights at this (unset: no clip)."
    )
    seed: int = Field(0, ge=0, description="Seed of FQE and the bootstrap.")
    constant_actions: list[Annotated[int, Field(ge=0, le=MAX_ACTIONS)]] = Field(
        default_factory=list,
        max_length=16,
        description="Discrete actions each evaluated as a target 'always:<action>' (the policy "
        "that takes it in every state): negative controls the gate should block. The demo adds "
        "one; none by default.",
    )
    clone_steps: int = Field(
        2000,
        ge=1,
        le=MAX_STEPS,
        description="BC steps to clone the current checkpoint from its own steps.",
    )
    workers: int = Field(
        2,
        ge=1,
        le=256,
        description="Processes evaluating targets in parallel (each fits on one thread); the "
        "estimates do not depend on it.",
    )
    folds: int = Field(
        2,
        ge=2,
        le=20,
        description="Cross-fitting folds of the evaluation episodes: FQE is fitted K times, "
        "each time without the fold it corrects.",
    )
    time_limit_is_terminal: bool = Field(
        False,
        description="Whether a session cut off at its end (truncated) ends the task there: "
        "then every estimator targets the return up to the cut (the H-step value) and FQE does "
        "not bootstrap past it. Set it when the horizon is the task (a session of at most H "
        "decisions); leave it false when the cut is a time limit of a longer task, whose value "
        "DM/DR/WDR/MDR complete with V̂(s′).",
    )
    return_lower_bound: float | None = Field(
        None,
        description="A stated lower bound of every episode's discounted return (for example "
        "the smallest per-step reward times Σγ^t over the longest session). When set, the IS "
        "record also carries `lower_bound`: a one-sided high-confidence bound at `level` "
        "(Thomas et al. 2015) that needs no weight bound and holds at any ESS, where the "
        "bootstrap interval does not.",
    )
    fqe: FQEConfig = Field(default_factory=FQEConfig)
    state_ratio: StateRatioConfig = Field(default_factory=StateRatioConfig)
    model_based: ModelBasedConfig = Field(default_factory=ModelBasedConfig)
    trust: TrustConfig = Field(default_factory=TrustConfig)
