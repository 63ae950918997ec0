"""``rlpipe build lm``, ``rlpipe train sft|reward|dpo``, ``rlpipe eval lm``: the language-model
side, on an ingest artifact and model directories, or as pipeline stages in the store."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from evals.records import read_records
from pipeline.cli.common import (
    EXIT_FAILED,
    DirectArtifact,
    add_command,
    artifact_fingerprint,
    config_opt,
    force_opt,
    load,
    run_one_stage,
    write_atomically,
)
from pipeline.config import ConfigError

LM_KINDS = ("pretrain", "sft", "reward", "dpo", "ppo", "grpo")
RL_KINDS = ("ppo", "grpo")
STAGE_OF = {kind: "pretrain" if kind == "pretrain" else f"train_{kind}" for kind in LM_KINDS}


def ingest_dir(path: str) -> Path:
    """An ingest artifact with preference and prompt datasets; a ConfigError otherwise."""
    data = Path(path)
    if not (data / "manifest.json").is_file() or not (data / "preferences").is_dir():
        raise ConfigError(f"{data}: not an ingest artifact (needs manifest.json and preferences/)")
    return data


def run_and_print(cfg, args: argparse.Namespace, stage: str, show) -> int:
    """Run one pipeline stage (and what it needs) and print its summary from its manifest."""
    path = run_one_stage(cfg, args, stage)
    if path is None:
        return EXIT_FAILED
    show(json.loads((path / "manifest.json").read_text()), path)
    return 0


def print_lm_summary(kind: str, manifest: dict[str, Any], path: Path, file=None) -> None:
    """One block per LM artifact: what it was trained on, its last metrics, its records."""
    w = (file or sys.stdout).write
    w(f"{kind}: {path}\n")
    if "parameters" in manifest:
        w(f"  {manifest['architecture']}: {manifest['parameters']:,} parameters, vocabulary ")
        w(f"{manifest['vocab_size']}, context {manifest['context_length']}\n")
    if "corpus" in manifest:
        corpus, runtime = manifest["corpus"], manifest.get("runtime", {})
        w(f"  pretrained on {corpus['train_tokens']:,} tokens of {corpus['train_documents']:,} ")
        w(f"documents ({manifest['epochs']:.2f} epochs, {manifest['steps']} steps)")
        if "tokens_per_second" in runtime:
            w(f", {runtime['tokens_per_second']:.0f} tokens/s, MFU {runtime['mfu']:.3f}")
        w("\n")
    count = next(
        (manifest[k] for k in ("train_examples", "train_pairs", "train_prompts") if k in manifest),
        None,
    )
    if count is not None:
        skipped = manifest.get("skipped", {}).get("by_reason", {})
        w(f"  trained on {count} examples for {manifest['steps']} steps")
        w(f"; skipped {skipped}\n" if skipped else "\n")
    final = manifest.get("final_metrics")
    if final:
        shown = ", ".join(f"{k}={v:.4g}" for k, v in final.items() if k != "epoch")
        w(f"  last metrics: {shown}\n")
    records = path / "metrics.json"
    if records.exists():
        for r in read_records(records):
            if not r.slice:
                w(f"  {r.split or ''} {r.name} [{r.method}]: {r.value_text()}\n")


def cmd_build(args: argparse.Namespace) -> int:
    from pipeline.stages.align import build_lm

    cfg = load(args)
    if args.data is None:
        return run_and_print(cfg, args, "build_lm", lambda m, p: print_lm_summary("model", m, p))
    if args.out is None:
        raise ConfigError("build lm: --out DIR is required with --data")
    path = Path(args.out)
    data = ingest_dir(args.data)
    section = cfg.align.build
    inputs = {"data": data}
    if section.base_model is not None:
        inputs["base_model"] = Path(section.base_model)
    artifact = DirectArtifact("build_lm", section, inputs, cfg.run.seed)
    manifest = write_atomically(
        path, args.force, lambda tmp: build_lm(data, section, tmp), artifact=artifact
    )
    print_lm_summary("model", manifest, path)
    return 0


def cmd_train_lm(args: argparse.Namespace) -> int:
    from pipeline.stages.align import run_dpo, run_reward, run_sft

    kind = args.kind
    overrides: dict[str, Any] = {}
    for name in ("steps", "seed"):
        if getattr(args, name) is not None:
            overrides[f"align.{kind}.loop.{name}"] = getattr(args, name)
    if args.source is not None:
        overrides["align.sft.source"] = args.source
    if args.corpus:
        overrides["align.pretrain.corpus"] = args.corpus
    cfg = load(args, overrides)
    section = getattr(cfg.align, kind)
    direct = args.data is not None or (kind == "pretrain" and args.out is not None)
    if not direct:
        return run_and_print(cfg, args, STAGE_OF[kind], lambda m, p: print_lm_summary(kind, m, p))
    if args.out is None or args.model is None:
        raise ConfigError(f"train {kind}: --model DIR and --out DIR are required with --data")
    data = None if args.data is None else ingest_dir(args.data)
    model, out = Path(args.model), Path(args.out)
    resume = out.with_name(out.name + ".resume")
    progress = sys.stderr.isatty()
    inputs = {"model": model, **({} if data is None else {"data": data})}
    config: Any = section
    if kind == "pretrain":
        from pipeline.stages.pretrain import corpus_file_digests, run_pretrain

        if data is None and not section.corpus:
            raise ConfigError("train pretrain: name a corpus (--corpus PATH) or --data ARTIFACT")
        corpus = list(section.corpus) or None
        inputs.update({k: Path(k.removeprefix("corpus/")) for k in corpus_file_digests(section)})

        def train(tmp: Path) -> dict[str, Any]:
            return run_pretrain(data, model, section, tmp, resume, progress, corpus)
    elif kind in RL_KINDS:
        from pipeline.stages.rl import run_grpo, run_ppo

        rl = run_ppo if kind == "ppo" else run_grpo
        reward = Path(args.reward_model) if args.reward_model else None
        truth = simulation_truth(args.simulation)
        inputs.update(truth_and_reward_inputs(reward, args.simulation))
        config = {f"align.{kind}": section, "align.rewards": cfg.align.rewards}

        def train(tmp: Path) -> dict[str, Any]:
            return rl(data, model, reward, section, cfg.align.rewards, tmp, resume, progress, truth)
    else:
        fn = {"sft": run_sft, "reward": run_reward, "dpo": run_dpo}[kind]

        def train(tmp: Path) -> dict[str, Any]:
            return fn(data, model, section, tmp, resume, progress)

    artifact = DirectArtifact(STAGE_OF[kind], config, inputs, cfg.run.seed)
    summary = write_atomically(out, args.force, train, scratch=resume, artifact=artifact)
    print_lm_summary(kind, summary, out)
    return 0


def truth_and_reward_inputs(reward: Path | None, log_dir: str | None) -> dict[str, Path]:
    """The optional inputs of a direct artifact: the reward model, and the simulation manifest
    the hidden truth is read from (not the logs beside it)."""
    inputs = {}
    if reward is not None:
        inputs["reward_model"] = reward
    if log_dir is not None:
        inputs["simulation"] = Path(log_dir) / "simulation.json"
    return inputs


def simulation_truth(log_dir: str | None):
    """The hidden text world of a simulated log directory (None without one)."""
    if log_dir is None:
        return None
    from pipeline.simulate.generate import load_simulation_manifest, text_world_from_manifest

    try:
        return text_world_from_manifest(load_simulation_manifest(log_dir))
    except FileNotFoundError:
        message = f"{log_dir}: no simulation.json (not a simulated log directory)"
        raise ConfigError(message) from None


def print_eval_summary(
    manifest: dict[str, Any], path: Path, file=None, runtime: dict[str, Any] | None = None
) -> None:
    """Each policy's headline numbers on the held-out prompts; generation speed from
    ``runtime`` (the run record's, for a store artifact) or the manifest's own."""
    w = (file or sys.stdout).write
    runtime = runtime if runtime is not None else manifest.get("runtime", {})
    speed = runtime.get("generation_tokens_per_s", {})
    w(f"LM evaluation on {manifest['prompts']} {manifest['split']} prompts ")
    w(f"({manifest['samples_per_prompt']} samples each): {path}\n")
    for name, m in manifest["policies"].items():
        parts = [f"pass rate {m['pass_rate']:.3f}"]
        if "true_utility" in m:
            parts.append(f"true utility {m['true_utility']:.3f}")
        if name != manifest["reference"] and "win_rate_vs_reference" in m:
            parts.append(f"win rate vs {manifest['reference']} {m['win_rate_vs_reference']:.3f}")
        if "reward_model_score" in m:
            parts.append(f"RM score {m['reward_model_score']:.3f}")
        parts.append(f"KL {m['kl_to_reference']:.2f} nats ({m['kl_per_token']:.3f}/token)")
        parts.append(f"{m['completion_tokens']:.1f} tokens")
        if name in speed:
            parts.append(f"{speed[name]:.0f} tokens/s")
        w(f"  {name:<6} " + ", ".join(parts) + "\n")


def eval_policies(specs: list[str], name: str | None) -> dict[str, Path]:
    """``--policy [NAME=]DIR`` values as target name → directory, in order: NAME where given,
    else ``--name`` (default 'policy') for a lone DIR, else the directory's name."""
    if name is not None and len(specs) > 1:
        raise ConfigError("eval lm: --name names a lone --policy; with several, pass NAME=DIR")
    policies: dict[str, Path] = {}
    for spec in specs:
        target, _, path = spec.rpartition("=") if "=" in spec else ("", "", spec)
        if not target:
            target = (name or "policy") if len(specs) == 1 else Path(path).name
        if target in policies:
            raise ConfigError(f"eval lm: two policies are named {target!r}; pass NAME=DIR")
        policies[target] = Path(path)
    return policies


def with_reference(policies: dict[str, Path], reference: str | None) -> str:
    """The reference's target name: the policy that is ``reference``'s directory (sampled once
    for both), else ``reference`` added as 'reference', else the first policy."""
    if reference is None:
        return next(iter(policies))
    path = Path(reference)
    same = [n for n, p in policies.items() if p.resolve() == path.resolve()]
    if same:
        return same[0]
    if "reference" in policies:
        raise ConfigError("eval lm: a policy is named 'reference' but is not --reference")
    policies["reference"] = path
    return "reference"


def cmd_eval(args: argparse.Namespace) -> int:
    from pipeline.stages.eval_lm import evaluate_lm

    cfg = load(args, {"align.eval.split": args.split} if args.split else {})
    if not args.policy:
        return run_and_print(cfg, args, "eval_lm", print_eval_summary)
    if args.data is None or args.out is None:
        raise ConfigError("eval lm: --data ARTIFACT and --out DIR are required with --policy")
    data, out = ingest_dir(args.data), Path(args.out)
    policies = eval_policies(args.policy, args.name)
    reference = with_reference(policies, args.reference)
    truth = simulation_truth(args.simulation)
    reward = Path(args.reward_model) if args.reward_model else None
    fingerprints = {n: artifact_fingerprint(p) or str(p) for n, p in policies.items()}
    inputs = {"data": data, **{f"policy/{n}": p for n, p in policies.items()}}
    inputs.update(truth_and_reward_inputs(reward, args.simulation))
    section = cfg.align.eval
    manifest = write_atomically(
        out,
        args.force,
        lambda tmp: evaluate_lm(
            data, policies, reference, reward, section, tmp, truth, fingerprints
        ),
        artifact=DirectArtifact("eval_lm", section, inputs, cfg.run.seed),
    )
    print_eval_summary(manifest, out)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the ``rlpipe`` parser (``train`` lives in train.py)."""
    p = add_command(
        sub,
        "build",
        "build the tokenizer and initial language model ([align.build])",
        "Train a byte-level BPE tokenizer on the train split's prompts and completions and "
        "build a tiny (~1M) or small (~10M) Llama/GPT-2 from it, saved with save_pretrained; "
        "or take [align.build].base_model, any local HuggingFace checkpoint directory. With "
        "--data/--out it builds from that ingest artifact into DIR; without, it runs the "
        "pipeline stage build_lm.",
    )
    p.add_argument("kind", choices=["lm"], help="what to build")
    config_opt(p)
    p.add_argument("--data", metavar="ARTIFACT", help="an ingest artifact directory")
    p.add_argument("--out", "-o", metavar="DIR", help="model directory (with --data)")
    p.add_argument("--root", default=None, help="artifact store root (default: [run].root)")
    force_opt(p, "rebuild / overwrite existing output")
    p.set_defaults(func=cmd_build)

    p = add_command(
        sub,
        "eval",
        "evaluate language-model policies on held-out prompts ([align.eval])",
        "Sample completions of the held-out prompts (seeded, batched, KV cache, temperature "
        "and top-p, stop at EOS) from every --policy and the reference, each sampled once, "
        "and write metric records: verified pass rate, reward-model score, KL to the "
        "reference per sequence and per token, completion length, generation tokens/s; with "
        "--simulation, the hidden true utility and the win rate against the reference. "
        "Per-prompt values go to per_unit/*.parquet keyed by prompt_id, for `rlpipe gate "
        "--records`. Without --policy it runs the pipeline stage eval_lm (every LM policy).",
    )
    p.add_argument("kind", choices=["lm"], help="what to evaluate")
    config_opt(p)
    p.add_argument(
        "--policy",
        action="append",
        metavar="[NAME=]DIR",
        help="policy checkpoint directory (repeatable); its target name is NAME, else --name "
        "for a lone DIR, else the directory's name",
    )
    p.add_argument(
        "--name", default=None, help="target name of a lone --policy DIR (default: policy)"
    )
    p.add_argument(
        "--reference",
        metavar="DIR",
        help="reference policy (KL, win rate; default: the first --policy); a --policy with "
        "the same directory is that reference",
    )
    p.add_argument(
        "--split",
        choices=["validation", "test"],
        default=None,
        help="held-out split of prompts (default: [align.eval].split)",
    )
    p.add_argument("--reward-model", metavar="DIR", help="reward model directory (scores)")
    p.add_argument("--data", metavar="ARTIFACT", help="an ingest artifact directory")
    p.add_argument("--simulation", metavar="LOGDIR", help="simulated log dir (hidden truth)")
    p.add_argument("--out", "-o", metavar="DIR", help="output directory (with --policy)")
    p.add_argument("--root", default=None, help="artifact store root (default: [run].root)")
    force_opt(p, "re-run / overwrite existing output")
    p.set_defaults(func=cmd_eval)


def print_align_summary(
    paths: dict[str, Path], file=None, runtime: dict[str, dict[str, Any]] | None = None
) -> None:
    """The demo's LM headline: reward-model accuracy beside the Bayes-optimal accuracy of the
    same pairs, then each policy's held-out numbers (win rate vs SFT, KL, pass rate);
    ``runtime`` is the run record's, by stage."""
    w = (file or sys.stdout).write
    if "pretrain" in paths:
        print_base_summary(paths["pretrain"], file, (runtime or {}).get("pretrain"))
    records = {r.name: r for r in read_records(paths["train_reward"] / "metrics.json")}
    if "pairwise_accuracy" in records:
        acc = records["pairwise_accuracy"]
        line = f"reward model: test accuracy {acc.value_text('.3f')} on {acc.n} pairs"
        if "bayes_optimal_accuracy" in records:
            line += f" (Bayes-optimal {records['bayes_optimal_accuracy'].value_text('.3f')})"
        ece = records["calibration_ece"].value_text(".3f")
        rho = records["reward_length_spearman"].value_text("+.2f")
        w(line + f", ECE {ece}, length Spearman {rho}\n")
    for kind in RL_KINDS:
        if STAGE_OF[kind] in paths:
            print_monitor_summary(kind, paths[STAGE_OF[kind]], file)
    manifest = json.loads((paths["eval_lm"] / "manifest.json").read_text())
    print_eval_summary(manifest, paths["eval_lm"], file, (runtime or {}).get("eval_lm"))


def print_base_summary(path: Path, file=None, runtime: dict[str, Any] | None = None) -> None:
    """The pretrained base: held-out NLL, pass@1 / pass@n on validation prompts, and the
    throughput in ``runtime`` (the run record's, for a store artifact) or the manifest's."""
    w = (file or sys.stdout).write
    records = {r.name: r for r in read_records(path / "metrics.json")}
    manifest = json.loads((path / "manifest.json").read_text())
    parts = []
    if "heldout_nll" in records:
        parts.append(f"held-out NLL {records['heldout_nll'].value_text('.3f')} nats/token")
    parts += [
        f"{name.replace('_at_', '@')} {records[name].value_text('.3f')}"
        for name in sorted(records)
        if name.startswith("pass_at_")
    ]
    runtime = runtime if runtime is not None else manifest.get("runtime", {})
    if "tokens_per_second" in runtime:
        parts.append(f"{runtime['tokens_per_second']:.0f} tokens/s, MFU {runtime['mfu']:.3f}")
    tokens = manifest["corpus"]["train_tokens"]
    w(f"pretrained base ({tokens:,} corpus tokens, {manifest['epochs']:.2f} epochs): ")
    w(", ".join(parts) + "\n")
    if manifest.get("committed_base"):
        w(
            f"  started from the committed base {manifest['committed_base']} (made from these "
            f"inputs in {manifest['steps']:,} steps; `make base` remakes it; tokens/s and MFU "
            "are the run that made it)\n"
        )


MONITOR_LABELS = {
    "pass_rate": ("pass rate", ".3f"),
    "true_utility": ("true utility", ".3f"),
    "reward_model_score": ("RM score", ".2f"),
    "judge_score": ("judge score", ".2f"),
    "kl": ("KL", ".2f"),
}


def print_monitor_summary(kind: str, path: Path, file=None) -> None:
    """Before → after of an RL run on the monitor's held-out prompts, and the curve's file."""
    w = (file or sys.stdout).write
    monitor = json.loads((path / "manifest.json").read_text()).get("monitor")
    if not monitor:
        return
    first, last = monitor["first"], monitor["last"]
    published = monitor.get("published") or last
    parts = [
        f"{label} {first[key]:{spec}} → {published[key]:{spec}}"
        for key, (label, spec) in MONITOR_LABELS.items()
        if key in first and key in published
    ]
    w(f"{kind} (monitor, step 0 → published step {int(published['step'])} of ")
    w(f"{int(last['step'])}): " + ", ".join(parts) + "\n")
    selection = json.loads((path / "manifest.json").read_text()).get("selection") or {}
    if selection.get("metric"):
        w(f"  published by {selection['metric']}")
        if selection.get("kl_budget") is not None:
            w(f" within the KL budget of {selection['kl_budget']:g} nats")
        w("\n")
    w(f"  curve: {path / 'overoptimisation.png'}\n")
