"""``rlpipe run`` and ``rlpipe demo``: the stage DAG, and the whole product on the simulator."""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from pipeline.cli.align import LM_KINDS, print_align_summary
from pipeline.cli.common import EXIT_FAILED, add_command, config_opt, load, runner_for
from pipeline.cli.data import print_ingest_summary, print_simulation_summary
from pipeline.cli.gate import print_gate_summary
from pipeline.cli.ope import print_ope_summary, print_policy_truth
from pipeline.cli.train import print_training_summary
from pipeline.run_report import write_run_report
from pipeline.runner import PlanEntry


def cmd_run(args: argparse.Namespace) -> int:
    cfg = load(args)
    runner = runner_for(cfg, args.root, args.debug, wait=not args.no_wait)
    if args.dry_run:
        print_plan(runner.explain(args.stages or None), args.force)
        return 0
    record = runner.run(args.stages or None, force=args.force, only=args.only, start=args.start)
    print(f"run report: {write_run_report(runner.store, record.run_id)}", file=sys.stderr)
    return 0 if record.ok else EXIT_FAILED


def print_plan(entries: list[PlanEntry], force: bool) -> None:
    """One line per stage: its fingerprint, and skip, or run with every reason why."""
    width = max((len(e.stage.name) for e in entries), default=0)
    for entry in entries:
        head = f"{entry.stage.name:<{width}}  {entry.fingerprint}"
        if entry.exists and not force:
            print(f"{head}  up to date")
        elif entry.exists:
            print(f"{head}  would re-run (--force)")
        else:
            since = f" (since {entry.previous[:8]}…)" if entry.previous else ""
            print(f"{head}  would run{since}: " + "; ".join(entry.reasons))


DEMO_KEY = "rlpipe-demo-key-not-for-production"


DEMO_STEPS = 2000
DEMO_LM_THREADS = 2  # the demo's stages run one at a time, so the LM trainers may use both cores
# A short PPO: 30 of its 60 default steps already show the reward model's score rising while the
# hidden true utility falls (the demo's point), at half the cost.
DEMO_PPO_STEPS = 30
# The gate's negative control: always a block completion (action 2), exact true value about −0.96
# against the current checkpoint's +0.59; the gate must block it.
DEMO_CONTROL_ACTION = 2


def use_demo_key_if_unset(cfg, command: str) -> None:
    """Simulated logs need no secret: without the anonymisation key's variable set, a
    simulator command uses the fixed demo key, and says so."""
    env = cfg.ingest.anonymise_key_env
    if cfg.ingest.anonymise and not os.environ.get(env):
        os.environ[env] = DEMO_KEY
        print(
            f"[{command}] {env} is not set: using a fixed demo anonymisation key", file=sys.stderr
        )


def cmd_demo(args: argparse.Namespace) -> int:
    from pipeline.stages.offline import stage_name

    overrides: dict[str, Any] = {"run.root": args.root}
    if args.sessions is not None:
        overrides["simulate.sessions"] = args.sessions
    if args.config is None or args.steps is not None:
        overrides["offline.loop.steps"] = args.steps or DEMO_STEPS
    if args.config is None:
        overrides.update({f"align.{kind}.loop.threads": DEMO_LM_THREADS for kind in LM_KINDS})
        overrides["align.eval.threads"] = DEMO_LM_THREADS
        overrides["align.ppo.loop.steps"] = DEMO_PPO_STEPS
        overrides["ope.constant_actions"] = [DEMO_CONTROL_ACTION]
    cfg = load(args, overrides)
    use_demo_key_if_unset(cfg, "demo")
    runner = runner_for(cfg, None, args.debug)
    train = [stage_name(algo) for algo in cfg.offline.algos]
    lm = [
        "build_lm", *(["pretrain"] if cfg.align.pretrain.enabled else []), "train_sft",
        "train_reward", "train_dpo", "train_ppo", "train_grpo", "eval_lm",
    ]  # fmt: skip
    record = runner.run(
        ["simulate", "ingest", *train, "ope", *(lm if cfg.align.enabled else []), "gate"]
    )
    if not record.ok:
        failed = next(s for s in record.stages if s.status == "failed")
        print(f"rlpipe demo: stage {failed.name} failed: {failed.error}", file=sys.stderr)
        return EXIT_FAILED
    paths = {s.name: runner.store.materialise(s.name, s.fingerprint) for s in record.stages}
    log_dir = paths["simulate"] / "logs"
    with open(log_dir / "simulation.json", encoding="utf-8") as fh:
        sim = json.load(fh)
    print_simulation_summary(sim, log_dir)
    print()
    with open(paths["ingest"] / "manifest.json", encoding="utf-8") as fh:
        print_ingest_summary(json.load(fh), paths["ingest"])
    print()
    for algo in cfg.offline.algos:
        path = paths[stage_name(algo)]
        print_training_summary(algo, json.loads((path / "manifest.json").read_text()), path)
    print()
    policies = {algo: paths[stage_name(algo)] for algo in cfg.offline.algos}
    print_policy_truth(sim, policies, constant_actions=cfg.ope.constant_actions)
    print()
    print_ope_summary(
        sim, paths["ope"], {algo: paths[stage_name(algo)] for algo in cfg.offline.algos}
    )
    print()
    if cfg.align.enabled:
        print_align_summary(paths, runtime={s.name: s.runtime for s in record.stages})
        print()
    summary = json.loads((paths["gate"] / "decision.json").read_text())
    print_gate_summary(summary, paths["gate"])
    print(f"run record: {runner.store.runs_dir / (record.run_id + '.json')}")
    print(f"run report: {write_run_report(runner.store, record.run_id)}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the ``rlpipe`` parser."""
    p = add_command(
        sub,
        "run",
        "run pipeline stages, skipping those whose artifact exists",
        "Run the stage DAG (or the named stages and what they depend on). Each stage's "
        "artifact directory is named by its fingerprint; existing artifacts are reused. "
        "A stage that another run on the same root is building is waited for, then reused. "
        "A run record is written to <root>/runs/.",
    )
    config_opt(p)
    p.add_argument("stages", nargs="*", metavar="STAGE", help="stages to run (default: all)")
    p.add_argument("--root", default=None, help="artifact store root (default: [run].root)")
    p.add_argument("--force", action="store_true", help="re-run stages even if artifacts exist")
    p.add_argument(
        "--no-wait",
        action="store_true",
        help="fail (exit 1) naming the other run instead of waiting when another run on this "
        "root is building a stage's artifact",
    )
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="print what would run and why (the config keys, inputs, seed or code version that "
        "changed since the stage's artifact of the last run); run nothing",
    )
    chosen = p.add_mutually_exclusive_group()
    chosen.add_argument(
        "--only",
        metavar="STAGE",
        default=None,
        help="run only STAGE, on the published artifacts of its inputs (nothing upstream runs)",
    )
    chosen.add_argument(
        "--from",
        dest="start",
        metavar="STAGE",
        default=None,
        help="re-run STAGE and every stage downstream of it, replacing their artifacts, on the "
        "published artifacts upstream",
    )
    p.set_defaults(func=cmd_run)

    p = add_command(
        sub,
        "demo",
        "run the whole product on the simulated coding assistant and print a summary",
        "Simulate a coding-assistant log directory, ingest it, train the [offline].algos "
        "policies (BC, CQL, IQL) and estimate them off-policy; build a tiny language model, "
        "fine-tune it (SFT), train a Bradley–Terry reward model and DPO on the simulated "
        "preferences and evaluate them on held-out prompts; gate every candidate against its "
        "baseline; print each estimate next to the simulator's exact truth.",
    )
    config_opt(p)
    p.add_argument("--root", default="demo-out", help="artifact store root (default: demo-out)")
    p.add_argument("--sessions", type=int, default=None, help="number of simulated sessions")
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help=f"offline-RL gradient steps per algorithm (default: {DEMO_STEPS}, or "
        "[offline.loop].steps of --config)",
    )
    p.set_defaults(func=cmd_demo)
