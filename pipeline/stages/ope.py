"""Stage ``ope``: off-policy estimates of every trained policy and of the current checkpoint.

Targets are the policies of the ``train_*`` stages and the current logging checkpoint (the one
that logged last), which is cloned by BC from its own logged steps so that its probabilities
exist at every logged state. Every estimator runs on the held-out episodes (validation and test
splits, never used to fit a target's weights); FQE is cross-fitted over folds of them and also
learns from the train split (``evals.ope.evaluate``). Written:

- ``metrics.json``: one metric record per target × estimator (DESIGN.md "Estimates are
  records"), with the ``[ope].interval`` bootstrap interval and ``samples`` pointing at
  per-episode values;
- ``per_unit/<target slug>__<estimator>.parquet``: episode_id and its value, for paired
  comparisons (the target's name through ``evals.names.file_slug``: names come from the logs);
- ``ope_report.json`` (per target: estimates, diagnostics, warnings; the behaviour model's
  calibration when propensities were estimated) and ``report.md`` for people, with the
  figures under ``plots/`` (estimates with intervals, trajectory weights, BC calibration).
"""

from __future__ import annotations

import json
import multiprocessing
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from evals.calibration import (
    classwise_calibration_error,
    expected_calibration_error,
    mean_nll,
    reliability_bins,
)
from evals.names import file_slug, markdown_text
from evals.ope.config import OPEConfig
from evals.ope.estimators import Estimate
from evals.ope.evaluate import (
    ALL_ESTIMATORS,
    PolicyEvaluation,
    estimate_summaries,
    evaluate_target,
)
from evals.ope.intervals import ReturnBoundError
from evals.records import MetricRecord, write_records
from evals.report.plots import estimates_plot, reliability_plot, weights_plot
from models.offline.config import BCConfig, LoopConfig
from models.offline.data import Transitions
from models.offline.policy import OfflinePolicy, constant_policy
from models.offline.replay import ObsNormaliser
from models.offline.train import fit
from pipeline.config import ConfigError, PipelineConfig
from pipeline.io.pool import ordered_map
from pipeline.reward import HIGHER_IS_BETTER
from pipeline.runner import Stage, StageContext
from pipeline.stages.offline import ALGORITHMS, stage_name
from pipeline.transitions import COMPONENT_PREFIX, SLICE_PREFIX, load_transitions

LOWER_BOUND_FIELDS = ("lower_bound", "lower_bound_confidence", "lower_bound_method")
REPORT_ESTIMATORS = ("dm", "wis", "dr", "wdr", "dr_tuned", "mdr")
EVALUATION_SPLITS = ("validation", "test")
INTERVAL_TEXT = {
    "normal": "estimate ± z·bootstrap standard error",
    "percentile": "bootstrap percentiles",
    "bca": "bias-corrected and accelerated bootstrap percentiles",
}
PLOTS = ("plots/estimates.png", "plots/weights.png")
COMPONENT_METRIC = "components/"
CONSTANT_PREFIX = "always:"
CALIBRATION_PLOT = "plots/behaviour_calibration.png"


def current_checkpoint(data: Transitions) -> str:
    """The checkpoint that logged the latest step."""
    return str(data.info["checkpoint"][int(np.argmax(data.info["timestamp_ns"]))])


def clone_checkpoint(data: Transitions, name: str, steps: int, seed: int) -> OfflinePolicy:
    """A stochastic BC model of one logged checkpoint, fitted on the steps it took."""
    rows = data.info["checkpoint"] == name
    config = BCConfig(hidden_sizes=[64, 64])
    loop = LoopConfig(steps=steps, log_every=steps, checkpoint_every=steps, seed=seed)
    return fit("bc", data.subset(np.flatnonzero(rows)), config, loop).policy


def constant_targets(actions: Sequence[int], train: Transitions) -> dict[str, tuple[Any, str]]:
    """``always:<a>`` → (the policy taking action a in every state, its fingerprint) for each
    configured negative control; a ConfigError for actions the data does not have."""
    if not actions:
        return {}
    space = train.action_space
    if not space.discrete:
        raise ConfigError("[ope].constant_actions needs discrete actions; these are continuous")
    unknown = [a for a in actions if not 0 <= a < space.n]
    if unknown:
        raise ConfigError(
            f"[ope].constant_actions: {unknown} not among the data's {space.n} actions "
            f"(0 to {space.n - 1})"
        )
    normaliser = ObsNormaliser.fit(train.obs)
    return {
        f"{CONSTANT_PREFIX}{a}": (constant_policy(a, space, normaliser), f"constant:{a}")
        for a in actions
    }


def per_unit_path(target: str, method: str, component: str | None = None) -> str:
    """Where the per-episode values of ``target`` by ``method`` (of a reward component's sum,
    if given) lie in the artifact: a relative path with the target's :func:`file_slug`."""
    prefix = "" if component is None else f"{component}__"
    return f"per_unit/{file_slug(target)}__{prefix}{method}.parquet"


def episode_ids(data: Transitions) -> list[str]:
    """Episode ids in the order :func:`pad_episodes` lays the episodes out."""
    ids = data.info["episode_id"]
    starts = np.flatnonzero(np.r_[True, data.episode[1:] != data.episode[:-1]])
    return [str(ids[i]) for i in starts]


def metric_records(
    target: str,
    fingerprint: str,
    evaluation: PolicyEvaluation,
    level: float,
    component_directions: dict[str, bool] | None = None,
) -> list[MetricRecord]:
    """One record per estimator of the value, and per component × estimator of each reward
    component's expected discounted sum (``components/<name>``; its direction is the sign of
    its weight in the reward spec)."""
    records = value_records(target, fingerprint, evaluation.estimates, level)
    for component, estimates in evaluation.components.items():
        higher = (component_directions or {}).get(component, True)
        records += value_records(target, fingerprint, estimates, level, component, higher)
    return records


def value_records(
    target: str,
    fingerprint: str,
    estimates: dict[str, dict[str, Any]],
    level: float,
    component: str | None = None,
    higher_is_better: bool = True,
) -> list[MetricRecord]:
    name = "policy_value" if component is None else f"{COMPONENT_METRIC}{component}"
    return [
        MetricRecord(
            name=name,
            value=est["value"],
            ci_low=est["ci_low"],
            ci_high=est["ci_high"],
            level=level,
            method=f"{method}+{est['interval']}",
            n=est["n"],
            higher_is_better=higher_is_better,
            policy=fingerprint,
            target=target,
            samples=per_unit_path(target, method, component),
            reliable=est["reliable"],
            reason=est["reason"],
            **{k: est[k] for k in LOWER_BOUND_FIELDS if k in est},
        )
        for method, est in estimates.items()
    ]


def component_directions(reward_spec: dict[str, Any]) -> dict[str, bool]:
    """Whether more of each reward component is better: what the component counts
    (``HIGHER_IS_BETTER``), whatever its weight; the sign of the weight only for a component
    this product does not know (a zero weight: higher is better)."""
    weights = dict(reward_spec.get("weights", {}))
    directions = {name: weight >= 0 for name, weight in weights.items()}
    return {**directions, **HIGHER_IS_BETTER}


def measured_components(
    components: dict[str, np.ndarray],
) -> tuple[dict[str, np.ndarray], list[str]]:
    """The reward components that vary in the logs, and the names of those that take one value
    at every step: a component the deployment never logs is recorded as 0 everywhere, and its
    estimate would be that constant with a zero-width interval, reported as reliable. It is not
    measured, so it gets no record (gate checks on it are then not applicable)."""
    measured = {k: v for k, v in components.items() if v.size and np.ptp(v) > 0}
    return measured, sorted(set(components) - set(measured))


def episode_slices(data: Transitions) -> dict[str, np.ndarray]:
    """Slice values of every episode (its first step's), in :func:`episode_ids` order."""
    starts = np.flatnonzero(np.r_[True, data.episode[1:] != data.episode[:-1]])
    return {
        key.removeprefix(SLICE_PREFIX): np.asarray(values[starts]).astype(str)
        for key, values in data.info.items()
        if key.startswith(SLICE_PREFIX)
    }


def on_policy_record(
    name: str, data: Transitions, config: OPEConfig, out: Path
) -> MetricRecord | None:
    """The logged checkpoint ``name``'s own held-out sessions' mean discounted return: an
    on-policy estimate of its value beside the off-policy ones (no weights, no model), with a
    bootstrap interval; per-episode returns under ``per_unit``. Cut-off sessions count their
    logged steps only, so it targets the H-step value."""
    rows = data.info["checkpoint"] == name
    if not rows.any():
        return None
    own = data.subset(np.flatnonzero(rows))
    gamma = config.fqe.gamma
    returns = own.episode_returns(gamma)
    est = Estimate("on_policy", returns[:, None].astype(np.float64), np.ones((len(returns), 1)))
    summary = estimate_summaries({"on_policy": est}, {}, config)[0]["on_policy"]
    target = f"current:{name}"
    path = per_unit_path(target, "on_policy")
    units = episode_ids(own)
    table = {"episode_id": units, "value": returns.astype(np.float64), **episode_slices(own)}
    pq.write_table(pa.table(table), out / path)
    return MetricRecord(
        name="policy_value",
        value=summary["value"],
        ci_low=summary["ci_low"],
        ci_high=summary["ci_high"],
        level=config.level,
        method=f"on_policy_return+{summary['interval']}",
        n=summary["n"],
        higher_is_better=True,
        policy=f"checkpoint:{name}",
        target=target,
        samples=path,
        reliable=True,
        cut_off_fraction=float(own.truncated.sum() / max(len(returns), 1)),
    )


def action_distribution_records(
    target: str, fingerprint: str, policy, data: Transitions, silent_action: int | None
) -> list[MetricRecord]:
    """The target's mean action distribution over the held-out states (the drift monitors'
    input), overall and on every slice value's states: shares per action, and as ``value``
    the share of steps it would show something."""
    if not data.action_space.discrete:
        return []
    probs = np.asarray(policy.action_probs(data.obs), np.float64)
    n = data.action_space.n
    records = [_action_record(target, fingerprint, probs, {}, n, silent_action)]
    for key, values in data.info.items():
        if not key.startswith(SLICE_PREFIX):
            continue
        values = np.asarray(values).astype(str)
        for value in sorted(set(values)):
            where = {key.removeprefix(SLICE_PREFIX): value}
            rows = values == value
            records.append(
                _action_record(target, fingerprint, probs[rows], where, n, silent_action)
            )
    return records


def _action_record(
    target: str,
    fingerprint: str,
    probs: np.ndarray,
    where: dict[str, str],
    n_actions: int,
    silent_action: int | None,
) -> MetricRecord:
    shares = probs.mean(0)
    names = ["silent" if a == silent_action else f"action {a}" for a in range(n_actions)]
    show = 1.0 - float(shares[silent_action]) if silent_action is not None else None
    return MetricRecord(
        name="action_distribution",
        value=show,
        method="mean_action_probs",
        n=len(probs),
        slice=where,
        policy=fingerprint,
        target=target,
        distribution=shares.tolist(),
        categories=names,
    )


def behaviour_calibration(behaviour, data: Transitions) -> dict[str, Any]:
    """How well the BC behaviour model's probabilities match the logged actions on ``data``:
    NLL, top-class ECE, the all-actions calibration error and its reliability bins."""
    probs = behaviour.action_probs(data.obs)
    bins = reliability_bins(probs, data.action)
    return {
        "episodes": data.n_episodes,
        "steps": len(data),
        "nll": mean_nll(probs, data.action),
        "ece": expected_calibration_error(probs, data.action),
        "classwise_calibration_error": classwise_calibration_error(bins),
        "bins": {k: [None if np.isnan(x) else float(x) for x in v] for k, v in bins.items()},
    }


def write_plots(
    out: Path, evaluations: dict[str, PolicyEvaluation], calibration: dict[str, Any] | None
) -> list[str]:
    """The report's figures under ``plots/``; returns their paths relative to ``out``."""
    estimates_plot(
        {t: e.estimates for t, e in evaluations.items()}, REPORT_ESTIMATORS, out / PLOTS[0]
    )
    weights_plot({t: e.weights for t, e in evaluations.items()}, out / PLOTS[1])
    written = list(PLOTS)
    if calibration is not None:
        bins = {k: np.array(v, dtype=float) for k, v in calibration["bins"].items()}
        title = (
            f"BC behaviour model, {calibration['steps']} held-out steps\n"
            f"calibration error {calibration['classwise_calibration_error']:.3f}"
        )
        reliability_plot(bins, title, out / CALIBRATION_PLOT)
        written.append(CALIBRATION_PLOT)
    return written


def write_report(
    path: Path,
    results: dict[str, dict[str, Any]],
    level: float,
    plots: list[str],
    calibration: dict[str, Any] | None,
    unmeasured: Sequence[str] = (),
) -> None:
    first = next(iter(results.values()))
    folds = first["diagnostics"]["folds"]
    interval = first["estimates"]["dr"]["interval"].removeprefix("bootstrap_")
    methods = [m for m in ALL_ESTIMATORS if m in first["estimates"]]
    lines = [
        "# Off-policy evaluation",
        "",
        f"Estimates on the held-out episodes (validation and test splits) with {level:.0%} "
        f"bootstrap intervals ({interval}: {INTERVAL_TEXT[interval]}). FQE is cross-fitted "
        f"over {folds} folds: the value model of each fold is fitted on the train split and "
        "the other folds, so DR/WDR never correct the episodes their value model was fitted "
        "on. MDR is marginalised DR: the cumulative weight of each step replaced by a "
        "regressed state-distribution ratio d^π_t(s)/d^μ_t(s), cross-fitted the same way; it "
        "is not hostage to a few heavy path weights, but trusts the observations to be Markov.",
        "",
        "| target | " + " | ".join(m.upper() for m in methods) + " | ESS | warnings |",
        "|---|" + "---|" * (len(methods) + 2),
    ]
    for target, r in results.items():
        cells = [
            f"{e['value']:+.3f} [{e['ci_low']:+.3f}, {e['ci_high']:+.3f}]"
            + ("" if e["reliable"] else " *")
            for e in (r["estimates"][m] for m in methods)
        ]
        diag = r["diagnostics"]
        lines.append(
            f"| {markdown_text(target)} | "
            + " | ".join(cells)
            + f" | {diag['ess']:.0f}/{diag['episodes']} | "
            f"{len(r['warnings'])} |"
        )
    if unmeasured:
        names = ", ".join(markdown_text(n) for n in unmeasured)
        lines += [
            "",
            f"Not measured: {names} (one value at every logged step, so no record; gate "
            "checks on them are not applicable).",
        ]
    bounds = {t: r["estimates"]["is"] for t, r in results.items()}
    if any("lower_bound" in e for e in bounds.values()):
        lines += [
            "",
            "High-confidence lower bounds (IS of returns shifted by the stated lower bound, "
            "truncated weights, empirical Bernstein; Thomas et al. 2015). They hold at any "
            "ESS, so they stand where the IS family's intervals are marked unreliable:",
            "",
            *(
                f"- {markdown_text(t)}: J ≥ {e['lower_bound']:+.3f} with confidence "
                f"{e['lower_bound_confidence']:.0%}"
                for t, e in bounds.items()
                if "lower_bound" in e
            ),
        ]
    lines += [
        "",
        "\\* `reliable = false` in the metric record: the estimator's own diagnostics (ESS, "
        "support, cut-off sessions, FQE's fit) say its interval cannot be trusted; DM's "
        "interval never can, as it holds the fitted FQE model fixed. `reason` says why.",
        "",
        f"![estimates]({plots[0]})",
        "",
        f"![trajectory weights]({plots[1]})",
        "",
    ]
    if calibration is not None:
        lines += [
            "## Behaviour model",
            "",
            "No propensities were logged: the behaviour probabilities μ̂(a|s) in every weight "
            f"come from the BC model. On {calibration['steps']} held-out steps its NLL is "
            f"{calibration['nll']:.4f} nats, top-class ECE {calibration['ece']:.4f} and the "
            "all-actions calibration error (predicted vs observed frequency of every action) "
            f"{calibration['classwise_calibration_error']:.4f}. Miscalibration biases IS, "
            "WIS, PDIS and DR alike.",
            "",
            f"![behaviour calibration]({CALIBRATION_PLOT})",
            "",
        ]
    for target, r in results.items():
        lines.append(f"## {markdown_text(target)}")
        lines.append("")
        diag = r["diagnostics"]
        lines.append(
            f"Behaviour propensities: {diag['behaviour_source']}. Horizon up to "
            f"{diag['horizon_max']} (mean {diag['horizon_mean']:.1f}); "
            f"{diag['cut_off_episodes']} episodes cut off by the log window. Weights: max "
            f"{diag['weight_max']:.3g}, p99 {diag['weight_p99']:.3g}, ESS {diag['ess']:.1f}. "
            f"Support violation {diag.get('support_violation', float('nan')):.2%}. FQE "
            f"validation TD error {diag['fqe_validation_td_error']:.4g} (targets' variance "
            f"{diag['fqe_validation_target_var']:.4g}) after {diag['fqe_steps']} steps "
            "(mean over folds). MDR's state ratios: mean "
            f"{diag['state_ratio_mean']:.3g}, max {diag['state_ratio_max']:.3g}. "
            "DR_TUNED clips cumulative weights at "
            + (
                "nothing (the data showed no need)."
                if diag["dr_tuned_clip"] is None
                else f"{diag['dr_tuned_clip']:g} (the least estimated MSE)."
            )
        )
        if "clipping_bias_bound" in diag:
            lines.append(
                f"Weights are clipped; the clipping can bias PDIS by up to "
                f"{diag['clipping_bias_bound']:.4g}."
            )
        for warning in r["warnings"]:
            lines.append(f"- **warning**: {warning}")
        lines.append("")
    path.write_text("\n".join(lines) + "\n")


def evaluate_targets(
    targets: dict[str, tuple[Any, str]],
    data: Transitions,
    evaluate: np.ndarray,
    config: OPEConfig,
    behaviour=None,
    component_rewards: dict[str, np.ndarray] | None = None,
) -> Iterator[PolicyEvaluation]:
    """``evaluate_target`` for each target in order, in ``config.workers`` spawned processes
    when there are several targets: each is seeded alone, so the results are the same."""
    jobs = []
    for policy, _ in targets.values():
        if not data.action_space.discrete and policy.mode == "greedy":
            policy = policy.with_mode("stochastic")
        jobs.append((policy, data, evaluate, config, behaviour, component_rewards))
    workers = min(config.workers, len(jobs))
    pool = multiprocessing.get_context("spawn").Pool(workers) if workers > 1 else None
    try:
        yield from ordered_map(evaluate_target, jobs, pool, "ope", show=False)
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()


def stated_bounds_checked(
    evaluations: Iterator[PolicyEvaluation], config: OPEConfig
) -> Iterator[PolicyEvaluation]:
    """``evaluations``, with a stated return bound the data breaks turned into a config error."""
    try:
        yield from evaluations
    except ReturnBoundError as exc:
        raise ConfigError(f"[ope].return_lower_bound = {config.return_lower_bound}: {exc}") from exc


def run_ope(
    dataset_dir: Path,
    action_space: dict[str, Any],
    policies: dict[str, tuple[Path, str]],
    config: OPEConfig,
    out: Path,
    behaviour_dir: Path | None = None,
    reward_spec: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Evaluate ``policies`` (name → (checkpoint dir, fingerprint)) and the current checkpoint:
    the value and every reward component logged with the transitions, per-episode values with
    the episodes' slices, the current checkpoint's on-policy return, and each target's action
    distribution on the held-out states."""
    train = load_transitions(dataset_dir, "train", action_space)
    data = load_transitions(dataset_dir, ("train", *EVALUATION_SPLITS), train.action_space)
    evaluate = np.isin(data.info["split"], EVALUATION_SPLITS)
    if not evaluate.any():
        raise ValueError(
            f"{dataset_dir}: the {' and '.join(EVALUATION_SPLITS)} splits are empty; "
            "nothing to evaluate on"
        )
    behaviour = OfflinePolicy.from_pretrained(behaviour_dir) if behaviour_dir else None
    targets: dict[str, tuple[Any, str]] = {
        name: (OfflinePolicy.from_pretrained(path), fp) for name, (path, fp) in policies.items()
    }
    current = None
    if train.action_space.discrete:
        current = current_checkpoint(train)
        clone = clone_checkpoint(train, current, config.clone_steps, config.seed)
        targets[f"current:{current}"] = (clone, f"checkpoint:{current}")
    targets.update(constant_targets(config.constant_actions, train))
    held_out = data.subset(evaluate)
    units = episode_ids(held_out)
    slices = episode_slices(held_out)
    components, unmeasured = measured_components(
        {
            key.removeprefix(COMPONENT_PREFIX): np.asarray(values, np.float64)
            for key, values in data.info.items()
            if key.startswith(COMPONENT_PREFIX)
        }
    )
    spec = (reward_spec or {}).get("spec", reward_spec or {})
    directions = component_directions(spec)
    silent = spec.get("silent_action")
    (out / "per_unit").mkdir(parents=True, exist_ok=True)
    records, results, evaluations = [], {}, {}
    evaluated = stated_bounds_checked(
        evaluate_targets(targets, data, evaluate, config, behaviour, components or None), config
    )
    for (name, (policy, fingerprint)), evaluation in zip(targets.items(), evaluated, strict=True):
        evaluations[name] = evaluation
        records += metric_records(name, fingerprint, evaluation, config.level, directions)
        per_unit = {None: evaluation.per_episode, **evaluation.component_per_episode}
        for component, values_by_method in per_unit.items():
            for method, values in values_by_method.items():
                table = pa.table(
                    {"episode_id": units, "value": values.astype(np.float64), **slices}
                )
                pq.write_table(table, out / per_unit_path(name, method, component))
        records += action_distribution_records(name, fingerprint, policy, held_out, silent)
        results[name] = {
            "policy": fingerprint,
            "estimates": evaluation.estimates,
            "components": evaluation.components,
            "diagnostics": evaluation.diagnostics,
            "warnings": evaluation.warnings,
        }
    if current is not None:
        on_policy = on_policy_record(current, held_out, config, out)
        if on_policy is not None:
            records.append(on_policy)
    sources = {r["diagnostics"]["behaviour_source"] for r in results.values()}
    calibration = None
    if "bc_estimate" in sources and behaviour is not None and train.action_space.discrete:
        calibration = behaviour_calibration(behaviour, data.subset(evaluate))
    plots = write_plots(out, evaluations, calibration)
    report: dict[str, Any] = {
        "targets": results,
        "plots": plots,
        "unmeasured_components": unmeasured,
    }
    if calibration is not None:
        report["behaviour_calibration"] = calibration
    write_records(out / "metrics.json", records)
    (out / "ope_report.json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    write_report(out / "report.md", results, config.level, plots, calibration, unmeasured)
    return {
        "targets": list(results),
        "evaluation_episodes": len(units),
        "unmeasured_components": unmeasured,
        "results": results,
    }


def _run(ctx: StageContext) -> None:
    config: OPEConfig = ctx.config
    trained = [s for s in ctx.inputs if s.startswith("train_")]
    policies = {
        s.removeprefix("train_"): (ctx.inputs[s], ctx.input_manifests[s]["fingerprint"])
        for s in trained
    }
    manifest = ctx.input_manifests["ingest"]
    behaviour = ctx.inputs.get("train_bc")
    ctx.manifest.update(
        run_ope(
            ctx.inputs["ingest"] / "transitions",
            manifest["action_space"],
            policies,
            config,
            ctx.out,
            behaviour,
            manifest.get("reward_spec"),
        )
    )


def stage(config: PipelineConfig) -> Stage:
    trained = tuple(stage_name(a) for a in ALGORITHMS if a in config.offline.algos)
    return Stage(
        name="ope",
        section="ope",
        inputs=("ingest", *trained),
        fn=_run,
        description="FQE/IS/WIS/PDIS/DR/WDR estimates with intervals for every trained policy.",
    )
