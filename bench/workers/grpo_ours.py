"""The ``ours`` worker of ``bench/grpo_speed.py``: ``train_grpo`` on the saved char Llama, timed
from one AdamW step's end to the next."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import IO

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from peers import run_worker, worker_parser  # noqa: E402

from workers.grpo import (  # noqa: E402
    BETA,
    COMPLETIONS,
    DISCARDED,
    GROUP,
    LEARNING_RATE,
    MAX_NEW_TOKENS,
    OURS_TIMING,
    PROMPTS_PER_STEP,
    event_counts,
    generation_check,
    instrument_generate,
    span_seconds,
    step_window,
)


def serve(args: argparse.Namespace, data: dict, proto: IO) -> None:
    """Load the policy and its reference, say ready, then run ``train_grpo`` for every request."""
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

    instrument_generate(policy, events, calls, data["eos_id"])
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
            seconds, start, stop = step_window(events, "o1", steps)
            source = "optimizer steps"
            phases["generate()"] = span_seconds(events, start, stop)["generate()"]
        else:  # no usable step ends: the step is the sum of the logged phases
            seconds = sum(v for v in phases.values() if v is not None)
            source = f"sum of the logged timings ({ends} AdamW steps seen)"
            phases["generate()"] = None
        known = [phases[p] for p in OURS_TIMING]
        phases["other"] = seconds - sum(known) if None not in known else None
        check = generation_check(calls, events, "o1", data, steps, decode) if calls else None
        timing = {
            "steps": steps,
            "seconds": seconds,
            "phases": phases,
            "step_source": source,
            "logged_steps": len(timed),
            "events": event_counts(events),
            "generate": check,
        }
        proto.write(json.dumps(timing) + "\n")


if __name__ == "__main__":
    run_worker(serve, worker_parser("GRPO worker: ours (train_grpo)"))
