"""Stage ``eval_lm``: sample every LM policy on held-out prompts and write metric records.

For each policy (``sft``, ``dpo``, …) and each held-out prompt, ``samples_per_prompt``
completions are sampled (seeded, batched, KV cache) and scored: verified pass rate, reward-model
score (gauged), KL to the reference (k1, per sequence and per token), completion length, and
on simulator data the hidden true utility and the win rate against the reference's own samples
under the hidden preference model. Per-prompt values go to ``per_unit/<policy>__<metric>.parquet``
keyed by ``prompt_id`` with ``task_type`` as a slice column, and ``metrics.json`` holds one
record per metric (overall and per task type), the contract the gate compares on.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from evals.lm import mean_record, per_prompt, sample_values
from evals.names import file_slug
from evals.records import MetricRecord, write_records
from models.alignment.config import EvalLMConfig
from models.alignment.data import usable_prompts
from models.alignment.factory import (
    context_length,
    load_causal_lm,
    load_reward_model,
    load_tokenizer,
)
from models.alignment.generate import Samples, sample_completions
from models.alignment.trainers import gauged, score_examples, sequence_logps
from pipeline.config import PipelineConfig
from pipeline.runner import Stage, StageContext
from pipeline.simulate.text import TextWorld
from pipeline.stages.align import (
    METRIC_RECORDS,
    load_split,
    require_rows,
    simulator_truth,
    truth_inputs,
    user_errors,
)

UNIT_KEY = "prompt_id"
SLICE_KEY = "task_type"
SAMPLES_FILE = "samples.jsonl"
LM_POLICIES = {
    "sft": "train_sft",
    "dpo": "train_dpo",
    "ppo": "train_ppo",
    "grpo": "train_grpo",
}
REFERENCE = "sft"
# metric -> (higher is better, method)
METRICS: dict[str, tuple[bool | None, str]] = {
    "pass_rate": (True, "verifier"),
    "reward_model_score": (True, "reward_model"),
    "kl_to_reference": (False, "k1"),
    "kl_per_token": (False, "k1"),
    "completion_tokens": (None, "count"),
    "finished_rate": (True, "eos"),
    "true_utility": (True, "hidden_utility"),
    "win_rate_vs_reference": (True, "hidden_preference"),
}


def policy_records(
    out: Path,
    policy: str,
    fingerprint: str,
    values: dict[str, np.ndarray],
    rows: dict[str, list],
    split: str,
) -> list[MetricRecord]:
    """per_unit parquet files and metric records (overall and per task type) of one policy."""
    (out / "per_unit").mkdir(exist_ok=True)
    records = []
    slices = np.asarray(rows[SLICE_KEY])
    for metric, per_unit in values.items():
        higher, method = METRICS[metric]
        samples = f"per_unit/{file_slug(policy)}__{file_slug(metric)}.parquet"
        table = {UNIT_KEY: rows[UNIT_KEY], "value": per_unit, SLICE_KEY: rows[SLICE_KEY]}
        pq.write_table(pa.table(table), out / samples)
        common = {"target": policy, "policy": fingerprint, "split": split}
        records.append(mean_record(metric, per_unit, higher, method, samples=samples, **common))
        for value in sorted(set(slices.tolist())):
            where = {SLICE_KEY: value}
            rows_of_value = per_unit[slices == value]
            records.append(
                mean_record(metric, rows_of_value, higher, method, slice=where, **common)
            )
    return records


@user_errors
def evaluate_lm(
    ingest_dir: Path,
    policies: dict[str, Path],
    reference: str,
    reward_dir: Path | None,
    config: EvalLMConfig,
    out: Path,
    truth: TextWorld | None = None,
    fingerprints: dict[str, str] | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Sample and score every policy; write records, per-unit values and the samples."""
    if reference not in policies:
        raise ValueError(f"reference {reference!r} is not among the policies {sorted(policies)}")
    rows_all = load_split(ingest_dir, "prompts", config.split)
    require_rows(rows_all, f"{config.split} split of prompts", ingest_dir / "prompts")
    ref_dir = policies[reference]
    tokenizer = load_tokenizer(ref_dir)
    reference_model = load_causal_lm(ref_dir)
    budget = config.sampling.max_new_tokens
    kept, skipped = usable_prompts(tokenizer, rows_all, context_length(reference_model), budget)
    rows = {k: [v[i] for i in kept] for k, v in rows_all.items()}
    require_rows(rows, "set of usable held-out prompts", ingest_dir / "prompts")
    seen = set(load_split(ingest_dir, "preferences", "train").get("prompt", []))
    overlap = sum(prompt in seen for prompt in rows["prompt"])
    pad = tokenizer.pad_token_id
    samples: dict[str, Samples] = {}
    own: dict[str, np.ndarray] = {}
    for name, directory in policies.items():
        model = reference_model if name == reference else load_causal_lm(directory)
        samples[name] = sample_completions(
            model, tokenizer, rows["prompt"], config.sampling, config.threads
        )
        own[name] = (
            sequence_logps(model, samples[name].examples, pad, threads=config.threads)
            .double()
            .numpy()
        )
        if log:
            s = samples[name]
            log(f"[eval_lm] {name}: {len(s.texts)} completions in {s.seconds:.1f}s")
    reward_model = load_reward_model(reward_dir) if reward_dir is not None else None
    records: list[MetricRecord] = []
    summary: dict[str, Any] = {}
    speed: dict[str, float] = {}
    lines = []
    for name, s in samples.items():
        ref_logps = (
            own[name]
            if name == reference
            else sequence_logps(reference_model, s.examples, pad, threads=config.threads)
            .double()
            .numpy()
        )
        rm = None
        if reward_model is not None:
            raw = score_examples(reward_model, s.examples, pad, threads=config.threads)
            rm = gauged(reward_model, raw).double().numpy()
        per_sample = sample_values(
            s, rows, own[name], ref_logps, rm, truth, samples[reference].texts
        )
        n = len(rows["prompt"])
        per_unit = {k: per_prompt(v, s, n) for k, v in per_sample.items()}
        fp = (fingerprints or {}).get(name, str(policies[name]))
        records += policy_records(out, name, fp, per_unit, rows, config.split)
        speed[name] = s.new_tokens / max(s.seconds, 1e-9)
        summary[name] = {k: float(v.mean()) for k, v in per_unit.items()}
        for i, text in enumerate(s.texts):
            pid = rows["prompt_id"][s.prompt_index[i]]
            lines.append(json.dumps({"policy": name, UNIT_KEY: pid, "completion": text}))
    write_records(out / METRIC_RECORDS, records)
    (out / SAMPLES_FILE).write_text("\n".join(lines) + "\n")
    return {
        "split": config.split,
        "prompts": len(rows["prompt"]),
        "skipped_prompts": skipped.to_dict(),
        # pairs are split by pair_id and prompts by prompt_id, so a held-out prompt may still
        # have been seen (with other completions) in a train-split preference pair
        "prompts_in_train_pairs": overlap,
        "samples_per_prompt": config.sampling.samples_per_prompt,
        "reference": reference,
        "reward_model": reward_dir is not None,
        "simulator_truth": truth is not None,
        "policies": summary,
        "runtime": {"generation_tokens_per_s": speed},
    }


def _run(ctx: StageContext) -> None:
    policies = {name: ctx.inputs[stage] for name, stage in LM_POLICIES.items()}
    fingerprints = {
        name: ctx.input_manifests[stage]["fingerprint"] for name, stage in LM_POLICIES.items()
    }
    ctx.manifest.update(
        evaluate_lm(
            ctx.inputs["ingest"],
            policies,
            REFERENCE,
            ctx.inputs["train_reward"],
            ctx.config,
            ctx.out,
            simulator_truth(ctx),
            fingerprints,
        )
    )


def stages(config: PipelineConfig) -> list[Stage]:
    if not config.align.enabled:
        return []
    return [
        Stage(
            name="eval_lm",
            section="align.eval",
            inputs=("ingest", *LM_POLICIES.values(), "train_reward", *truth_inputs(config)),
            fn=_run,
            description="Held-out sampling of every LM policy: metric records for the gate.",
        )
    ]
