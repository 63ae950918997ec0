"""``rlpipe train``: offline-RL policies from an ingest artifact, and their summary."""

from __future__ import annotations

import argparse
import json
import sys
import typing
from pathlib import Path
from typing import Any

from evals.records import read_records
from models.alignment.config import SFTSource
from pipeline.cli.common import (
    EXIT_FAILED,
    DirectArtifact,
    add_command,
    config_opt,
    force_opt,
    ingest_artifact,
    load,
    run_one_stage,
    write_atomically,
)
from pipeline.config import ConfigError


def print_training_summary(algo: str, manifest: dict[str, Any], path: Path, file=None) -> None:
    """One block per trained policy: data used, last logged losses, held-out records."""
    w = (file or sys.stdout).write
    w(f"{algo} policy: {path}\n")
    w(
        f"  trained on {manifest['train_rows']} transitions ({manifest['train_episodes']} "
        f"episodes), {manifest['action_space']['kind']} actions\n"
    )
    final = ", ".join(f"{k}={v:.4g}" for k, v in manifest["final_metrics"].items())
    w(f"  last metrics: {final}\n")
    records = path / "metrics.json"
    if records.exists():
        for r in read_records(records):
            w(f"  {r.split} {r.name} [{r.method}]: {r.value_text()} (n={r.n})\n")


def cmd_train(args: argparse.Namespace) -> int:
    from pipeline.cli.align import cmd_train_lm
    from pipeline.stages.offline import stage_name, train_offline

    if args.source is not None and args.kind != "sft":
        raise ConfigError(f"train {args.kind}: --source is only for 'train sft'")
    if args.corpus and args.kind != "pretrain":
        raise ConfigError(f"train {args.kind}: --corpus is only for 'train pretrain'")
    if args.kind != "offline":
        if args.algo is not None:
            raise ConfigError(f"train {args.kind}: --algo is only for 'train offline'")
        return cmd_train_lm(args)
    if args.algo is None:
        raise ConfigError("train offline: --algo bc|cql|iql|td3bc|bcq is required")

    overrides: dict[str, Any] = {}
    for name in ("steps", "seed"):
        if getattr(args, name) is not None:
            overrides[f"offline.loop.{name}"] = getattr(args, name)
    cfg = load(args, overrides)
    algo = args.algo
    if algo not in cfg.offline.algos:  # its stage exists only for algorithms the DAG trains
        cfg = load(args, {**overrides, "offline.algos": [*cfg.offline.algos, algo]})
    if args.data is None:
        path = run_one_stage(cfg, args, stage_name(algo))
        if path is None:
            return EXIT_FAILED
        manifest = json.loads((path / "manifest.json").read_text())
        print_training_summary(algo, manifest, path)
        return 0
    transitions, ingest_manifest = ingest_artifact(args.data)
    if args.out is None:
        raise ConfigError("train: --out DIR is required with --data")
    out = Path(args.out)
    resume = out.with_name(out.name + ".resume")
    section = {"offline.loop": cfg.offline.loop, f"offline.{algo}": getattr(cfg.offline, algo)}
    artifact = DirectArtifact(stage_name(algo), section, {"data": Path(args.data)}, cfg.run.seed)
    summary = write_atomically(
        out,
        args.force,
        lambda tmp: train_offline(
            algo,
            transitions,
            ingest_manifest["action_space"],
            getattr(cfg.offline, algo),
            cfg.offline.loop,
            tmp,
            resume,
            progress=sys.stderr.isatty(),
        ),
        scratch=resume,
        artifact=artifact,
    )
    print_training_summary(algo, summary, out)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the ``rlpipe`` parser."""
    p = add_command(
        sub,
        "train",
        "train an offline-RL policy (bc, cql, iql, td3bc, bcq) or a language model (pretrain …)",
        "offline: train BC, CQL, IQL, TD3+BC (continuous actions) or BCQ on the train split of "
        "an ingest `transitions` dataset and write a policy checkpoint (config.json + "
        "model.safetensors, metrics.jsonl, metrics.json); hyperparameters from "
        "[offline.<algo>] and [offline.loop]. "
        "pretrain: causal-LM training of the model in --model on the text corpus of "
        "[align.pretrain].corpus or --corpus (txt/md paragraphs, JSONL, Parquet, saved "
        "datasets; with --data and no corpus, the ingest train split's text), with the held-out "
        "NLL, tokens/s, MFU and, with --data, the base's pass@1/pass@8 on validation prompts. "
        "sft | reward | dpo: fine-tune the causal LM in --model on demonstrations, train a "
        "Bradley–Terry reward model from its backbone, or run DPO from it (the reference), "
        "on the ingest `preferences`/`prompts` datasets; hyperparameters from [align.<kind>]; "
        "ppo | grpo: on-policy RL from the SFT checkpoint in --model on the `prompts` train "
        "split, with rewards weighted in [align.<kind>].rewards ([align.rewards]: reward model "
        "from --reward-model, verifier, format, overlong penalty, custom callables), and the "
        "over-optimisation monitor (RM score, pass rate, KL and, with --simulation, the hidden "
        "true utility) in monitor.parquet and overoptimisation.png. "
        "The output is a save_pretrained directory. With --data/--out it trains on that "
        "ingest artifact into DIR; without, it runs the pipeline stage (train_<algo>, "
        "train_sft … train_grpo) and whatever it depends on in the artifact "
        "store. Training checkpoints periodically and a re-run after a kill resumes from the "
        "last checkpoint, ending with the same weights.",
    )
    p.add_argument(
        "kind",
        choices=["offline", "pretrain", "sft", "reward", "dpo", "ppo", "grpo"],
        help="what to train",
    )
    p.add_argument("--algo", choices=["bc", "cql", "iql", "td3bc", "bcq"], help="offline algorithm")
    config_opt(p)
    p.add_argument("--data", metavar="ARTIFACT", help="an ingest artifact directory")
    p.add_argument("--model", metavar="DIR", help="starting checkpoint (pretrain … grpo)")
    p.add_argument(
        "--corpus",
        action="append",
        metavar="PATH",
        help="pretrain: a corpus file or directory (repeatable; default: [align.pretrain].corpus)",
    )
    p.add_argument(
        "--out", "-o", metavar="DIR", help="checkpoint directory (with --data, or --corpus)"
    )
    p.add_argument(
        "--reward-model", metavar="DIR", help="ppo/grpo: reward model directory (with --data)"
    )
    p.add_argument(
        "--simulation", metavar="LOGDIR", help="ppo/grpo: simulated log dir (monitor truth)"
    )
    p.add_argument(
        "--source",
        choices=typing.get_args(SFTSource),
        default=None,
        help="sft: demonstrations, the chosen side of the pairs, the prompts' reference "
        "answers, both, or auto: reference answers where the prompts have them, else chosen "
        "(default: [align.sft].source)",
    )
    p.add_argument("--steps", type=int, default=None, help="optimiser steps (the loop's steps)")
    p.add_argument("--seed", type=int, default=None, help="training seed (the loop's seed)")
    p.add_argument("--root", default=None, help="artifact store root (default: [run].root)")
    force_opt(p, "retrain / overwrite existing output")
    p.set_defaults(func=cmd_train)
