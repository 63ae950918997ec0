"""Ingest: log files in, validated, anonymised, de-duplicated datasets out, nothing lost.

Three phases keep memory bounded by partition size, not by input size:
1. scan (per file, in parallel): read, validate, scrub, anonymise; spill rows by event id;
2. join (per event partition): duplicates, conflicts, action space, outcomes → rewards;
3. assemble (per episode partition): order steps, gaps, next_obs, splits.
Every record read ends in exactly one place: a dataset row, the quarantine, the duplicate
count or the late-outcome count; the manifest proves it per source and record kind.
"""

from __future__ import annotations

import hashlib
import math
import multiprocessing
import shutil
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
from datasets import Dataset, DatasetDict, Features, Value, disable_progress_bars
from datasets import Sequence as HFSequence
from datasets.table import MemoryMappedTable
from tqdm import tqdm

from pipeline.artifacts import file_sha256
from pipeline.config import IngestConfig, RewardSpec
from pipeline.io.assemble import (
    SPLITS,
    OutputSchemas,
    PhaseCounts,
    ResolvedActionSpace,
    assemble_partition,
    join_partition,
    resolve_action_space,
)
from pipeline.io.partitions import LATENCY_FIELDS, read_partition
from pipeline.io.privacy import anonymisation_key, key_fingerprint, validate_drop_fields
from pipeline.io.readers import discover_sources
from pipeline.io.scan import ScanResult, ScanSettings, scan_source
from pipeline.io.validate import iso_to_ns
from pipeline.reward import COMPONENTS
from pipeline.schemas import RECORD_KINDS, schema_version

DATASETS = ("transitions", "preferences", "prompts")
QUARANTINE = "quarantine"


class IngestError(RuntimeError):
    """The input is unusable as a whole (no readable file, too much quarantined)."""


def transition_features(space: ResolvedActionSpace, slice_keys: Sequence[str]) -> Features:
    """Explicit HF Features of ``transitions`` (no column is ever null-typed)."""
    obs = HFSequence(Value("float32"), length=space.feature_dim or -1)
    action = (
        Value("int64")
        if space.action_type == "discrete"
        else HFSequence(Value("float32"), length=space.vector_dim or -1)
    )
    return Features(
        {
            "episode_id": Value("string"),
            "step": Value("int64"),
            "event_id": Value("string"),
            "obs": obs,
            "action": action,
            "reward": Value("float64"),
            "next_obs": obs,
            "terminated": Value("bool"),
            "truncated": Value("bool"),
            "has_next_obs": Value("bool"),
            "propensity": Value("float64"),
            "action_probs": HFSequence(Value("float64")),
            "checkpoint": Value("string"),
            "user_id": Value("string"),
            "timestamp_ns": Value("int64"),
            "slices": {key: Value("string") for key in slice_keys},
            "reward_components": {name: Value("float64") for name in COMPONENTS},
            "latency_ms": {name: Value("float64") for name in LATENCY_FIELDS},
            "obs_text": Value("string"),
            "action_text": Value("string"),
        }
    )


PREFERENCE_FEATURES = Features(
    {
        "prompt": Value("string"),
        "chosen": Value("string"),
        "rejected": Value("string"),
        "pair_id": Value("string"),
        "annotator_id": Value("string"),
        "margin": Value("float64"),
        "prompt_id": Value("string"),
        "timestamp_ns": Value("int64"),
    }
)
PROMPT_FEATURES = Features(
    {
        "prompt": Value("string"),
        "answer": Value("string"),
        "task_type": Value("string"),
        "prompt_id": Value("string"),
        "timestamp_ns": Value("int64"),
    }
)
QUARANTINE_FEATURES = Features(
    {
        "source": Value("string"),
        "position": Value("string"),
        "record_kind": Value("string"),
        "reason": Value("string"),
        "message": Value("string"),
        "record_id": Value("string"),
        "raw": Value("binary"),
    }
)


@dataclass(frozen=True)
class IngestInputs:
    """Resolved inputs of one ingest: source files and the names they are reported under."""

    paths: list[Path]
    names: list[str]

    @staticmethod
    def from_specs(specs: Sequence[str], root: Path | None = None) -> IngestInputs:
        paths = discover_sources(list(specs))
        root = root.resolve() if root is not None else None
        names = [
            str(p.relative_to(root)) if root and p.is_relative_to(root) else str(p) for p in paths
        ]
        return IngestInputs(paths, names)


def _call(job: tuple[Callable, tuple]) -> Any:
    fn, args = job
    return fn(*args)


def _map(fn: Callable, items: Iterable[tuple], pool, desc: str, show: bool):
    """Ordered map over argument tuples: in ``pool`` when there is one and more than one job."""
    jobs = [(fn, args) for args in items]
    bar = tqdm(total=len(jobs), desc=desc, unit="part", disable=not show, leave=False)
    results = map(_call, jobs) if pool is None or len(jobs) <= 1 else pool.imap(_call, jobs)
    for result in results:
        bar.update()
        yield result
    bar.close()


def _dataset(files: list[Path], features: Features) -> Dataset:
    """One memory-mapped Dataset over phase-3 Arrow stream files, fingerprinted by content."""
    digest = hashlib.sha256()
    tables = []
    for path in files:
        digest.update(bytes.fromhex(file_sha256(path)))
        tables.append(MemoryMappedTable.from_file(str(path)))
    if tables:
        table = tables[0] if len(tables) == 1 else pa.concat_tables([t.table for t in tables])
        table = table if isinstance(table, MemoryMappedTable) else _in_memory(table)
    else:
        table = _in_memory(features.arrow_schema.empty_table())
    ds = Dataset(table, fingerprint=digest.hexdigest()[:32])
    return ds.cast(features) if ds.features != features else ds


def _in_memory(table: pa.Table):
    from datasets.table import InMemoryTable

    return InMemoryTable(table)


def run_ingest(
    inputs: IngestInputs,
    config: IngestConfig,
    reward: RewardSpec,
    out: Path,
    work: Path,
    *,
    progress: bool = False,
) -> dict[str, Any]:
    """Ingest ``inputs`` into ``out`` (datasets) using ``work`` for partitions; the manifest."""
    disable_progress_bars()
    if not inputs.paths:
        raise IngestError(
            "no log files to ingest: the sources matched no .mcap/.jsonl/.parquet file"
        )
    validate_drop_fields("interaction.step", list(config.drop_fields))
    key = anonymisation_key(config.anonymise_key_env, config.anonymise)
    total_bytes = sum(p.stat().st_size for p in inputs.paths)
    n_parts = max(1, math.ceil(total_bytes / config.partition_bytes))
    settings = ScanSettings(
        topics=dict(config.topics),
        timestamp_min_ns=iso_to_ns(config.timestamp_min),
        timestamp_max_ns=iso_to_ns(config.timestamp_max),
        anonymise_key=key,
        scrub_patterns=dict(config.scrub_patterns) if config.scrub else None,
        drop_fields=tuple(config.drop_fields),
        n_partitions=n_parts,
        batch_size=config.batch_size,
        work_dir=str(work),
    )
    jobs = max(len(inputs.paths), n_parts)
    workers = min(config.workers, jobs)
    pool = multiprocessing.get_context("spawn").Pool(workers) if workers > 1 else None
    try:
        return _run_phases(
            inputs, config, reward, out, work, settings, key, n_parts, pool, progress
        )
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()


def _run_phases(inputs, config, reward, out, work, settings, key, n_parts, pool, progress):
    """Scan, join and assemble (in ``pool`` if given), then write the datasets."""
    scans: list[ScanResult] = list(
        _map(
            scan_source,
            ((i, str(p), inputs.names[i], settings) for i, p in enumerate(inputs.paths)),
            pool,
            "scan",
            progress,
        )
    )
    if not any(sum(s.report.records.values()) for s in scans):
        problems = "; ".join(f"{s.report.source}: {i.code}" for s in scans for i in s.report.issues)
        raise IngestError(
            f"no readable log file among {len(scans)} source(s): {problems or 'empty'}"
        )
    dims: Counter = Counter()
    slice_keys: set[str] = set()
    for s in scans:
        dims.update(s.dims)
        slice_keys |= s.slice_keys
    space = resolve_action_space(dims)
    keys = sorted(slice_keys)

    counts = PhaseCounts()
    for c in _map(
        join_partition,
        (
            (p, work, n_parts, inputs.names, space, reward, config.batch_size)
            for p in range(n_parts)
        ),
        pool,
        "join",
        progress,
    ):
        counts.merge(c)
    schemas = OutputSchemas(
        transitions=transition_features(space, keys).arrow_schema,
        preferences=PREFERENCE_FEATURES.arrow_schema,
        prompts=PROMPT_FEATURES.arrow_schema,
    )
    fractions = (config.splits.train, config.splits.validation, config.splits.test)
    episodes: Counter = Counter()
    for c, report in _map(
        assemble_partition,
        (
            (p, work, inputs.names, schemas, keys, fractions, config.batch_size)
            for p in range(n_parts)
        ),
        pool,
        "assemble",
        progress,
    ):
        counts.merge(c)
        episodes.update(report)

    features = {
        "transitions": transition_features(space, keys),
        "preferences": PREFERENCE_FEATURES,
        "prompts": PROMPT_FEATURES,
    }
    fingerprints: dict[str, dict[str, str]] = {}
    for name in DATASETS:
        splits = {
            split: _dataset(sorted((work / "final" / name / split).glob("*.arrow")), features[name])
            for split in SPLITS
        }
        DatasetDict(splits).save_to_disk(
            str(out / name), num_shards={split: 1 for split, ds in splits.items() if not len(ds)}
        )
        fingerprints[name] = {split: ds._fingerprint for split, ds in splits.items()}
        if config.export_parquet:
            for split, ds in splits.items():
                ds.to_parquet(str(out / "parquet" / name / f"{split}.parquet"))
    quarantine = _quarantine_dataset(work, n_parts)
    quarantine.save_to_disk(str(out / QUARANTINE), num_shards=1 if not len(quarantine) else None)
    fingerprints[QUARANTINE] = {"all": quarantine._fingerprint}
    if config.export_parquet:
        quarantine.to_parquet(str(out / "parquet" / f"{QUARANTINE}.parquet"))
    shutil.rmtree(work, ignore_errors=True)
    manifest = _manifest(
        inputs,
        scans,
        counts,
        episodes,
        space,
        keys,
        config,
        reward,
        key,
        fingerprints,
        quarantine.num_rows,
    )
    return manifest


def _quarantine_dataset(work: Path, n_parts: int) -> Dataset:
    """All quarantine rows in a stable order: by phase, source and position in it."""
    tables = [read_partition(work / "scan", "quarantine", 0)]
    for phase in ("quarantine2", "quarantine3"):
        tables.append(read_partition(work / phase, "quarantine", 0))
    table = pa.concat_tables(tables).sort_by(
        [("src", "ascending"), ("seq", "ascending"), ("reason", "ascending")]
    )
    table = table.select(list(QUARANTINE_FEATURES)).cast(QUARANTINE_FEATURES.arrow_schema)
    digest = hashlib.sha256()
    for batch in table.to_batches():
        for column in batch.columns:
            for buf in column.buffers():
                if buf is not None:
                    digest.update(buf)
    return Dataset(_in_memory(table), fingerprint=digest.hexdigest()[:32])


def _manifest(
    inputs,
    scans,
    counts: PhaseCounts,
    episodes,
    space,
    slice_keys,
    config: IngestConfig,
    reward: RewardSpec,
    key,
    fingerprints,
    quarantine_rows,
) -> dict[str, Any]:
    """Row accounting per source and kind, file reports, reward statistics, privacy facts."""
    kinds = (*RECORD_KINDS, "unknown")
    per_source = []
    totals = {k: Counter() for k in kinds}
    file_issues = []
    for scan in scans:
        src = scan.src
        entry = {
            "source": inputs.names[src],
            "format": scan.report.format,
            "bytes": scan.report.bytes,
            "sha256": scan.report.sha256,
            "status": scan.report.status,
            "kinds": {},
        }
        quarantined: Counter = Counter()
        for (kind, _reason), n in scan.quarantined.items():
            quarantined[kind] += n
        for (s, kind, _reason), n in counts.quarantined.items():
            if s == src:
                quarantined[kind] += n
        for kind in kinds:
            row = {
                "read": scan.read.get(kind, 0),
                "written": counts.written.get((src, kind), 0),
                "quarantined": quarantined.get(kind, 0),
                "duplicates": counts.duplicates.get((src, kind), 0),
                "late": counts.late.get((src, kind), 0),
            }
            if any(row.values()):
                balanced = row["written"] + row["quarantined"] + row["duplicates"] + row["late"]
                if balanced != row["read"]:
                    raise AssertionError(
                        f"row accounting broken for {entry['source']} {kind}: {row}"
                    )
                entry["kinds"][kind] = row
                totals[kind].update(row)
        entry["issues"] = [
            {
                "code": i.code,
                "message": i.message,
                "position": i.position,
                "messages_lost": i.messages_lost,
            }
            for i in scan.report.issues
        ]
        entry["salvaged"] = sum(scan.report.records.values())
        if entry["issues"]:
            file_issues.append(
                {
                    "source": entry["source"],
                    "status": entry["status"],
                    "salvaged": entry["salvaged"],
                    "issues": entry["issues"],
                }
            )
        per_source.append(entry)
    reasons: Counter = Counter()
    for scan in scans:
        for (kind, reason), n in scan.quarantined.items():
            reasons[f"{kind}:{reason}"] += n
    for (_s, kind, reason), n in counts.quarantined.items():
        reasons[f"{kind}:{reason}"] += n
    read_total = sum(t["read"] for t in totals.values())
    quarantined_total = sum(t["quarantined"] for t in totals.values())
    fraction = quarantined_total / read_total if read_total else 1.0
    scrubbed: Counter = Counter()
    for scan in scans:
        scrubbed.update(scan.scrubbed)
    reward_stats: dict[str, dict] = {}
    for (group, value), (n, total, shown, accepted) in sorted(
        counts.reward_by.items(), key=lambda kv: (kv[0][0], str(kv[0][1]))
    ):
        reward_stats.setdefault(group, {})[str(value)] = {
            "steps": n,
            "reward_mean": total / n if n else None,
            "shown_rate": shown / n if n else None,
            "accept_rate": accepted / shown if shown else None,
        }
    return {
        "sources": per_source,
        "totals": {k: dict(v) for k, v in totals.items() if v},
        "quarantine": {
            "rows": quarantine_rows,
            "records": quarantined_total,
            "fraction": fraction,
            "max_fraction": config.max_quarantine_fraction,
            "by_reason": dict(sorted(reasons.items())),
        },
        "file_issues": file_issues,
        "episodes": dict(sorted(episodes.items())),
        "splits": {f"{d}/{s}": n for (d, s), n in sorted(counts.splits.items())},
        "action_space": space.to_dict(),
        "slice_keys": list(slice_keys),
        "reward_spec": {
            "version": reward.version,
            "hash": reward.spec_hash(),
            "spec": reward.model_dump(mode="json"),
        },
        "reward_stats": reward_stats,
        "schema_versions": {k: schema_version(k) for k in RECORD_KINDS},
        "privacy": {
            "anonymised": key is not None,
            "key_id": key_fingerprint(key),
            "scrubbed": dict(sorted(scrubbed.items())),
            "dropped_fields": list(config.drop_fields),
        },
        "datasets": {name: {"path": name, "fingerprints": fp} for name, fp in fingerprints.items()},
    }


def check_usable(manifest: dict[str, Any]) -> None:
    """Raise IngestError when too much of the input was quarantined."""
    q = manifest["quarantine"]
    if q["fraction"] > q["max_fraction"]:
        top = ", ".join(
            f"{k}={v}" for k, v in sorted(q["by_reason"].items(), key=lambda kv: -kv[1])[:5]
        )
        raise IngestError(
            f"{q['records']} of the records read were quarantined ({q['fraction']:.1%}), more than "
            f"max_quarantine_fraction = {q['max_fraction']:.1%}; most common reasons: {top}"
        )
