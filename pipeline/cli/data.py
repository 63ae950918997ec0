"""``rlpipe simulate``, ``ingest``, ``inspect`` and ``config``: logs in, datasets out, and
the summaries that say what was read and written."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from pipeline.cli.common import (
    EXIT_CONFIG,
    EXIT_FAILED,
    add_command,
    add_model_options,
    config_opt,
    load,
    overrides_with,
    runner_for,
    write_atomically,
)
from pipeline.cli.train import print_training_summary
from pipeline.config import ConfigError, SimulateConfig, default_config_toml
from pipeline.schemas import RECORD_KINDS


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

    overrides = {f"simulate.{k[4:]}": v for k, v in overrides_with(args, "sim.").items()}
    cfg = load(args, overrides)
    out = Path(args.out)

    def write(tmp: Path) -> dict[str, Any]:
        return simulate_logs(tmp, cfg.simulate, cfg.reward, progress=_progress(args))

    sim = write_atomically(out, args.overwrite, write)
    print_simulation_summary(sim, out)
    return 0


def _progress(args: argparse.Namespace):
    if getattr(args, "quiet", False):
        return None
    return lambda msg: print(f"[simulate] {msg}", file=sys.stderr, flush=True)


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
        known = loss["bytes"] + loss.get("bytes_missing", 0)
        w(
            f"unreadable input: {loss['bytes_lost']} of {known} bytes "
            f"({loss['fraction']:.2%}, limit {loss['max_fraction']:.2%}) in {loss['regions']} "
            f"damaged region(s), {loss['messages_lost_known']} messages known lost\n"
        )
        if loss.get("truncated_files"):
            w(
                f"cut short or empty: {loss['truncated_files']} file(s) "
                f"(limit {loss['max_truncated_files']}): {', '.join(loss['truncated_sources'])}\n"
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
    cfg = load(args, overrides)
    if not cfg.ingest.sources:
        raise ConfigError(
            "ingest: no sources: give log files/directories/globs or [ingest].sources"
        )
    runner = runner_for(cfg, args.root, args.debug)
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
    cfg = load(args)
    print(f"{args.config}: valid")
    if args.show:
        print(json.dumps(cfg.model_dump(mode="json"), indent=2))
    return 0


INGEST_DESCRIPTION = """\
Read MCAP (json or protobuf), JSONL(.gz) and Parquet logs, validate every record
against datasets/schemas, anonymise user ids (key from $RLPIPE_ANON_KEY or the
variable named by [ingest].anonymise_key_env), scrub secrets, de-duplicate, join
outcomes into rewards and write HF datasets plus a quarantine of every rejected
record. Damaged files are salvaged and reported in the manifest, never a crash.

Exits 1, publishing nothing, when no anonymisation key is set or the input is
unusable as a whole: no readable file; more than [ingest].max_truncated_files
(default 0) files cut short or empty; more than [ingest].max_quarantine_fraction
(default 5%) of the records quarantined; or more than [ingest].max_lost_fraction
(default 1%) of the input bytes unreadable. Exits 2, writing nothing, when a
source matches no log file.

A file whose name maps to no topic (e.g. pair_truth.jsonl beside the logs) is read
as unknown_topic records, which are quarantined: leave it out with
[ingest].exclude = ["pair_truth.jsonl"] (glob patterns on file names and paths)
or name the log files to read."""

INGEST_LOSS_HELP = """\
the manifest's loss section (each entry of sources has bytes, bytes_missing,
bytes_lost, messages_lost and truncated for its file):
  bytes                bytes of the files as read (a cut file: the bytes before the cut)
  bytes_missing        bytes a file's own records say it holds past its end (the rest
                       of an MCAP record cut through, by its header)
  bytes_lost           bytes whose records could not be read: damaged chunks (sized by
                       the chunk index when there is one), row groups and messages,
                       unreadable files, the record cut through at a cut, and
                       bytes_missing
  fraction             bytes_lost / (bytes + bytes_missing); fails the run past
                       max_fraction (= [ingest].max_lost_fraction)
  messages_lost_known  messages the lost regions are known to hold (none known for a cut)
  regions              damaged regions (issues) in all files
  unreadable_sources   files that yielded no record
  truncated_files      files cut short or empty (listed in truncated_sources); fails
                       the run past max_truncated_files. What followed a cut is unknown
                       and counted in no number above."""


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the ``rlpipe`` parser."""
    p = add_command(
        sub,
        "simulate",
        "write simulated coding-assistant logs with hidden ground truth",
        "Simulate user sessions of a coding assistant under several logging checkpoints and "
        "write them as MCAP (zstd/lz4 chunks), JSONL or Parquet, plus simulation.json with "
        "counts, injected faults and the exact value of every logged checkpoint. Options "
        "override the [simulate] section of --config.",
    )
    p.add_argument("--out", "-o", required=True, metavar="DIR", help="output log directory")
    p.add_argument(
        "--force",
        "--overwrite",
        dest="overwrite",
        action="store_true",
        help="replace DIR if it is not empty",
    )
    p.add_argument("--quiet", "-q", action="store_true", help="no progress messages on stderr")
    config_opt(p)
    group = p.add_argument_group("simulation (the [simulate] config section)")
    add_model_options(group, SimulateConfig, "sim.")
    p.set_defaults(func=cmd_simulate)

    p = add_command(
        sub,
        "inspect",
        "summarise an artifact or a log directory",
        "Print the manifest of an artifact directory, or the summary of a simulated log "
        "directory (one holding simulation.json).",
    )
    p.add_argument("path", metavar="PATH", help="artifact or log directory")
    p.add_argument("--rows", type=int, default=3, help="dataset rows to show (default: 3)")
    p.set_defaults(func=cmd_inspect)

    p = add_command(
        sub,
        "ingest",
        "validate and turn log files into datasets (transitions, preferences, prompts)",
        INGEST_DESCRIPTION,
    )
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = INGEST_LOSS_HELP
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

    p = add_command(
        sub,
        "config",
        "print the default config, or validate a config file",
        "Without --config: print every config key with its default and description as TOML. "
        "With --config: validate the file (unknown keys, types, ranges) and exit 0 if valid.",
    )
    config_opt(p)
    p.add_argument("--show", action="store_true", help="also print the effective config")
    p.set_defaults(func=cmd_config)
