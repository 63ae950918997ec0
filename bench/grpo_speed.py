"""GRPO completions/s (generation plus update) of ours against TRL's GRPOTrainer.

One tiny model for both sides: the char-level Llama of ``bench/align_speed.py`` (hidden 128, 2
layers, 4 heads, MLP 384, 259 tokens) built by ``models.alignment.factory`` with a context of 64
tokens and saved once with ``save_pretrained``; each side loads its policy and its reference
model from that directory. The prompts are the text world's 400 task prompts
(``generate_text_world``; ``prompt``, ``answer``, ``task_type``, ``prompt_id``). The model is
conditioned on ``[<s>] + tokens(prompt + "\\n")`` on both sides: ours encodes it so
(``encode_prompt``), TRL gets the text ``prompt + "\\n"`` and its tokenizer (the same saved one)
prepends ``<s>``; each worker's ready line says whether its tokenization gives those ids, and
every ``model.generate`` call is checked to receive them, for the same prompts in each step. A
step is 8 prompts x 8 completions (group size 8) = 64 completions of at most 8 new tokens
(temperature 1, top-p 1, no top-k, stopping at ``</s>``), the reward 1.0 when ``verify(answer,
completion)`` else 0.0 (``models/alignment/verifier.py``, which the TRL worker loads by path),
advantages scaled by the group's std, β = 0.04 (k3 KL to a reference model run on every step),
ε = 0.2, one optimiser pass per batch (μ = 1), the loss a token mean over the batch, AdamW at a
constant 1e-4 without warm-up and clipping at norm 1, fp32 on CPU, the same torch thread count
on both sides.

Ours: ``train_grpo`` with ``GRPOConfig(group_size=8, beta=0.04, rewards={"verifier": 1.0})``
(token-mean loss, group scaling and ε = 0.2 are its defaults), ``SamplingConfig(max_new_tokens=8,
samples_per_prompt=1, batch_size=64)``, ``LMLoopConfig(batch_size=8, learning_rate=1e-4,
warmup_steps=0, schedule="constant", log_every=1)``. Every request calls ``train_grpo`` afresh on
the same in-memory policy (its weights may change from call to call, see below, and each call
starts a new AdamW; neither changes the cost of a step); its prompts are ``batch_indices`` of the
loop seed, and TRL is given the same prompts in the same order. TRL 1.20.0 runs in its own venv
(made when missing): ``GRPOTrainer(model=<dir>, reward_funcs=verifier, ...)`` with
``per_device_train_batch_size=64``, ``num_generations=8``, ``max_completion_length=8``,
``steps_per_generation=1`` (so one generation batch per optimiser step and no separate old-policy
forward), ``num_iterations=1``, ``beta=0.04``, ``epsilon=0.2``, ``loss_type="bnpo"`` (the token
mean of the local batch; here it equals the default ``"dapo"``), ``scale_rewards="group"``,
``shuffle_dataset=False``, no activation checkpointing, ``bf16=False``, ``use_cpu=True``, plain
``model.generate`` (no vLLM, no continuous batching), no logging, saving or eval, and TRL's
default optimiser. A TRL request sets ``max_steps`` and calls ``train()`` again on the one
trainer (optimiser and models persist; the dataloader restarts at the first prompt), as
``bench/align_speed.py`` does.

A timed step is one whole optimiser step of the trainer's own loop (prompts, generation, decode,
reward, reference pass, advantages, forward, backward, clipping, AdamW, metrics), measured from
one step's end to the next inside a long-lived worker process (``bench/workers/grpo_ours.py``,
``grpo_trl.py``) (TRL: ``on_step_end``; ours: the
end of each AdamW step, from torch's global optimiser hook). Each request of N steps runs N + 2
and times steps 3..N+2 on both sides. The parent alternates the workers for ``--repeats`` rounds
after one untimed warm-up request and prints medians of completions/s = 64 / (seconds per step),
and where the step's time goes: ours from its ``metrics.jsonl`` (``timing/generation_s``,
``timing/update_s``, ``timing/reference_s``, ``timing/reward_s``), TRL from wrappers of its
``_generate`` (tokenize, ``model.generate``, decode) and ``_calculate_rewards``, hooks on its
reference model and from the policy's first forward with gradients to the end of the optimiser
step (forward, backward, clipping, AdamW); ``other`` is the rest of the step. Both sides' time
inside ``model.generate`` itself and their completions' mean length are shown too. With the
untrained model every verifier reward is 0, so every group's rewards are equal and every
advantage (and, the policy being its reference, every gradient) is 0: the weights do not in fact
move. Both trainers still run the whole update (forward, backward, AdamW); the checks print the
mean reward and the share of such groups from what ``model.generate`` produced on each side.

Target: ours ≥ 1.5x TRL's completions/s.

    .venv/bin/python bench/grpo_speed.py [--quick] [--steps 20] [--repeats 5] [--threads 1]
                                         [--keep DIR] [--trl-venv DIR] [--only trl|ours]

Always exits 0; a missed target prints a ``TARGET MISSED: ...`` line.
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

from align_speed import HEADS, HIDDEN, LAYERS  # noqa: E402
from peers import (  # noqa: E402
    DEFAULT_TRL_VENV,
    Worker,
    ensure_trl_venv,
    fmt,
    median,
    note,
    sayer,
    start_worker,
    table,
    verdict,
)
from workers.grpo import (  # noqa: E402
    BETA,
    COMPLETIONS,
    DISCARDED,
    GROUP,
    MAX_NEW_TOKENS,
    PHASES,
    PROMPTS_PER_STEP,
)

MIN_RATIO = 1.5
CONTEXT_LENGTH = 64  # the longest prompt is 45 tokens with <s>
WORLD = {"n_prompts": 400, "n_pairs": 0, "n_annotators": 5}  # prompts do not depend on n_pairs
SIDES = ("ours", "trl")
LABELS = {"ours": "ours train_grpo", "trl": "TRL GRPOTrainer"}
say = sayer("grpo_speed")


def prepare(scratch: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Write the model directory and data.json (prompts, their token ids, the prompt order of
    steps 1..max(steps, warm-up) + 2); return what the report needs."""
    import transformers

    from models.alignment.config import ModelConfig, TokenizerConfig
    from models.alignment.data import encode_prompt
    from models.alignment.factory import (
        build_causal_lm,
        build_tokenizer,
        model_dimensions,
        n_parameters,
    )
    from models.alignment.loop import batch_indices
    from pipeline.simulate.text import generate_text_world

    transformers.logging.set_verbosity_error()
    transformers.logging.disable_progress_bar()
    world = generate_text_world(args.seed, **WORLD)
    tokenizer = build_tokenizer([p["prompt"] for p in world.prompts], TokenizerConfig(kind="char"))
    config = ModelConfig(
        family="llama",
        hidden_size=HIDDEN,
        layers=LAYERS,
        heads=HEADS,
        context_length=CONTEXT_LENGTH,
        seed=args.seed,
    )
    lm = build_causal_lm(config, tokenizer)
    lm.save_pretrained(scratch / "lm")
    tokenizer.save_pretrained(scratch / "lm")

    rows = []
    for p in world.prompts:
        ids = encode_prompt(tokenizer, p["prompt"])
        if len(ids) + MAX_NEW_TOKENS <= CONTEXT_LENGTH:
            rows.append({k: p[k] for k in ("prompt", "answer", "task_type", "prompt_id")})
            rows[-1]["prompt_ids"] = ids
    calls = max(args.steps, args.warmup) + DISCARDED
    order = [
        i
        for step in range(1, calls + 1)
        for i in batch_indices(step, len(rows), PROMPTS_PER_STEP, args.seed)
    ]
    (scratch / "data.json").write_text(
        json.dumps(
            {
                "prompts": rows,
                "order": order,
                "pad_id": tokenizer.pad_token_id,
                "eos_id": tokenizer.eos_token_id,
            }
        )
    )
    timed = [rows[i] for i in order[PROMPTS_PER_STEP * DISCARDED : PROMPTS_PER_STEP * calls]]
    dims = model_dimensions(config)
    return {
        "prompts": len(rows),
        "world_prompts": len(world.prompts),
        "parameters": n_parameters(lm),
        "dims": {"intermediate": dims["intermediate_size"], "vocab": len(tokenizer)},
        "mean_prompt_tokens": statistics.fmean(len(r["prompt_ids"]) for r in timed),
    }


def bench(trl_python: Path | None, args, scratch: Path) -> dict[str, Any]:
    """Start the sides, warm them up, then time them alternately."""
    sides = []
    if args.only in (None, "ours"):
        sides.append(("ours", Path(sys.executable)))
    if args.only in (None, "trl") and trl_python:
        sides.append(("trl", trl_python))
    result: dict[str, Any] = {"ready": {}, "timings": {name: [] for name, _ in sides}}
    result["errors"] = {}
    workers: list[Worker] = []
    for name, python in sides:
        data = ["--data", str(scratch / "data.json")]
        log = scratch / f"{name}.log"
        workers.append(start_worker(python, f"grpo_{name}.py", name, log, args, data))
    live = []
    for worker in workers:
        try:
            result["ready"][worker.name] = json.loads(worker.wait_ready())
            worker.run(args.warmup)
            live.append(worker)
        except RuntimeError as exc:
            result["errors"][worker.name] = str(exc)
            say(str(exc))
    try:
        for repeat in range(args.repeats):
            for worker in list(live):
                try:
                    timing = worker.run(args.steps)
                except RuntimeError as exc:
                    result["errors"][worker.name] = str(exc)
                    say(str(exc))
                    live.remove(worker)
                    continue
                result["timings"][worker.name].append(timing)
                rate = _rate(timing)
                say(f"{worker.name} {repeat + 1}/{args.repeats}: {rate:.0f} completions/s")
    finally:
        for worker in workers:
            worker.close()
            worker.log.close()
    return result


def _rate(t: dict) -> float:
    return COMPLETIONS * t["steps"] / t["seconds"]


def report(info: dict, result: dict, args) -> list[str]:
    """Print the tables and the checks; return the missed targets."""
    missed: list[str] = []
    timings = result["timings"]
    rates = {side: median([_rate(t) for t in timings.get(side, [])]) for side in SIDES}
    ratio = rates["ours"] / rates["trl"] if rates["ours"] and rates["trl"] else None
    rows = [["side", "completions/s", "ms/step", "ratio", "target"]]
    for side in SIDES:
        if side not in timings and side not in result["errors"]:
            continue
        rate = rates[side]
        target = verdict(ratio, MIN_RATIO, side in result["errors"])
        if side == "trl":
            target = "baseline"
        elif ratio is not None and ratio < MIN_RATIO:
            missed.append(f"GRPO completions/s: ratio ours/TRL {ratio:.2f} < {MIN_RATIO}")
        ms = 1e3 * COMPLETIONS / rate if rate else None
        ratio_cell = fmt(ratio, ".2f") if side == "ours" else ""
        rows.append([LABELS[side], fmt(rate), fmt(ms), ratio_cell, target])
    table(rows)
    trl_ready = result["ready"].get("trl", {})
    note(
        f"(medians of {args.repeats} alternating repeats of {args.steps} timed steps, each "
        f"request's first {DISCARDED} steps untimed. A step is one optimiser step of "
        f"{PROMPTS_PER_STEP} prompts x {GROUP} completions = {COMPLETIONS} completions of at "
        f"most {MAX_NEW_TOKENS} new tokens; completions/s = {COMPLETIONS} / seconds per step. "
        f"ratio = ours / TRL. TRL's optimiser: {trl_ready.get('optim', 'n/a')}, loss_type "
        f"{trl_ready.get('loss_type', 'n/a')}, generation_batch_size "
        f"{trl_ready.get('generation_batch_size', 'n/a')}, steps_per_generation "
        f"{trl_ready.get('steps_per_generation', 'n/a')}, reference model run every step: "
        f"{trl_ready.get('reference_model', 'n/a')}.)"
    )

    print("\nwhere the step's time goes (median ms per step):")
    columns = [*PHASES, "step", "generate()", "tokens/completion"]
    rows = [["side", *columns]]
    for side in SIDES:
        ts = timings.get(side)
        if not ts:
            continue

        def per_step(t: dict, key: str) -> float | None:
            value = t["phases"].get(key)
            return None if value is None else 1e3 * value / t["steps"]

        cells = [median([per_step(t, p) for t in ts]) for p in PHASES]
        cells.append(median([1e3 * t["seconds"] / t["steps"] for t in ts]))
        cells.append(median([per_step(t, "generate()") for t in ts]))
        lengths = [(t.get("generate") or {}).get("mean_length") for t in ts]
        row = [LABELS[side], *map(fmt, cells), fmt(median(lengths), ".2f")]
        rows.append(row)
    table(rows)
    sources = {side: timings[side][-1]["step_source"] for side in SIDES if timings.get(side)}
    note(
        "(generation: ours timing/generation_s; TRL its _generate: tokenizing the prompts, "
        "model.generate, decoding. update: ours timing/update_s; TRL from the policy's "
        "forward with gradients to the end of AdamW (loss, backward, clipping, optimiser). "
        "reference: ours timing/reference_s; TRL its reference model's forwards. reward: ours "
        "timing/reward_s; TRL its _calculate_rewards (the verifier rule on 64 completions). "
        "other: the rest of the step (advantages, padding, metrics, zero_grad, data loading). "
        "generate(): the time inside model.generate alone, in both. tokens/completion: mean "
        "new tokens, up to and with </s>. Step ends: "
        + "; ".join(f"{s} {v}" for s, v in sources.items())
        + ".)"
    )

    print("\nchecks:")
    for side in SIDES:
        ready = result["ready"].get(side)
        if ready is None:
            continue
        ids = ready["ids"]
        how = "encode_prompt" if side == "ours" else "TRL's own _tokenize_prompts"
        same = ids["different"] == 0
        print(
            f"  {side}: {how} gives [<s>] + tokens(prompt + '\\n') for "
            f"{ids['compared'] - ids['different']} of {ids['compared']} prompts"
            + (" (identical)" if same else " (MISMATCH)")
        )
        if not same:
            missed.append(f"{side}: prompt token ids differ from [<s>] + tokens(prompt + '\\n')")
        checks = [t.get("generate") for t in timings.get(side, [])]
        if not checks:
            continue
        if any(c is None for c in checks):
            print(f"    {side}: model.generate was not called (no check of what it was given)")
            continue
        wrong = sum(c["steps_different"] for c in checks)
        total = sum(c["steps_checked"] for c in checks)
        made = sorted({n for c in checks for n in c["completions"]})
        threads = sorted({n for c in checks for n in c["threads"]})
        print(
            f"    model.generate got those ids, the step's prompts in our batch_indices order, in "
            f"{total - wrong} of {total} steps; completions per step {made}; torch threads "
            f"inside generate {threads}"
        )
        if wrong:
            print(
                f"    WARNING: {side} generated for other prompts in {wrong} steps (the prompt "
                "lengths, so the work, may differ between the sides)"
            )
        flat = sum(c["flat_groups"] for c in checks)
        groups = sum(c["groups"] for c in checks)
        reward = median([c["mean_reward"] for c in checks])
        print(
            f"    timed steps: mean verifier reward {fmt(reward, '.3f')}; {flat} of {groups} "
            "prompt groups with all rewards equal (zero advantages)"
        )
        if groups and flat == groups:
            print(
                "    (every advantage is 0, so the policy-gradient term is 0, and so is the KL "
                "term's gradient while the policy equals its reference: a trainer that skipped "
                "such groups would do less work than TRL, which runs the whole forward and "
                "backward regardless)"
            )
        if made != [COMPLETIONS]:
            missed.append(f"{side}: {made} completions per step, not {COMPLETIONS}")
        if threads != [args.threads]:
            missed.append(f"{side}: {threads} torch threads during generation, not {args.threads}")
    ours = timings.get("ours")
    if ours and any(t["logged_steps"] != t["steps"] for t in ours):
        print("  ours: metrics.jsonl did not have a line for every timed step")
    print(
        "  reward rule: models/alignment/verifier.py on both sides (the TRL worker loads it by "
        "path)"
    )
    for side, error in result["errors"].items():
        missed.append(f"{side}: {error.splitlines()[0]}")
    if args.only:
        print(f"  --only {args.only}: the ratio target is not checked")
    return missed


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="GRPO completions/s of ours vs TRL (char Llama 128x2, 8 prompts x 8).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--steps", type=int, default=20, help="timed steps per repeat")
    parser.add_argument("--warmup", type=int, default=3, help="steps of the untimed first request")
    parser.add_argument("--repeats", type=int, default=5, help="alternating rounds")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each side")
    parser.add_argument("--seed", type=int, default=0, help="seed of the prompts and the weights")
    parser.add_argument(
        "--quick", action="store_true", help="smoke run: 3 steps, 1 warm-up, 1 repeat"
    )
    parser.add_argument(
        "--trl-venv", type=Path, default=DEFAULT_TRL_VENV, help="venv with TRL (created if missing)"
    )
    parser.add_argument("--only", choices=SIDES, help="run one side only (debugging)")
    parser.add_argument(
        "--keep", type=Path, help="write the data, model and worker logs to DIR and keep them"
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.warmup, args.repeats = 3, 1, 1
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    trl_python = None
    if args.only != "ours":
        try:
            trl_python, install_s = ensure_trl_venv(args.trl_venv, say)
            if install_s is not None:
                say(f"TRL venv installed in {install_s:.0f} s")
        except (subprocess.CalledProcessError, OSError) as exc:
            say(f"could not set up TRL in {args.trl_venv}: {exc}")
    with tempfile.TemporaryDirectory(prefix="rlpipe-bench-grpo-") as temporary:
        scratch = args.keep or Path(temporary)
        scratch.mkdir(parents=True, exist_ok=True)
        info = prepare(scratch, args)
        result = bench(trl_python, args, scratch)
    versions = result["ready"].get("trl", {}).get("versions", {})
    note(
        f"GRPO completions/s, ours vs TRL {versions.get('trl', 'n/a')} (transformers "
        f"{versions.get('transformers', 'n/a')}): char-level Llama, hidden {HIDDEN}, {LAYERS} "
        f"layers, {HEADS} heads ({info['parameters']:,} parameters, vocab "
        f"{info['dims']['vocab']}), its policy and reference model, {PROMPTS_PER_STEP} prompts "
        f"x {GROUP} completions of <= {MAX_NEW_TOKENS} new tokens per step, beta {BETA}, fp32 "
        f"CPU, {args.threads} torch thread(s) a side, {args.steps} timed steps x "
        f"{args.repeats} alternating repeats.",
        "",
    )
    note(
        f"prompts: {info['prompts']} of the {info['world_prompts']} task prompts of "
        f"generate_text_world({args.seed}), [<s>] + prompt + '\\n' (those that fit "
        f"{CONTEXT_LENGTH} tokens with the completion), {info['mean_prompt_tokens']:.1f} tokens "
        "on average in the timed steps; the same prompts in the same order on both sides. "
        "Reward: 1.0 when verify(answer, completion), else 0.0.",
        "",
    )
    print()
    missed = report(info, result, args)
    if trl_python is None and args.only != "ours":
        missed.append(f"no TRL baseline (venv {args.trl_venv} could not be set up)")
    if args.only is None and not result["timings"].get("ours") and "ours" not in result["errors"]:
        missed.append("no measurement of ours, so no ratio")
    for line in missed:
        print(f"TARGET MISSED: {line}")
    if not missed:
        print("all targets met" if args.only is None else "no target checked (--only)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
