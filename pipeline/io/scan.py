"""Ingest phase 1: read one source file, validate every record, spill rows to partitions.

Runs in a worker process per file. Everything it decides about a record depends on that
record alone (parse, schema, ranges, privacy), so files can be scanned in any order and in
parallel; cross-record rules (duplicates, joins, episodes) come in later phases.
"""

from __future__ import annotations

import gc
import hashlib
import json
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson

from pipeline.io.partitions import LATENCY_FIELDS, PartitionWriter, partition_of
from pipeline.io.privacy import Scrubber, anonymise, drop_fields, scrub_record
from pipeline.io.readers import SourceReader
from pipeline.io.records import RawRecord, SourceIssue, SourceReport
from pipeline.io.validate import (
    DEFAULT_MAX_DEPTH,
    DEFAULT_MAX_FIELD_CHARS,
    RECORD_ERROR,
    RecordValidator,
    Rejection,
    parse_payload,
)

KIND_TABLE = {
    "interaction.step": "steps",
    "interaction.outcome": "outcomes",
    "preference.pair": "pairs",
    "task.prompt": "prompts",
}
ID_FIELD = {
    "interaction.step": "event_id",
    "interaction.outcome": "event_id",
    "preference.pair": "pair_id",
    "task.prompt": "prompt_id",
}


@dataclass(frozen=True)
class ScanSettings:
    """What a worker needs to scan a file (picklable)."""

    topics: dict[str, str]
    timestamp_min_ns: int
    timestamp_max_ns: int
    anonymise_key: bytes | None
    scrub_patterns: dict[str, str] | None
    drop_fields: tuple[str, ...]
    n_partitions: int
    batch_size: int
    work_dir: str
    max_depth: int = DEFAULT_MAX_DEPTH
    max_field_chars: int = DEFAULT_MAX_FIELD_CHARS


@dataclass
class ScanResult:
    """What one file contributed: its report, per-kind counts and action-space tallies."""

    src: int
    report: SourceReport
    read: Counter = field(default_factory=Counter)  # per kind
    quarantined: Counter = field(default_factory=Counter)  # per (kind, reason)
    scrubbed: Counter = field(default_factory=Counter)  # per pattern
    dims: Counter = field(default_factory=Counter)  # (dimension, value) -> steps
    slice_keys: set[str] = field(default_factory=set)


def content_hash(payload: bytes | dict[str, Any]) -> bytes:
    """Digest of a record as logged: its bytes (JSON sources), or its canonical JSON (decoded
    Parquet/protobuf rows). Two copies are exact duplicates when their digests agree."""
    if isinstance(payload, bytes):
        return hashlib.blake2b(payload, digest_size=16).digest()
    return hashlib.blake2b(
        orjson.dumps(payload, option=orjson.OPT_SORT_KEYS), digest_size=16
    ).digest()


def _raw_bytes(payload: bytes | dict) -> bytes:
    if isinstance(payload, bytes):
        return payload
    try:
        return orjson.dumps(payload, option=orjson.OPT_SORT_KEYS | orjson.OPT_SERIALIZE_NUMPY)
    except TypeError:
        return repr(payload).encode()


def _record_id(kind: str, parsed: dict | None, payload: bytes | dict) -> str | None:
    """The id of a rejected record when it can still be read (NaN literals included)."""
    if parsed is None:
        try:
            parsed = payload if isinstance(payload, dict) else json.loads(payload)
        except (ValueError, UnicodeDecodeError, RecursionError):
            return None
    rid = parsed.get(ID_FIELD[kind]) if isinstance(parsed, dict) else None
    return rid if isinstance(rid, str) else None


def step_row(record: dict[str, Any]) -> dict[str, Any]:
    """Scalar columns of one interaction.step plus its nested fields as JSON (``detail``).

    ``detail.obs`` is the observation's feature vector: the only input a policy may use.
    """
    obs = record["observation"]
    action = record["action"]
    latency = record["latency_ms"]
    latency_parts = [latency[k] for k in LATENCY_FIELDS]
    features = obs.get("features")
    probs = record.get("action_probs")
    vector = action.get("vector")
    detail = {
        "obs": features,
        "obs_text": obs.get("text"),
        "action_vector": vector,
        "action_text": action.get("text"),
        "propensity": record.get("propensity"),
        "action_probs": probs,
        "latency_ms": dict(zip(LATENCY_FIELDS, latency_parts, strict=True)),
        "slices": record["slices"],
    }
    return {
        "event_id": record["event_id"],
        "episode_id": record["episode_id"],
        "step": record["step"],
        "user_id": record["user_id"],
        "checkpoint": record["checkpoint"],
        "timestamp_ns": record["timestamp_ns"],
        "action": action.get("id"),
        "obs_len": None if features is None else len(features),
        "probs_len": None if probs is None else len(probs),
        "vector_len": None if vector is None else len(vector),
        "latency_total_ms": sum(latency_parts),
        "terminal": record["terminal"],
        "detail": orjson.dumps(detail),
    }


def _dims(record: dict[str, Any]) -> tuple[tuple[str, int], ...]:
    """The ``(dimension, value)`` pairs of a step's action space: its shape."""
    out = []
    features = record["observation"].get("features")
    out.append(("feature_dim", -1 if features is None else len(features)))
    action = record["action"]
    if "vector" in action:
        out.append(("vector_dim", len(action["vector"])))
    probs = record.get("action_probs")
    if probs is not None:
        out.append(("n_actions", len(probs)))
    if "id" in action:
        out.append(("max_action_id", action["id"]))
    out.append(("action_type", 0 if "id" in action else 1))
    return tuple(out)


class _Scanner:
    def __init__(self, src: int, settings: ScanSettings) -> None:
        self.src = src
        self.settings = settings
        self.validators = {
            kind: RecordValidator(
                kind,
                timestamp_min_ns=settings.timestamp_min_ns,
                timestamp_max_ns=settings.timestamp_max_ns,
                max_depth=settings.max_depth,
                max_field_chars=settings.max_field_chars,
            )
            for kind in KIND_TABLE
        }
        self.scrubber = Scrubber(settings.scrub_patterns) if settings.scrub_patterns else None
        self.out = PartitionWriter(
            Path(settings.work_dir) / "scan",
            settings.n_partitions,
            f"{src:05d}",
            settings.batch_size,
        )
        self.seq = 0
        self.shapes: Counter[tuple[tuple[str, int], ...]] = Counter()  # steps per shape
        self._anonymised: dict[str, str] = {}

    def _anonymise(self, value: str) -> str:
        """Keyed hash of an id, memoised: a file holds few distinct users and annotators."""
        out = self._anonymised.get(value)
        if out is None:
            if len(self._anonymised) > 100_000:
                self._anonymised.clear()
            out = self._anonymised[value] = anonymise(value, self.settings.anonymise_key)
        return out

    def quarantine(
        self,
        result: ScanResult,
        *,
        kind: str,
        reason: str,
        message: str,
        source: str,
        position: str,
        raw: bytes | None,
        record_id: str | None,
    ) -> None:
        result.quarantined[(kind, reason)] += 1
        row = {
            "source": source,
            "position": position,
            "record_kind": kind,
            "reason": reason,
            "message": message,
            "record_id": record_id,
            "raw": raw,
            "src": self.src,
            "seq": self.seq,
        }
        self.out.append("quarantine", 0, row)
        if kind == "interaction.step" and record_id is not None:
            part = partition_of(record_id, self.settings.n_partitions)
            self.out.append("rejected", part, {"event_id": record_id})

    def record(self, result: ScanResult, raw: RawRecord) -> None:
        """Validate one record and spill it as a row, or quarantine it; any exception the
        record provokes quarantines that record alone (``record_error``)."""
        kind = raw.kind or "unknown"
        result.read[kind] += 1
        self.seq += 1
        try:
            self._record(result, raw)
        except (OSError, MemoryError):
            raise  # the machine's trouble (disk, memory), not this record's
        except Exception as exc:
            self._reject(
                result, raw, RECORD_ERROR, f"record could not be processed: {exc!r:.300}", None
            )

    def _reject(
        self, result: ScanResult, raw: RawRecord, code: str, message: str, parsed: dict | None
    ) -> None:
        kind = raw.kind or "unknown"
        try:
            record_id = _record_id(kind, parsed, raw.payload) if raw.kind else None
        except Exception:
            record_id = None
        self.quarantine(
            result,
            kind=kind,
            reason=code,
            message=message,
            source=raw.source,
            position=raw.position,
            raw=_raw_bytes(raw.payload),
            record_id=record_id,
        )

    def _record(self, result: ScanResult, raw: RawRecord) -> None:
        if raw.kind is None:
            message = f"topic {raw.topic!r} maps to no record kind (see [ingest].topics)"
            self._reject(result, raw, "unknown_topic", message, None)
            return
        parsed: dict | None = None
        json_bytes = type(raw.payload) is bytes
        try:
            parsed = parse_payload(raw.payload, self.settings.max_depth)
            self.validators[raw.kind].validate(
                parsed,
                decoded_json=json_bytes,
                size_bytes=len(raw.payload) if json_bytes else None,
            )
        except Rejection as rej:
            self._reject(result, raw, rej.code, rej.message, parsed)
            return
        row, shape, slice_keys = self._row(raw.kind, parsed)
        row.update(
            src=self.src,
            seq=self.seq,
            position=raw.position,
            content_hash=content_hash(raw.payload),
            raw=_raw_bytes(raw.payload),
        )
        key = row[ID_FIELD[raw.kind]]
        self.out.append(KIND_TABLE[raw.kind], partition_of(key, self.settings.n_partitions), row)
        if shape is not None:
            self.shapes[shape] += 1
            result.slice_keys.update(slice_keys)

    def _row(self, kind: str, record: dict) -> tuple[dict, tuple | None, list[str]]:
        """The row of a valid record, and for a step its action-space shape and slice keys
        (counted by the caller only once the row is written)."""
        s = self.settings
        if s.drop_fields and kind == "interaction.step":
            record = drop_fields(record, s.drop_fields)
        if self.scrubber is not None:
            record = scrub_record(kind, record, self.scrubber)
        if kind == "interaction.step":
            row = step_row(record)
            if s.anonymise_key is not None:
                row["user_id"] = self._anonymise(row["user_id"])
            return row, _dims(record), list(record["slices"])
        row = dict(record)
        if kind == "preference.pair" and s.anonymise_key is not None:
            row["annotator_id"] = self._anonymise(row["annotator_id"])
        return row, None, []

    def issue(self, result: ScanResult, issue: SourceIssue) -> None:
        self.seq += 1
        self.quarantine(
            result,
            kind="file",
            reason=issue.code,
            message=issue.message,
            source=issue.source,
            position=issue.position,
            raw=issue.raw,
            record_id=None,
        )


@contextmanager
def fewer_gc_passes(young_objects: int = 100_000) -> Iterator[None]:
    """Run Python's cyclic garbage collector less often inside a loop that makes few cycles.

    A scan allocates a few dicts and lists per record and frees nearly all of them by
    reference counting; at the default threshold (700 allocations) the collector's passes
    found nothing and cost ~8% of the scan. Cycles, where a record makes one, are still
    collected, so memory stays bounded."""
    thresholds = gc.get_threshold()
    gc.set_threshold(young_objects, *thresholds[1:])
    try:
        yield
    finally:
        gc.set_threshold(*thresholds)


def scan_source(src: int, path: str, source_name: str, settings: ScanSettings) -> ScanResult:
    """Phase 1 for one file; never raises for damaged input (that becomes quarantine rows)."""
    scanner = _Scanner(src, settings)
    reader = SourceReader(Path(path), settings.topics, source_name=source_name)
    result = ScanResult(src=src, report=reader.report)
    with fewer_gc_passes():
        for item in reader:
            if isinstance(item, SourceIssue):
                scanner.issue(result, item)
            else:
                scanner.record(result, item)
    scanner.out.close()
    for shape, steps in scanner.shapes.items():
        for dimension in shape:
            result.dims[dimension] += steps
    result.report = reader.report
    if scanner.scrubber is not None:
        result.scrubbed = Counter(scanner.scrubber.counts)
    return result
