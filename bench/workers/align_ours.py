"""The ``ours`` worker of ``bench/align_speed.py``: ``train_reward_model`` or ``train_dpo`` on the
saved char Llama, its steps' phases timed by hooks on the backbone and AdamW."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import IO, Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from peers import run_worker  # noqa: E402

from workers.align import BATCH_SIZE, BETA, LEARNING_RATE, PHASES, align_parser  # noqa: E402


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


def serve(args: argparse.Namespace, data: dict, proto: IO) -> None:
    """Load the task's model, say ready with the agreement values, then train for every request."""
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


if __name__ == "__main__":
    run_worker(serve, align_parser("ours"))
