"""Ingest phase 1: read one source file, validate every record, spill rows to partitions.

Runs in a worker process per file. Everything it decides about a record depends on that
record alone (parse, schema, ranges, privacy), so files can be scanned in any order and in
parallel; cross-record rules (duplicates, joins, episodes) come in later phases.
"""

from __future__ import annotations

import gc
import json
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from itertools import chain
from operator import attrgetter, itemgetter
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import orjson
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.io.partitions import (
    ID_FIELD,
    LATENCY_FIELDS,
    OUTCOME_SCHEMA,
    PROVENANCE,
    STEP_SCHEMA,
    PartitionWriter,
    QuarantineRow,
    WorkLayout,
    partition_of,
    partitions_of,
)
from pipeline.io.privacy import (
    IDENTIFIER_FIELDS,
    Scrubber,
    anonymise,
    drop_fields,
    scrub_record,
    without_surrogates,
)
from pipeline.io.readers import SourceReader
from pipeline.io.reasons import RECORD_ERROR, SECRET_IN_IDENTIFIER, UNKNOWN_TOPIC
from pipeline.io.records import RawRecord, SourceIssue, SourceReport
from pipeline.io.validate import (
    DEFAULT_MAX_DEPTH,
    DEFAULT_MAX_FIELD_CHARS,
    OUTCOME,
    PAIR,
    STEP,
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
    work: WorkLayout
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
    hashed: Counter = field(default_factory=Counter)  # "kind:field" -> identifiers hashed
    scrubbed_fields: Counter = field(default_factory=Counter)  # "kind:field" -> texts scrubbed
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


# msgspec's encoder: 0.25 us for a slices object where orjson.dumps takes 3 us
_encode_json = msgspec.json.Encoder().encode
_decode_json = msgspec.json.Decoder(dict[str, str]).decode


def _values(name: str, items: Sequence[Any]) -> list[Any]:
    return list(map(attrgetter(name), items))


def step_columns(records: Sequence[Any]) -> dict[str, pa.Array]:
    """The columns of valid interaction.steps (decoded as :func:`record_type`, so every number
    is a float) by ``STEP_SCHEMA`` name, before the privacy rules, provenance aside.

    ``obs`` is the observation's feature vector: the only input a policy may use; float32
    is the IEEE rounding of the logged number.
    """
    observations = _values("observation", records)
    actions = _values("action", records)
    latency = _values("latency_ms", records)
    columns = {
        "event_id": _values("event_id", records),
        "episode_id": _values("episode_id", records),
        "step": _values("step", records),
        "user_id": _values("user_id", records),
        "checkpoint": _values("checkpoint", records),
        "timestamp_ns": _values("timestamp_ns", records),
        "action": _values("id", actions),
        "terminal": _values("terminal", records),
        "obs": _values("features", observations),
        "action_vector": _values("vector", actions),
        "obs_text": _values("text", observations),
        "action_text": _values("text", actions),
        "propensity": _values("propensity", records),
        "action_probs": _values("action_probs", records),
        **{f"latency_{name}_ms": _values(name, latency) for name in LATENCY_FIELDS},
        "slices": list(map(_encode_json, _values("slices", records))),
    }
    return {
        name: pa.array(values, STEP_SCHEMA.field(name).type) for name, values in columns.items()
    }


def outcome_columns(records: Sequence[Any]) -> dict[str, pa.Array]:
    """The columns of valid interaction.outcomes by ``OUTCOME_SCHEMA`` name, provenance aside."""
    names = ("event_id", "kind", "value", "timestamp_ns")
    return {
        name: pa.array(_values(name, records), OUTCOME_SCHEMA.field(name).type) for name in names
    }


def shape_counts(columns: Mapping[str, pa.Array]) -> Counter[tuple]:
    """Steps per shape: (action id, feature count, probability count, vector length), None
    where absent, from :func:`step_columns`."""
    shapes = pa.table(
        {
            "action": columns["action"],
            "features": pc.list_value_length(columns["obs"]),
            "probs": pc.list_value_length(columns["action_probs"]),
            "vector": pc.list_value_length(columns["action_vector"]),
        }
    )
    grouped = shapes.group_by(shapes.column_names, use_threads=False).aggregate([([], "count_all")])
    keys = zip(*(grouped[name].to_pylist() for name in shapes.column_names), strict=True)
    return Counter(dict(zip(keys, grouped["count_all"].to_pylist(), strict=True)))


def action_space_shape(shape: tuple) -> tuple[tuple[str, int], ...]:
    """The ``(dimension, value)`` pairs of a step's action space, from its shape
    (:func:`shape_counts`)."""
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


@dataclass
class Privatised:
    """What the privacy rules did to a batch of steps or outcomes: the matches scrubbed per
    pattern, the values hashed and texts scrubbed per ``"kind:field"``, and the slice keys
    as written."""

    matches: Counter = field(default_factory=Counter)
    hashed: Counter = field(default_factory=Counter)
    scrubbed: Counter = field(default_factory=Counter)
    slice_keys: set[str] = field(default_factory=set)


@dataclass
class IdentifierHits:
    """A batch's identifiers that match a scrub pattern: per field, the rows holding one, and
    the matching strings themselves (slice keys and values one by one)."""

    strings: set[str]
    rows: dict[str, np.ndarray] = field(default_factory=dict)
    texts: list[np.ndarray] = field(default_factory=list)  # per text column: rows with a match


# A valid step or outcome waiting for its batch: (record, seq, raw, semantic rules checked).
Pending = tuple[Any, int, RawRecord, bool]
# Records decoded and checked together: few enough to stay in the CPU's caches (2,048 steps
# took 7.8 us each to decode, check and make columns of; 20,000 at once took 11.4 us each).
# The partition writer still writes batch_size rows at a time. Long payloads make a batch
# of fewer rows (CHECK_BATCH_BYTES), far below Arrow's 2 GiB per binary column.
CHECK_BATCH_ROWS = 2048
CHECK_BATCH_BYTES = 64 << 20
COLUMNS = {STEP: step_columns, OUTCOME: outcome_columns}
TEXT_COLUMNS = {"obs_text": "observation.text", "action_text": "action.text"}  # scrubbed


class _Scanner:
    """Scans one file's records in order. Steps and outcomes are decoded one by one and then
    handled ``CHECK_BATCH_ROWS`` at a time: semantic rules as column checks, privacy rules on
    columns, each batch split by partition in Arrow. Pairs and prompts go row by row."""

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
            settings.work.scan,
            settings.n_partitions,
            f"{src:05d}",
            settings.batch_size,
        )
        # the fast path: JSON steps and outcomes within max_field_chars, no drop_fields
        fast_kinds = () if settings.drop_fields else (STEP, OUTCOME)
        self.fast = {kind: record_type(kind).decode for kind in fast_kinds}
        self.max_chars = settings.max_field_chars
        self.check_rows = min(CHECK_BATCH_ROWS, settings.batch_size)
        self.seq = 0
        self.pending: dict[str, list[Pending]] = {STEP: [], OUTCOME: []}
        self.pending_bytes = dict.fromkeys(self.pending, 0)  # of the JSON payloads pending
        self.shapes: Counter[tuple] = Counter()  # steps per shape (shape_counts)
        self._anonymised: dict[str, str] = {}

    def _anonymise(self, value: str) -> str:
        """Keyed hash of an id, memoised: a file holds few distinct users and annotators."""
        out = self._anonymised.get(value)
        if out is None:
            if len(self._anonymised) > 100_000:
                self._anonymised.clear()
            out = self._anonymised[value] = anonymise(value, self.settings.anonymise_key)
        return out

    def quarantine(self, result: ScanResult, row: QuarantineRow) -> None:
        """Write a quarantine row; a rejected step's id goes to ``rejected`` too, so that the
        join tells its outcomes from orphans."""
        result.quarantined[(row.record_kind, row.reason)] += 1
        row.write(self.out, len(row.raw or b""))
        if row.record_kind == STEP and row.record_id is not None:
            event_id = self._identifier(row.record_id)  # as its outcomes' event_id is written
            part = partition_of(event_id, self.settings.n_partitions)
            self.out.append("rejected", part, {"event_id": event_id})

    def record(self, result: ScanResult, raw: RawRecord) -> None:
        """Validate one record and queue it for its batch (or spill its row), or quarantine
        it; any exception the record provokes quarantines that record alone
        (``record_error``)."""
        kind = raw.kind or "unknown"
        result.read[kind] += 1
        self.seq += 1
        pending = self.pending.get(kind)
        try:
            record = self._decoded(raw)
            checked = record is None
            if checked:
                record = self._validated(result, raw, self.seq)
                if record is None:
                    return
            if pending is None:
                self._spill_row(result, raw, record)
                return
            pending.append((record, self.seq, raw, checked))
        except (OSError, MemoryError):
            raise  # the machine's trouble (disk, memory), not this record's
        except Exception as exc:
            self._failed(result, raw, self.seq, exc)
            return
        if type(raw.payload) is bytes:
            self.pending_bytes[kind] += len(raw.payload)
        if len(pending) >= self.check_rows or self.pending_bytes[kind] >= CHECK_BATCH_BYTES:
            self.spill(result, kind)

    def _failed(self, result: ScanResult, raw: RawRecord, seq: int, exc: Exception) -> None:
        # the exception's type only: its text may quote a value of the record
        message = f"record could not be processed: {type(exc).__name__}"
        self._reject(result, raw, RECORD_ERROR, message, None, seq)

    def _decoded(self, raw: RawRecord) -> Any | None:
        """The fast path: a JSON step or outcome decoded and structurally checked in one typed
        decode (its semantic rules follow as column checks). None sends the record down the
        precise path, which alone rejects, so the fast path only has to be never more lenient
        than it."""
        decode = self.fast.get(raw.kind)
        payload = raw.payload
        if decode is None or type(payload) is not bytes or len(payload) > self.max_chars:
            return None
        return decode(payload)

    def _validated(self, result: ScanResult, raw: RawRecord, seq: int) -> Any | None:
        """The precise path: the record parsed and validated, or None once quarantined.

        Steps (after ``drop_fields``) and outcomes come back as the fast path's types."""
        if raw.kind is None:
            message = f"topic {raw.topic!r} maps to no record kind (see [ingest].topics)"
            self._reject(result, raw, UNKNOWN_TOPIC, message, None, seq)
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
            self._reject(result, raw, rej.code, rej.message, parsed, seq)
            return None
        if raw.kind == STEP and self.settings.drop_fields:
            parsed = drop_fields(parsed, self.settings.drop_fields)
        if raw.kind in (STEP, OUTCOME):
            return record_type(raw.kind).convert(parsed)
        return parsed

    def _reject(
        self,
        result: ScanResult,
        raw: RawRecord,
        code: str,
        message: str,
        parsed: dict | None,
        seq: int,
    ) -> None:
        kind = raw.kind or "unknown"
        try:
            record_id = _record_id(kind, parsed, raw.payload) if raw.kind else None
        except Exception:
            record_id = None
        payload = _raw_bytes(raw.payload)
        row = QuarantineRow(
            raw.source, raw.position, kind, code, message, record_id, payload, self.src, seq
        )
        self.quarantine(result, row)

    def spill(self, result: ScanResult, kind: str) -> None:
        """Write the pending steps or outcomes as one batch."""
        rows, self.pending[kind] = self.pending[kind], []
        self.pending_bytes[kind] = 0
        if rows:
            self._spill_rows(result, kind, rows)

    def _spill_rows(self, result: ScanResult, kind: str, rows: list[Pending]) -> None:
        """Check, privatise and write ``rows``. Where building the batch raises, its halves
        are tried apart, down to the one record that provokes it (``record_error``)."""
        records = list(map(itemgetter(0), rows))
        try:
            columns = COLUMNS[kind](records)
        except (OSError, MemoryError):
            raise
        except Exception as exc:
            self._split(result, kind, rows, exc)
            return
        kept = self._rules_kept(result, kind, rows, columns)
        if kept is not None:
            rows = [(rows[i][0], rows[i][1], rows[i][2], True) for i in kept]
            records = list(map(itemgetter(0), rows))
        try:
            if kept is not None:
                taken = pa.array(kept, pa.int64())
                columns = {name: column.take(taken) for name, column in columns.items()}
            if self.scrubber is not None and self.settings.anonymise_key is None:
                rows, records, columns = self._unhashable_refused(
                    result, kind, rows, records, columns
                )
            done = self._private(kind, columns)
            batch = self._batch(kind, rows, columns)
            partitions = partitions_of(columns["event_id"].to_pylist(), self.out.n)
            shapes = shape_counts(columns) if kind == STEP else None
        except (OSError, MemoryError):
            raise
        except Exception as exc:
            self._split(result, kind, [(r, s, raw, True) for r, s, raw, _ in rows], exc)
            return
        if done.matches:
            self.scrubber.counts.update(done.matches)
        result.hashed.update(done.hashed)
        result.scrubbed_fields.update(done.scrubbed)
        if shapes is not None:
            self.shapes.update(shapes)
            result.slice_keys.update(done.slice_keys)
        self.out.append_partitioned(KIND_TABLE[kind], partitions, batch)

    def _split(self, result: ScanResult, kind: str, rows: list[Pending], exc: Exception) -> None:
        if len(rows) == 1:
            _record, seq, raw, _checked = rows[0]
            self._failed(result, raw, seq, exc)
            return
        half = len(rows) // 2
        self._spill_rows(result, kind, rows[:half])
        self._spill_rows(result, kind, rows[half:])

    def _rules_kept(
        self, result: ScanResult, kind: str, rows: list[Pending], columns: dict[str, pa.Array]
    ) -> list[int] | None:
        """The semantic rules as column checks; each suspect not yet checked goes down the
        precise path, which quarantines it or not. The rows kept, or None for all of them."""
        validator = self.validators[kind]
        try:
            if kind == STEP:
                suspects = validator.step_suspects(
                    columns["action"],
                    columns["action_vector"],
                    columns["obs"],
                    columns["propensity"],
                    columns["action_probs"],
                    columns["timestamp_ns"],
                )
            else:
                suspects = validator.outcome_suspects(columns["value"], columns["timestamp_ns"])
        except Exception:  # a check that cannot run suspects every row
            suspects = np.ones(len(rows), dtype=bool)
        refused = set()
        for i in np.flatnonzero(suspects).tolist():
            _record, seq, raw, checked = rows[i]
            if checked:
                continue
            try:
                if self._validated(result, raw, seq) is None:
                    refused.add(i)
            except (OSError, MemoryError):
                raise
            except Exception as exc:
                self._failed(result, raw, seq, exc)
                refused.add(i)
        if not refused:
            return None
        return [i for i in range(len(rows)) if i not in refused]

    def _private(self, kind: str, columns: dict[str, pa.Array]) -> Privatised:
        """Apply the privacy rules to a batch's columns in place: user ids anonymised,
        identifiers that match a scrub pattern replaced by their keyed hash, free text
        scrubbed. Each rule screens whole columns (:meth:`Scrubber.matching`); only the
        values it finds are handled one by one."""
        done = Privatised()
        key = self.settings.anonymise_key
        if kind == STEP and key is not None:
            ids = columns["user_id"]
            unique = pc.unique(ids)
            pseudonyms = pa.array(list(map(self._anonymise, unique.to_pylist())), pa.string())
            columns["user_id"] = pseudonyms.take(pc.index_in(ids, value_set=unique))
        if self.scrubber is not None:
            text_columns = TEXT_COLUMNS if kind == STEP else {}
            texts = [columns[name] for name in text_columns]
            hits = self._identifier_hits(kind, columns, texts, identifiers=key is not None)
            for name, rows in hits.rows.items():
                if rows.any():
                    done.hashed[f"{kind}:{name}"] += self._hash_identifiers(
                        name, rows, columns, hits.strings
                    )
            for (name, path), found in zip(text_columns.items(), hits.texts, strict=True):
                logged = columns[name]
                columns[name], matches = self.scrubber.scrub_array(logged, found)
                if matches:
                    done.matches.update(matches)
                    changed = pc.sum(pc.not_equal(logged, columns[name])).as_py()
                    done.scrubbed[f"{kind}:{path}"] += changed or 0
        if kind == STEP:
            distinct = pc.unique(columns["slices"]).to_pylist()
            done.slice_keys = {k for text in distinct for k in _decode_json(text)}
        return done

    def _identifier_hits(
        self,
        kind: str,
        columns: dict[str, pa.Array],
        texts: Sequence[pa.Array] = (),
        *,
        identifiers: bool = True,
    ) -> IdentifierHits:
        """The identifiers of a batch (:data:`IDENTIFIER_FIELDS`; none unless ``identifiers``)
        that match a scrub pattern, and which of the ``texts`` hold a match: each distinct
        identifier (for ``slices``: each key and value of each distinct object) and each text
        screened in one pass of :meth:`Scrubber.matching` over them all (Arrow compiles the
        patterns once per pass)."""
        names = IDENTIFIER_FIELDS[kind] if identifiers else ()
        distinct = {name: pc.unique(columns[name]) for name in names}
        screened: list[pa.Array] = []
        owners: dict[str, np.ndarray] = {}  # per field: the distinct value of each string
        for name, values in distinct.items():
            if name == "slices":
                items = [
                    list(chain.from_iterable(_decode_json(t).items())) for t in values.to_pylist()
                ]
                owners[name] = np.repeat(np.arange(len(items)), list(map(len, items)))
                screened.append(pa.array(list(chain.from_iterable(items)), pa.string()))
            else:
                owners[name] = np.arange(len(values))
                screened.append(values)
        n = sum(map(len, screened))
        everything = pa.concat_arrays([*screened, *texts]) if screened or texts else None
        found = self.scrubber.matching(everything) if everything is not None else np.zeros(0, bool)
        matches = np.flatnonzero(found[:n])
        strings = set(everything.take(pa.array(matches)).to_pylist()) if len(matches) else set()
        hits = IdentifierHits(strings=strings)
        start = n
        for text in texts:
            hits.texts.append(found[start : start + len(text)])
            start += len(text)
        start = 0
        for name, values in distinct.items():
            owner = owners[name]
            matched = np.zeros(len(values), dtype=bool)
            matched[owner[found[start : start + len(owner)]]] = True
            start += len(owner)
            if not matched.any():
                hits.rows[name] = np.zeros(len(columns[name]), dtype=bool)
                continue
            value_set = values.filter(pa.array(matched))
            rows = pc.is_in(columns[name], value_set=value_set)
            hits.rows[name] = rows.to_numpy(zero_copy_only=False)
        return hits

    def _hash_identifiers(
        self, name: str, rows: np.ndarray, columns: dict[str, pa.Array], strings: set[str]
    ) -> int:
        """Replace the identifiers of ``rows`` that are among the matching ``strings`` by
        their keyed hashes (a slice's key and value each on its own); the strings replaced."""
        column = columns[name]
        values = column.filter(pa.array(rows)).to_pylist()
        if name != "slices":
            hashed, n = list(map(self._anonymise, values)), len(values)
        else:
            screened: dict[bytes, tuple[bytes, int]] = {}
            for text in set(values):
                pairs, changed = {}, 0
                for k, v in _decode_json(text).items():
                    changed += (k in strings) + (v in strings)
                    k = self._anonymise(k) if k in strings else k
                    pairs[k] = self._anonymise(v) if v in strings else v
                screened[text] = (_encode_json(pairs), changed)
            hashed = [screened[text][0] for text in values]
            n = sum(screened[text][1] for text in values)
        columns[name] = pc.replace_with_mask(column, pa.array(rows), pa.array(hashed, column.type))
        return n

    def _identifier(self, value: str) -> str:
        """An identifier as the datasets keep it: its keyed hash where it matches a scrub
        pattern (decided as for a column), else itself."""
        if self.scrubber is None or self.settings.anonymise_key is None:
            return value
        return self._anonymise(value) if self.scrubber.found(value) else value

    def _unhashable_refused(
        self,
        result: ScanResult,
        kind: str,
        rows: list[Pending],
        records: list[Any],
        columns: dict[str, pa.Array],
    ) -> tuple[list[Pending], list[Any], dict[str, pa.Array]]:
        """Without an anonymisation key no identifier can be hashed: quarantine the rows
        whose identifier matches a scrub pattern (``secret_in_identifier``); the rest."""
        refused = np.zeros(len(rows), dtype=bool)
        for name, hits in self._identifier_hits(kind, columns).rows.items():
            for i in np.flatnonzero(hits & ~refused).tolist():
                _record, seq, raw, _checked = rows[i]
                self._reject(result, raw, SECRET_IN_IDENTIFIER, _unhashable(name), None, seq)
            refused |= hits
        if not refused.any():
            return rows, records, columns
        kept = np.flatnonzero(~refused)
        taken = pa.array(kept, pa.int64())
        columns = {name: column.take(taken) for name, column in columns.items()}
        return [rows[i] for i in kept.tolist()], [records[i] for i in kept.tolist()], columns

    def _batch(
        self, kind: str, rows: list[Pending], columns: dict[str, pa.Array]
    ) -> pa.RecordBatch:
        raws = list(map(itemgetter(2), rows))
        provenance = {
            "src": pa.array(np.full(len(rows), self.src, dtype=np.int32)),
            "seq": pa.array(list(map(itemgetter(1), rows)), pa.int64()),
            "position": pa.array(_values("position", raws), pa.string()),
            "raw": pa.array([_raw_bytes(raw.payload) for raw in raws], pa.binary()),
        }
        schema = STEP_SCHEMA if kind == STEP else OUTCOME_SCHEMA
        arrays = {**columns, **provenance}
        return pa.RecordBatch.from_arrays([arrays[name] for name in schema.names], schema=schema)

    def _spill_row(self, result: ScanResult, raw: RawRecord, record: dict[str, Any]) -> None:
        """Apply the privacy rules to a valid pair or prompt and append its row."""
        kind = raw.kind
        row = dict(record)
        hashed: list[str] = []
        scrubbed: Counter[str] = Counter()
        if self.scrubber is not None:
            hashed = [n for n in IDENTIFIER_FIELDS[kind] if self._matches(row.get(n))]
            if hashed and self.settings.anonymise_key is None:
                message = _unhashable(hashed[0])
                self._reject(result, raw, SECRET_IN_IDENTIFIER, message, None, self.seq)
                return
            for name in hashed:
                row[name] = self._anonymise(row[name])
            row = scrub_record(kind, row, self.scrubber, scrubbed)
        if kind == PAIR and self.settings.anonymise_key is not None:
            row["annotator_id"] = self._anonymise(row["annotator_id"])
        provenance = (self.src, self.seq, raw.position, _raw_bytes(raw.payload))
        row.update(zip(PROVENANCE_NAMES, provenance, strict=True))
        key = row[ID_FIELD[kind]]
        part = partition_of(key, self.settings.n_partitions)
        self.out.append(KIND_TABLE[kind], part, row, len(row["raw"]))
        result.hashed.update(f"{kind}:{name}" for name in hashed)
        result.scrubbed_fields.update({f"{kind}:{path}": n for path, n in scrubbed.items()})

    def _matches(self, value: Any) -> bool:
        return isinstance(value, str) and self.scrubber.found(value)

    def issue(self, result: ScanResult, issue: SourceIssue) -> None:
        self.seq += 1
        row = QuarantineRow(
            source=issue.source,
            position=issue.position,
            record_kind="file",
            reason=issue.code,
            message=issue.message,
            record_id=None,
            raw=issue.raw,
            src=self.src,
            seq=self.seq,
        )
        self.quarantine(result, row)

    def close(self, result: ScanResult) -> None:
        """Write what is pending and close the partition files."""
        for kind in self.pending:
            self.spill(result, kind)
        self.out.close()


def _unhashable(name: str) -> str:
    return (
        f"{name}: matches a scrub pattern; an identifier is kept only as its keyed hash, and "
        f"there is no key with [ingest].anonymise = false"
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
    scanner.close(result)
    for shape, steps in scanner.shapes.items():
        for dimension in action_space_shape(shape):
            result.dims[dimension] += steps
    result.report = reader.report
    if scanner.scrubber is not None:
        result.scrubbed = Counter(scanner.scrubber.counts)
    return result
