"""Stages ``train_bc``, ``train_cql``, ``train_iql``: an ingest ``transitions`` dataset → a policy.

The artifact directory is itself the policy checkpoint (``config.json`` + ``model.safetensors``,
loadable with ``OfflinePolicy.from_pretrained``), with the training log ``metrics.jsonl`` and
``metrics.json``: metric records on the test split (NLL/ECE of the behaviour estimate for BC,
whose softmax temperature is fitted on the validation split; action agreement for all).
Resumable training state lives beside the staging area under a name fixed by the fingerprint,
so a killed run continues where it stopped.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from evals.calibration import expected_calibration_error, fit_temperature, mean_nll
from models.offline.data import Transitions
from models.offline.policy import OfflinePolicy
from models.offline.train import METRICS_FILE, fit
from pipeline.config import PipelineConfig
from pipeline.runner import Stage, StageContext
from pipeline.transitions import load_transitions

ALGORITHMS = ("bc", "cql", "iql")
METRIC_RECORDS = "metrics.json"


def stage_name(algo: str) -> str:
    return f"train_{algo}"


def resume_dir(ctx: StageContext) -> Path:
    """Kill-safe training state: beside the staging dirs, named by stage and fingerprint."""
    return ctx.out.parent / f"{ctx.stage}-{ctx.fingerprint}.resume"


def train_offline(
    algo: str,
    dataset_dir: Path,
    action_space: dict[str, Any],
    config: Any,
    loop: Any,
    out: Path,
    resume: Path | None,
    progress: bool,
) -> dict[str, Any]:
    """Train on ``train``, calibrate a discrete BC policy's temperature on ``validation``, save
    the policy into ``out`` and write metric records measured on ``test``."""
    data = load_transitions(dataset_dir, "train", action_space)
    if len(data) == 0:
        raise ValueError(f"{dataset_dir}: the train split is empty; nothing to learn from")
    result = fit(algo, data, config, loop, out / METRICS_FILE, resume, progress)
    policy = result.policy
    validation = load_transitions(dataset_dir, "validation", data.action_space)
    if algo == "bc" and data.action_space.discrete and len(validation):
        logits = policy.logits(validation.obs).numpy()
        policy.temperature = fit_temperature(logits, validation.action)
    policy.save_pretrained(out)
    test = load_transitions(dataset_dir, "test", data.action_space)
    records = policy_metric_records(algo, policy, test)
    (out / METRIC_RECORDS).write_text(json.dumps(records, indent=2) + "\n")
    return {
        "algorithm": algo,
        "train_rows": len(data),
        "train_episodes": data.n_episodes,
        "validation_rows": len(validation),
        "test_rows": len(test),
        "action_space": data.action_space.to_dict(),
        "final_metrics": result.last_metrics,
        "temperature": policy.temperature,
        "resumed_from_step": result.resumed_from,
    }


def policy_metric_records(
    algo: str, policy: OfflinePolicy, held_out: Transitions
) -> list[dict[str, Any]]:
    """Held-out records: how often the policy picks the logged action; for BC (the behaviour
    estimator) its NLL and calibration error on the logged actions, next to the NLL of the
    logged propensities themselves (the floor a perfect behaviour model reaches)."""
    n = len(held_out)
    if n == 0:
        return []

    def record(name: str, value: float, higher_is_better: bool, method: str = algo) -> dict:
        return {
            "name": name,
            "value": float(value),
            "method": method,
            "n": n,
            "slice": {},
            "split": "test",
            "higher_is_better": higher_is_better,
        }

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
        )
    )
    shutil.rmtree(resume, ignore_errors=True)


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
