"""The ``rlpipe`` command line: run stages, simulate logs, inspect artifacts."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import traceback
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel

from pipeline.artifacts import ArtifactStore
from pipeline.config import (
    ConfigError,
    PipelineConfig,
    SimulateConfig,
    default_config_toml,
    load_config,
)
from pipeline.errors import ExpectedError
from pipeline.runner import Runner
from pipeline.schemas import RECORD_KINDS

EXIT_CONFIG = 2
EXIT_FAILED = 1
EXIT_INTERRUPTED = 130


def _option_name(prefix: str, field: str) -> str:
    return "--" + (prefix + field).replace("_", "-")


def _add_model_options(
    parser: argparse.ArgumentParser, model: type[BaseModel], dest_prefix: str, opt_prefix: str = ""
) -> None:
    """One option per field of ``model`` (nested sections get ``--<section>-<field>``)."""
    for name, field in model.model_fields.items():
        ann = field.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            _add_model_options(parser, ann, f"{dest_prefix}{name}.", f"{opt_prefix}{name}_")
            continue
        dest = f"{dest_prefix}{name}"
        help_ = f"{field.description} (default: {field.default!r})"
        flag = _option_name(opt_prefix, name)
        if ann is bool:
            parser.add_argument(
                flag, dest=dest, action=argparse.BooleanOptionalAction, default=None, help=help_
            )
        elif typing.get_origin(ann) is Literal:
            choices = typing.get_args(ann)
            parser.add_argument(flag, dest=dest, choices=choices, default=None, help=help_)
        else:
            parser.add_argument(
                flag, dest=dest, type=ann, default=None, metavar=name.upper(), help=help_
            )


def _overrides(args: argparse.Namespace, prefix: str) -> dict[str, Any]:
    return {k: v for k, v in vars(args).items() if k.startswith(prefix) and v is not None}


def _load(args: argparse.Namespace, overrides: dict[str, Any] | None = None) -> PipelineConfig:
    return load_config(getattr(args, "config", None), overrides)


def _write_atomically(out: Path, overwrite: bool, write) -> Any:
    """Run ``write(tmp_dir)`` then rename the directory to ``out``; nothing partial is left."""
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise ConfigError(f"{out}: exists and is not empty (pass --overwrite to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        result = write(tmp)
        if out.exists():
            shutil.rmtree(out)
        os.rename(tmp, out)
        return result
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def print_simulation_summary(sim: dict[str, Any], log_dir: Path, file=None) -> None:
    """Human summary of a simulated log directory: files, counts, slices, true values."""
    w = (file or sys.stdout).write
    counts, truth = sim["counts"], sim["truth"]
    total_bytes = sum(f["bytes"] for f in sim["files"])
    w(f"logs: {log_dir}  ({len(sim['files'])} files, {total_bytes / 1e6:.1f} MB)\n")
    for f in sim["files"]:
        per = ", ".join(f"{k}={f['counts'][k]}" for k in RECORD_KINDS if k in f["counts"])
        w(f"  {f['path']:<40} {f['bytes'] / 1e6:8.2f} MB  {per}\n")
    w("records per topic:\n")
    for topic in RECORD_KINDS:
        w(f"  {topic:<22} {counts['by_topic_written'][topic]:>10}\n")
    ep = counts["episodes"]
    w(
        f"sessions: {ep['sessions']} ({ep['terminated']} terminated, {ep['truncated']} truncated), "
        f"steps: {ep['steps']}, mean length {ep['mean_length']:.2f}\n"
    )
    w(f"per checkpoint (true value, discount {truth['gamma']}):\n")
    for name, c in counts["by_checkpoint"].items():
        w(
            f"  {name:<12} sessions={c['sessions']:>8} steps={c['steps']:>9} "
            f"shown={c['shown'] / max(c['steps'], 1):6.1%}  "
            f"true value={truth['checkpoints'][name]:+.4f}\n"
        )
    w(f"  behaviour mixture true value {truth['behaviour_mixture']:+.4f}; ")
    w(f"optimal {truth['optimal']:+.4f} ({truth['optimal_ignoring_hidden_effects']:+.4f} ")
    w(f"without per-user hidden effects); always silent {truth['always_silent']:+.4f}\n")
    w("sessions per slice:\n")
    for key, values in counts["sessions_by_slice"].items():
        w(f"  {key:<10} " + ", ".join(f"{k}={v}" for k, v in values.items()) + "\n")
    if sim["fault_counts"]:
        w(
            "injected faults: "
            + ", ".join(f"{k}={v}" for k, v in sim["fault_counts"].items())
            + "\n"
        )


def cmd_simulate(args: argparse.Namespace) -> int:
    from pipeline.simulate.generate import simulate_logs

    overrides = {f"simulate.{k[4:]}": v for k, v in _overrides(args, "sim.").items()}
    cfg = _load(args, overrides)
    out = Path(args.out)

    def write(tmp: Path) -> dict[str, Any]:
        return simulate_logs(tmp, cfg.simulate, cfg.reward, progress=_progress(args))

    sim = _write_atomically(out, args.overwrite, write)
    print_simulation_summary(sim, out)
    return 0


def _progress(args: argparse.Namespace):
    if getattr(args, "quiet", False):
        return None
    return lambda msg: print(f"[simulate] {msg}", file=sys.stderr, flush=True)


def _runner(cfg: PipelineConfig, root: str | None, debug: bool = False) -> Runner:
    """A runner over every stage; with ``debug`` it logs the traceback of any failure."""
    from pipeline.stages import build_stages

    store = ArtifactStore(root or cfg.run.root)
    return Runner(store, build_stages(cfg), cfg, seed=cfg.run.seed, debug=debug)


def print_ingest_summary(manifest: dict[str, Any], path: Path, file=None, rows: int = 0) -> None:
    """Human summary of an ingest artifact: sources, accounting, quarantine, episodes, splits."""
    w = (file or sys.stdout).write
    w(f"ingest artifact: {path}\n")
    w("sources:\n")
    for src in manifest["sources"]:
        w(f"  {src['source']:<44} {src['status']:<10} {src['bytes'] / 1e6:8.2f} MB\n")
        for issue in src["issues"]:
            w(f"      {issue['code']}: {issue['message']}\n")
    w("records (read = written + quarantined + duplicates + late):\n")
    for kind, t in manifest["totals"].items():
        w(
            f"  {kind:<22} read={t.get('read', 0):>9} written={t.get('written', 0):>9} "
            f"quarantined={t.get('quarantined', 0):>7} duplicates={t.get('duplicates', 0):>6} "
            f"late={t.get('late', 0):>6}\n"
        )
    loss = manifest.get("loss")
    if loss is not None:
        w(
            f"unreadable input: {loss['bytes_lost']} of {loss['bytes']} bytes "
            f"({loss['fraction']:.2%}, limit {loss['max_fraction']:.2%}) in {loss['regions']} "
            f"damaged region(s), {loss['messages_lost_known']} messages known lost\n"
        )
    q = manifest["quarantine"]
    w(f"quarantine: {q['records']} records ({q['fraction']:.2%}), {q['rows']} rows\n")
    for reason, n in q["by_reason"].items():
        w(f"  {reason:<48} {n:>8}\n")
    ep = manifest["episodes"]
    w(
        f"episodes: {ep.get('episodes', 0)} ({ep.get('terminated_episodes', 0)} terminated, "
        f"{ep.get('truncated_episodes', 0)} truncated), gaps {ep.get('gaps', 0)}, "
        f"repeated steps {ep.get('repeated_steps', 0)}\n"
    )
    w("splits: " + ", ".join(f"{k}={v}" for k, v in manifest["splits"].items()) + "\n")
    w("reward by checkpoint:\n")
    for name, st in manifest["reward_stats"].get("checkpoint", {}).items():
        acc = st["accept_rate"]
        w(
            f"  {name:<12} steps={st['steps']:>9} mean reward={st['reward_mean']:+.4f} "
            f"shown={st['shown_rate']:.1%} accepted={acc:.1%}\n"
            if acc is not None
            else f"  {name:<12} steps={st['steps']:>9} mean reward={st['reward_mean']:+.4f}\n"
        )
    priv = manifest["privacy"]
    w(
        f"privacy: anonymised={priv['anonymised']} scrubbed="
        + (", ".join(f"{k}={v}" for k, v in priv["scrubbed"].items()) or "none")
        + "\n"
    )
    for warning in manifest.get("warnings", ()):
        w(f"warning: {warning}\n")
    if rows:
        from datasets import load_from_disk

        for name in ("transitions", "preferences", "prompts"):
            ds = load_from_disk(str(path / name))["train"]
            w(f"{name} (train, {ds.num_rows} rows), first {min(rows, ds.num_rows)}:\n")
            for row in ds.select(range(min(rows, ds.num_rows))):
                w("  " + _short(row) + "\n")


def _short(row: dict[str, Any], width: int = 160) -> str:
    parts = []
    for key, value in row.items():
        if isinstance(value, list) and len(value) > 4:
            value = [round(v, 3) if isinstance(v, float) else v for v in value[:4]] + ["…"]
        elif isinstance(value, float):
            value = round(value, 4)
        elif isinstance(value, str) and len(value) > 30:
            value = value[:27] + "…"
        parts.append(f"{key}={value}")
    text = " ".join(parts)
    return text if len(text) <= width else text[: width - 1] + "…"


def cmd_ingest(args: argparse.Namespace) -> int:
    overrides: dict[str, Any] = {}
    if args.sources:
        overrides["ingest.sources"] = list(args.sources)
    for name in ("workers", "batch_size"):
        value = getattr(args, name)
        if value is not None:
            overrides[f"ingest.{name}"] = value
    cfg = _load(args, overrides)
    if not cfg.ingest.sources:
        raise ConfigError(
            "ingest: no sources: give log files/directories/globs or [ingest].sources"
        )
    runner = _runner(cfg, args.root, args.debug)
    record = runner.run(["ingest"], force=args.force)
    if not record.ok:
        failed = next(s for s in record.stages if s.status == "failed")
        where = "" if failed.name == "ingest" else f"stage {failed.name} failed: "
        print(f"rlpipe ingest: {where}{failed.error}", file=sys.stderr)
        return EXIT_FAILED
    path = Path(next(s for s in record.stages if s.name == "ingest").path)
    with open(path / "manifest.json", encoding="utf-8") as fh:
        print_ingest_summary(json.load(fh), path)
    return 0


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
        for r in json.loads(records.read_text()):
            w(f"  {r['split']} {r['name']} [{r['method']}]: {r['value']:.4f} (n={r['n']})\n")


def _run_one_stage(cfg: PipelineConfig, args: argparse.Namespace, name: str) -> Path | None:
    """Run stage ``name`` (and what it needs); its artifact path, or None after printing why."""
    record = _runner(cfg, args.root, args.debug).run([name], force=args.force)
    if not record.ok:
        failed = next(s for s in record.stages if s.status == "failed")
        print(f"rlpipe {args.command}: stage {failed.name} failed: {failed.error}", file=sys.stderr)
        return None
    return Path(next(s for s in record.stages if s.name == name).path)


def _ingest_artifact(path: str) -> tuple[Path, dict[str, Any]]:
    """An ingest artifact's transitions directory and manifest; a ConfigError if it is not one."""
    data = Path(path)
    if not (data / "manifest.json").is_file() or not (data / "transitions").is_dir():
        raise ConfigError(f"{data}: not an ingest artifact (needs manifest.json and transitions/)")
    return data / "transitions", json.loads((data / "manifest.json").read_text())


def cmd_train(args: argparse.Namespace) -> int:
    from pipeline.stages.offline import stage_name, train_offline

    overrides: dict[str, Any] = {}
    for name in ("steps", "seed"):
        if getattr(args, name) is not None:
            overrides[f"offline.loop.{name}"] = getattr(args, name)
    cfg = _load(args, overrides)
    algo = args.algo
    if args.data is None:
        path = _run_one_stage(cfg, args, stage_name(algo))
        if path is None:
            return EXIT_FAILED
        manifest = json.loads((path / "manifest.json").read_text())
        print_training_summary(algo, manifest, path)
        return 0
    transitions, ingest_manifest = _ingest_artifact(args.data)
    if args.out is None:
        raise ConfigError("train: --out DIR is required with --data")
    out = Path(args.out)
    resume = out.with_name(out.name + ".resume")
    summary = _write_atomically(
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
    )
    shutil.rmtree(resume, ignore_errors=True)
    print_training_summary(algo, summary, out)
    return 0


def cmd_ope(args: argparse.Namespace) -> int:
    from pipeline.stages.ope import run_ope

    cfg = _load(args)
    if args.data is None:
        path = _run_one_stage(cfg, args, "ope")
        if path is None:
            return EXIT_FAILED
        print((path / "report.md").read_text())
        return 0
    transitions, manifest = _ingest_artifact(args.data)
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
    _write_atomically(
        Path(args.out),
        args.force,
        lambda tmp: run_ope(
            transitions, manifest["action_space"], policies, cfg.ope, tmp, behaviour
        ),
    )
    print((Path(args.out) / "report.md").read_text())
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    cfg = _load(args)
    runner = _runner(cfg, args.root, args.debug)
    if args.dry_run:
        for stage, fp, exists in runner.plan(args.stages or None):
            state = "exists, would skip" if exists else "would run"
            print(f"{stage.name:<12} {fp}  {state}")
        return 0
    record = runner.run(args.stages or None, force=args.force)
    return 0 if record.ok else EXIT_FAILED


DEMO_KEY = "rlpipe-demo-key-not-for-production"


def print_policy_truth(sim: dict[str, Any], policies: dict[str, Path], file=None) -> None:
    """Exact true value of each trained policy next to the logged checkpoints and the optimum.

    The demo's simulator knows its hidden model, so each policy is valued by backward induction
    (``world.true_value``), not estimated: this is the yardstick the OPE stage is judged by.
    """
    from models.offline.policy import OfflinePolicy
    from pipeline.simulate.generate import world_from_manifest

    w = (file or sys.stdout).write
    truth = sim["truth"]
    world = world_from_manifest(sim)
    w(f"policies (exact true value, discount {truth['gamma']}):\n")
    for name, value in truth["checkpoints"].items():
        w(f"  logged {name:<16} {value:+.4f}\n")
    w(f"  behaviour mixture       {truth['behaviour_mixture']:+.4f}\n")
    best_logged = max(truth["checkpoints"].values())
    for algo, path in policies.items():
        value = world.true_value(OfflinePolicy.from_pretrained(path))
        gain = value - best_logged
        w(f"  learned {algo:<15} {value:+.4f}  ({gain:+.4f} vs best logged)  {path}\n")
    w(
        f"  optimum                 {truth['optimal']:+.4f} "
        f"({truth['optimal_ignoring_hidden_effects']:+.4f} from observable features)\n"
    )


def print_ope_summary(
    sim: dict[str, Any], ope_dir: Path, policies: dict[str, Path], file=None
) -> None:
    """DM/FQE, WIS, DR, WDR, DR-TUNED and MDR with intervals per target, next to the simulator's
    true value."""
    from models.offline.policy import OfflinePolicy
    from pipeline.simulate.generate import world_from_manifest

    w = (file or sys.stdout).write
    report = json.loads((ope_dir / "ope_report.json").read_text())["targets"]
    world = world_from_manifest(sim)
    truth = sim["truth"]
    first = json.loads((ope_dir / "metrics.json").read_text())[0]
    interval = first["method"].split("+", 1)[1].removeprefix("bootstrap_")
    w(
        f"off-policy estimates ({first['level']:.0%} bootstrap {interval} intervals, held-out "
        "episodes) vs exact true value:\n"
    )
    w(f"  {'target':<20} {'true':>8}" + "".join(f"{m.upper():>27}" for m in DEMO_ESTIMATORS))
    w("\n")
    for target, r in report.items():
        if target.startswith("current:"):
            true = truth["checkpoints"][target.split(":", 1)[1]]
        else:
            true = world.true_value(OfflinePolicy.from_pretrained(policies[target]))
        cells = []
        for m in DEMO_ESTIMATORS:
            e = r["estimates"][m]
            mark = "" if e["reliable"] else "*"
            cells.append(f"{e['value']:+.3f} [{e['ci_low']:+.3f},{e['ci_high']:+.3f}]{mark}")
        w(f"  {target:<20} {true:>+8.3f}" + "".join(f"{c:>27}" for c in cells) + "\n")
        for warning in r["warnings"]:
            w(f"      warning: {warning}\n")
    w("  * reliable = false: the estimator's own diagnostics break its interval (see the record)\n")
    w(f"  report: {ope_dir / 'report.md'}\n")


DEMO_STEPS = 2000
DEMO_ESTIMATORS = ("dm", "wis", "dr", "wdr", "dr_tuned", "mdr")


def cmd_demo(args: argparse.Namespace) -> int:
    from pipeline.stages.offline import stage_name

    overrides: dict[str, Any] = {"run.root": args.root}
    if args.sessions is not None:
        overrides["simulate.sessions"] = args.sessions
    if args.config is None or args.steps is not None:
        overrides["offline.loop.steps"] = args.steps or DEMO_STEPS
    cfg = _load(args, overrides)
    env = cfg.ingest.anonymise_key_env
    if cfg.ingest.anonymise and not os.environ.get(env):
        os.environ[env] = DEMO_KEY
        print(f"[demo] {env} is not set: using a fixed demo anonymisation key", file=sys.stderr)
    runner = _runner(cfg, None, args.debug)
    train = [stage_name(algo) for algo in cfg.offline.algos]
    record = runner.run(["simulate", "ingest", *train, "ope"])
    if not record.ok:
        failed = next(s for s in record.stages if s.status == "failed")
        print(f"rlpipe demo: stage {failed.name} failed: {failed.error}", file=sys.stderr)
        return EXIT_FAILED
    paths = {s.name: Path(s.path) for s in record.stages}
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
    print_policy_truth(sim, {algo: paths[stage_name(algo)] for algo in cfg.offline.algos})
    print()
    print_ope_summary(
        sim, paths["ope"], {algo: paths[stage_name(algo)] for algo in cfg.offline.algos}
    )
    print(f"run record: {runner.store.runs_dir / (record.run_id + '.json')}")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    path = Path(args.path)
    if (path / "simulation.json").exists():
        with open(path / "simulation.json", encoding="utf-8") as fh:
            print_simulation_summary(json.load(fh), path)
        return 0
    manifest = path / "manifest.json"
    if not manifest.exists():
        print(
            f"{path}: neither an artifact (manifest.json) nor a log directory (simulation.json)",
            file=sys.stderr,
        )
        return EXIT_CONFIG
    with open(manifest, encoding="utf-8") as fh:
        data = json.load(fh)
    if data.get("stage") == "ingest":
        print_ingest_summary(data, path, rows=args.rows)
    elif str(data.get("stage", "")).startswith("train_"):
        print_training_summary(data["algorithm"], data, path)
    else:
        print(json.dumps(data, indent=2, sort_keys=True))
    return 0


def cmd_config(args: argparse.Namespace) -> int:
    if args.config is None:
        sys.stdout.write(default_config_toml())
        return 0
    cfg = _load(args)
    print(f"{args.config}: valid")
    if args.show:
        print(json.dumps(cfg.model_dump(mode="json"), indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rlpipe",
        description=(
            "Offline-RL and LLM-alignment pipeline: logs -> datasets -> reward models and "
            "policies -> off-policy estimates -> ship/block gates."
        ),
    )
    parser.add_argument(
        "--debug",
        action="store_true",
        help="print the traceback of every failure, expected ones (bad input, missing key) too",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name: str, help_: str, description: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_, description=description)
        return p

    def config_opt(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--config",
            "-c",
            metavar="TOML",
            default=None,
            help="pipeline config file (TOML); `rlpipe config` prints every key with its default",
        )

    p = add(
        "simulate",
        "write simulated coding-assistant logs with hidden ground truth",
        "Simulate user sessions of a coding assistant under several logging checkpoints and "
        "write them as MCAP (zstd/lz4 chunks), JSONL or Parquet, plus simulation.json with "
        "counts, injected faults and the exact value of every logged checkpoint. Options "
        "override the [simulate] section of --config.",
    )
    p.add_argument("--out", "-o", required=True, metavar="DIR", help="output log directory")
    p.add_argument("--overwrite", action="store_true", help="replace DIR if it is not empty")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress messages on stderr")
    config_opt(p)
    group = p.add_argument_group("simulation (the [simulate] config section)")
    _add_model_options(group, SimulateConfig, "sim.")
    p.set_defaults(func=cmd_simulate)

    p = add(
        "run",
        "run pipeline stages, skipping those whose artifact exists",
        "Run the stage DAG (or the named stages and what they depend on). Each stage's "
        "artifact directory is named by its fingerprint; existing artifacts are reused. "
        "A run record is written to <root>/runs/.",
    )
    config_opt(p)
    p.add_argument("stages", nargs="*", metavar="STAGE", help="stages to run (default: all)")
    p.add_argument("--root", default=None, help="artifact store root (default: [run].root)")
    p.add_argument("--force", action="store_true", help="re-run stages even if artifacts exist")
    p.add_argument("--dry-run", action="store_true", help="print the plan and fingerprints only")
    p.set_defaults(func=cmd_run)

    p = add(
        "demo",
        "run the whole product on the simulated coding assistant and print a summary",
        "Simulate a coding-assistant log directory, ingest it, train the [offline].algos "
        "policies (BC, CQL, IQL) on it, and print what was written and each policy's exact "
        "true value next to the logged checkpoints' and the optimum.",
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

    p = add(
        "inspect",
        "summarise an artifact or a log directory",
        "Print the manifest of an artifact directory, or the summary of a simulated log "
        "directory (one holding simulation.json).",
    )
    p.add_argument("path", metavar="PATH", help="artifact or log directory")
    p.add_argument("--rows", type=int, default=3, help="dataset rows to show (default: 3)")
    p.set_defaults(func=cmd_inspect)

    p = add(
        "ingest",
        "validate and turn log files into datasets (transitions, preferences, prompts)",
        "Read MCAP (json or protobuf), JSONL(.gz) and Parquet logs, validate every record "
        "against datasets/schemas, anonymise user ids (key from $RLPIPE_ANON_KEY or the "
        "variable named by [ingest].anonymise_key_env), scrub secrets, de-duplicate, join "
        "outcomes into rewards and write HF datasets plus a quarantine of every rejected "
        "record. Exits 1 when the input is unusable as a whole (no readable file, or more "
        "than [ingest].max_quarantine_fraction quarantined) or no anonymisation key is set, "
        "and 2, writing nothing, when a source matches no log file.",
    )
    config_opt(p)
    p.add_argument(
        "sources",
        nargs="*",
        metavar="SOURCE",
        help="log files, directories or globs (default: [ingest].sources)",
    )
    p.add_argument("--root", default=None, help="artifact store root (default: [run].root)")
    p.add_argument(
        "--workers", type=int, default=None, help="processes (default: [ingest].workers)"
    )
    p.add_argument(
        "--batch-size", type=int, default=None, help="rows per batch (default: [ingest].batch_size)"
    )
    p.add_argument("--force", action="store_true", help="re-run even if the artifact exists")
    p.set_defaults(func=cmd_ingest)

    p = add(
        "train",
        "train a policy offline (bc, cql, iql) from an ingest transitions dataset",
        "Train BC, CQL or IQL on the train split of an ingest `transitions` dataset and write a "
        "policy checkpoint (config.json + model.safetensors, metrics.jsonl, metrics.json). "
        "With --data/--out it trains on that ingest artifact into DIR; without, it runs the "
        "pipeline stage train_<algo> (and whatever it depends on) in the artifact store. "
        "Hyperparameters come from [offline.<algo>] and [offline.loop] of --config. Training "
        "checkpoints every [offline.loop].checkpoint_every steps and a re-run after a kill "
        "resumes from the last one.",
    )
    p.add_argument("kind", choices=["offline"], help="what to train (offline RL)")
    p.add_argument("--algo", required=True, choices=["bc", "cql", "iql"], help="algorithm")
    config_opt(p)
    p.add_argument("--data", metavar="ARTIFACT", help="an ingest artifact directory")
    p.add_argument("--out", "-o", metavar="DIR", help="checkpoint directory (with --data)")
    p.add_argument("--steps", type=int, default=None, help="gradient steps ([offline.loop].steps)")
    p.add_argument("--seed", type=int, default=None, help="training seed ([offline.loop].seed)")
    p.add_argument("--root", default=None, help="artifact store root (default: [run].root)")
    p.add_argument("--force", action="store_true", help="retrain / overwrite existing output")
    p.set_defaults(func=cmd_train)

    p = add(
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

    p = add(
        "config",
        "print the default config, or validate a config file",
        "Without --config: print every config key with its default and description as TOML. "
        "With --config: validate the file (unknown keys, types, ranges) and exit 0 if valid.",
    )
    config_opt(p)
    p.add_argument("--show", action="store_true", help="also print the effective config")
    p.set_defaults(func=cmd_config)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; expected failures print ``rlpipe: <message>``, not a traceback.

    Exit codes: 0 success, 1 a stage or the input failed, 2 a usage or config error, 130
    interrupted. ``--debug`` adds the traceback to every failure.
    """
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ExpectedError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"rlpipe: {exc}", file=sys.stderr)
        return EXIT_CONFIG if isinstance(exc, ConfigError) else EXIT_FAILED
    except KeyboardInterrupt:
        if args.debug:
            traceback.print_exc()
        print(f"rlpipe: {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
