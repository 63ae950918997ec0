"""``rlpipe gate``: may a candidate replace the baseline? Exit 0 ship, 1 block, 2 inconclusive."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from evals.names import one_line
from pipeline.cli.common import (
    EXIT_FAILED,
    add_command,
    config_opt,
    load,
    run_one_stage,
    write_atomically,
)


def print_gate_summary(summary: dict[str, Any], out: Path, file=None) -> None:
    """One block per candidate: the verdict, why, and where the scorecard is; names from the
    logs on one line each (:func:`one_line`)."""
    w = (file or sys.stdout).write
    baseline = one_line(summary["baseline"])
    w(f"gate decisions (policy {summary['policy']}, baseline {baseline}):\n")
    for candidate, result in summary["candidates"].items():
        against = ""
        if result.get("baseline", summary["baseline"]) != summary["baseline"]:
            against = f" vs {one_line(result['baseline'])} [{result['policy']}]"
        verdict = result["verdict"].upper()
        w(f"  {one_line(candidate):<16} {verdict:<13} (exit {result['exit_code']}){against}\n")
        for reason in result["reasons"]:
            w(f"      {one_line(reason)}\n")
        w(f"      scorecard: {out / result['scorecard']}\n")


def check_gate_paths(args: argparse.Namespace) -> None:
    """Usage errors a path shows, found before the statistics are imported: a --records
    directory without metric records, a --policy file that does not exist."""
    from pipeline.errors import UsageError

    for directory in args.records or ():
        if not (Path(directory) / "metrics.json").is_file():
            raise UsageError(f"{directory}: no metrics.json of metric records (--records)")
    if args.policy is not None and not Path(args.policy).is_file():
        raise UsageError(f"{args.policy}: gate policy file not found (--policy)")


def cmd_gate(args: argparse.Namespace) -> int:
    check_gate_paths(args)
    from pipeline.stages.gate import (
        RecordIndex,
        combined_exit_code,
        default_candidates,
        load_gate_policy,
        resolve_baseline,
        run_gate,
    )

    if args.records:
        load_gate_policy(args.policy)
        dirs = [Path(d) for d in args.records]
        index = RecordIndex(dirs)
        baseline = resolve_baseline(args.baseline, index.targets)
        candidates = args.candidate or default_candidates(index.targets, baseline)
        inputs = {}
        for d in dirs:
            manifest = d / "manifest.json"
            fingerprint = (
                json.loads(manifest.read_text()).get("fingerprint") if manifest.is_file() else None
            )
            inputs[d.name] = fingerprint or "unknown"
        out = Path(args.out)
        summary = write_atomically(
            out,
            args.force,
            lambda tmp: run_gate(
                dirs, inputs, candidates, baseline, args.policy, tmp, not args.no_junit
            ),
        )
    else:
        overrides: dict[str, Any] = {}
        if args.policy is not None:
            overrides["gate.policy"] = str(Path(args.policy).resolve())
        if args.baseline != "current":
            overrides["gate.baseline"] = args.baseline
        if args.candidate:
            overrides["gate.candidates"] = list(args.candidate)
        if args.no_junit:
            overrides["gate.junit"] = False
        cfg = load(args, overrides)
        load_gate_policy(cfg.gate.policy)
        out = run_one_stage(cfg, args, "gate")
        if out is None:
            return EXIT_FAILED
        summary = json.loads((out / "decision.json").read_text())
    print_gate_summary(summary, out)
    return combined_exit_code(r["verdict"] for r in summary["candidates"].values())


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the ``rlpipe`` parser."""
    p = add_command(
        sub,
        "gate",
        "decide whether candidates may replace the baseline (exit 0 ship, 1 block, 2 inconclusive)",
        "Apply a gate policy (TOML: success, guardrail, floor and drift checks with margins, "
        "levels, slices and severities) to the metric records of a candidate and a baseline, "
        "on intervals of their paired per-unit differences. Writes decisions/<name>.json, "
        "scorecards/<name>.html (self-contained) and junit/<name>.xml per candidate (<name>: "
        "the candidate's name if plain lower-case ASCII, else a slug of it and a hash), and "
        "decision.json with every verdict and those paths. "
        "With --records DIR... it decides on those artifacts' metrics.json into --out; "
        "without, it runs the pipeline stage gate on the ope stage's records. Exit code: 0 "
        "when every candidate ships, 1 when any is blocked, 2 when any is inconclusive (a "
        "required metric missing, too few units, an interval too wide to decide) or on a "
        "usage or policy error (nothing is written then).",
    )
    config_opt(p)
    p.add_argument(
        "--candidate",
        action="append",
        metavar="NAME",
        help="candidate target (repeatable; default: every trained policy except BC)",
    )
    p.add_argument(
        "--baseline",
        default="current",
        metavar="NAME",
        help="baseline target (default: 'current', the current logging checkpoint)",
    )
    p.add_argument(
        "--policy",
        metavar="TOML",
        default=None,
        help="gate policy file (default: [gate].policy, else pipeline/gates/assistant.toml)",
    )
    p.add_argument(
        "--records",
        nargs="+",
        metavar="DIR",
        help="artifact directories holding metrics.json (and the per-unit samples)",
    )
    p.add_argument("--out", "-o", default="gate-out", help="output directory with --records")
    p.add_argument("--no-junit", action="store_true", help="do not write JUnit XML")
    p.add_argument("--root", default=None, help="artifact store root (default: [run].root)")
    p.add_argument("--force", action="store_true", help="re-run / overwrite existing output")
    p.set_defaults(func=cmd_gate)
