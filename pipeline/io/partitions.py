"""Row buffers spilled to hash partitions as Arrow IPC files.

Ingest never holds a whole input in memory: phase 1 appends validated rows to per-partition
buffers that are flushed every ``batch_size`` rows; later phases load one partition at a time.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc

LATENCY_FIELDS = ("queue", "prefill", "decode", "network", "render")
# the id column of each record kind's table: what duplicates and partitions are keyed by
ID_FIELD = {
    "interaction.step": "event_id",
    "interaction.outcome": "event_id",
    "preference.pair": "pair_id",
    "task.prompt": "prompt_id",
}
QUARANTINE = "quarantine"

# Where a row came from (source index, record number, position text) and its payload.
PROVENANCE = [
    ("src", pa.int32()),
    ("seq", pa.int64()),
    ("position", pa.string()),
    # the payload as logged (JSON sources) or a typed row's canonical JSON: what duplicates
    # are compared by, and what the quarantine keeps
    ("raw", pa.binary()),
]
STEP_SCHEMA = pa.schema(
    [
        ("event_id", pa.string()),
        ("episode_id", pa.string()),
        ("step", pa.int64()),
        ("user_id", pa.string()),
        ("checkpoint", pa.string()),
        ("timestamp_ns", pa.int64()),
        ("action", pa.int64()),
        ("terminal", pa.bool_()),
        # the nested fields, after privacy rules
        ("obs", pa.list_(pa.float32())),
        ("action_vector", pa.list_(pa.float32())),
        ("obs_text", pa.string()),
        ("action_text", pa.string()),
        ("propensity", pa.float64()),
        ("action_probs", pa.list_(pa.float64())),
        *[(f"latency_{name}_ms", pa.float64()) for name in LATENCY_FIELDS],
        # a JSON object: the dataset's slice keys are known only once every file is scanned
        ("slices", pa.binary()),
    ]
    + PROVENANCE
)
OUTCOME_SCHEMA = pa.schema(
    [
        ("event_id", pa.string()),
        ("kind", pa.string()),
        ("value", pa.float64()),
        ("timestamp_ns", pa.int64()),
    ]
    + PROVENANCE
)
PAIR_SCHEMA = pa.schema(
    [
        ("pair_id", pa.string()),
        ("prompt", pa.string()),
        ("chosen", pa.string()),
        ("rejected", pa.string()),
        ("annotator_id", pa.string()),
        ("margin", pa.float64()),
        ("prompt_id", pa.string()),
        ("timestamp_ns", pa.int64()),
    ]
    + PROVENANCE
)
PROMPT_SCHEMA = pa.schema(
    [
        ("prompt_id", pa.string()),
        ("prompt", pa.string()),
        ("answer", pa.string()),
        ("task_type", pa.string()),
        ("timestamp_ns", pa.int64()),
    ]
    + PROVENANCE
)
QUARANTINE_SCHEMA = pa.schema(
    [
        ("source", pa.string()),
        ("position", pa.string()),
        ("record_kind", pa.string()),
        ("reason", pa.string()),
        ("message", pa.string()),
        ("record_id", pa.string()),
        ("raw", pa.binary()),
        ("src", pa.int32()),
        ("seq", pa.int64()),
    ]
)


class QuarantineRow(NamedTuple):
    """One row of the ``quarantine`` table (``QUARANTINE_SCHEMA``), as every phase writes it.

    ``record_kind`` is ``"file"`` for a damaged region of a source; ``raw`` the payload as
    logged (the privacy rules decide what of it is published)."""

    source: str
    position: str
    record_kind: str
    reason: str
    message: str
    record_id: str | None
    raw: bytes | None
    src: int
    seq: int

    def write(self, writer: PartitionWriter, nbytes: int = 0) -> None:
        """Append the row to ``writer``'s quarantine (one partition)."""
        writer.append(QUARANTINE, 0, self._asdict(), nbytes)


# Ids of steps rejected before the join, so their outcomes are told apart from orphans.
REJECTED_SCHEMA = pa.schema([("event_id", pa.string())])

SCHEMAS: dict[str, pa.Schema] = {
    "steps": STEP_SCHEMA,
    "outcomes": OUTCOME_SCHEMA,
    "pairs": PAIR_SCHEMA,
    "prompts": PROMPT_SCHEMA,
    QUARANTINE: QUARANTINE_SCHEMA,
    "rejected": REJECTED_SCHEMA,
}


@dataclass(frozen=True)
class WorkLayout:
    """The work directory of one ingest: where each phase writes, named once."""

    root: Path

    @property
    def scan(self) -> Path:
        """Phase 1: rows by event-id partition, its quarantine, the ids of rejected steps."""
        return self.root / "scan"

    @property
    def joined(self) -> Path:
        """Phase 2: joined steps by episode partition, pairs and prompts by id partition."""
        return self.root / "joined"

    @property
    def join_quarantine(self) -> Path:
        return self.root / "quarantine2"

    @property
    def assemble_quarantine(self) -> Path:
        return self.root / "quarantine3"

    @property
    def quarantines(self) -> tuple[Path, ...]:
        """Every phase's quarantine partitions, in phase order."""
        return (self.scan, self.join_quarantine, self.assemble_quarantine)

    def final(self, dataset: str, split: str) -> Path:
        """Phase 3: the Arrow files of one split of a final dataset."""
        return self.root / "final" / dataset / split

    @property
    def quarantine_file(self) -> Path:
        """The quarantine, every phase's rows sanitised, as one Arrow stream."""
        return self.root / "final" / "quarantine.arrow"


def partition_of(key: str, n_partitions: int) -> int:
    """Stable partition of a key (independent of Python's hash seed)."""
    return zlib.crc32(key.encode("utf-8", "surrogatepass")) % n_partitions


def partitions_of(keys: Sequence[str], n_partitions: int) -> np.ndarray:
    """:func:`partition_of` of every key, as an int64 array."""
    if n_partitions == 1:
        return np.zeros(len(keys), dtype=np.int64)
    crc32 = zlib.crc32
    hashes = [crc32(key.encode("utf-8", "surrogatepass")) for key in keys]
    return np.array(hashes, dtype=np.int64) % n_partitions


class RowBuffer:
    """Rows of one table for one partition, each a tuple in schema order (None is null).

    Tuples, not dicts: a batch is built by transposing them (``zip``, in C) and converting
    each column once, which costs a fraction of ``RecordBatch.from_pylist`` on dicts."""

    def __init__(self, schema: pa.Schema) -> None:
        self.schema = schema
        self.names = schema.names
        self.held: list[tuple] = []

    @property
    def rows(self) -> int:
        return len(self.held)

    def append(self, row: dict) -> None:
        """A row by column name; a missing column is null."""
        self.held.append(tuple(map(row.get, self.names)))

    def take(self) -> pa.RecordBatch:
        """The rows held (at least one) as a batch; the buffer is left empty."""
        held, self.held = self.held, []
        columns = zip(*held, strict=True)
        arrays = [pa.array(c, type=f.type) for c, f in zip(columns, self.schema, strict=True)]
        return pa.RecordBatch.from_arrays(arrays, schema=self.schema)


# Bytes a writer holds at most (of batches, and of payloads in rows): long texts make rows
# of any size, and one Arrow binary or string column holds at most 2 GiB.
FLUSH_BYTES = 256 << 20


class PartitionWriter:
    """Append-only Arrow IPC files ``<dir>/p<k>/<table>-<tag>.arrow``.

    Buffers are flushed when the rows held across *all* partitions reach ``batch_size`` (or
    the bytes held reach ``FLUSH_BYTES``), so memory is bounded whatever the number of
    partitions.
    """

    def __init__(self, root: Path, n_partitions: int, tag: str, batch_size: int) -> None:
        self.root = root
        self.n = n_partitions
        self.tag = tag
        self.batch_size = batch_size
        self.buffers: dict[tuple[str, int], RowBuffer] = {}
        self.writers: dict[tuple[str, int], ipc.RecordBatchFileWriter] = {}
        # per table, batches of rows with each row's partition (append_partitioned)
        self.batches: dict[str, list[tuple[pa.RecordBatch, np.ndarray]]] = {}
        self.buffered = self.buffered_bytes = 0

    def path(self, table: str, partition: int) -> Path:
        return self.root / f"p{partition:05d}" / f"{table}-{self.tag}.arrow"

    def _buffer(self, table: str, partition: int) -> RowBuffer:
        key = (table, partition)
        buf = self.buffers.get(key)
        if buf is None:
            buf = self.buffers[key] = RowBuffer(SCHEMAS[table])
        return buf

    def _appended(self, rows: int, nbytes: int) -> None:
        self.buffered += rows
        self.buffered_bytes += nbytes
        if self.buffered >= self.batch_size or self.buffered_bytes >= FLUSH_BYTES:
            self.flush()

    def append(self, table: str, partition: int, row: dict, nbytes: int = 0) -> None:
        """Append a row by column name (a missing column is null); ``nbytes``: its size, where
        it may be large (a payload)."""
        self._buffer(table, partition).append(row)
        self._appended(1, nbytes)

    def flush(self) -> None:
        """Write every non-empty buffer as one batch."""
        for key in self.buffers:
            self._flush(key)
        batches, self.batches = self.batches, {}
        for table, held in batches.items():
            self._flush_partitioned(table, held)
        self.buffered = self.buffered_bytes = 0

    def append_batch(self, table: str, partition: int, batch: pa.RecordBatch) -> None:
        """Write a ready batch (any schema, fixed per table) straight to the partition file."""
        self._writer((table, partition), batch.schema).write_batch(batch)

    def append_partitioned(self, table: str, partitions: np.ndarray, batch: pa.RecordBatch) -> None:
        """Append each row of ``batch`` to its partition (``partitions``, one per row); it is
        written with the buffered rows, rows of a partition in their order of appending."""
        if batch.num_rows:
            self.batches.setdefault(table, []).append((batch, partitions))
            self._appended(batch.num_rows, batch.nbytes)

    def _flush_partitioned(self, table: str, held: list[tuple[pa.RecordBatch, np.ndarray]]) -> None:
        """One batch per partition from the batches held for ``table``."""
        combined = pa.Table.from_batches([batch for batch, _ in held]).combine_chunks()
        partitions = np.concatenate([partitions for _, partitions in held])
        counts = np.bincount(partitions, minlength=self.n)
        if np.count_nonzero(counts) > 1:
            combined = combined.take(pa.array(np.argsort(partitions, kind="stable")))
        start = 0
        for partition in np.flatnonzero(counts).tolist():
            rows = int(counts[partition])
            for batch in combined.slice(start, rows).to_batches():
                self.append_batch(table, partition, batch)
            start += rows

    def _writer(self, key: tuple[str, int], schema: pa.Schema) -> ipc.RecordBatchFileWriter:
        writer = self.writers.get(key)
        if writer is None:
            path = self.path(*key)
            path.parent.mkdir(parents=True, exist_ok=True)
            writer = self.writers[key] = ipc.new_file(str(path), schema)
        return writer

    def _flush(self, key: tuple[str, int]) -> None:
        buf = self.buffers[key]
        if not buf.rows:
            return
        self._writer(key, buf.schema).write_batch(buf.take())

    def close(self) -> None:
        self.flush()
        for writer in self.writers.values():
            writer.close()
        self.writers.clear()


def read_partition(
    root: Path, table: str, partition: int, schema: pa.Schema | None = None
) -> pa.Table:
    """Every batch of ``table`` in one partition, from all writers, as one table."""
    files = sorted((root / f"p{partition:05d}").glob(f"{table}-*.arrow"))
    tables = [ipc.open_file(pa.memory_map(str(f))).read_all() for f in files]
    if not tables:
        return (schema or SCHEMAS[table]).empty_table()
    return pa.concat_tables(tables)


def remove_partition(root: Path, tables: tuple[str, ...], partition: int) -> None:
    """Delete the files of ``tables`` in one partition, once nothing will read them again:
    the phase's own worker frees the disk while the others still compute, rather than one
    deletion of everything at the end."""
    for table in tables:
        for path in (root / f"p{partition:05d}").glob(f"{table}-*.arrow"):
            path.unlink()
