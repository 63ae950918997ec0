"""Stage ``pretrain``: causal-LM training of the base on a text corpus.

The corpus is ``[align.pretrain].corpus`` (files, directories, saved datasets:
``pipeline.io.corpus``), else the simulator's (stage ``simulate_corpus``), else the ingest train
split's own text. The artifact is a HuggingFace checkpoint with ``metrics.jsonl`` and
``metrics.json`` (held-out NLL; the base's pass@1 and pass@n on validation prompts); SFT, the
reward models and the PPO value model start from it.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from evals.lm import pretrain_records
from evals.records import write_records
from models.alignment.config import LMLoopConfig, PretrainConfig
from models.alignment.data import prompt_text
from models.alignment.factory import context_length, load_causal_lm, load_tokenizer
from models.alignment.generate import sample_completions
from models.alignment.pretrain import CorpusSplit, split_corpus, throughput, trained_tokens
from models.alignment.trainers import train_sft
from models.alignment.verifier import verify
from pipeline.config import ConfigError
from pipeline.io import bases as committed
from pipeline.io.bases import base_inputs, bases_digests, find_base, use_base
from pipeline.io.corpus import Corpus, CorpusError, corpus_digests, read_corpus
from pipeline.runner import Stage, StageContext
from pipeline.stages.align import METRIC_RECORDS, load_split, train_in_stage, user_errors

TRAIN_SPLIT_CORPUS = "ingest train split (prompts with answers, pairs with chosen)"


def base_pass_at_k(
    model, tokenizer, ingest_dir: Path | None, config: PretrainConfig
) -> np.ndarray | None:
    """Verifier outcomes ``[prompts, n]`` of n samples for the validation prompts with an
    answer (the first ``eval_prompts``), or None when there are none."""
    if config.eval_prompts == 0 or ingest_dir is None or not (ingest_dir / "prompts").is_dir():
        return None
    rows = load_split(ingest_dir, "prompts", "validation")
    keep = [i for i, a in enumerate(rows.get("answer", [])) if a][: config.eval_prompts]
    if not keep:
        return None
    prompts = [rows["prompt"][i] for i in keep]
    samples = sample_completions(model, tokenizer, prompts, config.sampling, config.loop.threads)
    outcomes = [
        verify(rows["answer"][keep[p]], text)
        for p, text in zip(samples.prompt_index, samples.texts, strict=True)
    ]
    return np.array(outcomes, dtype=bool).reshape(len(keep), config.sampling.samples_per_prompt)


@user_errors
def run_pretrain(
    ingest_dir: Path | None,
    model_dir: Path,
    config: PretrainConfig,
    out: Path,
    resume: Path | None,
    progress: bool,
    corpus: list[str] | None,
    source_names: dict[str, str] | None = None,
    bases: Path | None = None,
) -> dict[str, Any]:
    """Next-token training of the model in ``model_dir`` on the corpus files (None: the ingest
    train split's text, ``train_split_documents``); save it into ``out``. With ``bases`` (a
    directory of committed bases), a base made from exactly these inputs is used instead of
    training (``pipeline.io.bases``); its records are measured afresh."""
    tokenizer, model = load_tokenizer(model_dir), load_causal_lm(model_dir)
    if corpus is None:
        if ingest_dir is None:
            raise ConfigError("[align.pretrain]: no corpus named and no ingest artifact")
        documents = Corpus()
        documents.add(TRAIN_SPLIT_CORPUS, train_split_documents(ingest_dir))
    else:
        try:
            documents = read_corpus(corpus, config.text_field)
        except CorpusError as exc:
            raise ConfigError(f"[align.pretrain].corpus: {exc}") from None
    if not documents.documents:
        raise ConfigError(f"[align.pretrain].corpus: no non-empty document in {corpus}")
    block = min(config.block_tokens, context_length(model))
    split = split_corpus(tokenizer, documents.documents, block, config.held_out_fraction)
    if not split.train:
        raise ConfigError("[align.pretrain]: every document is held out; lower held_out_fraction")
    inputs = base_inputs(model_dir, documents.documents, config)
    base = find_base(inputs, bases) if bases is not None else None
    if base is None:
        training = train_base(model, split, tokenizer.pad_token_id, config, out, resume, progress)
    else:
        training, model = use_base(base, out), load_causal_lm(base)
    correct = base_pass_at_k(model, tokenizer, ingest_dir, config)
    records = pretrain_records(model, split.held_out, tokenizer.pad_token_id, correct)
    model.save_pretrained(out)
    tokenizer.save_pretrained(out)
    write_records(out / METRIC_RECORDS, records)
    return {
        "corpus": {
            "documents": len(documents.documents),
            "per_source": {
                (source_names or {}).get(k, k): n for k, n in documents.per_source.items()
            },
            "empty_dropped": documents.empty_dropped,
            "train_documents": split.train_documents,
            "held_out_documents": split.held_out_documents,
            "train_blocks": len(split.train),
            "train_tokens": split.train_tokens,
            "block_tokens": block,
        },
        "base_inputs": inputs,
        "committed_base": None if base is None else f"datasets/bases/{base.name}",
        **training,
    }


def train_base(
    model,
    split: CorpusSplit,
    pad_token_id: int,
    config: PretrainConfig,
    out: Path,
    resume: Path | None,
    progress: bool,
) -> dict[str, Any]:
    """Train ``model`` on the split's training blocks in place; the training summary."""
    loop = capped_loop(config, len(split.train))
    started = time.perf_counter()
    result = train_sft(
        model,
        split.train,
        pad_token_id,
        loop,
        out / "metrics.jsonl",
        resume,
        progress,
        name="pretrain",
    )
    seconds = time.perf_counter() - started
    tokens = trained_tokens(split.train, loop, result.resumed_from + 1)
    speed = throughput(model, split.train, tokens, seconds, loop.threads)
    return {
        "steps": result.steps,
        "epochs": trained_tokens(split.train, loop) / max(split.train_tokens, 1),
        "runtime": {"resumed_from_step": result.resumed_from, **speed},
        "final_metrics": result.last_metrics,
    }


def capped_loop(config: PretrainConfig, train_blocks: int) -> LMLoopConfig:
    """``config.loop`` with its steps cut to ``max_epochs`` passes over ``train_blocks`` blocks
    (at least one step)."""
    if config.max_epochs is None:
        return config.loop
    steps = max(1, math.ceil(config.max_epochs * train_blocks / config.loop.batch_size))
    if steps >= config.loop.steps:
        return config.loop
    return config.loop.model_copy(update={"steps": steps})


def pretrain_corpus(ctx: StageContext) -> list[str] | None:
    """The configured corpus files, else the simulator's corpus, else None (the ingest train
    split's own text)."""
    if ctx.config.corpus:
        return list(ctx.config.corpus)
    if "simulate_corpus" not in ctx.inputs:
        return None
    from pipeline.stages.simulate import CORPUS_FILE

    return [str(ctx.inputs["simulate_corpus"] / CORPUS_FILE)]


def train_split_documents(ingest_dir: Path) -> list[str]:
    """The fallback corpus: the train split's prompts with their reference answers and the
    preference pairs' prompts with their chosen completions, one document each (train split
    only, so nothing held out is learnt)."""
    tasks = load_split(ingest_dir, "prompts", "train")
    pairs = load_split(ingest_dir, "preferences", "train")
    documents = [
        prompt_text(p) + a
        for p, a in zip(tasks.get("prompt", []), tasks.get("answer", []), strict=True)
        if a
    ]
    documents += [
        prompt_text(p) + c
        for p, c in zip(pairs.get("prompt", []), pairs.get("chosen", []), strict=True)
    ]
    return documents


def _pretrain(ctx: StageContext) -> None:
    corpus = pretrain_corpus(ctx)
    names = {}
    if "simulate_corpus" in ctx.inputs and corpus:
        from pipeline.stages.simulate import CORPUS_FILE

        names = {corpus[0]: f"simulate_corpus/{CORPUS_FILE}"}  # no store path in the artifact
    bases = committed.BASES_DIR if ctx.config.use_committed_base else None
    train_in_stage(ctx, run_pretrain, "build_lm", corpus=corpus, source_names=names, bases=bases)


def pretrain_digests(section: PretrainConfig) -> dict[str, str]:
    """Checksums of the configured corpus files and of the committed bases a run may start
    from (they enter the fingerprint)."""
    bases = bases_digests() if section.use_committed_base else {}
    return {**corpus_file_digests(section), **bases}


def corpus_file_digests(section: PretrainConfig) -> dict[str, str]:
    """``corpus/<path>`` → sha256 of every configured corpus file."""
    try:
        return corpus_digests(section.corpus)
    except CorpusError as exc:
        raise ConfigError(f"[align.pretrain].corpus: {exc}") from None


def pretrain_stage(simulated_corpus: tuple[str, ...]) -> Stage:
    """The stage; ``simulated_corpus`` is ``("simulate_corpus",)`` when it reads the
    simulator's corpus."""
    return Stage(
        name="pretrain",
        section="align.pretrain",
        inputs=("ingest", "build_lm", *simulated_corpus),
        fn=_pretrain,
        description="Base model: causal-LM training on a text corpus (HuggingFace directory).",
        external_inputs=pretrain_digests,
    )
