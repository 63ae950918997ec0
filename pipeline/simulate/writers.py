"""Log writers: MCAP with JSON messages, JSONL and Parquet, byte-identical for the same input.

MCAP files hold every topic, one ``jsonschema`` schema and one ``json`` channel per topic;
JSONL and Parquet files hold one topic each. Topics are the record kinds of
:data:`pipeline.schemas.RECORD_KINDS`.
"""

from __future__ import annotations

import hashlib
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, Literal

import orjson
import pyarrow as pa
import pyarrow.parquet as pq
from mcap.writer import CompressionType, Writer

from pipeline.schemas import RECORD_KINDS, load_schema, schema_version, schemas_dir

LogFormat = Literal["mcap", "jsonl", "parquet"]
McapCompression = Literal["zstd", "lz4", "none"]

MCAP_METADATA_NAME = "rlpipe"
MCAP_METADATA = {"writer": "rlpipe.simulate", "schema_version": "1"}
PARQUET_COMPRESSION = "zstd"

_MCAP_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_ARROW_SCALARS = {
    "string": pa.string(),
    "integer": pa.int64(),
    "number": pa.float64(),
    "boolean": pa.bool_(),
}


def encode_json(record: dict[str, Any]) -> bytes:
    """Compact JSON of one record (orjson)."""
    return orjson.dumps(record)


@dataclass(frozen=True, slots=True)
class LogMessage:
    """One logged record on a topic; ``raw``, when set, is written verbatim by the JSON formats."""

    topic: str
    log_time_ns: int
    record: dict[str, Any]
    raw: bytes | None = None

    def payload(self) -> bytes:
        """The bytes the JSON formats write: ``raw`` if set, else the encoded record."""
        return self.raw if self.raw is not None else encode_json(self.record)


@dataclass(frozen=True, slots=True)
class FileInfo:
    """A written log file: path relative to the output directory, messages per topic, checksum."""

    path: str
    format: str
    counts: dict[str, int]
    bytes: int
    sha256: str

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "format": self.format,
            "counts": dict(self.counts),
            "bytes": self.bytes,
            "sha256": self.sha256,
        }


def file_info(out_dir: Path, path: str, fmt: str, counts: dict[str, int]) -> FileInfo:
    """Describe the file ``out_dir / path`` as it is on disk now."""
    data = (Path(out_dir) / path).read_bytes()
    return FileInfo(path, fmt, dict(counts), len(data), hashlib.sha256(data).hexdigest())


def check_topic(topic: str) -> None:
    """Raise ``ValueError`` unless ``topic`` is a record kind."""
    if topic not in RECORD_KINDS:
        raise ValueError(
            f"unknown topic {topic!r}; topics are the record kinds: {', '.join(RECORD_KINDS)}"
        )


def topic_counts(messages: Sequence[LogMessage]) -> dict[str, int]:
    """Messages per topic, in ``RECORD_KINDS`` order, topics without messages left out."""
    for topic in {m.topic for m in messages}:
        check_topic(topic)
    counts = Counter(m.topic for m in messages)
    return {topic: counts[topic] for topic in RECORD_KINDS if counts[topic]}


def schema_bytes(kind: str) -> bytes:
    """The schema file of a record kind, byte for byte."""
    check_topic(kind)
    return (schemas_dir() / f"{kind}.schema.json").read_bytes()


def write_mcap(
    path: str | Path,
    messages: Sequence[LogMessage],
    *,
    compression: McapCompression = "zstd",
    chunk_size: int = 1 << 20,
) -> dict[str, int]:
    """Write all topics to one chunked MCAP file, in the given order; returns counts per topic.

    Schemas and channels are registered on a topic's first message; ``log_time`` and
    ``publish_time`` are the message's ``log_time_ns``; ``sequence`` counts per channel from 0.
    """
    if compression not in _MCAP_COMPRESSION:
        raise ValueError(
            f"unknown MCAP compression {compression!r}; allowed: {', '.join(_MCAP_COMPRESSION)}"
        )
    channels: dict[str, int] = {}
    sequences: dict[str, int] = {}
    with open(path, "wb") as fh:
        writer = Writer(fh, chunk_size=chunk_size, compression=_MCAP_COMPRESSION[compression])
        writer.start(profile="")
        writer.add_metadata(MCAP_METADATA_NAME, dict(MCAP_METADATA))
        for message in messages:
            topic = message.topic
            if topic not in channels:
                schema_id = writer.register_schema(
                    name=topic, encoding="jsonschema", data=schema_bytes(topic)
                )
                channels[topic] = writer.register_channel(
                    topic=topic, message_encoding="json", schema_id=schema_id, metadata={}
                )
                sequences[topic] = 0
            writer.add_message(
                channels[topic],
                log_time=message.log_time_ns,
                data=message.payload(),
                publish_time=message.log_time_ns,
                sequence=sequences[topic],
            )
            sequences[topic] += 1
        writer.finish()
    return {topic: sequences[topic] for topic in RECORD_KINDS if topic in sequences}


def _single_topic(messages: Sequence[LogMessage]) -> str | None:
    topics = sorted({m.topic for m in messages})
    if len(topics) > 1:
        raise ValueError(f"one topic per file, got {', '.join(topics)}")
    if topics:
        check_topic(topics[0])
    return topics[0] if topics else None


def write_jsonl(path: str | Path, messages: Sequence[LogMessage]) -> int:
    """Write one topic as JSON Lines (``raw`` bytes where set); returns the number of lines."""
    _single_topic(messages)
    with open(path, "wb") as fh:
        for message in messages:
            payload = message.payload()
            if b"\n" in payload:
                raise ValueError(f"payload of {message.topic} holds a newline: {payload[:80]!r}")
            fh.write(payload + b"\n")
    return len(messages)


def arrow_type(node: dict[str, Any]) -> pa.DataType:
    """The Arrow type of a JSON Schema node.

    Scalars map to string/int64/float64/bool, arrays to lists, objects with ``properties``
    to structs and objects with only typed ``additionalProperties`` to ``map<string, T>``.
    """
    kind = node.get("type")
    if kind in _ARROW_SCALARS:
        return _ARROW_SCALARS[kind]
    if kind == "array":
        return pa.list_(arrow_type(node["items"]))
    if kind == "object" and "properties" in node:
        return pa.struct([pa.field(k, arrow_type(v)) for k, v in node["properties"].items()])
    if kind == "object" and isinstance(node.get("additionalProperties"), dict):
        return pa.map_(pa.string(), arrow_type(node["additionalProperties"]))
    raise ValueError(f"no Arrow type for JSON Schema node {node!r}")


@cache
def arrow_schema(kind: str) -> pa.Schema:
    """The Parquet schema of a record kind, derived from its JSON Schema; every field nullable.

    Required fields are nullable too, so that a record missing one is still writable and
    reaches ingest, which validates it against the JSON Schema.
    """
    check_topic(kind)
    struct = arrow_type(load_schema(kind))
    metadata = {"rlpipe.record_kind": kind, "rlpipe.schema_version": str(schema_version(kind))}
    return pa.schema(list(struct), metadata=metadata)


def write_parquet(path: str | Path, messages: Sequence[LogMessage]) -> int:
    """Write one topic's records (``raw`` is ignored) as a zstd Parquet file; returns rows."""
    topic = _single_topic(messages)
    if topic is None:
        raise ValueError("cannot write a Parquet file without messages: its topic is unknown")
    table = pa.Table.from_pylist([m.record for m in messages], schema=arrow_schema(topic))
    pq.write_table(
        table,
        path,
        compression=PARQUET_COMPRESSION,
        version="2.6",
        use_dictionary=True,
        write_statistics=True,
    )
    return table.num_rows


def part_path(index: int, fmt: LogFormat, topic: str | None = None) -> str:
    """File name of a part: ``part-0003.mcap`` or ``part-0003.<topic>.jsonl|parquet``."""
    stem = f"part-{index:04d}"
    return f"{stem}.{fmt}" if topic is None else f"{stem}.{topic}.{fmt}"


def write_part(
    out_dir: Path,
    index: int,
    messages: Sequence[LogMessage],
    fmt: LogFormat,
    *,
    compression: McapCompression = "zstd",
    chunk_size: int = 1 << 20,
) -> list[FileInfo]:
    """Write one part: a single MCAP file, or one JSONL/Parquet file per topic present.

    ``compression`` and ``chunk_size`` apply to MCAP only.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if fmt == "mcap":
        path = part_path(index, fmt)
        counts = write_mcap(
            out_dir / path, messages, compression=compression, chunk_size=chunk_size
        )
        return [file_info(out_dir, path, fmt, counts)]
    if fmt not in ("jsonl", "parquet"):
        raise ValueError(f"unknown log format {fmt!r}; allowed: mcap, jsonl, parquet")
    write = write_jsonl if fmt == "jsonl" else write_parquet
    infos = []
    for topic in topic_counts(messages):
        selected = [m for m in messages if m.topic == topic]
        path = part_path(index, fmt, topic)
        infos.append(file_info(out_dir, path, fmt, {topic: write(out_dir / path, selected)}))
    return infos
