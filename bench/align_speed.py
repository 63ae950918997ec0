"""Reward-model and DPO training pairs/s of ours against TRL's RewardTrainer and DPOTrainer.

One tiny model for both sides: a char-level Llama (hidden 128, 2 layers, 4 heads, MLP 384, 259
tokens) built by ``models.alignment.factory`` and saved with ``save_pretrained``; every worker
loads the same directories: the initial LM, a reward model whose new score head is initialised
once and saved, and an LM of another seed that is only the DPO agreement check's policy. The
data are the text world's preference pairs (``generate_text_world``) whose chosen and rejected
sequences, ``[<s>] + prompt + "\\n" + completion + [</s>]`` as ``encode_pairs`` builds them, both
fit 32 tokens, so nothing is truncated; TRL tokenizes the same text itself and is checked to get
the same token ids. Both sides take the same batches of 16 pairs in the same order (our
``batch_indices``; TRL reads the pairs in that order, ``train_sampling_strategy="sequential"``),
fp32 on CPU, with the same torch thread count, a constant learning rate and no warm-up.

Ours: ``train_reward_model`` with ``RewardConfig(center_coef=0.0)`` and ``train_dpo`` with
``DPOConfig(beta=0.1, rpo_alpha=0.0)`` (plain DPO, TRL's default; our default adds RPO's NLL
term, checked against TRL's ``loss_type=["sigmoid", "sft"]`` in the agreement lines), and
``LMLoopConfig(batch_size=16, warmup_steps=0, schedule="constant")``,
as shipped (per batch the cheapest of shared-prompt pair rows, packed rows of ``pack_tokens``
and padded rows) and with ``pack_tokens=0`` (one
padded row per sequence). Our DPO caches the reference log-probs (``reference_logps``, run once
before training, as the ``train_dpo`` stage does); it is timed with and without that pass over
the pairs it trains on. TRL 1.20.0 runs in its own venv, which this script creates when it is
missing: ``RewardTrainer`` / ``DPOTrainer`` with ``bf16=False``, no activation checkpointing,
``max_length=32``, no logging, saving or eval, and for DPO its default reference model, kept in
memory and run on every batch (``precompute_ref_log_probs=False``).

A timed step is one whole optimiser step of the trainer's own loop (batch building, forward,
backward, clipping, AdamW, metrics), measured from one step to the next inside a long-lived
worker process: startup and each call's first step are excluded. The parent alternates the
workers for ``--repeats`` rounds and prints medians, the model FLOP utilisation against a 1024²
fp32 GEMM peak measured in the same run, where our step's time goes (hooks on the backbone and
AdamW), and both sides' BT and DPO losses on one fixed batch.

Targets: ours ≥ 1.5× TRL's pairs/s for the reward model and for DPO (ours with its reference
pass), and |ours − TRL| ≤ 1e-5 for both losses.

    .venv/bin/python bench/align_speed.py [--quick] [--steps 30] [--repeats 7] [--threads 1]
                                          [--tasks reward dpo] [--keep DIR] [--trl-venv DIR]

Always exits 0; a missed target prints a ``TARGET MISSED: ...`` line. GRPO's completions/s
against TRL's ``GRPOTrainer`` is ``bench/grpo_speed.py`` (same venv, same worker pattern).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import IO, Any

# Only the standard library at module level: the TRL venv runs this same file as its worker,
# and it has neither the project nor its dependencies.
sys.path.insert(0, str(Path(__file__).resolve().parent))

from peers import Worker, ensure_venv, fmt, print_targets, table  # noqa: E402

TRL_VERSION = "1.20.0"
TRL_REQUIREMENTS = ("torch==2.13.0", f"trl=={TRL_VERSION}")  # torch first, then pinned
DEFAULT_VENV = Path.home() / ".cache" / "rlpipe-bench" / "trl-venv"
MIN_RATIO = 1.5
TOLERANCE = 1e-5

BATCH_SIZE = 16
MAX_LENGTH = 32
HIDDEN, LAYERS, HEADS = 128, 2, 4
WORLD = {"n_prompts": 400, "n_pairs": 20_000, "n_annotators": 5}
LEARNING_RATE = {"reward": 1e-3, "dpo": 5e-4}  # our RewardConfig / DPOConfig defaults
BETA = 0.1
TASKS = ("reward", "dpo")
VARIANTS = ("shipped", "padded")  # pack_tokens: the LMLoopConfig default, or 0 (or --variants N)
PHASES = ("forward", "head+loss", "backward", "clip", "optimizer", "other")


# ---- data and models (parent, project venv) --------------------------------------------------
def prepare(scratch: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Write the pairs, the batch order and the three model directories; return what the report
    needs (counts and model FLOPs)."""
    import torch
    import transformers

    from models.alignment.config import DPOConfig, ModelConfig, TokenizerConfig
    from models.alignment.data import SkipReport, encode_pairs
    from models.alignment.factory import (
        build_causal_lm,
        build_tokenizer,
        load_reward_model,
        model_dimensions,
        n_parameters,
    )
    from models.alignment.loop import batch_indices
    from pipeline.simulate.text import generate_text_world

    transformers.logging.set_verbosity_error()
    transformers.logging.disable_progress_bar()
    world = generate_text_world(args.seed, **WORLD)
    raw = world.pairs
    prompts, chosen, rejected = ([p[k] for p in raw] for k in ("prompt", "chosen", "rejected"))
    tokenizer = build_tokenizer(prompts + chosen + rejected, TokenizerConfig(kind="char"))
    skipped = SkipReport()
    pairs, kept = encode_pairs(
        tokenizer, prompts, chosen, rejected, [p["pair_id"] for p in raw], MAX_LENGTH, skipped
    )
    config = ModelConfig(
        family="llama",
        hidden_size=HIDDEN,
        layers=LAYERS,
        heads=HEADS,
        context_length=MAX_LENGTH,
        seed=args.seed,
    )
    for name, seed in (("lm", args.seed), ("policy", args.seed + 1)):
        lm = build_causal_lm(config.model_copy(update={"seed": seed}), tokenizer)
        lm.save_pretrained(scratch / name)
        tokenizer.save_pretrained(scratch / name)
    torch.manual_seed(args.seed)
    reward_model = load_reward_model(scratch / "lm")  # LM backbone + a new score head, saved once
    reward_model.save_pretrained(scratch / "rm")
    tokenizer.save_pretrained(scratch / "rm")

    calls = max(args.steps, args.warmup) + 2
    order = [
        i for s in range(1, calls + 1) for i in batch_indices(s, len(pairs), BATCH_SIZE, args.seed)
    ]
    rows = [
        {
            "prompt": prompts[i],
            "chosen": chosen[i],
            "rejected": rejected[i],
            "prompt_ids": pair.chosen.prompt_ids,
            "chosen_ids": pair.chosen.completion_ids,
            "rejected_ids": pair.rejected.completion_ids,
        }
        for pair, i in zip(pairs, kept, strict=True)
    ]
    (scratch / "data.json").write_text(
        json.dumps(
            {
                "pairs": rows,
                "order": order,
                "pad_id": tokenizer.pad_token_id,
                "rpo_alpha": DPOConfig().rpo_alpha,  # our default, for the RPO agreement line
            }
        )
    )

    # Model FLOPs of one forward of a sequence of n tokens (PaLM's convention): 2 per token and
    # matmul weight (each layer's 4 attention and 3 MLP projections; the LM head for DPO, the
    # 1-output score head once per sequence for the reward model) + attention 4·layers·d·n per
    # token (QKᵀ and AV, the full square). Training counts 3 forwards. Padding, packing and the
    # embedding lookup are not counted, so both sides get the same FLOPs for the same pairs.
    dims = model_dimensions(config)
    d, ff, layers, vocab = (
        dims["hidden_size"],
        dims["intermediate_size"],
        dims["layers"],
        len(tokenizer),
    )
    weights = layers * (4 * d * d + 3 * d * ff)

    def forward_flops(n: int, task: str) -> int:
        if task == "dpo":
            return n * (2 * (weights + d * vocab) + 4 * layers * d * n)
        return n * (2 * weights + 4 * layers * d * n) + 2 * d

    timed = [pairs[i] for i in order[BATCH_SIZE : BATCH_SIZE * (args.steps + 1)]]  # steps 2..N+1
    lengths = [[len(e) for e in (p.chosen, p.rejected)] for p in timed]
    return {
        "pairs": len(pairs),
        "world_pairs": len(raw),
        "skipped": dict(skipped.counts),
        "parameters": n_parameters(lm),
        "dims": {"hidden": d, "layers": layers, "intermediate": ff, "vocab": vocab},
        "forward_flops": {  # per pair (its two sequences), averaged over the timed steps
            task: statistics.fmean(sum(forward_flops(n, task) for n in pair) for pair in lengths)
            for task in TASKS
        },
        "mean_length": statistics.fmean(n for pair in lengths for n in pair),
    }


def gemm_peak(threads: int, size: int = 1024, repeats: int = 10) -> float:
    """Best FLOP/s of a ``size``² fp32 ``torch.mm`` with ``threads`` threads."""
    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(size, size), torch.randn(size, size)
    out = torch.empty(size, size)
    torch.mm(a, b, out=out)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(4):
            torch.mm(a, b, out=out)
        best = min(best, (time.perf_counter() - start) / 4)
    return 2 * size**3 / best


# ---- workers ---------------------------------------------------------------------------------
def _events(model) -> list[tuple[str, float]]:
    """Time stamps of each training step's phases, from hooks (nothing in the trainer changes):
    backbone forward start/end, start of the backbone's backward (the gradient of its output),
    end of backward (the input embedding's gradient, the last one accumulated) and the
    optimiser step's start/end (torch's global optimiser hooks)."""
    import torch
    from torch.optim import optimizer as optim

    events: list[tuple[str, float]] = []
    backbone = model.base_model

    def mark(name: str) -> None:
        events.append((name, time.perf_counter()))

    def forward_pre(module, inputs, kwargs):
        if torch.is_grad_enabled():  # the trainers' layout probes run without gradients
            mark("f0")

    def forward_post(module, inputs, kwargs, output):
        if torch.is_grad_enabled():
            mark("f1")
            output.last_hidden_state.register_hook(lambda grad: mark("b0"))

    backbone.register_forward_pre_hook(forward_pre, with_kwargs=True)
    backbone.register_forward_hook(forward_post, with_kwargs=True)
    backbone.get_input_embeddings().weight.register_post_accumulate_grad_hook(lambda p: mark("b1"))
    optim.register_optimizer_step_pre_hook(lambda *a: mark("o0"))
    optim.register_optimizer_step_post_hook(lambda *a: mark("o1"))
    return events


def _phases(events: list[tuple[str, float]], first: int, steps: int) -> tuple[float, dict]:
    """Seconds of steps ``first``..``first + steps − 1`` (1-based; from one step's forward start
    to the next one's) and their time per phase."""
    starts = [i for i, (name, _) in enumerate(events) if name == "f0"]
    totals = dict.fromkeys(PHASES, 0.0)
    for k in range(first - 1, first - 1 + steps):
        stamp = dict(events[starts[k] : starts[k + 1]])
        stamp["next"] = events[starts[k + 1]][1]
        for phase, (a, b) in zip(
            PHASES,
            [("f0", "f1"), ("f1", "b0"), ("b0", "b1"), ("b1", "o0"), ("o0", "o1"), ("o1", "next")],
            strict=True,
        ):
            totals[phase] += stamp[b] - stamp[a]
    seconds = events[starts[first - 1 + steps]][1] - events[starts[first - 1]][1]
    return seconds, totals


def serve_ours(args: argparse.Namespace, data: dict, proto: IO) -> None:
    import torch
    import transformers

    from models.alignment.config import DPOConfig, LMLoopConfig, RewardConfig
    from models.alignment.data import Example, PairExample
    from models.alignment.factory import load_causal_lm, load_reward_model
    from models.alignment.loop import batch_indices
    from models.alignment.sequences import completion_logps, sequence_scores
    from models.alignment.trainers import (
        DPOBatch,
        PairBatch,
        dpo_batch_loss,
        make_pair_batcher,
        reference_logps,
        reward_batch_loss,
        train_dpo,
        train_reward_model,
    )

    transformers.logging.set_verbosity_error()
    transformers.logging.disable_progress_bar()
    torch.set_num_threads(args.threads)
    scratch, pad = args.data.parent, data["pad_id"]
    pairs = [
        PairExample(
            Example(r["prompt_ids"], r["chosen_ids"]), Example(r["prompt_ids"], r["rejected_ids"])
        )
        for r in data["pairs"]
    ]
    pack = LMLoopConfig().pack_tokens if args.pack_tokens < 0 else args.pack_tokens
    ref_pack = {} if args.pack_tokens < 0 else {"pack_tokens": pack}  # as the stage calls it
    fixed = pairs[:BATCH_SIZE]
    agreement: dict[str, Any] = {}
    with torch.no_grad():
        if args.task == "reward":
            model = load_reward_model(scratch / "rm")
            sequences = make_pair_batcher(model, pairs, pad, pack)(fixed)
            loss, _ = reward_batch_loss(model, PairBatch(sequences, None), RewardConfig())
            loss_no_centre, _ = reward_batch_loss(
                model, PairBatch(sequences, None), RewardConfig(center_coef=0.0)
            )
            agreement["loss"] = float(loss_no_centre)
            agreement["loss_default_centring"] = float(loss)
            agreement["values"] = sequence_scores(model, sequences).tolist()
        else:
            model = load_causal_lm(scratch / "lm")
            policy = load_causal_lm(scratch / "policy")
            ref = reference_logps(model, fixed, pad, threads=args.threads, **ref_pack)
            sequences = make_pair_batcher(policy, pairs, pad, pack)(fixed)
            batch = DPOBatch(sequences, *ref)
            loss, _ = dpo_batch_loss(policy, batch, DPOConfig(beta=BETA, rpo_alpha=0.0))
            agreement["loss"] = float(loss)
            rpo = DPOConfig(beta=BETA, rpo_alpha=data["rpo_alpha"])
            agreement["loss_rpo"] = float(dpo_batch_loss(policy, batch, rpo)[0])
            agreement["values"] = completion_logps(policy, sequences).tolist()
            agreement["reference"] = torch.cat(ref).tolist()
            del policy
        mask = make_pair_batcher(model, pairs, pad, pack)(fixed).attention_mask
        layout = "packed" if mask is None else "shared prompt" if mask.dim() == 4 else "padded"
        reference = (
            reference_logps(model, pairs, pad, threads=args.threads, **ref_pack)
            if args.task == "dpo"
            else None
        )
    events = _events(model)
    ready = {"agreement": agreement, "layout": layout, "pack_tokens": pack}
    proto.write(json.dumps({**ready, "rpo_alpha": data["rpo_alpha"]}) + "\n")

    for line in sys.stdin:
        steps = int(line)
        loop = LMLoopConfig(
            steps=steps + 2,
            batch_size=BATCH_SIZE,
            learning_rate=LEARNING_RATE[args.task],
            warmup_steps=0,
            schedule="constant",
            pack_tokens=pack,
            threads=args.threads,
            seed=args.seed,  # the batch order the parent gave TRL
        )
        events.clear()
        ref_s = None
        if args.task == "reward":
            train_reward_model(model, pairs, None, pad, RewardConfig(center_coef=0.0, loop=loop))
        else:
            # plain DPO, as TRL's default (rpo_alpha adds a term on the same log-probs)
            config = DPOConfig(beta=BETA, rpo_alpha=0.0, loop=loop)
            train_dpo(model, pairs, reference, pad, config)
            # The reference pass over the pairs the timed steps trained on, with the policy's
            # current weights (the cost does not depend on them).
            timed = [
                pairs[i]
                for step in range(2, steps + 2)
                for i in batch_indices(step, len(pairs), BATCH_SIZE, args.seed)
            ]
            start = time.perf_counter()
            reference_logps(model, timed, pad, threads=args.threads, **ref_pack)
            ref_s = time.perf_counter() - start
        seconds, phases = _phases(events, 2, steps)
        timing = {"steps": steps, "seconds": seconds, "phases": phases, "ref_s": ref_s}
        proto.write(json.dumps(timing) + "\n")


def serve_trl(args: argparse.Namespace, data: dict, proto: IO) -> None:
    import torch

    torch.set_num_threads(args.threads)
    import datasets
    import transformers
    import trl
    from transformers import (
        AutoModelForCausalLM,
        AutoModelForSequenceClassification,
        AutoTokenizer,
        TrainerCallback,
    )

    datasets.disable_progress_bars()
    transformers.logging.set_verbosity_error()
    transformers.logging.disable_progress_bar()
    scratch = args.data.parent
    rows = [
        {"prompt": r["prompt"] + "\n", "chosen": r["chosen"], "rejected": r["rejected"]}
        for r in data["pairs"]
    ]
    ordered = datasets.Dataset.from_list([rows[i] for i in data["order"]])
    tokenizer = AutoTokenizer.from_pretrained(scratch / "lm")
    config_class = trl.RewardConfig if args.task == "reward" else trl.DPOConfig
    names = {f.name for f in dataclasses.fields(config_class)}
    no_checkpointing = (
        {"activation_checkpointing": False}  # transformers ≥ 5.23's name
        if "activation_checkpointing" in names
        else {"gradient_checkpointing": False}
    )

    def make_config(**extra):
        return config_class(
            output_dir=str(scratch / f"trl-{args.task}"),
            per_device_train_batch_size=BATCH_SIZE,
            gradient_accumulation_steps=1,
            bf16=False,
            fp16=False,
            **no_checkpointing,
            max_length=MAX_LENGTH,
            learning_rate=LEARNING_RATE[args.task],
            lr_scheduler_type="constant",
            warmup_steps=0,
            weight_decay=0.0,
            max_grad_norm=1.0,
            max_steps=1,
            train_sampling_strategy="sequential",
            report_to="none",
            logging_strategy="no",
            save_strategy="no",
            eval_strategy="no",
            disable_tqdm=True,
            dataloader_num_workers=0,
            dataloader_pin_memory=False,
            use_cpu=True,
            seed=args.seed,
            **({"beta": BETA} if args.task == "dpo" else {}),
            **extra,
        )

    config = make_config()

    class Stamps(TrainerCallback):
        def __init__(self) -> None:
            self.times: list[float] = []

        def on_step_end(self, *_args, **_kwargs):
            self.times.append(time.perf_counter())

    stamps = Stamps()
    agreement: dict[str, Any] = {}
    everything = datasets.Dataset.from_list(rows)  # the agreement's trainer: every pair, in order
    if args.task == "reward":
        columns = ("chosen_ids", "rejected_ids")
        expect = [
            (r["prompt_ids"] + r["chosen_ids"], r["prompt_ids"] + r["rejected_ids"])
            for r in data["pairs"]
        ]

        def load():
            return AutoModelForSequenceClassification.from_pretrained(
                scratch / "rm", num_labels=1, dtype=torch.float32
            )

        check = trl.RewardTrainer(
            model=load(), args=config, train_dataset=everything, processing_class=tokenizer
        )
        batch = check.data_collator([check.train_dataset[i] for i in range(BATCH_SIZE)])
        with torch.no_grad():
            loss, outputs = check.compute_loss(check.model, dict(batch), return_outputs=True)
        agreement["loss"] = float(loss)
        agreement["values"] = outputs.logits.squeeze(-1).tolist()
        trainer = trl.RewardTrainer(
            model=load(),
            args=config,
            train_dataset=ordered,
            processing_class=tokenizer,
            callbacks=[stamps],
        )
    else:
        columns = ("prompt_ids", "chosen_ids", "rejected_ids")
        expect = [(r["prompt_ids"], r["chosen_ids"], r["rejected_ids"]) for r in data["pairs"]]

        def load(name: str):
            return AutoModelForCausalLM.from_pretrained(scratch / name, dtype=torch.float32)

        check = trl.DPOTrainer(
            model=load("policy"),
            ref_model=load("lm"),
            args=config,
            train_dataset=everything,
            processing_class=tokenizer,
        )
        batch = check.data_collator([check.train_dataset[i] for i in range(BATCH_SIZE)])
        with torch.no_grad():
            agreement["loss"] = float(check.compute_loss(check.model, dict(batch)))
            policy_logps = check.compute_ref_log_probs(check.model, batch)
            ref_logps = check.compute_ref_log_probs(check.ref_model, batch)
        agreement["values"] = torch.cat(policy_logps).tolist()
        agreement["reference"] = torch.cat(ref_logps).tolist()
        if data["rpo_alpha"]:  # RPO: TRL's "sft" loss, the chosen completions' token-mean NLL
            rpo = trl.DPOTrainer(
                model=load("policy"),
                ref_model=load("lm"),
                args=make_config(
                    loss_type=["sigmoid", "sft"], loss_weights=[1.0, data["rpo_alpha"]]
                ),
                train_dataset=datasets.Dataset.from_list(rows[:BATCH_SIZE]),
                processing_class=tokenizer,
            )
            with torch.no_grad():
                agreement["loss_rpo"] = float(rpo.compute_loss(rpo.model, dict(batch)))
            del rpo
        # The default: a reference model loaded again from the policy's directory and run on
        # every batch (precompute_ref_log_probs=False).
        trainer = trl.DPOTrainer(
            model=load("lm"),
            args=config,
            train_dataset=ordered,
            processing_class=tokenizer,
            callbacks=[stamps],
        )
        agreement["reference_model_each_step"] = trainer.ref_model is not None

    def different(dataset, indices: list[int]) -> int:
        seen = [tuple(e[c] for c in columns) for e in dataset]
        wrong = sum(a != expect[i] for a, i in zip(seen, indices, strict=False))
        return wrong + abs(len(seen) - len(indices))

    # TRL tokenized the text itself: are its ids ours, pair by pair (every pair, and the timed
    # trainer's copy in batch order)?
    ids = {
        "compared": len(expect),
        "different": different(check.train_dataset, list(range(len(expect)))),
        "order_different": different(trainer.train_dataset, data["order"]),
    }
    del check
    versions = {"trl": trl.__version__, "transformers": transformers.__version__}
    ready = {
        "agreement": agreement,
        "ids": ids,
        "versions": versions,
        "optim": str(getattr(config.optim, "value", config.optim)),
    }
    proto.write(json.dumps(ready) + "\n")

    for line in sys.stdin:
        steps = int(line)
        trainer.args.max_steps = steps + 1
        stamps.times = []
        trainer.train()
        seconds = stamps.times[steps] - stamps.times[0]  # steps 2..N+1, end to end
        proto.write(json.dumps({"steps": steps, "seconds": seconds}) + "\n")


def serve(args: argparse.Namespace) -> None:
    """Worker: build one side, say ready (with its agreement values), then time ``N`` steps for
    every ``N`` read on stdin. The protocol uses a duplicate of the original stdout; fd 1 is
    pointed at stderr so that library output cannot interleave with it."""
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    data = json.loads(args.data.read_text())
    (serve_ours if args.worker == "ours" else serve_trl)(args, data, proto)


# ---- parent ----------------------------------------------------------------------------------
WORKER_ENV = {"HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}


def ensure_trl_venv(venv: Path) -> tuple[Path, float | None]:
    """The venv's python, after creating ``venv`` with TRL when it lacks it; install seconds.
    torch is installed first and pinned by a constraint, so pip never replaces the local CPU
    wheel with another build."""
    torch, *rest = TRL_REQUIREMENTS
    return ensure_venv(venv, rest, "trl", TRL_VERSION, torch, say=_say, expect="a minute or two")


def bench_task(task: str, trl_python: Path | None, args, scratch: Path) -> dict[str, Any]:
    """Start every side of ``task``, warm them up, then time them alternately."""
    sides = [(f"ours-{v}", Path(sys.executable), "ours", v) for v in args.variants]
    if trl_python:
        sides.append(("trl", trl_python, "trl", None))
    result: dict[str, Any] = {"ready": {}, "timings": {name: [] for name, *_ in sides}}
    workers: list[Worker] = []
    try:
        for name, python, worker, variant in sides:
            extra = ["--worker", worker, "--task", task, "--data", str(scratch / "data.json")]
            if variant is not None:
                pack = {"shipped": -1, "padded": 0}.get(variant, variant)
                extra += ["--pack-tokens", str(pack)]
            # A long-lived worker process: ``python`` runs this file with ``--worker``.
            command = [str(python), str(Path(__file__).resolve()), *extra]
            command += ["--threads", str(args.threads), "--seed", str(args.seed)]
            log = open(scratch / f"{task}-{name}.log", "w+")  # noqa: SIM115
            workers.append(Worker(command, name, args.threads, log, WORKER_ENV))
        for worker in workers:
            result["ready"][worker.name] = json.loads(worker.wait_ready())
            worker.run(args.warmup)
        for repeat in range(args.repeats):
            for worker in workers:
                timing = worker.run(args.steps)
                result["timings"][worker.name].append(timing)
                rate = BATCH_SIZE * timing["steps"] / timing["seconds"]
                _say(f"{task} {worker.name} {repeat + 1}/{args.repeats}: {rate:.0f} pairs/s")
    except RuntimeError as exc:
        result["error"] = str(exc)
        _say(str(exc))
    finally:
        for worker in workers:
            worker.close()
            worker.log.close()
    return result


def _median(timings: list[dict], value) -> float | None:
    return statistics.median(value(t) for t in timings) if timings else None


def _pairs_per_s(t: dict, with_ref: bool = False) -> float:
    """pairs/s of one timing; ``with_ref`` adds the reference pass over the same pairs."""
    return BATCH_SIZE * t["steps"] / (t["seconds"] + (t["ref_s"] if with_ref else 0.0))


def _label(variant: str) -> str:
    return {"shipped": "ours", "padded": "ours pack=0"}.get(variant, f"ours pack={variant}")


def report(info: dict, results: dict[str, dict], peak: float, args) -> list[str]:
    """Print the tables and the verdicts; return the missed targets."""
    missed: list[str] = []
    rows = [["case", "pairs/s", "ms/step", "ratio", "target", "GFLOP/pair", "GFLOP/s", "MFU"]]
    for task, r in results.items():
        train_flops = 3 * info["forward_flops"][task]
        ref_flops = info["forward_flops"][task]  # one more forward, of the reference
        trl = _median(r["timings"].get("trl", []), _pairs_per_s)
        cases = []  # (name, pairs/s, model FLOPs per pair, checked against the target)
        for variant in args.variants:
            timings = r["timings"][f"ours-{variant}"]
            name, checked = f"{task} {_label(variant)}", variant == "shipped"
            if task == "reward":
                cases.append((name, _median(timings, _pairs_per_s), train_flops, checked))
            else:
                with_ref = _median(timings, lambda t: _pairs_per_s(t, True))
                cases.append((f"{name} + ref", with_ref, train_flops + ref_flops, checked))
                cases.append(
                    (
                        f"{name}, cached ref",
                        _median(timings, _pairs_per_s),
                        train_flops,
                        False,
                    )
                )
        for name, rate, flops, checked in cases:
            ratio = rate / trl if rate and trl else None
            if ratio is None:
                verdict = "error" if "error" in r else "n/a"
            elif not checked:
                verdict = "(info)"
            elif ratio < MIN_RATIO:
                missed.append(f"{name}: ratio {ratio:.2f} < {MIN_RATIO}")
                verdict = f">= {MIN_RATIO} MISSED"
            else:
                verdict = f">= {MIN_RATIO} met"
            rows.append(_row(name, rate, ratio, verdict, flops, peak))
        if task == "reward":
            rows.append(_row("reward TRL RewardTrainer", trl, None, "baseline", train_flops, peak))
        else:
            name = "dpo TRL DPOTrainer"
            rows.append(_row(name, trl, None, "baseline", train_flops + ref_flops, peak))
        if "error" in r:
            missed.append(f"{task}: {r['error'].splitlines()[0]}")
    table(rows)
    d = info["dims"]
    trl_ready = results.get("dpo", {}).get("ready", {}).get("trl", {})
    every_step = trl_ready.get("agreement", {}).get("reference_model_each_step", True)
    trl_reference = (
        "TRL's DPOTrainer runs its reference model on every batch "
        "(precompute_ref_log_probs=False, its default)"
        if every_step
        else "TRL's DPOTrainer used precomputed reference log-probs"
    )
    shipped = next(
        (
            r["ready"]["ours-shipped"]["pack_tokens"]
            for r in results.values()
            if "ours-shipped" in r["ready"]
        ),
        "n/a",
    )
    trl_optim = next(
        (r["ready"]["trl"]["optim"] for r in results.values() if "trl" in r["ready"]), "n/a"
    )
    _note(
        f"(medians of {args.repeats} alternating repeats of {args.steps} steps. A step is one "
        f"optimiser step of {BATCH_SIZE} pairs, batch building to AdamW and metrics. ratio = "
        f"ours / TRL; the targets are on ours as shipped (LMLoopConfig's pack_tokens={shipped}"
        "). pack=0: LMLoopConfig(pack_tokens=0), no packed rows (shared-prompt or padded). "
        "+ ref: with our "
        "reference_logps pass over the same pairs (run once, before training, by the train_dpo "
        f"stage); {trl_reference}. TRL's optimiser: {trl_optim}; ours: torch AdamW "
        "(foreach=False). GFLOP/pair: model FLOPs, 3 forwards for "
        "training + 1 for a reference; a forward is 2 FLOPs per token per matmul weight "
        f"({d['layers']} x (4 x {d['hidden']}^2 + 3 x {d['hidden']} x {d['intermediate']}), + "
        f"the {d['hidden']} x {d['vocab']} LM head for DPO) + attention 4 x layers x hidden x n "
        "per token of an n-token sequence; padding and packing are not counted. MFU = GFLOP/s / "
        f"GEMM peak {peak / 1e9:.1f} GFLOP/s (best fp32 1024^2 torch.mm, {args.threads} "
        "thread(s), this run).)"
    )

    print(
        "\nwhere our step's time goes (median ms per step, from hooks on the backbone and AdamW):"
    )
    rows = [["case", "layout", *PHASES, "step", "ref pass"]]
    for task, r in results.items():
        for variant in args.variants:
            timings = r["timings"].get(f"ours-{variant}")
            if not timings:
                continue
            ready = r["ready"][f"ours-{variant}"]
            layout = ready["layout"]
            layout = f"packed {ready['pack_tokens']}" if layout == "packed" else layout
            cells = [
                _median(timings, lambda t, p=p: 1e3 * t["phases"][p] / t["steps"]) for p in PHASES
            ]
            cells.append(_median(timings, lambda t: 1e3 * t["seconds"] / t["steps"]))
            ref = (
                _median(timings, lambda t: 1e3 * t["ref_s"] / t["steps"]) if task == "dpo" else None
            )
            rows.append(
                [f"{task} {_label(variant)}", layout, *map(fmt, cells), fmt(ref) if ref else ""]
            )
    table(rows)
    _note(
        "(forward, backward: the backbone's; head+loss: score or LM head, log-softmax and loss, "
        "forward and backward; clip: grad-norm clipping; other: metrics, zero_grad and the next "
        "batch's indices and layout; ref pass: reference_logps over one step's "
        f"{BATCH_SIZE} pairs.)"
    )

    print("\nagreement on one fixed batch (the first 16 pairs, the same saved weights):")
    missed += _agreement(results)
    return missed


def _row(name: str, rate, ratio, verdict: str, flops: float, peak: float) -> list[str]:
    achieved = flops * rate if rate else None
    return [
        name,
        fmt(rate),
        fmt(1e3 * BATCH_SIZE / rate if rate else None),
        fmt(ratio, ".2f"),
        verdict,
        fmt(flops / 1e9, ".4f"),
        fmt(achieved / 1e9 if achieved else None, ".2f"),
        f"{100 * achieved / peak:.1f}%" if achieved else "n/a",
    ]


def _agreement(results: dict[str, dict]) -> list[str]:
    missed = []
    for task, r in results.items():
        ours = next((v for k, v in r["ready"].items() if k.startswith("ours")), None)
        trl = r["ready"].get("trl")
        if not ours or not trl:
            missed.append(f"{task} agreement: a side did not start")
            continue
        a, b = ours["agreement"], trl["agreement"]
        losses = [("BT loss, no centring" if task == "reward" else "DPO loss, beta 0.1", "loss")]
        if "loss_rpo" in a and "loss_rpo" in b:
            losses.append(("DPO + RPO (our default)", "loss_rpo"))
        for what, key in losses:
            diff = abs(a[key] - b[key])
            verdict = "PASS" if diff <= TOLERANCE else "FAIL"
            print(
                f"  {what:23s}  ours {a[key]:.8f}  TRL {b[key]:.8f}  |ours - TRL| {diff:.1e}  "
                f"{verdict} (<= {TOLERANCE:g})"
            )
            if verdict == "FAIL":
                missed.append(f"{task} {what}: |ours - TRL| = {diff:.2e} > {TOLERANCE:g}")
        values = max(abs(x - y) for x, y in zip(a["values"], b["values"], strict=True))
        if task == "reward":
            _note(
                f"max |diff| of the 32 rewards {values:.1e}. center_coef=0.0 is TRL's default "
                "(center_rewards_coefficient=None); our default center_coef=0.01 gives "
                f"{a['loss_default_centring']:.8f} on this batch",
                "    ",
            )
        else:
            ref = max(abs(x - y) for x, y in zip(a["reference"], b["reference"], strict=True))
            _note(
                "policy: an LM of another seed, reference: the initial LM; max |diff| of the "
                f"32 log pi {values:.1e}, of the 32 log pi_ref {ref:.1e}. Plain DPO is TRL's "
                "default; RPO is our DPOConfig default rpo_alpha="
                f"{ours.get('rpo_alpha', 'n/a')} against TRL's loss_type=['sigmoid', 'sft'] "
                "with those weights",
                "    ",
            )
        ids = trl["ids"]
        wrong = ids["different"] + ids["order_different"]
        print(
            f"    token ids: TRL tokenized the text itself and got ours for "
            f"{ids['compared'] - ids['different']} of {ids['compared']} pairs"
            + (
                " (identical)"
                if not wrong
                else f" (MISMATCH; {ids['order_different']} in batch order)"
            )
        )
        if wrong:
            missed.append(f"{task}: TRL's token ids differ from ours")
    return missed


def _note(text: str, indent: str = "") -> None:
    print(textwrap.fill(text, 100, initial_indent=indent, subsequent_indent=indent + " "))


def _say(message: str) -> None:
    print(f"[bench/align_speed] {message}", file=sys.stderr, flush=True)


def _variant(text: str) -> str:
    if text in VARIANTS or (text.isdigit() and int(text) > 0):
        return text
    raise argparse.ArgumentTypeError(f"{text!r}: not shipped, padded or a positive number")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Reward-model and DPO pairs/s of ours vs TRL (char Llama 128x2, batch 16).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--steps", type=int, default=30, help="timed steps per repeat")
    parser.add_argument("--warmup", type=int, default=5, help="untimed steps before timing")
    parser.add_argument("--repeats", type=int, default=7, help="alternating rounds per task")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each side")
    parser.add_argument("--seed", type=int, default=0, help="seed of the data and the weights")
    parser.add_argument(
        "--quick", action="store_true", help="smoke run: 5 steps, 2 warm-up, 1 repeat"
    )
    parser.add_argument(
        "--trl-venv", type=Path, default=DEFAULT_VENV, help="venv with TRL (created if missing)"
    )
    parser.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS))
    parser.add_argument(
        "--variants",
        nargs="+",
        type=_variant,
        default=list(VARIANTS),
        help="our layouts: shipped (LMLoopConfig's pack_tokens), padded (pack_tokens=0) or a "
        "number N (pack_tokens=N)",
    )
    parser.add_argument(
        "--keep", type=Path, help="write the data, models and worker logs to DIR and keep them"
    )
    # Internal: what a worker process of this script does.
    parser.add_argument("--worker", choices=("ours", "trl"), help=argparse.SUPPRESS)
    parser.add_argument("--task", choices=TASKS, help=argparse.SUPPRESS)
    parser.add_argument("--data", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--pack-tokens", type=int, default=-1, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.warmup, args.repeats = 5, 2, 1
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker:
        serve(args)
        return 0
    try:
        trl_python, install_s = ensure_trl_venv(args.trl_venv)
        if install_s is not None:
            _say(f"TRL venv installed in {install_s:.0f} s")
    except (subprocess.CalledProcessError, OSError) as exc:
        _say(f"could not set up TRL in {args.trl_venv}: {exc}")
        trl_python = None
    results = {}
    with tempfile.TemporaryDirectory(prefix="rlpipe-bench-align-") as temporary:
        scratch = args.keep or Path(temporary)
        scratch.mkdir(parents=True, exist_ok=True)
        info = prepare(scratch, args)
        peaks = [gemm_peak(args.threads)]
        for task in args.tasks:
            results[task] = bench_task(task, trl_python, args, scratch)
        peaks.append(gemm_peak(args.threads))
    versions = next(
        (r["ready"]["trl"]["versions"] for r in results.values() if "trl" in r["ready"]), {}
    )
    skipped = ", ".join(f"{k} {v}" for k, v in sorted(info["skipped"].items()))
    _note(
        f"pairs/s of reward-model and DPO training, ours vs TRL {versions.get('trl', 'n/a')} "
        f"(transformers {versions.get('transformers', 'n/a')}): char-level Llama, hidden "
        f"{HIDDEN}, {LAYERS} layers, {HEADS} heads ({info['parameters']:,} parameters), batch "
        f"{BATCH_SIZE} pairs, fp32 CPU, {args.threads} torch thread(s) a side, {args.steps} "
        f"timed steps x {args.repeats} alternating repeats.",
        "",
    )
    _note(
        f"data: {info['pairs']} of the {info['world_pairs']} pairs of generate_text_world("
        f"{args.seed}, {', '.join(map(str, WORLD.values()))}), those whose chosen and rejected "
        f"[<s>] + prompt + '\\n' + completion + [</s>] both fit {MAX_LENGTH} tokens (skipped: "
        f"{skipped}); nothing is truncated; {info['mean_length']:.1f} tokens a sequence on "
        "average. Both sides get the same token ids (checked below) in the same batches in the "
        "same order.",
        "",
    )
    print()
    missed = report(info, results, max(peaks), args)
    if trl_python is None:
        missed.append(f"no TRL baseline (venv {args.trl_venv} could not be set up)")
    print_targets(missed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
