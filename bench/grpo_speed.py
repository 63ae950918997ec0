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
completion)`` else 0.0 (``models/alignment/verifier.py``; the TRL worker uses a copy of that
rule, checked against the original on the world's completions), advantages scaled by the
group's std, β = 0.04 (k3 KL to a reference model run on every step), ε = 0.2, one optimiser
pass per batch (μ = 1), the loss a token mean over the batch, AdamW at a constant 1e-4 without
warm-up and clipping at norm 1, fp32 on CPU, the same torch thread count on both sides.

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
one step's end to the next inside a long-lived worker process (TRL: ``on_step_end``; ours: the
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
import os
import re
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

from align_speed import (  # noqa: E402
    DEFAULT_VENV,
    HEADS,
    HIDDEN,
    LAYERS,
    ensure_trl_venv,
)
from peers import Worker, fmt, table  # noqa: E402

MIN_RATIO = 1.5
GROUP = 8  # completions per prompt (our group_size, TRL's num_generations)
PROMPTS_PER_STEP = 8
COMPLETIONS = GROUP * PROMPTS_PER_STEP  # per optimiser step
MAX_NEW_TOKENS = 8
CONTEXT_LENGTH = 64  # the longest prompt is 45 tokens with <s>
WORLD = {"n_prompts": 400, "n_pairs": 0, "n_annotators": 5}  # prompts do not depend on n_pairs
BETA = 0.04
EPSILON = 0.2
LEARNING_RATE = 1e-4
DISCARDED = 2  # steps run untimed at the start of every request, on both sides
SIDES = ("ours", "trl")
PHASES = ("generation", "update", "reference", "reward", "other")
# Spans timed in the workers: phase -> (start event, end event).
SPANS = {
    "generation": ("g0", "g1"),
    "update": ("u0", "o1"),
    "reference": ("r0", "r1"),
    "reward": ("w0", "w1"),
    "generate()": ("m0", "m1"),
}
OURS_TIMING = {
    "generation": "timing/generation_s",
    "update": "timing/update_s",
    "reference": "timing/reference_s",
    "reward": "timing/reward_s",
}


# ---- the reward rule (stdlib: the TRL worker cannot import the project) ----------------------
# A copy of models/alignment/verifier.py's extract_final_answer / verify, the rule of our
# verifier reward; ``prepare`` checks that it agrees with the original.
_ANSWER_MARKER = re.compile(r"answer is\s*:?\s*", re.IGNORECASE)


def _normalise(text: str) -> str:
    return " ".join(text.split())


def _extract_final_answer(completion: str) -> str | None:
    text = completion.strip()
    if not text:
        return None
    markers = list(_ANSWER_MARKER.finditer(text))
    if markers:
        candidate = re.split(r"\.\s|\n", text[markers[-1].end() :], maxsplit=1)[0]
    else:
        candidate = text.splitlines()[-1]
    candidate = candidate.strip()
    return _normalise(candidate[:-1] if candidate.endswith(".") else candidate)


def _verify(answer: str, completion: str) -> bool:
    return _extract_final_answer(completion) == _normalise(answer)


# ---- data and model (parent, project venv) ---------------------------------------------------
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
    from models.alignment.verifier import verify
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
    # The TRL worker's copy of the reward rule against models/alignment/verifier.py, on every world
    # completion of every prompt (correct ones, near misses, refusals, ...).
    cases = [
        (p["answer"], c.text) for p in world.prompts for c in world.completions(p["prompt_id"])
    ]
    disagree = sum(_verify(a, c) != verify(a, c) for a, c in cases)
    timed = [rows[i] for i in order[PROMPTS_PER_STEP * DISCARDED : PROMPTS_PER_STEP * calls]]
    dims = model_dimensions(config)
    return {
        "prompts": len(rows),
        "world_prompts": len(world.prompts),
        "parameters": n_parameters(lm),
        "dims": {"intermediate": dims["intermediate_size"], "vocab": len(tokenizer)},
        "mean_prompt_tokens": statistics.fmean(len(r["prompt_ids"]) for r in timed),
        "verifier_cases": len(cases),
        "verifier_disagree": disagree,
    }


# ---- workers ---------------------------------------------------------------------------------
def _instrument_generate(model, events: list, calls: list, eos_id: int) -> None:
    """Wrap ``model.generate`` (an instance attribute shadows the method): its time (events
    m0/m1) and, after it, the unpadded prompt rows it was given, the completions' lengths (up to
    and with the first EOS) and the torch thread count (``calls``). The bookkeeping is outside
    the m0/m1 span and takes well under a millisecond a call."""
    import torch

    original = model.generate

    def generate(*args, **kwargs):
        input_ids = kwargs.get("input_ids", args[0] if args else None)
        mask = kwargs.get("attention_mask")
        events.append(("m0", time.perf_counter()))
        out = original(*args, **kwargs)
        events.append(("m1", time.perf_counter()))
        sequences = out if isinstance(out, torch.Tensor) else out.sequences
        if mask is None:
            rows = input_ids.tolist()
        else:
            rows = [ids[m.bool()].tolist() for ids, m in zip(input_ids, mask, strict=True)]
        new = [
            row[: row.index(eos_id) + 1] if eos_id in row else row
            for row in sequences[:, input_ids.shape[1] :].tolist()
        ]
        calls.append(
            {"t": events[-1][1], "rows": rows, "new": new, "threads": torch.get_num_threads()}
        )
        return out

    model.generate = generate


def _window(events: list, end: str, steps: int) -> tuple[float, float, float]:
    """(seconds of steps DISCARDED+1..DISCARDED+steps, window start, window end); a step ends
    at each ``end`` event."""
    ends = [t for name, t in events if name == end]
    if len(ends) < DISCARDED + steps:
        raise RuntimeError(f"{len(ends)} step ends recorded, {DISCARDED + steps} expected")
    start, stop = ends[DISCARDED - 1], ends[DISCARDED - 1 + steps]
    return stop - start, start, stop


def _spans(events: list, start: float, stop: float) -> dict[str, float]:
    """Seconds inside each of SPANS between ``start`` and ``stop``."""
    totals = dict.fromkeys(SPANS, 0.0)
    opened: dict[str, float] = {}
    for name, t in events:
        if t <= start or t > stop:
            continue
        for phase, (a, b) in SPANS.items():
            if name == a and phase not in opened:
                opened[phase] = t
            elif name == b and phase in opened:
                totals[phase] += t - opened.pop(phase)
    return totals


def _counts(events: list) -> dict[str, int]:
    """How many of each event the request recorded (a diagnostic in the timing line)."""
    counts: dict[str, int] = {}
    for name, _ in events:
        counts[name] = counts.get(name, 0) + 1
    return counts


def _generation_check(calls: list, events: list, end: str, data: dict, steps: int, decode) -> dict:
    """What ``model.generate`` received and made in each step of the request (steps 1..steps +
    2), after the request: steps whose prompt ids differ from data.json's for that step,
    completions per step, and over the timed steps the completions' mean length, the mean
    verifier reward of their decoded text (``decode``) and the fraction of prompt groups whose
    rewards are all equal (zero advantages)."""
    ends = [t for name, t in events if name == end]
    per_step: dict[int, list] = {}
    for call in calls:
        step = 1 + sum(t < call["t"] for t in ends)
        per_step.setdefault(step, []).append(call)
    prompts, order = data["prompts"], data["order"]
    answers = {tuple(p["prompt_ids"]): p["answer"] for p in prompts}
    different, completions, lengths, rewards, flat_groups, groups = 0, [], [], [], 0, 0
    for step in range(1, steps + DISCARDED + 1):
        made = per_step.get(step, [])
        seen = [row for call in made for row in call["rows"]]
        collapsed = [row for k, row in enumerate(seen) if k == 0 or row != seen[k - 1]]
        expect = [
            prompts[i]["prompt_ids"]
            for i in order[(step - 1) * PROMPTS_PER_STEP : step * PROMPTS_PER_STEP]
        ]
        different += collapsed != expect
        # each completion with its prompt row (num_return_sequences k: row j // k)
        pairs = [
            (call["rows"][j // max(1, len(call["new"]) // len(call["rows"]))], new)
            for call in made
            for j, new in enumerate(call["new"])
        ]
        completions.append(len(pairs))
        if step <= DISCARDED:
            continue
        by_group: list[list[float]] = []
        for k, (row, new) in enumerate(pairs):
            reward = float(_verify(answers.get(tuple(row), ""), decode(new)))
            if k == 0 or row != pairs[k - 1][0]:
                by_group.append([])
            by_group[-1].append(reward)
            rewards.append(reward)
            lengths.append(len(new))
        groups += len(by_group)
        flat_groups += sum(len(set(g)) == 1 for g in by_group)
    return {
        "calls": len(calls),
        "steps_different": different,
        "steps_checked": steps + DISCARDED,
        "completions": sorted(set(completions)),
        "mean_length": statistics.fmean(lengths) if lengths else None,
        "mean_reward": statistics.fmean(rewards) if rewards else None,
        "flat_groups": flat_groups,
        "groups": groups,
        "threads": sorted({c["threads"] for c in calls}),
    }


def serve_ours(args: argparse.Namespace, data: dict, proto: IO) -> None:
    import torch
    import transformers
    from torch.optim import optimizer as optim

    from models.alignment.config import GRPOConfig, LMLoopConfig, SamplingConfig
    from models.alignment.data import encode_prompt
    from models.alignment.factory import load_causal_lm, load_tokenizer
    from models.alignment.grpo import train_grpo
    from models.alignment.rewards import verifier_reward
    from models.alignment.rollout import PromptSet

    transformers.logging.set_verbosity_error()
    transformers.logging.disable_progress_bar()
    torch.set_num_threads(args.threads)
    scratch = args.data.parent
    tokenizer = load_tokenizer(scratch / "lm")
    policy = load_causal_lm(scratch / "lm")
    reference = load_causal_lm(scratch / "lm")
    rows = data["prompts"]
    tasks = PromptSet(
        [r["prompt"] for r in rows],
        {k: [r[k] for r in rows] for k in ("answer", "task_type", "prompt_id")},
    )
    different = sum(encode_prompt(tokenizer, r["prompt"]) != r["prompt_ids"] for r in rows)
    events: list[tuple[str, float]] = []
    calls: list[dict] = []

    def decode(ids: list[int]) -> str:
        return tokenizer.decode(ids, skip_special_tokens=True)

    _instrument_generate(policy, events, calls, data["eos_id"])
    optim.register_optimizer_step_post_hook(lambda *a: events.append(("o1", time.perf_counter())))
    versions = {"torch": torch.__version__, "transformers": transformers.__version__}
    ready = {"ids": {"compared": len(rows), "different": different}, "versions": versions}
    proto.write(json.dumps(ready) + "\n")

    metrics = scratch / "ours-metrics.jsonl"
    for line in sys.stdin:
        steps = int(line)
        config = GRPOConfig(
            group_size=GROUP,
            beta=BETA,
            rewards={"verifier": 1.0},
            sampling=SamplingConfig(
                max_new_tokens=MAX_NEW_TOKENS,
                samples_per_prompt=1,
                batch_size=COMPLETIONS,
                temperature=1.0,
                top_p=1.0,
            ),
            loop=LMLoopConfig(
                steps=steps + DISCARDED,
                batch_size=PROMPTS_PER_STEP,
                learning_rate=LEARNING_RATE,
                warmup_steps=0,
                schedule="constant",
                log_every=1,
                threads=args.threads,
                seed=args.seed,  # the prompt order the parent gave TRL
            ),
        )
        events.clear()
        calls.clear()
        metrics.unlink(missing_ok=True)
        train_grpo(
            policy,
            reference,
            tokenizer,
            tasks,
            {"verifier": verifier_reward},
            {"verifier": 1.0},
            config,
            metrics_path=metrics,
        )
        logged = [json.loads(x) for x in metrics.read_text().splitlines() if x.strip()]
        timed = [m for m in logged if DISCARDED < m["step"] <= DISCARDED + steps]
        phases = {
            phase: sum(m[key] for m in timed) if timed and all(key in m for m in timed) else None
            for phase, key in OURS_TIMING.items()
        }
        ends = sum(name == "o1" for name, _ in events)
        if ends == steps + DISCARDED:  # one AdamW step per GRPO step (iterations = 1)
            seconds, start, stop = _window(events, "o1", steps)
            source = "optimizer steps"
            phases["generate()"] = _spans(events, start, stop)["generate()"]
        else:  # no usable step ends: the step is the sum of the logged phases
            seconds = sum(v for v in phases.values() if v is not None)
            source = f"sum of the logged timings ({ends} AdamW steps seen)"
            phases["generate()"] = None
        known = [phases[p] for p in OURS_TIMING]
        phases["other"] = seconds - sum(known) if None not in known else None
        check = _generation_check(calls, events, "o1", data, steps, decode) if calls else None
        timing = {
            "steps": steps,
            "seconds": seconds,
            "phases": phases,
            "step_source": source,
            "logged_steps": len(timed),
            "events": _counts(events),
            "generate": check,
        }
        proto.write(json.dumps(timing) + "\n")


def serve_trl(args: argparse.Namespace, data: dict, proto: IO) -> None:
    import torch

    torch.set_num_threads(args.threads)
    import dataclasses

    import datasets
    import transformers
    import trl
    from torch.optim import optimizer as optim
    from transformers import TrainerCallback

    datasets.disable_progress_bars()
    transformers.logging.set_verbosity_error()
    transformers.logging.disable_progress_bar()
    scratch = args.data.parent
    rows = data["prompts"]
    # The prompts of steps 1, 2, ... in order (shuffle_dataset=False): those of our batch_indices.
    ordered = datasets.Dataset.from_list(
        [
            {
                "prompt": rows[i]["prompt"] + "\n",
                "answer": rows[i]["answer"],
                "task_type": rows[i]["task_type"],
                "prompt_id": rows[i]["prompt_id"],
            }
            for i in data["order"]
        ]
    )
    tokenizer = transformers.AutoTokenizer.from_pretrained(scratch / "lm")
    names = {f.name for f in dataclasses.fields(trl.GRPOConfig)}
    no_checkpointing = (
        {"activation_checkpointing": False}  # transformers ≥ 5.23's name
        if "activation_checkpointing" in names
        else {"gradient_checkpointing": False}
    )
    config = trl.GRPOConfig(
        output_dir=str(scratch / "trl-grpo"),
        model_init_kwargs={"dtype": "float32"},
        per_device_train_batch_size=COMPLETIONS,
        gradient_accumulation_steps=1,
        steps_per_generation=1,
        num_generations=GROUP,
        max_completion_length=MAX_NEW_TOKENS,
        num_iterations=1,
        beta=BETA,
        epsilon=EPSILON,
        loss_type="bnpo",
        scale_rewards="group",
        temperature=1.0,
        top_p=1.0,
        top_k=0,
        use_vllm=False,
        shuffle_dataset=False,
        learning_rate=LEARNING_RATE,
        lr_scheduler_type="constant",
        warmup_steps=0,
        weight_decay=0.0,
        max_grad_norm=1.0,
        max_steps=1,
        bf16=False,
        fp16=False,
        **no_checkpointing,
        use_cpu=True,
        report_to="none",
        logging_strategy="no",
        save_strategy="no",
        eval_strategy="no",
        log_completions=False,
        disable_tqdm=True,
        dataloader_num_workers=0,
        dataloader_pin_memory=False,
        seed=args.seed,
    )

    events: list[tuple[str, float]] = []
    calls: list[dict] = []

    def mark(name: str) -> None:
        events.append((name, time.perf_counter()))

    def decode(ids: list[int]) -> str:
        return tokenizer.decode(ids, skip_special_tokens=True)

    def verifier(prompts, completions, answer, **_):
        """Our verifier reward's rule (models/alignment/verifier.py, copied above)."""
        return [1.0 if _verify(a, c) else 0.0 for a, c in zip(answer, completions, strict=True)]

    class Stamps(TrainerCallback):
        def on_step_end(self, *_args, **_kwargs):
            mark("end")

    trainer = trl.GRPOTrainer(
        model=str(scratch / "lm"),
        reward_funcs=verifier,
        args=config,
        train_dataset=ordered,
        processing_class=tokenizer,
        callbacks=[Stamps()],
    )

    def timed(method, start: str, stop: str):
        def wrapper(*a, **kw):
            mark(start)
            try:
                return method(*a, **kw)
            finally:
                mark(stop)

        return wrapper

    # Instance attributes shadow the methods the trainer calls on itself.
    trainer._generate = timed(trainer._generate, "g0", "g1")  # tokenize, generate, decode
    trainer._calculate_rewards = timed(trainer._calculate_rewards, "w0", "w1")
    policy = trainer.accelerator.unwrap_model(trainer.model)
    _instrument_generate(policy, events, calls, data["eos_id"])
    trainer.ref_model.register_forward_pre_hook(lambda *a: mark("r0"))
    trainer.ref_model.register_forward_hook(lambda *a: mark("r1"))

    def policy_forward(*_args):  # the loss's forward; generation runs without gradients
        if torch.is_grad_enabled():
            mark("u0")

    policy.register_forward_pre_hook(policy_forward)
    optim.register_optimizer_step_post_hook(lambda *a: mark("o1"))

    texts = [r["prompt"] + "\n" for r in rows]
    trl_ids, _, _ = trainer._tokenize_prompts(texts)  # TRL's own tokenization of its prompts
    different = sum(list(a) != b["prompt_ids"] for a, b in zip(trl_ids, rows, strict=True))
    versions = {
        "trl": trl.__version__,
        "transformers": transformers.__version__,
        "torch": torch.__version__,
    }
    ready = {
        "ids": {"compared": len(rows), "different": different},
        "versions": versions,
        "optim": str(getattr(config.optim, "value", config.optim)),
        "reference_model": trainer.ref_model is not None,
        "loss_type": trainer.loss_type,
        "generation_batch_size": config.generation_batch_size,
        "steps_per_generation": config.steps_per_generation,
    }
    proto.write(json.dumps(ready) + "\n")

    for line in sys.stdin:
        steps = int(line)
        trainer.args.max_steps = steps + DISCARDED
        events.clear()
        calls.clear()
        trainer.train()
        seconds, start, stop = _window(events, "end", steps)
        spans = _spans(events, start, stop)
        phases = {p: spans[p] for p in (*PHASES[:-1], "generate()")}
        phases["other"] = seconds - sum(spans[p] for p in PHASES[:-1])
        updates = sum(name == "o1" for name, _ in events)
        timing = {
            "steps": steps,
            "seconds": seconds,
            "phases": phases,
            "step_source": f"on_step_end ({updates} AdamW steps)",
            "events": _counts(events),
            "generate": _generation_check(calls, events, "end", data, steps, decode),
        }
        proto.write(json.dumps(timing) + "\n")


def serve(args: argparse.Namespace) -> None:
    """Worker: build one side, say ready, then time ``N`` steps for every ``N`` read on stdin.
    The protocol uses a duplicate of the original stdout; fd 1 is pointed at stderr so that
    library output cannot interleave with it."""
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    data = json.loads(args.data.read_text())
    (serve_ours if args.worker == "ours" else serve_trl)(args, data, proto)


# ---- parent ----------------------------------------------------------------------------------
WORKER_ENV = {"HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}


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
        # A long-lived worker process: ``python`` runs this file with ``--worker``.
        command = [str(python), str(Path(__file__).resolve()), "--worker", name]
        command += ["--data", str(scratch / "data.json")]
        command += ["--threads", str(args.threads), "--seed", str(args.seed)]
        log = open(scratch / f"{name}.log", "w+")  # noqa: SIM115
        workers.append(Worker(command, name, args.threads, log, WORKER_ENV))
    live = []
    for worker in workers:
        try:
            result["ready"][worker.name] = json.loads(worker.wait_ready())
            worker.run(args.warmup)
            live.append(worker)
        except RuntimeError as exc:
            result["errors"][worker.name] = str(exc)
            _say(str(exc))
    try:
        for repeat in range(args.repeats):
            for worker in list(live):
                try:
                    timing = worker.run(args.steps)
                except RuntimeError as exc:
                    result["errors"][worker.name] = str(exc)
                    _say(str(exc))
                    live.remove(worker)
                    continue
                result["timings"][worker.name].append(timing)
                rate = COMPLETIONS * timing["steps"] / timing["seconds"]
                _say(f"{worker.name} {repeat + 1}/{args.repeats}: {rate:.0f} completions/s")
    finally:
        for worker in workers:
            worker.close()
            worker.log.close()
    return result


def _median(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def _rate(t: dict) -> float:
    return COMPLETIONS * t["steps"] / t["seconds"]


LABELS = {"ours": "ours train_grpo", "trl": "TRL GRPOTrainer"}


def report(info: dict, result: dict, args) -> list[str]:
    """Print the tables and the checks; return the missed targets."""
    missed: list[str] = []
    timings = result["timings"]
    rates = {side: _median([_rate(t) for t in timings.get(side, [])]) for side in SIDES}
    ratio = rates["ours"] / rates["trl"] if rates["ours"] and rates["trl"] else None
    rows = [["side", "completions/s", "ms/step", "ratio", "target"]]
    for side in SIDES:
        if side not in timings and side not in result["errors"]:
            continue
        rate = rates[side]
        if side == "trl":
            verdict = "baseline"
        elif ratio is None:
            verdict = "error" if side in result["errors"] else "n/a"
        elif ratio < MIN_RATIO:
            verdict = f">= {MIN_RATIO} MISSED"
            missed.append(f"GRPO completions/s: ratio ours/TRL {ratio:.2f} < {MIN_RATIO}")
        else:
            verdict = f">= {MIN_RATIO} met"
        ms = 1e3 * COMPLETIONS / rate if rate else None
        rows.append(
            [
                LABELS[side],
                fmt(rate),
                fmt(ms),
                fmt(ratio, ".2f") if side == "ours" else "",
                verdict,
            ]
        )
    table(rows)
    trl_ready = result["ready"].get("trl", {})
    _note(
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

        cells = [_median([per_step(t, p) for t in ts]) for p in PHASES]
        cells.append(_median([1e3 * t["seconds"] / t["steps"] for t in ts]))
        cells.append(_median([per_step(t, "generate()") for t in ts]))
        lengths = [(t.get("generate") or {}).get("mean_length") for t in ts]
        row = [LABELS[side], *map(fmt, cells), fmt(_median(lengths), ".2f")]
        rows.append(row)
    table(rows)
    sources = {side: timings[side][-1]["step_source"] for side in SIDES if timings.get(side)}
    _note(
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
        reward = _median([c["mean_reward"] for c in checks])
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
        f"  reward rule: the TRL worker's copy agrees with models/alignment/verifier.py on "
        f"{info['verifier_cases'] - info['verifier_disagree']} of {info['verifier_cases']} "
        "world completions"
    )
    if info["verifier_disagree"]:
        missed.append("the TRL worker's reward rule disagrees with models/alignment/verifier.py")
    for side, error in result["errors"].items():
        missed.append(f"{side}: {error.splitlines()[0]}")
    if args.only:
        print(f"  --only {args.only}: the ratio target is not checked")
    return missed


def _note(text: str, indent: str = "") -> None:
    print(textwrap.fill(text, 100, initial_indent=indent, subsequent_indent=indent + " "))


def _say(message: str) -> None:
    print(f"[bench/grpo_speed] {message}", file=sys.stderr, flush=True)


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
        "--trl-venv", type=Path, default=DEFAULT_VENV, help="venv with TRL (created if missing)"
    )
    parser.add_argument("--only", choices=SIDES, help="run one side only (debugging)")
    parser.add_argument(
        "--keep", type=Path, help="write the data, model and worker logs to DIR and keep them"
    )
    # Internal: what a worker process of this script does.
    parser.add_argument("--worker", choices=SIDES, help=argparse.SUPPRESS)
    parser.add_argument("--data", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.warmup, args.repeats = 3, 1, 1
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker:
        serve(args)
        return 0
    trl_python = None
    if args.only != "ours":
        try:
            trl_python, install_s = ensure_trl_venv(args.trl_venv)
            if install_s is not None:
                _say(f"TRL venv installed in {install_s:.0f} s")
        except (subprocess.CalledProcessError, OSError) as exc:
            _say(f"could not set up TRL in {args.trl_venv}: {exc}")
    with tempfile.TemporaryDirectory(prefix="rlpipe-bench-grpo-") as temporary:
        scratch = args.keep or Path(temporary)
        scratch.mkdir(parents=True, exist_ok=True)
        info = prepare(scratch, args)
        result = bench(trl_python, args, scratch)
    versions = result["ready"].get("trl", {}).get("versions", {})
    _note(
        f"GRPO completions/s, ours vs TRL {versions.get('trl', 'n/a')} (transformers "
        f"{versions.get('transformers', 'n/a')}): char-level Llama, hidden {HIDDEN}, {LAYERS} "
        f"layers, {HEADS} heads ({info['parameters']:,} parameters, vocab "
        f"{info['dims']['vocab']}), its policy and reference model, {PROMPTS_PER_STEP} prompts "
        f"x {GROUP} completions of <= {MAX_NEW_TOKENS} new tokens per step, beta {BETA}, fp32 "
        f"CPU, {args.threads} torch thread(s) a side, {args.steps} timed steps x "
        f"{args.repeats} alternating repeats.",
        "",
    )
    _note(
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
