"""The ``trl`` worker of ``bench/grpo_speed.py``, run by the TRL venv: ``GRPOTrainer`` on the
saved char Llama with our verifier rule, timed from one ``on_step_end`` to the next."""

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
    EPSILON,
    GROUP,
    LEARNING_RATE,
    MAX_NEW_TOKENS,
    PHASES,
    event_counts,
    generation_check,
    instrument_generate,
    span_seconds,
    step_window,
    verify,
)


def serve(args: argparse.Namespace, data: dict, proto: IO) -> None:
    """Build one GRPOTrainer, say ready, then ``train()`` it again for every request."""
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
        """Our verifier reward's rule (models/alignment/verifier.py, loaded by path)."""
        return [1.0 if verify(a, c) else 0.0 for a, c in zip(answer, completions, strict=True)]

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
    instrument_generate(policy, events, calls, data["eos_id"])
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
        seconds, start, stop = step_window(events, "end", steps)
        spans = span_seconds(events, start, stop)
        phases = {p: spans[p] for p in (*PHASES[:-1], "generate()")}
        phases["other"] = seconds - sum(spans[p] for p in PHASES[:-1])
        updates = sum(name == "o1" for name, _ in events)
        timing = {
            "steps": steps,
            "seconds": seconds,
            "phases": phases,
            "step_source": f"on_step_end ({updates} AdamW steps)",
            "events": event_counts(events),
            "generate": generation_check(calls, events, "end", data, steps, decode),
        }
        proto.write(json.dumps(timing) + "\n")


if __name__ == "__main__":
    run_worker(serve, worker_parser("GRPO worker: TRL's GRPOTrainer"))
