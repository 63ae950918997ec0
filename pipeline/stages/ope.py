"""Stage ``ope``: off-policy estimates of every trained policy and of the current checkpoint.

Targets are the policies of the ``train_*`` stages and the current logging checkpoint (the one
that logged last), which is cloned by BC from its own logged steps so that its probabilities
exist at every logged state. Every estimator runs on the held-out episodes (validation and test
splits, never used to fit a target's weights); FQE is cross-fitted over folds of them and also
learns from the train split (``evals.ope.evaluate``). Written:

- ``metrics.json``: one metric record per target × estimator (DESIGN.md "Estimates are
  records"), with the ``[ope].interval`` bootstrap interval and ``samples`` pointing at
  per-episode values;
- ``per_unit/<target>__<estimator>.parquet``: episode_id and its value, for paired comparisons;
- ``ope_report.json`` (per target: estimates, diagnostics, warnings; the behaviour model's
  calibration when propensities were estimated) and ``report.md`` for people, with the
  figures under ``plots/`` (estimates with intervals, trajectory weights, BC calibration).
"""

from __future__ import annotations

import json
import multiprocessing
from collections.abc import Iterator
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
from evals.ope.config import OPEConfig
from evals.ope.evaluate import ESTIMATORS, PolicyEvaluation, evaluate_target
from evals.report.plots import estimates_plot, reliability_plot, weights_plot
from models.offline.config import BCConfig, LoopConfig
from models.offline.data import Transitions
from models.offline.policy import OfflinePolicy
from models.offline.train import fit
from pipeline.config import PipelineConfig
from pipeline.io.pool import ordered_map
from pipeline.runner import Stage, StageContext
from pipeline.stages.offline import ALGORITHMS, stage_name
from pipeline.transitions import load_transitions

REPORT_ESTIMATORS = ("dm", "wis", "dr", "wdr", "dr_tuned", "mdr")
EVALUATION_SPLITS = ("validation", "test")
INTERVAL_TEXT = {
    "normal": "estimate ± z·bootstrap standard error",
    "percentile": "bootstrap percentiles",
    "bca": "bias-corrected and accelerated bootstrap percentiles",
}
PLOTS = ("plots/estimates.png", "plots/weights.png")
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


def episode_ids(data: Transitions) -> list[str]:
    """Episode ids in the order :func:`pad_episodes` lays the episodes out."""
    ids = data.info["episode_id"]
    starts = np.flatnonzero(np.r_[True, data.episode[1:] != data.episode[:-1]])
    return [str(ids[i]) for i in starts]


def metric_records(
    target: str, fingerprint: str, evaluation: PolicyEvaluation, level: float
) -> list[dict[str, Any]]:
    records = []
    for method, est in evaluation.estimates.items():
        records.append(
            {
                "name": "policy_value",
                "value": est["value"],
                "ci_low": est["ci_low"],
                "ci_high": est["ci_high"],
                "level": level,
                "method": f"{method}+{est['interval']}",
                "n": est["n"],
                "reliable": est["reliable"],
                "reason": est["reason"],
                "slice": {},
                "higher_is_better": True,
                "policy": fingerprint,
                "target": target,
                "samples": f"per_unit/{target}__{method}.parquet",
            }
        )
    return records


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
) -> None:
    first = next(iter(results.values()))
    folds = first["diagnostics"]["folds"]
    interval = first["estimates"]["dr"]["interval"].removeprefix("bootstrap_")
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
        "| target | " + " | ".join(m.upper() for m in ESTIMATORS) + " | ESS | warnings |",
        "|---|" + "---|" * (len(ESTIMATORS) + 2),
    ]
    for target, r in results.items():
        cells = [
            f"{e['value']:+.3f} [{e['ci_low']:+.3f}, {e['ci_high']:+.3f}]"
            + ("" if e["reliable"] else " *")
            for e in (r["estimates"][m] for m in ESTIMATORS)
        ]
        diag = r["diagnostics"]
        lines.append(
            f"| {target} | " + " | ".join(cells) + f" | {diag['ess']:.0f}/{diag['episodes']} | "
            f"{len(r['warnings'])} |"
        )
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
        lines.append(f"## {target}")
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
) -> Iterator[PolicyEvaluation]:
    """``evaluate_target`` for each target in order, in ``config.workers`` spawned processes
    when there are several targets: each is seeded alone, so the results are the same."""
    jobs = []
    for policy, _ in targets.values():
        if not data.action_space.discrete and policy.mode == "greedy":
            policy = policy.with_mode("stochastic")
        jobs.append((policy, data, evaluate, config, behaviour))
    workers = min(config.workers, len(jobs))
    pool = multiprocessing.get_context("spawn").Pool(workers) if workers > 1 else None
    try:
        yield from ordered_map(evaluate_target, jobs, pool, "ope", show=False)
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()


def run_ope(
    dataset_dir: Path,
    action_space: dict[str, Any],
    policies: dict[str, tuple[Path, str]],
    config: OPEConfig,
    out: Path,
    behaviour_dir: Path | None = None,
) -> dict[str, Any]:
    """Evaluate ``policies`` (name → (checkpoint dir, fingerprint)) and the current checkpoint."""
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
    if train.action_space.discrete:
        current = current_checkpoint(train)
        clone = clone_checkpoint(train, current, config.clone_steps, config.seed)
        targets[f"current:{current}"] = (clone, f"checkpoint:{current}")
    units = episode_ids(data.subset(evaluate))
    (out / "per_unit").mkdir(parents=True, exist_ok=True)
    records, results, evaluations = [], {}, {}
    for (name, (_, fingerprint)), evaluation in zip(
        targets.items(), evaluate_targets(targets, data, evaluate, config, behaviour), strict=True
    ):
        evaluations[name] = evaluation
        records += metric_records(name, fingerprint, evaluation, config.level)
        for method, values in evaluation.per_episode.items():
            table = pa.table({"episode_id": units, "value": values.astype(np.float64)})
            pq.write_table(table, out / "per_unit" / f"{name}__{method}.parquet")
        results[name] = {
            "policy": fingerprint,
            "estimates": evaluation.estimates,
            "diagnostics": evaluation.diagnostics,
            "warnings": evaluation.warnings,
        }
    sources = {r["diagnostics"]["behaviour_source"] for r in results.values()}
    calibration = None
    if "bc_estimate" in sources and behaviour is not None and train.action_space.discrete:
        calibration = behaviour_calibration(behaviour, data.subset(evaluate))
    plots = write_plots(out, evaluations, calibration)
    report: dict[str, Any] = {"targets": results, "plots": plots}
    if calibration is not None:
        report["behaviour_calibration"] = calibration
    (out / "metrics.json").write_text(json.dumps(records, indent=2) + "\n")
    (out / "ope_report.json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    write_report(out / "report.md", results, config.level, plots, calibration)
    return {"targets": list(results), "evaluation_episodes": len(units), "results": results}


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
