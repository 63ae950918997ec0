"""``rlpipe ope``: off-policy estimates, and the summaries that print them beside the
simulator's truth."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from evals.names import file_slug, one_line
from evals.records import read_records
from pipeline.cli.common import (
    EXIT_FAILED,
    DirectArtifact,
    add_command,
    config_opt,
    ingest_artifact,
    load,
    run_one_stage,
    write_atomically,
)
from pipeline.config import ConfigError

DEMO_ESTIMATORS = ("dm", "wis", "dr", "wdr", "dr_tuned", "mdr")


def cmd_ope(args: argparse.Namespace) -> int:
    from pipeline.stages.ope import run_ope

    cfg = load(args)
    if args.data is None:
        path = run_one_stage(cfg, args, "ope")
        if path is None:
            return EXIT_FAILED
        print((path / "report.md").read_text())
        return 0
    transitions, manifest = ingest_artifact(args.data)
    if args.out is None or not args.policy:
        raise ConfigError("ope: --data needs --out DIR and at least one --policy CHECKPOINT")
    policies = {}
    for spec in args.policy:
        name, _, path = spec.rpartition("=") if "=" in spec else ("", "", spec)
        path = Path(path)
        if not (path / "config.json").is_file():
            raise ConfigError(f"--policy {spec}: {path} is not a policy checkpoint directory")
        policies[name or path.name] = (path, str(path.resolve()))
    behaviour = Path(args.behaviour) if args.behaviour else None
    inputs = {"data": Path(args.data)}
    inputs.update({f"policy/{file_slug(n)}": p for n, (p, _) in policies.items()})
    if behaviour is not None:
        inputs["behaviour"] = behaviour
    write_atomically(
        Path(args.out),
        args.force,
        lambda tmp: run_ope(
            transitions,
            manifest["action_space"],
            policies,
            cfg.ope,
            tmp,
            behaviour,
            manifest.get("reward_spec"),
        ),
        artifact=DirectArtifact("ope", cfg.ope, inputs, cfg.run.seed),
    )
    print((Path(args.out) / "report.md").read_text())
    return 0


def constant_policy_of(world, action: int):
    """The policy taking ``action`` in every state of ``world`` (an ``always:<a>`` target)."""
    import numpy as np

    from models.offline.data import ActionSpace
    from models.offline.policy import constant_policy
    from models.offline.replay import ObsNormaliser
    from pipeline.simulate.world import N_ACTIONS, OBS_DIM

    identity = ObsNormaliser(np.zeros(OBS_DIM, np.float32), np.ones(OBS_DIM, np.float32))
    space = ActionSpace.from_dict({"kind": "discrete", "n": N_ACTIONS})
    return constant_policy(action, space, identity)


def constant_truth(world, target: str) -> float:
    """The exact true value of an ``always:<a>`` target (the ope stage's negative control)."""
    return world.true_value(constant_policy_of(world, int(target.split(":", 1)[1])))


def print_policy_truth(
    sim: dict[str, Any], policies: dict[str, Path], file=None, constant_actions=()
) -> None:
    """Exact true value of each trained policy (and each ``always:<a>`` negative control) next
    to the logged checkpoints and the optimum.

    The demo's simulator knows its hidden model, so each policy is valued by backward induction
    (``world.true_value``), not estimated: this is the yardstick the OPE stage is judged by.
    """
    from models.offline.policy import OfflinePolicy
    from pipeline.reward import reward_from_components
    from pipeline.simulate.generate import world_from_manifest
    from pipeline.simulate.world import ACTIONS

    w = (file or sys.stdout).write
    truth = sim["truth"]
    world = world_from_manifest(sim)
    w(f"policies (exact true value, discount {truth['gamma']}):\n")
    for name, value in truth["checkpoints"].items():
        w(f"  logged {name:<16} {value:+.4f}\n")
    w(f"  behaviour mixture       {truth['behaviour_mixture']:+.4f}\n")
    best_logged = max(truth["checkpoints"].values())
    learned = {f"learned {a}": OfflinePolicy.from_pretrained(p) for a, p in policies.items()}
    controls = {f"always {ACTIONS[a]}": constant_policy_of(world, a) for a in constant_actions}
    current = world.checkpoints[-1]
    shown = {current.name: current, **learned, **controls}
    parts = dict(zip(shown, world.true_component_values(list(shown.values())), strict=True))
    value = {name: float(reward_from_components(world.reward_spec, parts[name])) for name in shown}
    for label, path in zip(learned, policies.values(), strict=True):
        gain = value[label] - best_logged
        w(f"  {label:<23} {value[label]:+.4f}  ({gain:+.4f} vs best logged)  {path}\n")
    for label in controls:
        gain = value[label] - best_logged
        w(f"  {label:<23} {value[label]:+.4f}  ({gain:+.4f} vs best logged; a control)\n")
    w(
        f"  optimum                 {truth['optimal']:+.4f} "
        f"({truth['optimal_ignoring_hidden_effects']:+.4f} from observable features)\n"
    )
    print_component_truth(parts, current.name, w)


def print_component_truth(parts: dict[str, dict[str, float]], baseline: str, w) -> None:
    """Exact expected discounted sum of every reward component per session (the guardrails'
    truth, ``world.true_component_values``) of ``baseline`` (the latest logged checkpoint, the
    gate's baseline) and of each other policy with its relative change, so that a gate
    decision can be read against what is true."""
    from pipeline.reward import HIGHER_IS_BETTER

    base = parts[baseline]
    components = [c for c in base if c != "shown"]
    w(
        f"reward components (exact expected discounted sum per session, change vs {baseline}, "
        "the latest logged checkpoint; ↑ more is better, ↓ less):\n"
    )
    heads = [
        c.removesuffix("_followup") + (" ↑" if HIGHER_IS_BETTER[c] else " ↓") for c in components
    ]
    w(f"  {'':<23}" + "".join(f"{h:>18}" for h in heads) + "\n")
    for name, row in parts.items():
        cells = []
        for c in components:
            change = row[c] / base[c] - 1.0 if base[c] else 0.0
            cells.append(f"{row[c]:.4f}" + ("" if name == baseline else f" {change:+.0%}"))
        w(f"  {one_line(name):<23}" + "".join(f"{cell:>18}" for cell in cells) + "\n")


def print_ope_summary(
    sim: dict[str, Any], ope_dir: Path, policies: dict[str, Path], file=None
) -> None:
    """DM/FQE, WIS, DR, WDR, DR-TUNED and MDR with intervals per target, next to the simulator's
    true value."""
    from models.offline.policy import OfflinePolicy
    from pipeline.simulate.generate import world_from_manifest

    w = (file or sys.stdout).write
    full_report = json.loads((ope_dir / "ope_report.json").read_text())
    report = full_report["targets"]
    world = world_from_manifest(sim)
    truth = sim["truth"]
    first = read_records(ope_dir / "metrics.json")[0]
    interval = first.method.split("+", 1)[1].removeprefix("bootstrap_")
    w(
        f"off-policy estimates ({first.level:.0%} bootstrap {interval} intervals, held-out "
        "episodes) vs exact true value:\n"
    )
    w(f"  {'target':<20} {'true':>8}" + "".join(f"{m.upper():>27}" for m in DEMO_ESTIMATORS))
    w("\n")
    for target, r in report.items():
        if target.startswith("current:"):
            true = truth["checkpoints"][target.split(":", 1)[1]]
        elif target.startswith("always:"):
            true = constant_truth(world, target)
        else:
            true = world.true_value(OfflinePolicy.from_pretrained(policies[target]))
        cells = []
        for m in DEMO_ESTIMATORS:
            e = r["estimates"][m]
            mark = "" if e["reliable"] else "*"
            cells.append(f"{e['value']:+.3f} [{e['ci_low']:+.3f},{e['ci_high']:+.3f}]{mark}")
        w(f"  {one_line(target):<20} {true:>+8.3f}" + "".join(f"{c:>27}" for c in cells) + "\n")
        for warning in r["warnings"]:
            w(f"      warning: {warning}\n")
    w("  * reliable = false: the estimator's own diagnostics break its interval (see the record)\n")
    unmeasured = full_report.get("unmeasured_components")
    if unmeasured:
        names = ", ".join(one_line(str(n)) for n in unmeasured)
        w(f"  not measured (one value at every logged step, so no record): {names}\n")
    w(f"  report: {ope_dir / 'report.md'}\n")


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the ``rlpipe`` parser."""
    p = add_command(
        sub,
        "ope",
        "estimate policies' values off-policy (FQE, IS, WIS, PDIS, DR, WDR, MDR) with intervals",
        "Estimate the value of one or more target policies from logged transitions: DM, IS, "
        "WIS, PDIS, WPDIS, DR, WDR, tuned DR and marginalised DR (MDR) run on the held-out "
        "episodes (validation and test splits), each with a bootstrap interval "
        "([ope].interval, .level, .resamples), with FQE and MDR's state-ratio model "
        "cross-fitted over [ope].folds folds of them (each fold's models fitted on the train "
        "split and the other folds), plus the current logging checkpoint (cloned by BC from "
        "its own steps). Writes metrics.json (metric records), per_unit/*.parquet "
        "(per-episode values), ope_report.json (diagnostics: ESS, weights, support violation, "
        "FQE TD error, state ratios, cut-off sessions, warnings), report.md and its plots/. "
        "With --data/--policy/--out it evaluates those checkpoints on that ingest artifact; "
        "without, it runs the pipeline stage ope.",
    )
    config_opt(p)
    p.add_argument("--data", metavar="ARTIFACT", help="an ingest artifact directory")
    p.add_argument(
        "--policy",
        action="append",
        metavar="[NAME=]DIR",
        help="a policy checkpoint directory (repeatable)",
    )
    p.add_argument(
        "--behaviour",
        metavar="DIR",
        help="BC checkpoint used as behaviour model when propensities were not logged",
    )
    p.add_argument("--out", "-o", metavar="DIR", help="output directory (with --data)")
    p.add_argument("--root", default=None, help="artifact store root (default: [run].root)")
    p.add_argument("--force", action="store_true", help="re-run / overwrite existing output")
    p.set_defaults(func=cmd_ope)
