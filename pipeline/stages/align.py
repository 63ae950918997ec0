"""Stages ``build_lm``, ``train_sft``, ``train_reward``, ``train_judge``, ``train_dpo``: the
language-model side (``pretrain`` is in ``pipeline/stages/pretrain.py``).

Each artifact directory is itself a HuggingFace checkpoint (``save_pretrained``: config.json,
model.safetensors, tokenizer files) that plain ``transformers`` loads, with the training log
``metrics.jsonl`` and ``metrics.json`` (metric records on held-out data). Inputs are the ingest
``preferences`` and ``prompts`` datasets and the previous stage's checkpoint directory, so any
local checkpoint can stand in for the factory's (``[align.build].base_model``).

- ``build_lm``: a byte-level BPE tokenizer trained on the train split's prompts, answers and
  completions, and a seeded tiny/small Llama or GPT-2 (or the configured base model, copied).
- ``train_sft``: the reference policy, trained on demonstrations (``[align.sft].source``).
- ``train_reward``: a Bradley–Terry reward model started from the base (``pretrain``, or
  ``build_lm`` when pretraining is off), its gauge fixed
  on the validation pairs' completions; records on the test pairs, and on simulator data the
  Bayes-optimal accuracy of the same pairs from the hidden preference model.
- ``train_judge`` (when ``[align.reward].judge_fraction`` > 0): the same on the train pairs
  ``train_reward`` never sees (``pair_part``): the held-out judge PPO/GRPO's monitor scores with.
- ``train_dpo``: DPO from the SFT checkpoint; reference log-probs computed once before training
  and cached in ``reference_logps.parquet``.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, ParamSpec, TypeVar

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from datasets import load_from_disk
from pydantic import BaseModel
from transformers.utils import logging as hf_logging

from evals.lm import dpo_records, reward_records, sft_records
from evals.records import write_records
from models.alignment.config import (
    BuildConfig,
    DPOConfig,
    RewardConfig,
    SFTConfig,
)
from models.alignment.data import (
    PairEquality,
    SkipReport,
    encode_examples,
    encode_pairs,
)
from models.alignment.factory import (
    ModelLoadError,
    build_causal_lm,
    build_tokenizer,
    context_length,
    load_causal_lm,
    load_reward_model,
    load_tokenizer,
    model_dimensions,
    n_parameters,
    require_safetensors,
)
from models.alignment.rewards import RewardFunctionError
from models.alignment.trainers import (
    fit_gauge,
    reference_logps,
    score_examples,
    set_gauge,
    train_dpo,
    train_reward_model,
    train_sft,
)
from models.errors import DivergenceError
from models.hashing import unit_hash
from models.state import discard_resume
from pipeline.artifacts import file_sha256
from pipeline.config import ConfigError, PipelineConfig
from pipeline.errors import TrainingFailed
from pipeline.io.assemble import prompt_split_key
from pipeline.runner import Stage, StageContext
from pipeline.simulate.text import TextWorld

METRIC_RECORDS = "metrics.json"
REFERENCE_LOGPS = "reference_logps.parquet"
CALIBRATION_FILE = "calibration.json"
P = ParamSpec("P")
R = TypeVar("R")
PairPart = Literal["all", "policy", "judge"]


def quiet_transformers() -> None:
    """No per-file progress bars or load reports from transformers in stage logs."""
    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()


def user_errors(fn: Callable[P, R]) -> Callable[P, R]:
    """Failures a user can act on (an unloadable model directory, a diverging loss) become
    one-line expected errors instead of tracebacks."""

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        quiet_transformers()
        try:
            return fn(*args, **kwargs)
        except ModelLoadError as exc:
            raise ConfigError(str(exc)) from None
        except (DivergenceError, RewardFunctionError) as exc:
            raise TrainingFailed(str(exc)) from None

    return wrapper


def load_split(ingest_dir: Path, dataset: str, split: str) -> dict[str, list]:
    """Columns of one split of an ingest dataset (``preferences`` or ``prompts``)."""
    path = ingest_dir / dataset
    if not path.is_dir():
        raise ConfigError(f"{ingest_dir}: no {dataset} dataset (is it an ingest artifact?)")
    splits = load_from_disk(str(path))
    if split not in splits:
        raise ConfigError(f"{path}: no split {split!r}; it has {sorted(splits)}")
    return splits[split].to_dict()


def require_rows(rows: dict[str, list], what: str, where: Path) -> None:
    if not rows or not next(iter(rows.values()), []):
        raise ConfigError(f"{where}: the {what} is empty; nothing to train or evaluate on")


# ---- build_lm --------------------------------------------------------------------------------
def tokenizer_corpus(ingest_dir: Path) -> list[str]:
    """Train-split text only: prompts, reference answers, chosen and rejected completions."""
    pairs = load_split(ingest_dir, "preferences", "train")
    prompts = load_split(ingest_dir, "prompts", "train")
    return [
        *prompts.get("prompt", []),
        *prompts.get("answer", []),
        *pairs.get("prompt", []),
        *pairs.get("chosen", []),
        *pairs.get("rejected", []),
    ]


@user_errors
def build_lm(ingest_dir: Path, config: BuildConfig, out: Path) -> dict[str, Any]:
    """Write the tokenizer and the initial causal LM into ``out``; their description."""
    if config.base_model is not None:
        source = Path(config.base_model)
        tokenizer, model = load_tokenizer(source), load_causal_lm(source)
        origin: dict[str, Any] = {"base_model": str(source)}
    else:
        corpus = tokenizer_corpus(ingest_dir)
        if not corpus:
            raise ConfigError(f"{ingest_dir}: no train-split text to build a tokenizer from")
        tokenizer = build_tokenizer(corpus, config.tokenizer)
        model = build_causal_lm(config.model, tokenizer)
        origin = {
            "factory": config.model.model_dump(mode="json"),
            "dimensions": model_dimensions(config.model),
            "tokenizer": config.tokenizer.model_dump(mode="json"),
            "tokenizer_corpus_texts": len(corpus),
        }
    model.save_pretrained(out)
    tokenizer.save_pretrained(out)
    return {
        **origin,
        "architecture": type(model).__name__,
        "parameters": n_parameters(model),
        "vocab_size": len(tokenizer),
        "context_length": context_length(model),
    }


def base_model_digests(section: BuildConfig) -> dict[str, str]:
    """Checksums of a configured base model's files (they enter the fingerprint)."""
    if section.base_model is None:
        return {}
    path = Path(section.base_model)
    if not (path / "config.json").is_file():
        raise ConfigError(f"[align.build].base_model: {path} is not a checkpoint directory")
    try:
        require_safetensors(path, "base model")
    except ModelLoadError as exc:
        raise ConfigError(f"[align.build].base_model: {exc}") from None
    return {f"base_model/{f.name}": file_sha256(f) for f in sorted(path.iterdir()) if f.is_file()}


# ---- pretrain: pipeline/stages/pretrain.py ---------------------------------------------
def base_stage(config: PipelineConfig) -> str:
    """The stage whose checkpoint SFT, the reward model and the value model start from."""
    return "pretrain" if config.align.pretrain.enabled else "build_lm"


# ---- SFT -------------------------------------------------------------------------------------
RL_SALT = "rl"


def in_hashed_part(prompt: str, salt: str, fraction: float) -> bool:
    """Whether u < ``fraction`` for u the sha256 of ``salt`` and the prompt's split key
    (``prompt_split_key``) as a number in [0, 1). The key is salted: the split itself hashes
    the bare key, and every train prompt's bare u is below the train fraction."""
    return unit_hash(f"{salt}\x00{prompt_split_key(prompt)}") < fraction


def rl_part(prompts: list[str], fraction: float, rl: bool) -> list[int]:
    """Indices of the train prompts PPO/GRPO train on (``rl``) or SFT does (not ``rl``): the
    ``fraction`` in the RL part by ``in_hashed_part``, so no prompt trains both; every prompt
    is in both when ``fraction`` is 0."""
    if fraction == 0:
        return list(range(len(prompts)))
    return [i for i, p in enumerate(prompts) if in_hashed_part(p, RL_SALT, fraction) == rl]


def sft_rl_fraction(sft_dir: Path) -> float:
    """The ``rl_fraction`` the SFT checkpoint in ``sft_dir`` was trained with (its manifest);
    0 for a checkpoint without one (a user's own SFT model: RL may use every prompt)."""
    try:
        manifest = json.loads((sft_dir / "manifest.json").read_text())
    except (OSError, ValueError):
        return 0.0
    value = manifest.get("rl_fraction", 0.0) if isinstance(manifest, dict) else 0.0
    return float(value) if isinstance(value, int | float) else 0.0


def resolved_source(ingest_dir: Path, source: str) -> str:
    """``source`` with 'auto' resolved: 'reference' when a train-split prompt has an answer,
    else 'chosen'."""
    if source != "auto":
        return source
    path = ingest_dir / "prompts"
    answers = load_split(ingest_dir, "prompts", "train").get("answer", []) if path.is_dir() else []
    return "reference" if any(answers) else "chosen"


def demonstrations(
    ingest_dir: Path, source: str, split: str, rl_fraction: float = 0.0
) -> tuple[list[str], list[str], list]:
    """(prompts, completions, ids) of the SFT demonstrations of ``split``: the chosen side of
    the preference pairs, the prompts' reference answers stated plainly (the simulator's
    concise style), both, or 'auto' (``resolved_source``); without the prompts of the RL part
    (``rl_part``) of ``rl_fraction``."""
    prompts, completions, ids = _all_demonstrations(ingest_dir, source, split)
    keep = rl_part(prompts, rl_fraction, rl=False)
    return [prompts[i] for i in keep], [completions[i] for i in keep], [ids[i] for i in keep]


def _all_demonstrations(ingest_dir: Path, source: str, split: str):
    source = resolved_source(ingest_dir, source)
    prompts, completions, ids = [], [], []
    if source in ("chosen", "both"):
        pairs = load_split(ingest_dir, "preferences", split)
        prompts += pairs.get("prompt", [])
        completions += pairs.get("chosen", [])
        ids += pairs.get("pair_id", [])
    if source in ("reference", "both"):
        tasks = load_split(ingest_dir, "prompts", split)
        prompts += tasks.get("prompt", [])
        completions += tasks.get("answer", [])
        ids += tasks.get("prompt_id", [])
    return prompts, completions, ids


def _encode_demonstrations(
    tokenizer, ingest_dir: Path, source: str, split: str, max_length: int, rl_fraction=0.0
):
    report = SkipReport()
    prompts, completions, ids = demonstrations(ingest_dir, source, split, rl_fraction)
    examples, _ = encode_examples(tokenizer, prompts, completions, ids, max_length, report)
    return examples, report, len(prompts)


@user_errors
def run_sft(
    ingest_dir: Path,
    model_dir: Path,
    config: SFTConfig,
    out: Path,
    resume: Path | None,
    progress: bool,
) -> dict[str, Any]:
    """Fine-tune the model in ``model_dir`` on the demonstrations; save it into ``out``."""
    tokenizer, model = load_tokenizer(model_dir), load_causal_lm(model_dir)
    limit = context_length(model)
    train, skipped, n_in = _encode_demonstrations(
        tokenizer, ingest_dir, config.source, "train", limit, config.rl_fraction
    )
    if not train:
        raise ConfigError(
            f"{ingest_dir}: no usable '{config.source}' demonstrations in the train split "
            f"({n_in} read outside the RL prompts of [align.sft].rl_fraction = "
            f"{config.rl_fraction}, skipped: {skipped.to_dict()['by_reason']})"
        )
    result = train_sft(
        model, train, tokenizer.pad_token_id, config.loop, out / "metrics.jsonl", resume, progress
    )
    held_out, _, _ = _encode_demonstrations(
        tokenizer, ingest_dir, config.source, "validation", limit
    )
    records = sft_records(model, held_out, tokenizer.pad_token_id)
    model.save_pretrained(out)
    tokenizer.save_pretrained(out)
    write_records(out / METRIC_RECORDS, records)
    return {
        "source": resolved_source(ingest_dir, config.source),
        "source_configured": config.source,
        "rl_fraction": config.rl_fraction,
        "train_examples": len(train),
        "skipped": skipped.to_dict(),
        "steps": result.steps,
        "runtime": {"resumed_from_step": result.resumed_from},
        "final_metrics": result.last_metrics,
    }


# ---- reward model ----------------------------------------------------------------------------
def pair_part(prompts: list[str], part: PairPart, judge_fraction: float) -> list[int]:
    """Indices of the pairs in ``part``: a pair is the judge's when its prompt is in the
    ``judge_fraction`` of ``in_hashed_part`` (salt 'judge'), the policy's reward model's
    otherwise, so no prompt trains both."""

    if part == "all":
        return list(range(len(prompts)))
    judge = part == "judge"
    return [i for i, p in enumerate(prompts) if in_hashed_part(p, "judge", judge_fraction) == judge]


def encoded_pairs(
    tokenizer,
    ingest_dir: Path,
    split: str,
    max_length: int,
    pair_equality: PairEquality = "exact",
    part: PairPart = "all",
    judge_fraction: float = 0.0,
):
    """Encoded pairs of a split (of its ``part``, ``pair_part``), their source rows (kept only)
    and the skip report; ``pair_equality`` says when a pair's sides count as one completion
    (``same_completion``)."""
    rows = load_split(ingest_dir, "preferences", split)
    report = SkipReport()
    if not rows:
        return [], {}, report
    if part != "all":
        kept = pair_part(rows["prompt"], part, judge_fraction)
        rows = {k: [v[i] for i in kept] for k, v in rows.items()}
    pairs, kept = encode_pairs(
        tokenizer,
        rows["prompt"],
        rows["chosen"],
        rows["rejected"],
        rows["pair_id"],
        max_length,
        report,
        pair_equality=pair_equality,
    )
    return pairs, {k: [v[i] for i in kept] for k, v in rows.items()}, report


def hidden_preference(truth: TextWorld, rows: dict[str, list]) -> np.ndarray:
    """q = P(chosen ≻ rejected) of each pair under the simulator's hidden preference model
    (annotator pool average: ingest anonymised who labelled each pair)."""
    return np.array(
        [
            truth.preference_probability(pid, c, r)
            for pid, c, r in zip(rows["prompt_id"], rows["chosen"], rows["rejected"], strict=True)
        ]
    )


@user_errors
def run_reward(
    ingest_dir: Path,
    model_dir: Path,
    config: RewardConfig,
    out: Path,
    resume: Path | None,
    progress: bool,
    truth: TextWorld | None = None,
    part: PairPart = "all",
) -> dict[str, Any]:
    """Train a BT reward model from the backbone in ``model_dir`` on the ``part`` of the train
    pairs (``pair_part``: the policy's reward model, the held-out judge, or all); gauge,
    records on every test pair, save."""
    tokenizer = load_tokenizer(model_dir)
    torch.manual_seed(config.loop.seed)
    model = load_reward_model(model_dir)
    model.config.pad_token_id = tokenizer.pad_token_id
    limit = context_length(model)
    train, train_rows, skipped = encoded_pairs(
        tokenizer, ingest_dir, "train", limit, config.pair_equality, part, config.judge_fraction
    )
    if not train:
        where = "" if part == "all" else f" ({part} part, judge_fraction {config.judge_fraction})"
        raise ConfigError(
            f"{ingest_dir}: no usable preference pairs in the train split{where} "
            f"(skipped: {skipped.to_dict()['by_reason']})"
        )
    margins = train_rows.get("margin") if config.margin else None
    result = train_reward_model(
        model,
        train,
        margins,
        tokenizer.pad_token_id,
        config,
        out / "metrics.jsonl",
        resume,
        progress,
    )
    pad = tokenizer.pad_token_id
    validation, _, _ = encoded_pairs(
        tokenizer, ingest_dir, "validation", limit, config.pair_equality
    )
    gauge_set = validation or train
    reference = [side for p in gauge_set for side in (p.chosen, p.rejected)]
    gauge = fit_gauge(score_examples(model, reference, pad))
    set_gauge(model, gauge, "validation completions" if validation else "train completions")
    test, test_rows, test_skipped = encoded_pairs(
        tokenizer, ingest_dir, "test", limit, config.pair_equality
    )
    q_chosen = hidden_preference(truth, test_rows) if truth is not None and test else None
    records, calibration = reward_records(model, test, pad, config.ece_bins, q_chosen)
    model.save_pretrained(out)
    tokenizer.save_pretrained(out)
    write_records(out / METRIC_RECORDS, records)
    (out / CALIBRATION_FILE).write_text(json.dumps(calibration, indent=2) + "\n")
    return {
        "train_pairs": len(train),
        "train_part": {"part": part, "judge_fraction": config.judge_fraction},
        "skipped": skipped.to_dict(),
        "test_pairs": len(test),
        "test_skipped": test_skipped.to_dict(),
        "gauge": gauge,
        "steps": result.steps,
        "runtime": {"resumed_from_step": result.resumed_from},
        "final_metrics": result.last_metrics,
    }


# ---- DPO -------------------------------------------------------------------------------------
def _write_reference(path: Path, ids: list[str], logps: tuple[torch.Tensor, torch.Tensor]):
    table = pa.table(
        {
            "pair_id": ids,
            "chosen": logps[0].double().numpy(),
            "rejected": logps[1].double().numpy(),
        }
    )
    pq.write_table(table, path)


@user_errors
def run_dpo(
    ingest_dir: Path,
    model_dir: Path,
    config: DPOConfig,
    out: Path,
    resume: Path | None,
    progress: bool,
) -> dict[str, Any]:
    """DPO from the checkpoint in ``model_dir`` (the reference); records on the test pairs."""
    tokenizer, model = load_tokenizer(model_dir), load_causal_lm(model_dir)
    pad, limit = tokenizer.pad_token_id, context_length(model)
    train, train_rows, skipped = encoded_pairs(
        tokenizer, ingest_dir, "train", limit, config.pair_equality
    )
    if not train:
        raise ConfigError(
            f"{ingest_dir}: no usable preference pairs in the train split "
            f"(skipped: {skipped.to_dict()['by_reason']})"
        )
    test, test_rows, _ = encoded_pairs(tokenizer, ingest_dir, "test", limit, config.pair_equality)
    threads = config.loop.threads
    reference = reference_logps(model, train, pad, threads=threads)
    test_reference = reference_logps(model, test, pad, threads=threads) if test else None
    _write_reference(out / REFERENCE_LOGPS, train_rows["pair_id"], reference)
    result = train_dpo(
        model, train, reference, pad, config, out / "metrics.jsonl", resume, progress
    )
    records = dpo_records(model, test, test_reference, pad, config) if test else []
    model.save_pretrained(out)
    tokenizer.save_pretrained(out)
    write_records(out / METRIC_RECORDS, records)
    return {
        "train_pairs": len(train),
        "skipped": skipped.to_dict(),
        "test_pairs": len(test),
        "beta": config.beta,
        "loss": config.loss,
        "steps": result.steps,
        "runtime": {"resumed_from_step": result.resumed_from},
        "final_metrics": result.last_metrics,
    }


# ---- stages ----------------------------------------------------------------------------------
def resume_dir(ctx: StageContext) -> Path:
    return ctx.out.parent / f"{ctx.stage}-{ctx.fingerprint}.resume"


def simulator_truth(ctx: StageContext) -> TextWorld | None:
    """The simulator's text world when the data came from the simulate stage, else None."""
    if "simulate" not in ctx.inputs:
        return None
    from pipeline.simulate.generate import load_simulation_manifest, text_world_from_manifest
    from pipeline.stages.simulate import LOG_DIR

    return text_world_from_manifest(load_simulation_manifest(ctx.inputs["simulate"] / LOG_DIR))


@dataclass(frozen=True)
class TrainJob:
    """One LM training stage's call with every argument named, so that the same job runs in
    this process or on each Ray Train worker (``on_ray_train``).

    ``fn(ingest_dir=…, model_dir=…, config=…, out=…, resume=…, progress=…, **options)`` trains,
    writes the artifact into ``out`` and returns its manifest; ``options`` are the stage's own
    inputs (``truth``, ``reward_dir``, ``rewards``)."""

    fn: Callable[..., dict[str, Any]]
    ingest_dir: Path
    model_dir: Path
    config: BaseModel
    out: Path
    resume: Path
    options: dict[str, Any] = field(default_factory=dict)

    def run(self, out: Path | None = None, progress: bool = False) -> dict[str, Any]:
        """Train into ``out`` (the job's own by default); the artifact's manifest."""
        return self.fn(
            ingest_dir=self.ingest_dir,
            model_dir=self.model_dir,
            config=self.config,
            out=self.out if out is None else out,
            resume=self.resume,
            progress=progress,
            **self.options,
        )


def run_job(ctx: StageContext, job: TrainJob, workers: int) -> None:
    """Run ``job`` in this process (one worker) or on ``workers`` Ray Train workers; its
    manifest into the stage's, then drop the resume state."""
    if workers == 1:
        manifest = job.run(progress=os.isatty(2))
    else:
        manifest = on_ray_train(ctx, workers, job)
    ctx.manifest.update(manifest)
    discard_resume(job.resume)


def train_in_stage(
    ctx: StageContext, fn: Callable[..., dict[str, Any]], model_input: str, **options: Any
) -> None:
    job = TrainJob(
        fn=fn,
        ingest_dir=ctx.inputs["ingest"],
        model_dir=ctx.inputs[model_input],
        config=ctx.config,
        out=ctx.out,
        resume=resume_dir(ctx),
        options=options,
    )
    run_job(ctx, job, ctx.config.loop.workers)


def on_ray_train(ctx: StageContext, workers: int, job: TrainJob) -> dict[str, Any]:
    """Run ``job`` on ``workers`` Ray Train workers: each trains on its share of every
    micro-batch (``models.alignment.loop``), rank 0 writes the artifact into ``job.out`` and
    the others into scratch beside the staging area; rank 0's manifest is returned."""
    if ctx.engine != "ray":
        raise ConfigError(
            f"[{ctx.stage.replace('train_', 'align.')}.loop].workers = {workers} trains on Ray "
            "Train: set [run].engine = 'ray' (or workers = 1)"
        )
    from models.distributed import run_data_parallel

    scratch = ctx.out.parent / f"{ctx.stage}-{ctx.fingerprint}.ddp"
    work = {"job": job, "scratch": str(scratch)}
    try:
        run_data_parallel(_stage_worker, work, workers, scratch / "ray", ctx.ray_address)
        return json.loads((scratch / "manifest.json").read_text())
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _stage_worker(work: dict[str, Any]) -> None:
    from models.distributed import world

    rank, _ = world()
    job, scratch = work["job"], Path(work["scratch"])
    out = job.out
    if rank:
        out = scratch / f"rank-{rank}"
        out.mkdir(parents=True, exist_ok=True)
    manifest = job.run(out)
    if rank == 0:
        (scratch / "manifest.json").write_text(json.dumps(manifest))


def _build(ctx: StageContext) -> None:
    ctx.manifest.update(build_lm(ctx.inputs["ingest"], ctx.config, ctx.out))


def _reward(ctx: StageContext, part: PairPart) -> None:
    base = "pretrain" if "pretrain" in ctx.inputs else "build_lm"
    train_in_stage(ctx, run_reward, base, truth=simulator_truth(ctx), part=part)


def truth_inputs(config: PipelineConfig) -> tuple[str, ...]:
    """``("simulate",)`` when the data comes from the simulator (no ingest sources configured):
    the stages that print metrics beside their hidden truth take its artifact as an input."""
    return () if config.ingest.sources else ("simulate",)


def stages(config: PipelineConfig) -> list[Stage]:
    """The LM stages (none when ``[align].enabled`` is false)."""
    if not config.align.enabled:
        return []
    from pipeline.stages.pretrain import pretrain_stage
    from pipeline.stages.simulate import CORPUS_STAGE

    truth = truth_inputs(config)
    base = base_stage(config)
    pretrain = config.align.pretrain
    simulated_corpus = (
        ("simulate_corpus",)
        if pretrain.enabled and not pretrain.corpus and truth and config.simulate.corpus_documents
        else ()
    )
    return [
        *([CORPUS_STAGE] if simulated_corpus else []),
        Stage(
            name="build_lm",
            section="align.build",
            inputs=("ingest",),
            fn=_build,
            description="Tokenizer + initial causal LM (HuggingFace directory).",
            external_inputs=base_model_digests,
        ),
        *([pretrain_stage(simulated_corpus)] if config.align.pretrain.enabled else []),
        Stage(
            name="train_sft",
            section="align.sft",
            inputs=("ingest", base),
            fn=lambda ctx: train_in_stage(ctx, run_sft, base),
            description="SFT reference policy (HuggingFace directory).",
        ),
        Stage(
            name="train_reward",
            section="align.reward",
            inputs=("ingest", base, *truth),
            fn=lambda ctx: _reward(ctx, "policy"),
            description="Bradley–Terry reward model with its gauge (sequence classifier).",
        ),
        *(
            [
                Stage(
                    name="train_judge",
                    section="align.reward",
                    inputs=("ingest", base, *truth),
                    fn=lambda ctx: _reward(ctx, "judge"),
                    description="Held-out judge: a Bradley–Terry reward model on the train "
                    "pairs train_reward never sees (sequence classifier).",
                )
            ]
            if config.align.reward.judge_fraction > 0
            else []
        ),
        Stage(
            name="train_dpo",
            section="align.dpo",
            inputs=("ingest", "train_sft"),
            fn=lambda ctx: train_in_stage(ctx, run_dpo, "train_sft"),
            description="DPO policy from the SFT reference (HuggingFace directory).",
        ),
    ]
