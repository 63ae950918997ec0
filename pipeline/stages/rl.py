"""Stages ``train_ppo`` and ``train_grpo``: on-policy RL from the SFT reference.

Inputs: the ingest ``prompts`` dataset (train split: the RL prompts with their answers, those
the SFT checkpoint did not see by the ``rl_fraction`` of its manifest; the
monitor's held-out split), the SFT checkpoint (the starting policy and the frozen reference) and
the reward model (a reward function when weighted, the value model's start in PPO, and the
monitor's RM score) and, when ``[align.reward].judge_fraction`` > 0, the held-out judge
(``train_judge``: the monitor's ``judge_score``). On simulator data the monitor also scores the
hidden true utility. Each artifact is a HuggingFace checkpoint of the published policy with
``metrics.jsonl`` (per-step training metrics), ``monitor.parquet`` / ``monitor.json`` (RM and
judge score, true utility, pass rate and KL from the reference at every evaluation step),
``overoptimisation.png`` (the selection metric and the truth over steps, the published step
marked) and ``metrics.json`` (the published step's monitor row as metric records).

The published policy is the last step's (``select = "last"``) or, by default, the weights of
the monitor evaluation ``select_step`` picks: the best ``select_metric`` among the evaluations
within ``kl_budget`` — signals a user has, never the hidden utility. Those weights are copied
when the evaluation is the best so far and checkpointed with the run (``KeptWeights``), so a
resumed run publishes the same bytes; the manifest's ``selection`` says which step, by which
metric and value, and which steps the KL budget excluded.

``[align.ppo.loop].workers`` / ``[align.grpo.loop].workers`` > 1 (with the Ray engine) trains
on that many Ray Train workers (each samples and trains on its share of every step's
prompts); rank 0 runs the monitor and writes the artifact, the others scratch.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
from transformers import PreTrainedModel, PreTrainedTokenizerBase

from evals.lm import monitor_records
from evals.records import write_records
from evals.report.plots import overoptimisation_plot
from models.alignment.config import GRPOConfig, PPOConfig, RewardsConfig
from models.alignment.data import SkipReport, usable_prompts
from models.alignment.factory import (
    context_length,
    load_causal_lm,
    load_reward_model,
    load_tokenizer,
)
from models.alignment.grpo import train_grpo
from models.alignment.loop import KeptWeights
from models.alignment.monitor import Monitor, over_budget, select_step, selection_metric
from models.alignment.ppo import train_ppo
from models.alignment.rewards import (
    RewardFunction,
    RewardLoadError,
    RewardModelReward,
    build_reward_functions,
)
from models.alignment.rollout import PromptSet
from pipeline.config import ConfigError, PipelineConfig
from pipeline.runner import Stage, StageContext
from pipeline.simulate.text import TextWorld
from pipeline.stages.align import (
    METRIC_RECORDS,
    TrainJob,
    load_split,
    resume_dir,
    rl_part,
    run_job,
    sft_rl_fraction,
    simulator_truth,
    truth_inputs,
    user_errors,
)

MONITOR_TABLE = "monitor.parquet"
MONITOR_JSON = "monitor.json"
MONITOR_PLOT = "overoptimisation.png"
PROMPT_COLUMNS = ("answer", "task_type", "prompt_id")
RL_STAGES = {"ppo": "train_ppo", "grpo": "train_grpo"}


def prompt_set(
    ingest_dir: Path,
    split: str,
    tokenizer,
    limit: int,
    budget: int,
    first=None,
    rl_fraction: float = 0.0,
):
    """The usable prompts of a split (room for ``budget`` new tokens), only those of the RL
    part of ``rl_fraction`` (``rl_part``), and the skip report."""
    rows = load_split(ingest_dir, "prompts", split)
    if not rows or not rows.get("prompt"):
        return PromptSet([]), None
    part = rl_part(rows["prompt"], rl_fraction, rl=True)
    rows = {k: [v[i] for i in part] for k, v in rows.items()}
    kept, report = usable_prompts(tokenizer, rows, limit, budget)
    kept = kept[:first] if first else kept
    columns = {k: [rows[k][i] for i in kept] for k in PROMPT_COLUMNS if k in rows}
    return PromptSet([rows["prompt"][i] for i in kept], columns), report


@dataclass(frozen=True)
class RLSetup:
    """What either RL trainer starts from: the SFT policy and its frozen copy, the weighted
    reward functions, the train prompts (with the skip report), the held-out monitor and the
    copy of the weights to publish (``keep``, None: the last weights) with the metric it is
    selected by and a note when that is not the configured one."""

    tokenizer: PreTrainedTokenizerBase
    policy: PreTrainedModel
    reference: PreTrainedModel
    functions: dict[str, RewardFunction]
    tasks: PromptSet
    skipped: SkipReport | None
    monitor: Monitor | None
    keep: KeptWeights | None
    metric: str | None
    note: str | None
    rl_fraction: float = 0.0


def _selection(
    section: GRPOConfig | PPOConfig, monitor: Monitor | None
) -> tuple[str | None, str | None]:
    """(the monitor metric the published step is selected by, a note): None with
    ``select = "last"`` or without a monitor; the fallback of ``selection_metric`` otherwise."""
    if section.select == "last":
        return None, None
    if monitor is None:
        return None, "no held-out monitor prompts; published the last step"
    return selection_metric(section.select_metric, monitor.metrics())


def _setup(
    ingest_dir: Path,
    sft_dir: Path,
    reward_dir: Path | None,
    section: GRPOConfig | PPOConfig,
    rewards: RewardsConfig,
    truth: TextWorld | None,
    judge_dir: Path | None = None,
) -> RLSetup:
    """Load the models, build the reward functions, select the train and monitor prompts, and
    set up the selection of the published step."""
    tokenizer = load_tokenizer(sft_dir)
    policy, reference = load_causal_lm(sft_dir), load_causal_lm(sft_dir)
    reference.requires_grad_(False)
    limit, budget = context_length(policy), section.sampling.max_new_tokens
    fraction = sft_rl_fraction(sft_dir)
    tasks, skipped = prompt_set(ingest_dir, "train", tokenizer, limit, budget, None, fraction)
    if not len(tasks):
        raise ConfigError(
            f"{ingest_dir / 'prompts'}: no usable train-split prompts with room for {budget} "
            f"new tokens among those SFT did not see ([align.sft].rl_fraction = {fraction} "
            f"of the SFT checkpoint; skipped: "
            f"{skipped.to_dict()['by_reason'] if skipped else 'none'})"
        )
    reward_model = load_reward_model(reward_dir) if reward_dir is not None else None
    if reward_model is not None:
        reward_model.requires_grad_(False)
    threads = section.loop.threads
    if "reward_model" in section.rewards and reward_model is None:
        raise ConfigError("rewards: 'reward_model' is weighted but no reward model was given")
    try:
        functions = build_reward_functions(
            section.rewards, rewards, reward_model, tokenizer, threads
        )
    except RewardLoadError as exc:
        raise ConfigError(f"[align.rewards].custom: {exc}") from None
    held_out, _ = prompt_set(
        ingest_dir, section.monitor.split, tokenizer, limit, budget, section.monitor.prompts
    )
    monitor = None
    if len(held_out):
        judge = load_reward_model(judge_dir) if judge_dir is not None else None
        if judge is not None:
            judge.requires_grad_(False)
        monitor = Monitor(
            tokenizer,
            reference,
            held_out,
            section.sampling,
            section.monitor.seed,
            policy,
            RewardModelReward(reward_model, tokenizer, threads=threads) if reward_model else None,
            truth.utility if truth is not None else None,
            RewardModelReward(judge, tokenizer, threads=threads) if judge else None,
            section.monitor.samples,
        )
    metric, note = _selection(section, monitor)
    keep = None
    if metric is not None:
        keep = KeptWeights(
            policy, functools.partial(select_step, metric=metric, kl_budget=section.kl_budget)
        )
    return RLSetup(
        tokenizer,
        policy,
        reference,
        functions,
        tasks,
        skipped,
        monitor,
        keep,
        metric,
        note,
        fraction,
    )


def _published_row(
    setup: RLSetup, rows: list[dict[str, float]]
) -> tuple[dict[str, float] | None, str | None]:
    """Load the kept weights into the policy (when some were kept); the monitor row of the
    step it now holds (the last row otherwise) and the notes on how it was selected."""
    keep, notes = setup.keep, [setup.note] if setup.note else []
    if keep is None or keep.weights is None:
        if keep is not None and rows:
            notes.append("no monitor evaluation was eligible; published the last step")
        return (rows[-1] if rows else None), "; ".join(notes) or None
    setup.policy.load_state_dict(keep.weights)
    return next(r for r in rows if int(r["step"]) == keep.step), "; ".join(notes) or None


def _publish(
    out: Path, kind: str, section: GRPOConfig | PPOConfig, setup: RLSetup, result
) -> dict[str, Any]:
    """Save the published policy, the monitor table and plot, and the published step's monitor
    row as records; the selection for the manifest."""
    rows = result.monitor
    published, note = _published_row(setup, rows)
    setup.policy.save_pretrained(out)
    setup.tokenizer.save_pretrained(out)
    records = []
    step = result.steps if published is None else int(published["step"])
    shown = setup.metric or "reward_model_score"
    if rows:
        pq.write_table(pa.Table.from_pylist(rows), out / MONITOR_TABLE)
        (out / MONITOR_JSON).write_text(json.dumps(rows, indent=2) + "\n")
        title = f"{kind.upper()}: the monitor over training; published step {step} (by {shown})"
        overoptimisation_plot(rows, out / MONITOR_PLOT, title, shown, step)
        records = monitor_records(published, kind, section.monitor.prompts, section.monitor.split)
    write_records(out / METRIC_RECORDS, records)
    excluded = over_budget(rows, section.kl_budget) if setup.metric else []
    selection = {
        "select": section.select,
        "select_metric": section.select_metric,
        "metric": setup.metric,
        "step": step,
        "value": published.get(setup.metric) if published and setup.metric else None,
        "kl": published["kl"] if published else None,
        "kl_budget": section.kl_budget,
        "kl_budget_excluded": bool(excluded),
        "kl_budget_excluded_steps": excluded,
        "note": note,
    }
    return {
        "train_prompts": len(setup.tasks),
        "rl_fraction": setup.rl_fraction,
        "skipped": setup.skipped.to_dict() if setup.skipped else {},
        "rewards": dict(section.rewards),
        "steps": result.steps,
        "runtime": {"resumed_from_step": result.resumed_from, **result.timings},
        "final_metrics": result.last_metrics,
        "selection": selection,
        "monitor": {"first": rows[0], "published": published, "last": rows[-1]} if rows else None,
        "trainer_state": {k: v for k, v in result.state.items() if k != "monitor"},
    }


@user_errors
def run_grpo(
    ingest_dir: Path,
    model_dir: Path,
    reward_dir: Path | None,
    config: GRPOConfig,
    rewards: RewardsConfig,
    out: Path,
    resume: Path | None,
    progress: bool,
    truth: TextWorld | None = None,
    judge_dir: Path | None = None,
) -> dict[str, Any]:
    """GRPO from the SFT checkpoint in ``model_dir``; save the selected policy and the
    monitor."""
    setup = _setup(ingest_dir, model_dir, reward_dir, config, rewards, truth, judge_dir)
    result = train_grpo(
        setup.policy,
        setup.reference if config.beta else None,
        setup.tokenizer,
        setup.tasks,
        setup.functions,
        dict(config.rewards),
        config,
        out / "metrics.jsonl",
        resume,
        progress,
        setup.monitor,
        setup.keep,
    )
    return _publish(out, "grpo", config, setup, result)


@user_errors
def run_ppo(
    ingest_dir: Path,
    model_dir: Path,
    reward_dir: Path | None,
    config: PPOConfig,
    rewards: RewardsConfig,
    out: Path,
    resume: Path | None,
    progress: bool,
    truth: TextWorld | None = None,
    judge_dir: Path | None = None,
) -> dict[str, Any]:
    """PPO from the SFT checkpoint in ``model_dir`` with a value model; save the selected
    policy and the monitor."""
    setup = _setup(ingest_dir, model_dir, reward_dir, config, rewards, truth, judge_dir)
    if config.value_init == "reward_model" and reward_dir is None:
        raise ConfigError("[align.ppo].value_init = 'reward_model' needs a reward model")
    value_model = load_reward_model(
        reward_dir if config.value_init == "reward_model" else model_dir
    )
    value_model.config.pad_token_id = setup.tokenizer.pad_token_id
    result = train_ppo(
        setup.policy,
        value_model,
        setup.reference,
        setup.tokenizer,
        setup.tasks,
        setup.functions,
        dict(config.rewards),
        config,
        out / "metrics.jsonl",
        resume,
        progress,
        setup.monitor,
        setup.keep,
    )
    return _publish(out, "ppo", config, setup, result)


def _run(ctx: StageContext, kind: str) -> None:
    section = ctx.config[f"align.{kind}"]
    workers = section.loop.workers
    if workers != 1 and section.loop.batch_size % workers:
        raise ConfigError(
            f"[align.{kind}.loop].batch_size = {section.loop.batch_size} prompts do not split "
            f"evenly among workers = {workers}"
        )
    options = {
        "reward_dir": ctx.inputs["train_reward"],
        "rewards": ctx.config["align.rewards"],
        "truth": simulator_truth(ctx),
        "judge_dir": ctx.inputs.get("train_judge"),
    }
    job = TrainJob(
        fn=run_ppo if kind == "ppo" else run_grpo,
        ingest_dir=ctx.inputs["ingest"],
        model_dir=ctx.inputs["train_sft"],
        config=section,
        out=ctx.out,
        resume=resume_dir(ctx),
        options=options,
    )
    run_job(ctx, job, workers)


def stages(config: PipelineConfig) -> list[Stage]:
    """``train_ppo`` and ``train_grpo`` (none when ``[align].enabled`` is false)."""
    if not config.align.enabled:
        return []
    truth = truth_inputs(config)
    judge = ("train_judge",) if config.align.reward.judge_fraction > 0 else ()
    return [
        Stage(
            name=RL_STAGES[kind],
            section=(f"align.{kind}", "align.rewards"),
            inputs=("ingest", "train_sft", "train_reward", *judge, *truth),
            fn=lambda ctx, kind=kind: _run(ctx, kind),
            description=f"{kind.upper()} policy from the SFT reference (HuggingFace directory), "
            "published at the step the monitor selects, with the over-optimisation monitor.",
        )
        for kind in ("ppo", "grpo")
    ]
