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
worker process (``bench/workers/align_ours.py``, ``align_trl.py``): startup and each call's
first step are excluded. The parent alternates the workers for ``--repeats`` rounds and prints
medians, the model FLOP utilisation against a 1024² fp32 GEMM peak measured in the same run,
where our step's time goes (hooks on the backbone and AdamW), and both sides' BT and DPO losses
on one fixed batch.

Targets: ours ≥ 1.5× TRL's pairs/s for the reward model and for DPO (ours with its reference
pass), and |ours − TRL| ≤ 1e-5 for both losses.

    .venv/bin/python bench/align_speed.py [--quick] [--steps 30] [--repeats 7] [--threads 1]
                                          [--tasks reward dpo] [--keep DIR] [--trl-venv DIR]

Always exits 0; a missed target prints a ``TARGET MISSED: ...`` line. GRPO's completions/s
against TRL's ``GRPOTrainer`` is ``bench/grpo_speed.py`` (same venv, same worker pattern).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from peers import (  # noqa: E402
    DEFAULT_TRL_VENV,
    Worker,
    ensure_trl_venv,
    fmt,
    gemm_peak,
    median,
    note,
    print_targets,
    sayer,
    start_worker,
    table,
    verdict,
)
from workers.align import BATCH_SIZE, MAX_LENGTH, PHASES, TASKS  # noqa: E402

MIN_RATIO = 1.5
TOLERANCE = 1e-5
HIDDEN, LAYERS, HEADS = 128, 2, 4
WORLD = {"n_prompts": 400, "n_pairs": 20_000, "n_annotators": 5}
VARIANTS = ("shipped", "padded")  # pack_tokens: the LMLoopConfig default, or 0 (or --variants N)
say = sayer("align_speed")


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


def bench_task(task: str, trl_python: Path | None, args, scratch: Path) -> dict[str, Any]:
    """Start every side of ``task``, warm them up, then time them alternately."""
    sides = [(f"ours-{v}", Path(sys.executable), "ours", v) for v in args.variants]
    if trl_python:
        sides.append(("trl", trl_python, "trl", None))
    result: dict[str, Any] = {"ready": {}, "timings": {name: [] for name, *_ in sides}}
    workers: list[Worker] = []
    try:
        for name, python, worker, variant in sides:
            extra = ["--task", task, "--data", str(scratch / "data.json")]
            if variant is not None:
                pack = {"shipped": -1, "padded": 0}.get(variant, variant)
                extra += ["--pack-tokens", str(pack)]
            log = scratch / f"{task}-{name}.log"
            workers.append(start_worker(python, f"align_{worker}.py", name, log, args, extra))
        for worker in workers:
            result["ready"][worker.name] = json.loads(worker.wait_ready())
            worker.run(args.warmup)
        for repeat in range(args.repeats):
            for worker in workers:
                timing = worker.run(args.steps)
                result["timings"][worker.name].append(timing)
                rate = BATCH_SIZE * timing["steps"] / timing["seconds"]
                say(f"{task} {worker.name} {repeat + 1}/{args.repeats}: {rate:.0f} pairs/s")
    except RuntimeError as exc:
        result["error"] = str(exc)
        say(str(exc))
    finally:
        for worker in workers:
            worker.close()
            worker.log.close()
    return result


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
        trl = median([_pairs_per_s(t) for t in r["timings"].get("trl", [])])
        cases = []  # (name, pairs/s, model FLOPs per pair, checked against the target)
        for variant in args.variants:
            timings = r["timings"][f"ours-{variant}"]
            name, checked = f"{task} {_label(variant)}", variant == "shipped"
            if task == "reward":
                cases.append(
                    (name, median([_pairs_per_s(t) for t in timings]), train_flops, checked)
                )
            else:
                with_ref = median([_pairs_per_s(t, True) for t in timings])
                cases.append((f"{name} + ref", with_ref, train_flops + ref_flops, checked))
                cases.append(
                    (
                        f"{name}, cached ref",
                        median([_pairs_per_s(t) for t in timings]),
                        train_flops,
                        False,
                    )
                )
        for name, rate, flops, checked in cases:
            ratio = rate / trl if rate and trl else None
            target = verdict(ratio, MIN_RATIO, "error" in r)
            if ratio is not None and not checked:
                target = "(info)"
            elif ratio is not None and ratio < MIN_RATIO:
                missed.append(f"{name}: ratio {ratio:.2f} < {MIN_RATIO}")
            rows.append(_row(name, rate, ratio, target, flops, peak))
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
    note(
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
            cells = [median([1e3 * t["phases"][p] / t["steps"] for t in timings]) for p in PHASES]
            cells.append(median([1e3 * t["seconds"] / t["steps"] for t in timings]))
            ref = (
                median([1e3 * t["ref_s"] / t["steps"] for t in timings]) if task == "dpo" else None
            )
            rows.append(
                [f"{task} {_label(variant)}", layout, *map(fmt, cells), fmt(ref) if ref else ""]
            )
    table(rows)
    note(
        "(forward, backward: the backbone's; head+loss: score or LM head, log-softmax and loss, "
        "forward and backward; clip: grad-norm clipping; other: metrics, zero_grad and the next "
        "batch's indices and layout; ref pass: reference_logps over one step's "
        f"{BATCH_SIZE} pairs.)"
    )

    print("\nagreement on one fixed batch (the first 16 pairs, the same saved weights):")
    missed += _agreement(results)
    return missed


def _row(name: str, rate, ratio, target: str, flops: float, peak: float) -> list[str]:
    achieved = flops * rate if rate else None
    return [
        name,
        fmt(rate),
        fmt(1e3 * BATCH_SIZE / rate if rate else None),
        fmt(ratio, ".2f"),
        target,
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
            note(
                f"max |diff| of the 32 rewards {values:.1e}. center_coef=0.0 is TRL's default "
                "(center_rewards_coefficient=None); our default center_coef=0.01 gives "
                f"{a['loss_default_centring']:.8f} on this batch",
                "    ",
            )
        else:
            ref = max(abs(x - y) for x, y in zip(a["reference"], b["reference"], strict=True))
            note(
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
        "--trl-venv", type=Path, default=DEFAULT_TRL_VENV, help="venv with TRL (created if missing)"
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
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.warmup, args.repeats = 5, 2, 1
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        trl_python, install_s = ensure_trl_venv(args.trl_venv, say)
        if install_s is not None:
            say(f"TRL venv installed in {install_s:.0f} s")
    except (subprocess.CalledProcessError, OSError) as exc:
        say(f"could not set up TRL in {args.trl_venv}: {exc}")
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
    note(
        f"pairs/s of reward-model and DPO training, ours vs TRL {versions.get('trl', 'n/a')} "
        f"(transformers {versions.get('transformers', 'n/a')}): char-level Llama, hidden "
        f"{HIDDEN}, {LAYERS} layers, {HEADS} heads ({info['parameters']:,} parameters), batch "
        f"{BATCH_SIZE} pairs, fp32 CPU, {args.threads} torch thread(s) a side, {args.steps} "
        f"timed steps x {args.repeats} alternating repeats.",
        "",
    )
    note(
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
