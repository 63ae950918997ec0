"""The ``trl`` worker of ``bench/align_speed.py``, run by the TRL venv: ``RewardTrainer`` or
``DPOTrainer`` on the saved char Llama, timed from one ``on_step_end`` to the next."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import IO, Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from peers import run_worker  # noqa: E402

from workers.align import BATCH_SIZE, BETA, LEARNING_RATE, MAX_LENGTH, align_parser  # noqa: E402


def serve(args: argparse.Namespace, data: dict, proto: IO) -> None:
    """Build the task's TRL trainer, say ready with the agreement values, then ``train()`` it
    again for every request."""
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


if __name__ == "__main__":
    run_worker(serve, align_parser("trl"))
