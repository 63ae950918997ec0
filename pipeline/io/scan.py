"""Ingest phase 1: read one source file, validate every record, spill rows to partitions.

Runs in a worker process per file. Everything it decides about a record depends on that
record alone (parse, schema, ranges, privacy), so files can be scanned in any order and in
parallel; cross-record rules (duplicates, joins, episodes) come in later phases.
"""

from __future__ import annotations

import gc
import json
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from operator import attrgetter
from pathlib import Path
from typing import Any

import orjson

from pipeline.io.partitions import LATENCY_FIELDS, PROVENANCE, PartitionWriter, partition_of
from pipeline.io.privacy import (
    Scrubber,
    anonymise,
    drop_fields,
    scrub_record,
    scrub_struct,
    without_surrogates,
)
from pipeline.io.readers import SourceReader
from pipeline.io.records import RawRecord, SourceIssue, SourceReport
from pipeline.io.validate import (
    DEFAULT_MAX_DEPTH,
    DEFAULT_MAX_FIELD_CHARS,
    OUTCOME,
    PAIR,
    RECORD_ERROR,
    STEP,
    UNKNOWN_TOPIC,
    RecordValidator,
    Rejection,
    parse_payload,
    record_type,
)

KIND_TABLE = {
    "interaction.step": "steps",
    "interaction.outcome": "outcomes",
    "preference.pair": "pairs",
    "task.prompt": "prompts",
}
PROVENANCE_NAMES = tuple(name for name, _type in PROVENANCE)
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


def _raw_bytes(payload: bytes | dict) -> bytes:
    """A record as logged: its bytes (JSON sources), or its canonical JSON (decoded Parquet or
    protobuf rows, keys sorted). Two copies are exact duplicates when these agree."""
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
    return without_surrogates(rid) if isinstance(rid, str) else None


_LATENCY_PARTS = attrgetter(*LATENCY_FIELDS)


def step_row(record: Any, user_id: str) -> tuple[tuple, tuple]:
    """The columns of one valid interaction.step (decoded as :func:`record_type`, so every
    number is a float) in ``STEP_SCHEMA`` order, provenance aside; and its shape: (action id,
    feature count, probability count, vector length), None where absent.

    ``obs`` is the observation's feature vector: the only input a policy may use; float32
    is the IEEE rounding of the logged number.
    """
    obs = record.observation
    action = record.action
    features = obs.features
    probs = record.action_probs
    vector = action.vector
    row = (
        record.event_id,
        record.episode_id,
        record.step,
        user_id,
        record.checkpoint,
        record.timestamp_ns,
        action.id,
        record.terminal,
        features,
        vector,
        obs.text,
        action.text,
        record.propensity,
        probs,
        *_LATENCY_PARTS(record.latency_ms),
        orjson.dumps(record.slices),
    )
    shape = (
        action.id,
        None if features is None else len(features),
        None if probs is None else len(probs),
        None if vector is None else len(vector),
    )
    return row, shape


def outcome_row(record: Any) -> tuple:
    """The columns of one valid interaction.outcome in ``OUTCOME_SCHEMA`` order."""
    return record.event_id, record.kind, record.value, record.timestamp_ns


def action_space_shape(shape: tuple) -> tuple[tuple[str, int], ...]:
    """The ``(dimension, value)`` pairs of a step's action space, from its shape
    (:func:`step_row`)."""
    action_id, n_features, n_probs, n_vector = shape
    out = [("feature_dim", -1 if n_features is None else n_features)]
    if n_vector is not None:
        out.append(("vector_dim", n_vector))
    if n_probs is not None:
        out.append(("n_actions", n_probs))
    if action_id is not None:
        out.append(("max_action_id", action_id))
    out.append(("action_type", 0 if action_id is not None else 1))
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
        # the fast path: JSON steps and outcomes within max_field_chars, no drop_fields
        fast_kinds = () if settings.drop_fields else (STEP, OUTCOME)
        self.fast = {kind: record_type(kind).decode for kind in fast_kinds}
        self.max_chars = settings.max_field_chars
        self.seq = 0
        self.shapes: Counter[tuple] = Counter()  # steps per shape (step_row)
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
            record = self._decoded(raw)
            if record is None:
                record = self._validated(result, raw)
            if record is not None:
                self._spill(result, raw, record)
        except (OSError, MemoryError):
            raise  # the machine's trouble (disk, memory), not this record's
        except Exception as exc:
            self._reject(
                result, raw, RECORD_ERROR, f"record could not be processed: {exc!r:.300}", None
            )

    def _decoded(self, raw: RawRecord) -> Any | None:
        """The fast path: a JSON step or outcome decoded and checked in one typed decode plus
        its semantic rules. None sends the record down the precise path, which alone
        rejects, so the fast path only has to be never more lenient than it."""
        decode = self.fast.get(raw.kind)
        payload = raw.payload
        if decode is None or type(payload) is not bytes or len(payload) > self.max_chars:
            return None
        record = decode(payload)
        if record is None:
            return None
        validator = self.validators[raw.kind]
        try:
            if raw.kind == STEP:
                action = record.action
                validator.check_step(
                    action.id,
                    action.vector is not None,
                    record.propensity,
                    record.action_probs,
                    record.timestamp_ns,
                )
            else:
                validator.check_outcome(record.value, record.timestamp_ns)
        except Rejection:
            return None
        return record

    def _validated(self, result: ScanResult, raw: RawRecord) -> Any | None:
        """The precise path: the record parsed and validated, or None once quarantined.

        Steps (after ``drop_fields``) and outcomes come back as the fast path's types."""
        if raw.kind is None:
            message = f"topic {raw.topic!r} maps to no record kind (see [ingest].topics)"
            self._reject(result, raw, UNKNOWN_TOPIC, message, None)
            return None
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
            return None
        if raw.kind == STEP and self.settings.drop_fields:
            parsed = drop_fields(parsed, self.settings.drop_fields)
        if raw.kind in (STEP, OUTCOME):
            return record_type(raw.kind).convert(parsed)
        return parsed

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

    def _spill(self, result: ScanResult, raw: RawRecord, record: Any) -> None:
        """Apply the privacy rules to a valid record and append its row to its partition."""
        kind = raw.kind
        provenance = (self.src, self.seq, raw.position, _raw_bytes(raw.payload))
        if kind == STEP:
            if self.scrubber is not None:
                record = scrub_struct(kind, record, self.scrubber)
            user_id = record.user_id
            if self.settings.anonymise_key is not None:
                user_id = self._anonymise(user_id)
            row, shape = step_row(record, user_id)
            self.out.append_values("steps", self._partition(record.event_id), row + provenance)
            self.shapes[shape] += 1
            result.slice_keys.update(record.slices)
            return
        if kind == OUTCOME:
            row = outcome_row(record)
            self.out.append_values("outcomes", self._partition(record.event_id), row + provenance)
            return
        if self.scrubber is not None:
            record = scrub_record(kind, record, self.scrubber)
        row = dict(record)
        if kind == PAIR and self.settings.anonymise_key is not None:
            row["annotator_id"] = self._anonymise(row["annotator_id"])
        row.update(zip(PROVENANCE_NAMES, provenance, strict=True))
        key = row[ID_FIELD[kind]]
        self.out.append(KIND_TABLE[kind], self._partition(key), row)

    def _partition(self, key: str) -> int:
        return partition_of(key, self.settings.n_partitions)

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
        for dimension in action_space_shape(shape):
            result.dims[dimension] += steps
    result.report = reader.report
    if scanner.scrubber is not None:
        result.scrubbed = Counter(scanner.scrubber.counts)
    return result
