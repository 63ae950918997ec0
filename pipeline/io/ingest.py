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
import json
import math
import os
import shutil
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.ipc as ipc
from datasets import DatasetInfo, Features, Value, disable_progress_bars, load_from_disk
from datasets import Sequence as HFSequence

from pipeline.artifacts import file_sha256
from pipeline.config import IngestConfig, RewardSpec
from pipeline.errors import ExpectedError
from pipeline.io.assemble import (
    SPLITS,
    OutputSchemas,
    PhaseCounts,
    ResolvedActionSpace,
    assemble_partition,
    join_partition,
    resolve_action_space,
    write_stream,
)
from pipeline.io.partitions import LATENCY_FIELDS, QUARANTINE, WorkLayout, read_partition
from pipeline.io.pool import ordered_map, worker_pool
from pipeline.io.privacy import (
    QuarantineSanitiser,
    Scrubber,
    anonymisation_key,
    key_fingerprint,
    validate_drop_fields,
)
from pipeline.io.readers import discover_sources
from pipeline.io.remote import download_log_files, is_url, remote_log_files
from pipeline.io.scan import ScanResult, ScanSettings, scan_source
from pipeline.io.validate import iso_to_ns
from pipeline.reward import COMPONENTS
from pipeline.schemas import RECORD_KINDS, schema_version

DATASETS = ("transitions", "preferences", "prompts")


class IngestError(ExpectedError, RuntimeError):
    """The input is unusable as a whole (no readable file, too much quarantined or lost, a
    file cut short)."""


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
        "raw_kept": Value("string"),
        "raw_prefix": Value("string"),
        "raw_bytes": Value("int64"),
        "raw_sha256": Value("string"),
    }
)


@dataclass(frozen=True)
class IngestInputs:
    """Resolved inputs of one ingest: source files and the names they are reported under."""

    paths: list[Path]
    names: list[str]

    @staticmethod
    def from_specs(
        specs: Sequence[str],
        root: Path | None = None,
        download_dir: Path | None = None,
        exclude: Sequence[str] = (),
    ) -> IngestInputs:
        """Local specs (files, directories, globs) and fsspec URLs, less the files an
        ``exclude`` pattern matches; the files a URL names are downloaded into
        ``download_dir`` and reported under their URLs."""
        local = [s for s in specs if not is_url(s)]
        urls = [u for s in specs if is_url(s) for u in remote_log_files(s, exclude)]
        paths = discover_sources(local, exclude) if local else []
        root = root.resolve() if root is not None else None
        names = [
            str(p.relative_to(root)) if root and p.is_relative_to(root) else str(p) for p in paths
        ]
        if urls:
            if download_dir is None:
                raise ValueError("log sources at URLs need a directory to download them into")
            paths += download_log_files(urls, download_dir)
            names += urls
        return IngestInputs(paths, names)


def publish_dataset(
    path: Path,
    files: list[Path],
    features: Features,
    known: Mapping[str, tuple[int, str]] | None = None,
) -> str:
    """Move Arrow stream files (written with ``features.arrow_schema``) into place as the
    shards of an HF dataset, in the layout ``Dataset.save_to_disk`` writes, and return its
    content fingerprint. No data is copied or read back into memory; a file in ``known``
    (path -> rows, hex sha256, as its writer recorded them) is not read at all."""
    path.mkdir(parents=True, exist_ok=True)
    known = known or {}
    files = [f for f in files if (known[str(f)][0] if str(f) in known else _has_rows(f))]
    if not files:
        empty = path / "empty.arrow"
        write_stream(empty, features.arrow_schema.empty_table())
        files = [empty]
    digest = hashlib.sha256()
    names = []
    for k, src in enumerate(files):
        name = f"data-{k:05d}-of-{len(files):05d}.arrow"
        digest.update(bytes.fromhex(known[str(src)][1] if str(src) in known else file_sha256(src)))
        os.replace(src, path / name)
        names.append({"filename": name})
    fingerprint = digest.hexdigest()[:32]
    state = {
        "_data_files": names,
        "_fingerprint": fingerprint,
        "_format_columns": None,
        "_format_kwargs": {},
        "_format_type": None,
        "_output_all_columns": False,
        "_split": None,
    }
    (path / "state.json").write_text(json.dumps(state, indent=2, sort_keys=True), "utf-8")
    info = asdict(DatasetInfo(features=features))
    info_sorted = {key: info[key] for key in sorted(info)}
    (path / "dataset_info.json").write_text(json.dumps(info_sorted, indent=2), "utf-8")
    return fingerprint


def _has_rows(path: Path) -> bool:
    with pa.memory_map(str(path)) as source:
        return any(batch.num_rows for batch in ipc.open_stream(source))


def publish_dataset_dict(
    path: Path,
    splits: dict[str, list[Path]],
    features: Features,
    known: Mapping[str, tuple[int, str]] | None = None,
) -> dict:
    """``publish_dataset`` per split plus ``dataset_dict.json``: a ``DatasetDict`` on disk."""
    fingerprints = {
        name: publish_dataset(path / name, files, features, known) for name, files in splits.items()
    }
    (path / "dataset_dict.json").write_text(json.dumps({"splits": list(splits)}), "utf-8")
    return fingerprints


def run_ingest(
    inputs: IngestInputs,
    config: IngestConfig,
    reward: RewardSpec,
    out: Path,
    work: Path,
    *,
    progress: bool = False,
    engine: str = "local",
    ray_address: str | None = None,
) -> dict[str, Any]:
    """Ingest ``inputs`` into ``out`` (datasets) using ``work`` for partitions; the manifest.

    With ``config.workers`` > 1 the phases run in a ``spawn`` process pool, so a script that
    calls this must guard its entry point with ``if __name__ == "__main__":``; with
    ``engine = "ray"`` they run on Ray Data (``pool.worker_pool``), which on several nodes
    need ``work`` and ``out`` on a filesystem every node shares."""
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
        work=WorkLayout(work),
        max_depth=config.max_nesting_depth,
        max_field_chars=config.max_field_chars,
    )
    jobs = max(len(inputs.paths), n_parts)
    workers = min(config.workers, jobs)
    pool = worker_pool(engine, workers, ray_address)
    try:
        return _run_phases(IngestWork(inputs, config, reward, out, settings, key), pool, progress)
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()


@dataclass(frozen=True)
class IngestWork:
    """One ingest as its phases see it: what to read, under which rules, where to write."""

    inputs: IngestInputs
    config: IngestConfig
    reward: RewardSpec
    out: Path
    settings: ScanSettings
    key: bytes | None  # the anonymisation key; None with [ingest].anonymise = false

    @property
    def dirs(self) -> WorkLayout:
        return self.settings.work

    @property
    def n_partitions(self) -> int:
        return self.settings.n_partitions


@dataclass(frozen=True)
class PhaseResults:
    """What the phases found and wrote, for the manifest."""

    scans: list[ScanResult]
    counts: PhaseCounts
    episodes: Counter
    space: ResolvedActionSpace
    slice_keys: list[str]
    fingerprints: dict[str, dict[str, str]]
    quarantine_rows: int
    quarantine_scrubbed: Counter  # matches replaced in quarantine rows, per pattern


def _run_phases(job: IngestWork, pool: Any, progress: bool) -> dict[str, Any]:
    """Scan, join and assemble (in ``pool`` if given), then write the datasets."""
    inputs, config, reward, out = job.inputs, job.config, job.reward, job.out
    work, n_parts = job.dirs, job.n_partitions
    scans: list[ScanResult] = list(
        ordered_map(
            scan_source,
            ((i, str(p), inputs.names[i], job.settings) for i, p in enumerate(inputs.paths)),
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
    for c in ordered_map(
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
    for c, report in ordered_map(
        assemble_partition,
        (
            (p, work, n_parts, inputs.names, schemas, keys, fractions, config.batch_size)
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
        splits = {split: sorted(work.final(name, split).glob("*.arrow")) for split in SPLITS}
        fingerprints[name] = publish_dataset_dict(out / name, splits, features[name], counts.files)
    sanitiser = QuarantineSanitiser(
        job.key,
        Scrubber(config.scrub_patterns) if config.scrub else None,
        keep_raw=config.quarantine_raw,
        max_depth=config.max_nesting_depth,
    )
    quarantine_rows = _write_quarantine(work, sanitiser)
    fingerprints[QUARANTINE] = {
        "all": publish_dataset(out / QUARANTINE, [work.quarantine_file], QUARANTINE_FEATURES)
    }
    if config.export_parquet:
        _export_parquet(out)
    shutil.rmtree(work.root, ignore_errors=True)
    quarantine_scrubbed = sanitiser.scrubber.counts if sanitiser.scrubber else Counter()
    found = PhaseResults(
        scans, counts, episodes, space, keys, fingerprints, quarantine_rows, quarantine_scrubbed
    )
    return _manifest(job, found)


def _write_quarantine(work: WorkLayout, sanitiser: QuarantineSanitiser) -> int:
    """All quarantine rows in a stable order (source, position in it) as one Arrow stream
    (``work.quarantine_file``), each payload, message and id kept only as the privacy rules
    allow (``sanitiser``)."""
    tables = [read_partition(phase, QUARANTINE, 0) for phase in work.quarantines]
    table = pa.concat_tables(tables).sort_by(
        [("src", "ascending"), ("seq", "ascending"), ("reason", "ascending")]
    )
    safe = [sanitiser.payload(raw) for raw in table["raw"].to_pylist()]
    columns = {
        "message": [
            sanitiser.text(message, p.ids)
            for message, p in zip(table["message"].to_pylist(), safe, strict=True)
        ],
        "record_id": [sanitiser.record_id(rid) for rid in table["record_id"].to_pylist()],
        "raw": [p.raw for p in safe],
        "raw_kept": [p.kept for p in safe],
        "raw_prefix": [p.prefix for p in safe],
        "raw_bytes": [p.size for p in safe],
        "raw_sha256": [p.sha256 for p in safe],
    }
    for name, values in columns.items():
        field = QUARANTINE_FEATURES.arrow_schema.field(name)
        array = pa.array(values, type=field.type)
        if name in table.column_names:
            table = table.set_column(table.column_names.index(name), field, array)
        else:
            table = table.append_column(field, array)
    table = table.select(list(QUARANTINE_FEATURES)).cast(QUARANTINE_FEATURES.arrow_schema)
    write_stream(work.quarantine_file, table)
    return table.num_rows


def _export_parquet(out: Path) -> None:
    """Every dataset split (and the quarantine) also as one Parquet file under parquet/."""
    for name in DATASETS:
        for split, ds in load_from_disk(str(out / name)).items():
            ds.to_parquet(str(out / "parquet" / name / f"{split}.parquet"))
    load_from_disk(str(out / QUARANTINE)).to_parquet(str(out / "parquet" / f"{QUARANTINE}.parquet"))


def _manifest(job: IngestWork, found: PhaseResults) -> dict[str, Any]:
    """Row accounting per source and kind, file reports, reward statistics, privacy facts."""
    inputs, config, reward, key = job.inputs, job.config, job.reward, job.key
    scans, counts = found.scans, found.counts
    warnings = []
    if config.quarantine_raw:
        warnings.append(
            "[ingest].quarantine_raw = true: the quarantine keeps rejected payloads exactly as "
            "logged, raw user/annotator ids and secrets included; restrict access to it"
        )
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
            "truncated": scan.report.truncated,
            "unknown_topics": {
                topic: n for topic, n in scan.report.records.items() if topic not in config.topics
            },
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
                "bytes_lost": i.bytes_lost,
                "bytes_missing": i.bytes_missing,
            }
            for i in scan.report.issues
        ]
        entry["bytes_missing"] = sum(i.bytes_missing for i in scan.report.issues)
        present_lost = min(sum(i.bytes_lost for i in scan.report.issues), entry["bytes"])
        entry["bytes_lost"] = present_lost + entry["bytes_missing"]
        entry["messages_lost"] = sum(i.messages_lost or 0 for i in scan.report.issues)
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
        warnings.extend(_unknown_topic_warnings(entry))
    reasons: Counter = Counter()
    for scan in scans:
        for (kind, reason), n in scan.quarantined.items():
            reasons[f"{kind}:{reason}"] += n
    for (_s, kind, reason), n in counts.quarantined.items():
        reasons[f"{kind}:{reason}"] += n
    bytes_total = sum(entry["bytes"] for entry in per_source)
    bytes_missing = sum(entry["bytes_missing"] for entry in per_source)
    bytes_lost = sum(entry["bytes_lost"] for entry in per_source)
    known = bytes_total + bytes_missing
    truncated = [entry["source"] for entry in per_source if entry["truncated"]]
    loss = {
        "bytes": bytes_total,
        "bytes_missing": bytes_missing,
        "bytes_lost": bytes_lost,
        "fraction": bytes_lost / known if known else 0.0,
        "max_fraction": config.max_lost_fraction,
        "messages_lost_known": sum(entry["messages_lost"] for entry in per_source),
        "regions": sum(len(entry["issues"]) for entry in per_source),
        "unreadable_sources": sum(entry["status"] == "unreadable" for entry in per_source),
        "truncated_files": len(truncated),
        "max_truncated_files": config.max_truncated_files,
        "truncated_sources": truncated,
    }
    read_total = sum(t["read"] for t in totals.values())
    quarantined_total = sum(t["quarantined"] for t in totals.values())
    fraction = quarantined_total / read_total if read_total else 1.0
    scrubbed: Counter = Counter()
    hashed: Counter = Counter()
    scrubbed_fields: Counter = Counter()
    for scan in scans:
        scrubbed.update(scan.scrubbed)
        hashed.update(scan.hashed)
        scrubbed_fields.update(scan.scrubbed_fields)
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
            "rows": found.quarantine_rows,
            "records": quarantined_total,
            "fraction": fraction,
            "max_fraction": config.max_quarantine_fraction,
            "by_reason": dict(sorted(reasons.items())),
        },
        "loss": loss,
        "file_issues": file_issues,
        "episodes": dict(sorted(found.episodes.items())),
        "splits": {f"{d}/{s}": n for (d, s), n in sorted(counts.splits.items())},
        "action_space": found.space.to_dict(),
        "slice_keys": list(found.slice_keys),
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
            "scrubbed_fields": dict(sorted(scrubbed_fields.items())),
            "hashed_identifiers": dict(sorted(hashed.items())),
            "dropped_fields": list(config.drop_fields),
            "quarantine_raw": config.quarantine_raw,
            "quarantine_scrubbed": dict(sorted(found.quarantine_scrubbed.items())),
        },
        "warnings": warnings,
        "datasets": {
            name: {"path": name, "fingerprints": fp} for name, fp in found.fingerprints.items()
        },
    }


def _topic_origin(source: dict[str, Any]) -> str:
    return "an MCAP channel" if source["format"] == "mcap" else "from its file name"


def _unknown_topic_warnings(source: dict[str, Any]) -> list[str]:
    return [
        f"{source['source']}: {n} records on topic {topic!r} ({_topic_origin(source)}) map to "
        f"no record kind and are quarantined as unknown_topic; map the topic in "
        f"[ingest].topics or leave the file out with [ingest].exclude"
        for topic, n in source["unknown_topics"].items()
    ]


def _unknown_topic_hint(sources: list[dict[str, Any]]) -> str:
    """What the quarantine's unknown_topic records are: which files, which topics, and how
    to map a topic or leave a file out (a file that holds nothing else)."""
    found = [src for src in sources if src["unknown_topics"]]
    if not found:
        return ""
    where = ", ".join(
        f"{src['source']} (topic {topic!r}, {_topic_origin(src)}: {n} records)"
        for src in found
        for topic, n in src["unknown_topics"].items()
    )
    strays = [
        Path(s["source"]).name for s in found if sum(s["unknown_topics"].values()) == s["salvaged"]
    ]
    exclude = (
        f"[ingest].exclude = {json.dumps(sorted(set(strays)))}" if strays else "[ingest].exclude"
    )
    return (
        f"; records on topics that map to no record kind: {where}; map a topic to a record kind "
        f"in [ingest].topics, or leave a file out with {exclude} or by naming the log files to read"
    )


def _cut_state(source: dict[str, Any]) -> str:
    return "empty" if source["bytes"] == 0 else f"{source['bytes']} bytes read"


def check_usable(manifest: dict[str, Any]) -> None:
    """Raise IngestError when a file was cut short (more than ``max_truncated_files``), or too
    much of the input was quarantined or unreadable."""
    loss = manifest["loss"]
    truncated = [src for src in manifest["sources"] if src["truncated"]]
    if len(truncated) > loss["max_truncated_files"]:
        listed = ", ".join(f"{src['source']} ({_cut_state(src)})" for src in truncated[:5])
        more = f" and {len(truncated) - 5} more" if len(truncated) > 5 else ""
        raise IngestError(
            f"{len(truncated)} source file(s) cut short or empty, more than "
            f"max_truncated_files = {loss['max_truncated_files']}: {listed}{more}; what followed "
            f"a cut is unknown, so max_lost_fraction cannot count it; set "
            f"[ingest].max_truncated_files = {len(truncated)} to accept them"
        )
    q = manifest["quarantine"]
    if q["fraction"] > q["max_fraction"]:
        top = ", ".join(
            f"{k}={v}" for k, v in sorted(q["by_reason"].items(), key=lambda kv: -kv[1])[:5]
        )
        raise IngestError(
            f"{q['records']} of the records read were quarantined ({q['fraction']:.1%}), more than "
            f"max_quarantine_fraction = {q['max_fraction']:.1%}; most common reasons: {top}"
            + _unknown_topic_hint(manifest["sources"])
        )
    if loss["fraction"] > loss["max_fraction"]:
        worst = sorted(manifest["sources"], key=lambda src: -src["bytes_lost"])[:3]
        where = ", ".join(
            f"{src['source']} ({src['bytes_lost']} bytes, {src['status']})"
            for src in worst
            if src["bytes_lost"]
        )
        known = loss["bytes"] + loss["bytes_missing"]
        raise IngestError(
            f"{loss['bytes_lost']} of {known} input bytes were unreadable "
            f"({loss['fraction']:.1%}), more than max_lost_fraction = {loss['max_fraction']:.1%}; "
            f"most loss in: {where}; set [ingest].max_lost_fraction to accept it"
        )
