"""Stages ``train_bc``, ``train_cql``, ``train_iql``, ``train_td3bc``, ``train_bcq``: an ingest
``transitions`` dataset → a policy.

The artifact directory is itself the policy checkpoint (``config.json`` + ``model.safetensors``,
loadable with ``OfflinePolicy.from_pretrained``), with the training log ``metrics.jsonl`` and
``metrics.json``: metric records on the test split (NLL/ECE of the behaviour estimate for BC,
whose softmax temperature is fitted on the validation split; action agreement for all).

With ``[offline.loop].selection = "ope"`` every stage but BC publishes the snapshot (one every
``eval_every`` steps) with the highest FQE estimate of its value on the validation split
(``evals.ope.selection``); ``selection.json`` holds the curve as metric records, one per
snapshot, and ``metrics.json`` the selected one's. Constrained CQL publishes its last step: the
snapshots' FQE values see the reward only. BC is the behaviour estimate, judged by its
likelihood rather than its value, and always publishes its last step.

Resumable training state lives beside the staging area under a name fixed by the fingerprint,
so a killed run continues where it stopped. With ``[offline.loop].workers`` > 1 (and
``[run].engine = "ray"``) training runs on that many Ray Train workers (torch DDP), resuming
from and checkpointing into the same state.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from evals.calibration import expected_calibration_error, fit_temperature, mean_nll
from evals.ope.config import FQEConfig
from evals.ope.selection import Selection, select_by_fqe
from evals.records import MetricRecord, write_records
from models.offline.config import CommonConfig, LoopConfig
from models.offline.data import Transitions, component_names
from models.offline.policy import OfflinePolicy
from models.offline.train import METRICS_FILE, TrainResult, fit
from models.state import discard_resume
from pipeline.config import ConfigError, PipelineConfig
from pipeline.runner import Stage, StageContext
from pipeline.transitions import load_transitions

ALGORITHMS = ("bc", "cql", "iql", "td3bc", "bcq")
METRIC_RECORDS = "metrics.json"
SELECTION_FILE = "selection.json"
SELECTION_METHOD = "fqe_dm"


def stage_name(algo: str) -> str:
    return f"train_{algo}"


def resume_dir(ctx: StageContext) -> Path:
    """Kill-safe training state: beside the staging dirs, named by stage and fingerprint."""
    return ctx.out.parent / f"{ctx.stage}-{ctx.fingerprint}.resume"


def data_parallel_dir(ctx: StageContext) -> Path:
    """Scratch space of a data-parallel run (Ray Train's run directory, rank 0's policy):
    beside the staging dirs, never inside the artifact."""
    return ctx.out.parent / f"{ctx.stage}-{ctx.fingerprint}.ddp"


def train(
    algo: str,
    data: Transitions,
    config: Any,
    loop: LoopConfig,
    metrics_path: Path,
    resume: Path | None,
    progress: bool,
    engine: str = "local",
    scratch: Path | None = None,
    ray_address: str | None = None,
) -> TrainResult:
    """``fit`` in this process, or with ``loop.workers`` > 1 on that many Ray Train workers."""
    if loop.workers == 1:
        return fit(algo, data, config, loop, metrics_path, resume, progress)
    if engine != "ray" or scratch is None:
        raise ConfigError(
            f"[offline.loop].workers = {loop.workers} trains on Ray Train: set [run].engine = "
            "'ray' (or workers = 1)"
        )
    if config.batch_size % loop.workers:
        raise ConfigError(
            f"[offline.{algo}].batch_size = {config.batch_size} is not divisible by "
            f"[offline.loop].workers = {loop.workers}"
        )
    from models.offline.distributed import fit_data_parallel

    try:
        run = fit_data_parallel(
            algo, data, config, loop, loop.workers, scratch / "policy", scratch / "ray",
            metrics_path, resume, ray_address,
        )  # fmt: skip
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return run.result


def train_offline(
    algo: str,
    dataset_dir: Path,
    action_space: dict[str, Any],
    config: Any,
    loop: Any,
    out: Path,
    resume: Path | None,
    progress: bool,
    engine: str = "local",
    scratch: Path | None = None,
    ray_address: str | None = None,
) -> dict[str, Any]:
    """Train on ``train``, choose the published snapshot on ``validation`` (see the module
    docstring), calibrate a discrete BC policy's temperature there, save the policy into ``out``
    and write metric records measured on ``test``."""
    data = load_transitions(dataset_dir, "train", action_space)
    if len(data) == 0:
        raise ValueError(f"{dataset_dir}: the train split is empty; nothing to learn from")
    check_constraints(algo, config, data, dataset_dir)
    if algo == "td3bc" and data.action_space.discrete:
        raise ConfigError(
            f"{dataset_dir}: td3bc is for continuous actions and these logs have "
            f"{data.action_space.n} discrete ones; train cql, iql or bcq on them"
        )
    result = train(
        algo, data, config, loop, out / METRICS_FILE, resume, progress, engine, scratch, ray_address
    )
    validation = load_transitions(dataset_dir, "validation", data.action_space)
    selection = None
    constrained = bool(getattr(config, "constraints", None))
    if algo != "bc" and loop.selection == "ope" and len(validation) and not constrained:
        fit_on = load_transitions(dataset_dir, ["train", "validation"], data.action_space)
        selection = select_snapshot(result, fit_on, validation, config, loop, progress)
    policy = result.policy if selection is None else result.policy_at(selection.selected)
    if algo == "bc" and data.action_space.discrete and len(validation):
        logits = policy.logits(validation.obs).numpy()
        policy.temperature = fit_temperature(logits, validation.action)
    policy.save_pretrained(out)
    test = load_transitions(dataset_dir, "test", data.action_space)
    records = policy_metric_records(algo, policy, test)
    if selection is not None:
        curve = selection_records(algo, selection)
        records += [r for r in curve if r.extras["selected"]]
        (out / SELECTION_FILE).write_text(
            json.dumps(selection_summary(selection, curve, loop, config), indent=2) + "\n"
        )
    write_records(out / METRIC_RECORDS, records)
    return {
        "algorithm": algo,
        "train_rows": len(data),
        "train_episodes": data.n_episodes,
        "validation_rows": len(validation),
        "test_rows": len(test),
        "action_space": data.action_space.to_dict(),
        "final_metrics": result.last_metrics,
        "temperature": policy.temperature,
        "runtime": {"resumed_from_step": result.resumed_from},
        "selection": "last" if selection is None else loop.selection,
        "selected_step": result.steps if selection is None else selection.selected,
    }


def check_constraints(algo: str, config: Any, data: Transitions, dataset_dir: Path) -> None:
    """``[offline.<algo>].constraints`` name components the logs carry, on discrete CQL."""
    wanted = getattr(config, "constraints", None) or {}
    if not wanted:
        return
    if algo != "cql" or not data.action_space.discrete:
        raise ConfigError(
            f"[offline.{algo}].constraints: constrained training is built for discrete CQL "
            f"only, not {algo} on {data.action_space.kind} actions"
        )
    missing = sorted(set(wanted) - set(component_names(data)))
    if missing:
        raise ConfigError(
            f"[offline.{algo}].constraints: {dataset_dir} has no reward component "
            f"{', '.join(map(repr, missing))}; it has {component_names(data) or 'none'}"
        )


def selection_fqe_config(config: CommonConfig, loop: LoopConfig) -> FQEConfig:
    """The small FQE that scores snapshots: the policy's discount, the loop's budget and seed."""
    return FQEConfig(
        gamma=config.gamma,
        hidden_sizes=list(loop.selection_fqe_hidden_sizes),
        steps=loop.selection_fqe_steps,
        min_steps=loop.selection_fqe_steps,
        eval_every=loop.selection_fqe_steps,
        seed=loop.seed,
        threads=loop.threads,
    )


def select_snapshot(
    result: TrainResult,
    fit_on: Transitions,
    validation: Transitions,
    config: CommonConfig,
    loop: LoopConfig,
    progress: bool = False,
) -> Selection:
    """FQE-score every snapshot of ``result`` (fitted on ``fit_on``, valued on the initial
    states of ``validation``) and pick the best; ``progress`` shows a bar over the snapshots."""
    candidates = {step: result.policy_at(step) for step in result.snapshots}
    fqe = selection_fqe_config(config, loop)
    return select_by_fqe(candidates, fit_on, validation, fqe, progress)


def selection_records(algo: str, selection: Selection) -> list[MetricRecord]:
    """One metric record per snapshot: its estimated value on the validation split."""
    return [
        MetricRecord(
            name="snapshot_value",
            value=value,
            method=SELECTION_METHOD,
            n=selection.n_episodes,
            split="validation",
            higher_is_better=True,
            target=algo,
            step=step,
            selected=step == selection.selected,
        )
        for step, value in selection.curve.items()
    ]


def selection_summary(
    selection: Selection, curve: list[MetricRecord], loop: LoopConfig, config: CommonConfig
) -> dict[str, Any]:
    """``selection.json``: what was chosen, how, and the whole curve."""
    return {
        "selection": loop.selection,
        "method": SELECTION_METHOD,
        "selected_step": selection.selected,
        "last_step": max(selection.curve),
        "eval_every": loop.eval_every,
        "fqe": selection_fqe_config(config, loop).model_dump(mode="json"),
        "curve": [record.to_json() for record in curve],
    }


def policy_metric_records(
    algo: str, policy: OfflinePolicy, held_out: Transitions
) -> list[MetricRecord]:
    """Held-out records: how often the policy picks the logged action; for BC (the behaviour
    estimator) its NLL and calibration error on the logged actions, next to the NLL of the
    logged propensities themselves (the floor a perfect behaviour model reaches)."""
    n = len(held_out)
    if n == 0:
        return []

    def record(name: str, value: float, higher_is_better: bool, method: str = algo):
        return MetricRecord(
            name=name,
            value=value,
            method=method,
            n=n,
            split="test",
            higher_is_better=higher_is_better,
            target=algo,
        )

    records = []
    logged = held_out.propensity
    if algo == "bc" and logged is not None and np.isfinite(logged).all():
        floor = float(-np.log(np.maximum(logged, 1e-300)).mean())
        records.append(record("behaviour_nll", floor, False, method="logged_propensity"))
    if held_out.action_space.discrete:
        agreement = float((policy.act(held_out.obs) == held_out.action).mean())
        records.append(record("logged_action_agreement", agreement, True))
        if algo == "bc":
            probs = policy.with_mode("stochastic").action_probs(held_out.obs)
            records.append(record("behaviour_nll", mean_nll(probs, held_out.action), False))
            ece = expected_calibration_error(probs, held_out.action)
            records.append(record("behaviour_ece", ece, False))
    elif algo == "bc":
        logp = policy.with_mode("stochastic").log_prob(held_out.obs, held_out.action)
        records.append(record("behaviour_nll", float(-np.mean(logp)), False))
    return records


def _run(ctx: StageContext, algo: str) -> None:
    loop, config = ctx.config["offline.loop"], ctx.config[f"offline.{algo}"]
    manifest = ctx.input_manifests["ingest"]
    resume = resume_dir(ctx)
    ctx.manifest.update(
        train_offline(
            algo,
            ctx.inputs["ingest"] / "transitions",
            manifest["action_space"],
            config,
            loop,
            ctx.out,
            resume,
            progress=os.isatty(2),
            engine=ctx.engine,
            scratch=data_parallel_dir(ctx),
            ray_address=ctx.ray_address,
        )
    )
    discard_resume(resume)


def stage(algo: str) -> Stage:
    return Stage(
        name=stage_name(algo),
        section=("offline.loop", f"offline.{algo}"),
        inputs=("ingest",),
        fn=lambda ctx: _run(ctx, algo),
        description=f"{algo.upper()} policy checkpoint trained on the ingested transitions.",
    )


def stages(config: PipelineConfig) -> list[Stage]:
    return [stage(algo) for algo in ALGORITHMS if algo in config.offline.algos]
