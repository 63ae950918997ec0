"""``rlpipe loop``: the production cycle on the simulator, round after round."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from evals.names import one_line
from pipeline.cli.common import EXIT_FAILED, add_command, config_opt, load
from pipeline.cli.run import use_demo_key_if_unset
from pipeline.runner import StageFailed

LOOP_STEPS = 2000  # the demo's offline steps: a round costs what the demo's offline half does


def _rounds(rounds: list[int]) -> str:
    return f"round {rounds[0]}" if len(rounds) == 1 else f"rounds {rounds[0]}–{rounds[-1]}"


def print_round(record: dict[str, Any], file=None) -> None:
    """One round: what served, the logs, each candidate's verdict beside its exact truth, and
    what serves next."""
    w = (file or sys.stdout).write
    d, logs = record["deployed"], record["logs"]
    explore = f", exploration {logs['exploration']:g}" if logs["exploration"] is not None else ""
    w(
        f"round {record['round']}: deployed {one_line(d['name'])} (since round "
        f"{d['since_round']}; exact true value {d['true_value_served']:+.4f} as served{explore}); "
        f"learns from {_rounds(logs['rounds'])}: {logs['sessions']} sessions, "
        f"{logs['staleness']:.0%} of steps by other checkpoints\n"
    )
    for name, c in record["candidates"].items():
        true = c["true_value_served"]
        truth = (
            f"true Δ {c['true_gain']:+.4f} as judged, {c['true_gain_served']:+.4f} as served "
            f"(value {true:+.4f}): {c['truth']}"
            if true is not None
            else "no exact truth"
        )
        w(f"  {one_line(name):<16} {c['verdict'].upper():<13} {truth}\n")
        if c["verdict"] != "ship":
            for reason in c["reasons"][:2]:
                w(f"      {one_line(reason)}\n")
    nxt = record["shipped"]
    w(f"  → {'deploy ' + one_line(nxt) if nxt else 'keep ' + one_line(d['name'])}  "
      f"({record['runtime_s']:.0f} s)\n")  # fmt: skip


def cmd_loop(args: argparse.Namespace) -> int:
    from pipeline.loop import REPORT_FILE, ROUNDS_FILE, run_loop

    overrides: dict[str, Any] = {}
    if args.root is not None:
        overrides["run.root"] = args.root
    if args.sessions is not None:
        overrides["simulate.sessions"] = args.sessions
    if args.config is None or args.steps is not None:
        overrides["offline.loop.steps"] = args.steps or LOOP_STEPS
    if args.rounds is not None:
        overrides["loop.rounds"] = args.rounds
    cfg = load(args, overrides)
    use_demo_key_if_unset(cfg, "loop")
    try:
        records, directory = run_loop(
            cfg, cfg.run.root, cfg.loop.rounds, debug=args.debug, on_round=print_round
        )
    except StageFailed as exc:
        print(f"rlpipe loop: {exc}", file=sys.stderr)
        return EXIT_FAILED
    print(f"loop record: {directory / ROUNDS_FILE}")
    print(f"loop report: {directory / REPORT_FILE}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the ``rlpipe`` parser."""
    p = add_command(
        sub,
        "loop",
        "run the production loop on the simulator: serve, collect, train, gate, redeploy",
        "Run [loop].rounds rounds of the production cycle on the simulated coding assistant. "
        "Round k logs [simulate].sessions sessions served by the deployed checkpoint (round 0: "
        "the simulator's logging checkpoints; later: the policy the last SHIP published, with "
        "[simulate].exploration random actions), ingests them, trains the [offline].algos "
        "policies, estimates them off-policy and gates them against the deployed checkpoint; "
        "the SHIP with the surest value gain (largest lower bound) serves the next round. Each "
        "round is ordinary stage artifacts on the store, so a re-run or a killed loop resumes "
        "where it stopped. Prints every round's decisions beside the exact truth and writes "
        "<root>/loop/<id>/rounds.json and report.html.",
    )
    config_opt(p)
    p.add_argument("--root", default=None, help="artifact store root (default: [run].root)")
    p.add_argument("--rounds", type=int, default=None, help="rounds (default: [loop].rounds)")
    p.add_argument("--sessions", type=int, default=None, help="sessions logged per round")
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help=f"offline-RL gradient steps per algorithm (default: {LOOP_STEPS}, or "
        "[offline.loop].steps of --config)",
    )
    p.set_defaults(func=cmd_loop)
