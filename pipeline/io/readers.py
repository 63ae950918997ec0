"""Streaming readers for ingest: MCAP (json, protobuf), JSONL (optionally gzipped) and Parquet.

A :class:`SourceReader` yields one :class:`RawRecord` per record and one :class:`SourceIssue`
per damaged region, never raising for damaged input, and fills a :class:`SourceReport`
(bytes, streaming sha256, records per topic, issues) once it is exhausted. Memory stays
bounded: one MCAP chunk, one JSONL line or one Parquet batch at a time.

MCAP chunks are checked here, not by ``mcap``: its readers treat an unknown compression
string as uncompressed, check CRCs only when asked (and then raise), and a seeking or
log-time-ordered reader yields nothing from a truncated file. So the data section is read
with ``StreamReader(emit_chunks=True)`` and every chunk is decompressed, CRC-checked and
split here; a damaged chunk becomes one issue and the rest of the file is still read.

Damage and its codes:

- Any format: an empty file (0 bytes) is ``truncated_file``: it holds nothing and says
  nothing of what it should have held.
- MCAP: a file that does not start with the MCAP magic is ``not_mcap``. A part of the
  magic, or a file ending inside a record is ``truncated_file`` (every byte present fits an
  MCAP file that was cut; what came before the cut is kept; the rest of the record cut
  through, as its header gives it, is ``bytes_missing``). A corrupt record with bytes left
  after it (a wrong closing magic) is ``unreadable_file``. A chunk with an unknown
  compression, a CRC mismatch, or bytes that do not decompress or parse is one
  ``unknown_compression``/``crc_mismatch``/``decode_error`` with ``messages_lost``; its size
  comes from the summary's chunk index when the file has one. A chunk the chunk index lists
  but that was never read (a record ``mcap`` skips as unknown) is ``unreadable_file``. A
  message on an unknown channel, schema or encoding is one ``decode_error``.
- JSONL: a last line without ``"\n"`` is ``truncated_file`` (writers end every line with
  one), as is a gzip stream that ends early; a corrupt gzip stream is ``unreadable_file``.
- Parquet: a file that starts with the Parquet magic but does not end with it was cut: it
  has no footer, so nothing is readable and it is ``truncated_file``. Any other file
  without a readable footer, or a row group that does not decode, is ``unreadable_file``;
  the other row groups are still read.
"""

from __future__ import annotations

import base64
import fnmatch
import glob
import gzip
import hashlib
import math
import os
import struct
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import lz4.frame
import pyarrow as pa
import pyarrow.parquet as pq
import zstandard
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import Message as ProtoMessage
from mcap.exceptions import InvalidMagic
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    McapRecord,
    Message,
    MessageIndex,
    Schema,
)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary
from mcap_protobuf.decoder import DecoderFactory

from pipeline.io.reasons import (
    CRC_MISMATCH,
    DECODE_ERROR,
    NOT_MCAP,
    TRUNCATED_FILE,
    UNKNOWN_COMPRESSION,
    UNREADABLE_FILE,
)
from pipeline.io.records import DEFAULT_TOPICS, RawRecord, SourceIssue, SourceReport

Item = RawRecord | SourceIssue

SUFFIXES: dict[str, str] = {
    ".jsonl.gz": "jsonl",
    ".jsonl": "jsonl",
    ".parquet": "parquet",
    ".mcap": "mcap",
}
MCAP_MAGIC = b"\x89MCAP0\r\n"
PARQUET_MAGIC = b"PAR1"
MCAP_RECORD_LIMIT_BYTES = 1 << 30
MAX_RAW_BYTES = 1 << 20
READ_BLOCK_BYTES = 1 << 16
PARQUET_BATCH_ROWS = 1024
GLOB_CHARS = frozenset("*?[")
FIRST_POSITION = {"mcap": "offset=0", "jsonl": "line=1", "parquet": "row=0"}
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, record length
_MESSAGE_HEADER = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_INDEX_HEADER = struct.Struct("<HI")  # channel id, length of the entries
_INDEX_ENTRY = struct.Struct("<QQ")  # log time, offset


def _suffix(path: Path) -> str | None:
    return next((s for s in SUFFIXES if path.name.endswith(s)), None)


def source_format(path: Path) -> str:
    """``"mcap"``, ``"jsonl"`` or ``"parquet"`` by suffix (``.jsonl.gz`` is JSONL)."""
    suffix = _suffix(Path(path))
    if suffix is None:
        raise ValueError(
            f"{path}: unsupported log file suffix; expected one of {', '.join(SUFFIXES)}"
        )
    return SUFFIXES[suffix]


def topic_of_file(path: Path, known: Mapping[str, str] | None = None) -> str | None:
    """The topic of a JSONL or Parquet file, read from its name; None for MCAP.

    With the format suffix removed, the rest of the name is the topic when it is a known
    topic (a key of ``known``, by default :data:`DEFAULT_TOPICS`): ``interaction.step.jsonl``.
    Otherwise the part before the first ``"."`` labels the file and the rest is the topic:
    ``part-0000.interaction.step.jsonl`` -> ``interaction.step``. A name with no ``"."``
    left is its own topic: ``events.parquet`` -> ``events``.
    """
    path = Path(path)
    if source_format(path) == "mcap":
        return None
    stem = path.name[: -len(_suffix(path) or "")]
    if stem in (DEFAULT_TOPICS if known is None else known):
        return stem
    _, dot, rest = stem.partition(".")
    return rest if dot and rest else stem


def _log_files(path: Path) -> list[Path]:
    if path.is_dir():
        return [p for p in path.rglob("*") if p.is_file() and _suffix(p)]
    return [path] if path.is_file() and _suffix(path) else []


def _expand(spec: str) -> list[Path]:
    if GLOB_CHARS & set(spec):
        return [f for match in glob.glob(spec, recursive=True) for f in _log_files(Path(match))]
    path = Path(spec)
    if path.is_file():
        source_format(path)
    return _log_files(path)


def is_excluded(name: str, full: str, exclude: Sequence[str]) -> bool:
    """Whether a file's ``name`` or its ``full`` path (or URL) matches an ``exclude`` pattern
    (``fnmatch``, case-sensitive; ``*`` also matches ``/``)."""
    return any(fnmatch.fnmatchcase(name, p) or fnmatch.fnmatchcase(full, p) for p in exclude)


def no_match_message(spec: str, excluded: int) -> str:
    """Why ``spec`` names no log file to read: none there, or all left out by ``exclude``."""
    if excluded:
        return f"log source {spec!r} matches no log file not left out by [ingest].exclude"
    return f"log source {spec!r} matches no {', '.join(SUFFIXES)} file"


def discover_sources(specs: Sequence[str], exclude: Sequence[str] = ()) -> list[Path]:
    """Log files named by files, directories (searched recursively) or glob patterns.

    Directories and globs contribute only files with a log suffix (``.mcap``, ``.jsonl``,
    ``.jsonl.gz``, ``.parquet``); a file named explicitly must have one (``ValueError``).
    A file whose name or resolved path matches an ``exclude`` pattern is left out
    (:func:`is_excluded`). Returns resolved paths, deduplicated and sorted. Raises
    ``FileNotFoundError`` naming the first spec that matches no log file.
    """
    found: set[Path] = set()
    for spec in specs:
        paths = [p.resolve() for p in _expand(str(spec))]
        kept = [p for p in paths if not is_excluded(p.name, p.as_posix(), exclude)]
        if not kept:
            raise FileNotFoundError(no_match_message(str(spec), len(paths)))
        found.update(kept)
    return sorted(found, key=str)


class _HashingFile:
    """A binary file read front to back that hashes every byte it hands out.

    Reads never go past the size the file had when opened, so a corrupt length field
    cannot make a reader allocate more than the file holds.
    """

    def __init__(self, path: Path) -> None:
        self._fh = open(path, "rb")
        self.size = os.fstat(self._fh.fileno()).st_size
        self.count = 0
        self.head = b""
        self._sha256 = hashlib.sha256()

    def read(self, n: int | None = -1) -> bytes:
        left = self.size - self.count
        data = self._fh.read(left if n is None or n < 0 else min(n, left))
        self._sha256.update(data)
        self.count += len(data)
        if len(self.head) < len(MCAP_MAGIC):
            self.head = (self.head + data)[: len(MCAP_MAGIC)]
        return data

    def peek(self, n: int) -> bytes:
        """At most ``n`` of the next bytes, without reading them (fewer at a buffer's end)."""
        return self._fh.peek(n)[: min(n, self.size - self.count)]

    def drain(self) -> None:
        """Read (and hash) whatever the consumer left unread."""
        while self.read(READ_BLOCK_BYTES):
            pass

    def hexdigest(self) -> str:
        return self._sha256.hexdigest()

    def close(self) -> None:
        self._fh.close()


class SourceReader:
    """Iterate one log file as records and issues; ``report`` is complete after iteration.

    ``topics`` maps topics to record kinds; a record on an unmapped topic has kind None.
    ``source_name`` (default ``str(path)``) is the ``source`` of every record and issue.
    ``bytes_read`` says how far into the file reading has got.
    """

    def __init__(
        self,
        path: Path,
        topics: Mapping[str, str] = DEFAULT_TOPICS,
        *,
        source_name: str | None = None,
    ) -> None:
        self.path = Path(path)
        self.topics = topics
        self.source = str(path) if source_name is None else source_name
        self.format = source_format(self.path)
        self.report = SourceReport(self.source, self.format, 0, "")
        self._file: _HashingFile | None = None

    @property
    def bytes_read(self) -> int:
        return 0 if self._file is None else self._file.count

    def __iter__(self) -> Iterator[Item]:
        self.report = SourceReport(self.source, self.format, 0, "")
        self._file = _HashingFile(self.path)
        records = self.report.records
        try:
            for item in self._items(self._file):
                if type(item) is SourceIssue:
                    self.report.issues.append(item)
                else:
                    records[item.topic] = records.get(item.topic, 0) + 1
                yield item
            self._file.drain()
            self.report.bytes, self.report.sha256 = self._file.count, self._file.hexdigest()
        finally:
            self._file.close()

    def _items(self, raw: _HashingFile) -> Iterator[Item]:
        if raw.size == 0:
            message = "empty file (0 bytes): it holds no record and nothing says what it held"
            empty = SourceIssue(TRUNCATED_FILE, message, self.source, FIRST_POSITION[self.format])
            return iter([empty])
        if self.format == "mcap":
            return _McapSource(self.path, self.source, self.topics).items(raw)
        topic = topic_of_file(self.path, self.topics) or ""
        kind = self.topics.get(topic)
        if self.format == "jsonl":
            return _jsonl_items(raw, self.path, self.source, topic, kind)
        raw.drain()  # pyarrow reads by random access: hash the file first
        return _parquet_items(self.path, self.source, topic, kind)


def read_source(
    path: Path, topics: Mapping[str, str] = DEFAULT_TOPICS, *, source_name: str | None = None
) -> Iterator[Item]:
    """Records and issues of one log file; use :class:`SourceReader` to get its report."""
    return iter(SourceReader(path, topics, source_name=source_name))


def _keepable(data: bytes) -> bytes | None:
    return data if len(data) <= MAX_RAW_BYTES else None


# --- JSONL lines ----------------------------------------------------------------------------------


def _jsonl_items(
    raw: _HashingFile, path: Path, source: str, topic: str, kind: str | None
) -> Iterator[Item]:
    """One record per non-blank line; a last line without ``"\\n"`` means the file was cut.

    Blank lines (empty or whitespace only) are skipped but keep their line numbers. Line
    contents are not checked here: ingest parses and validates them.
    """
    read = raw.read
    if path.name.endswith(".gz"):
        # read1: one decompression step per call, so a cut loses no data decompressed before it
        read = gzip.GzipFile(fileobj=raw, mode="rb").read1  # type: ignore[arg-type]
    buffer = bytearray()
    line = 0
    consumed = 0
    try:
        while True:
            consumed = raw.count
            if not (block := read(READ_BLOCK_BYTES)):
                break
            searched = len(buffer)
            buffer += block
            start = 0
            while (end := buffer.find(b"\n", max(start, searched))) >= 0:
                line += 1
                payload = bytes(buffer[start:end])
                if payload.strip():
                    yield RawRecord(kind, topic, payload, source, f"line={line}")
                start = end + 1
            del buffer[:start]
    except EOFError as exc:
        yield _jsonl_cut(bytes(buffer), line + 1, source, f"gzip stream ends early ({exc})")
        return
    except (gzip.BadGzipFile, zlib.error) as exc:
        yield SourceIssue(
            UNREADABLE_FILE,
            f"corrupt gzip stream after line {line}, rest of the file not read: {exc}",
            source,
            f"line={line + 1}",
            raw=_keepable(bytes(buffer)) if buffer else None,
            bytes_lost=raw.size - consumed + len(buffer),
        )
        return
    if bytes(buffer).strip():
        yield _jsonl_cut(bytes(buffer), line + 1, source, "last line has no trailing newline")


def _jsonl_cut(tail: bytes, line: int, source: str, why: str) -> SourceIssue:
    return SourceIssue(
        TRUNCATED_FILE,
        f"file cut at line {line}: {why}; {len(tail)} bytes of a partial line dropped",
        source,
        f"line={line}",
        raw=_keepable(tail) if tail else None,
        bytes_lost=len(tail),
    )


# --- Parquet rows ---------------------------------------------------------------------------------


def drop_nulls(value: Any) -> Any:
    """A Parquet row as a JSON record: mapping entries whose value is None are absent fields."""
    if isinstance(value, dict):
        return {k: drop_nulls(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [drop_nulls(v) for v in value]
    return value


def _parquet_items(path: Path, source: str, topic: str, kind: str | None) -> Iterator[Item]:
    """One record per row, a batch at a time; an unreadable row group is one issue.

    Row groups are independent, so reading goes on with the next one after a damaged one;
    row numbers stay those of the file.
    """
    try:
        parquet = pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as exc:
        size = path.stat().st_size
        if _parquet_cut(path, size):
            code = TRUNCATED_FILE
            message = (
                f"file cut: it starts with the Parquet magic but does not end with it, so its "
                f"footer is gone and none of its {size} bytes is readable ({exc})"
            )
        else:
            code, message = UNREADABLE_FILE, f"not a readable Parquet file: {exc}"
        yield SourceIssue(code, message, source, "row=0", bytes_lost=size)
        return
    with parquet:
        first = 0
        for group in range(parquet.num_row_groups):
            yield from _row_group_items(parquet, group, first, source, topic, kind)
            first += parquet.metadata.row_group(group).num_rows


def _parquet_cut(path: Path, size: int) -> bool:
    """Whether a file is the start of a Parquet file whose footer was cut off: it starts with
    the magic (or a part of it) and has no closing magic after the opening one."""
    magic = len(PARQUET_MAGIC)
    with open(path, "rb") as fh:
        head = fh.read(magic)
        fh.seek(max(size - magic, 0))
        tail = fh.read(magic)
    if size < 2 * magic:
        return PARQUET_MAGIC.startswith(head)
    return head == PARQUET_MAGIC and tail != PARQUET_MAGIC


def _row_group_items(
    parquet: pq.ParquetFile, group: int, first: int, source: str, topic: str, kind: str | None
) -> Iterator[Item]:
    rows = parquet.metadata.row_group(group).num_rows
    row = first
    try:
        for batch in parquet.iter_batches(batch_size=PARQUET_BATCH_ROWS, row_groups=[group]):
            for values in batch.to_pylist(maps_as_pydicts="strict"):
                yield RawRecord(kind, topic, drop_nulls(values), source, f"row={row}")
                row += 1
    except (pa.ArrowException, OSError, KeyError) as exc:
        lost = first + rows - row
        yield SourceIssue(
            UNREADABLE_FILE,
            f"row group {group} (rows {first}..{first + rows - 1}) unreadable at row {row}: {exc}",
            source,
            f"row={row}",
            messages_lost=lost,
            bytes_lost=math.ceil(_row_group_bytes(parquet, group) * lost / max(rows, 1)),
        )


def _row_group_bytes(parquet: pq.ParquetFile, group: int) -> int:
    """Bytes of a row group in the file: its column chunks, compressed."""
    meta = parquet.metadata.row_group(group)
    return sum(meta.column(c).total_compressed_size for c in range(meta.num_columns))


# --- protobuf messages as JSON records ------------------------------------------------------------


def protobuf_to_dict(message: ProtoMessage) -> dict[str, Any]:
    """A protobuf message as the JSON record it mirrors, keyed by proto field names.

    Integers stay ints (``MessageToDict`` would make int64 strings), nested messages become
    dicts, maps dicts, enums their names, bytes base64 (the proto3 JSON mapping). Fields with
    presence (messages, ``optional``, oneofs) appear only when set; plain proto3 scalars
    always appear. Empty repeated fields are left out (proto3 cannot tell them from absent
    ones; the schemas never allow an empty list); maps always appear, empty or not.
    """
    record: dict[str, Any] = {}
    for field in message.DESCRIPTOR.fields:
        value = getattr(message, field.name)
        if _is_map(field):
            value_field = field.message_type.fields_by_name["value"]
            record[field.name] = {k: _proto_value(value_field, v) for k, v in value.items()}
        elif field.is_repeated:
            if len(value):
                record[field.name] = [_proto_value(field, v) for v in value]
        elif not field.has_presence or message.HasField(field.name):
            record[field.name] = _proto_value(field, value)
    return record


def _is_map(field: FieldDescriptor) -> bool:
    return bool(field.message_type and field.message_type.GetOptions().map_entry)


def _proto_value(field: FieldDescriptor, value: Any) -> Any:
    if field.type in (FieldDescriptor.TYPE_MESSAGE, FieldDescriptor.TYPE_GROUP):
        return protobuf_to_dict(value)
    if field.type == FieldDescriptor.TYPE_ENUM:
        named = field.enum_type.values_by_number.get(value)
        return named.name if named else value
    if field.type == FieldDescriptor.TYPE_BYTES:
        return base64.b64encode(value).decode("ascii")
    return value


# --- MCAP chunks, channels and messages -----------------------------------------------------------


@dataclass
class _RejectedChunk:
    """A chunk whose messages are not yielded; its issue waits for the message indexes after it.

    ``counted`` is the number of messages parsed from the chunk when it could be parsed;
    otherwise the Message Index records that follow the chunk give the count.
    """

    code: str
    message: str
    position: str
    counted: int | None
    size: int
    indexed: int | None = None

    def issue(self, source: str) -> SourceIssue:
        lost = self.counted if self.counted is not None else self.indexed
        return SourceIssue(
            self.code, self.message, source, self.position, messages_lost=lost, bytes_lost=self.size
        )


class _Damage(Exception):
    """Why a chunk or a message yields no record; ``counted`` is a chunk's parsed messages."""

    def __init__(self, code: str, message: str, counted: int | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.counted = counted


def _decompress(chunk: Chunk) -> bytes:
    if chunk.compression == "":
        return chunk.data
    if chunk.compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(
            chunk.data, max_output_size=chunk.uncompressed_size
        )
    if chunk.compression == "lz4":
        return lz4.frame.decompress(chunk.data)
    raise _Damage(
        UNKNOWN_COMPRESSION,
        f"unknown chunk compression {chunk.compression!r} (known: '', 'zstd', 'lz4')",
    )


def _parse_chunk(payload: bytes, chunk: Chunk) -> list[McapRecord]:
    messages = _messages_only(payload)
    if messages is not None:
        return [
            Message(c, log_time, data, publish, seq) for c, seq, log_time, publish, data in messages
        ]
    return breakup_chunk(replace(chunk, compression="", data=payload))


# A Message record's fields as a tuple: channel id, sequence, log time, publish time, data.
MessageFields = tuple[int, int, int, int, bytes]


def _messages_only(payload: bytes) -> list[MessageFields] | None:
    """The records of a chunk that holds only well-formed Message records, read with one
    ``struct`` call per record (as tuples: a ``Message`` object costs more than the read);
    None for any other chunk (schemas, channels, odd lengths), which ``breakup_chunk`` reads."""
    messages: list[MessageFields] = []
    offset, end = 0, len(payload)
    while offset < end:
        if end - offset < _RECORD_HEADER.size + _MESSAGE_HEADER.size:
            return None
        opcode, length = _RECORD_HEADER.unpack_from(payload, offset)
        body = offset + _RECORD_HEADER.size
        offset = body + length
        if opcode != Opcode.MESSAGE or length < _MESSAGE_HEADER.size or offset > end:
            return None
        header = _MESSAGE_HEADER.unpack_from(payload, body)
        messages.append((*header, bytes(payload[body + _MESSAGE_HEADER.size : offset])))
    return messages


class _DataSectionReader(StreamReader):
    """``mcap``'s ``StreamReader`` (chunks emitted whole), but a message index that is
    complete and well formed is read in one call rather than two per entry (per message).
    Any other index is left to ``mcap``, so a damaged file reads exactly as before."""

    def __init__(self, raw: _HashingFile) -> None:
        super().__init__(
            raw,  # type: ignore[arg-type]
            skip_magic=False,
            emit_chunks=True,
            record_size_limit=MCAP_RECORD_LIMIT_BYTES,
        )
        self._raw = raw

    def _read_record(self, opcode: int, length: int) -> McapRecord | None:
        if opcode == Opcode.MESSAGE_INDEX and self._whole_index(length):
            body = memoryview(self._stream.read(length))
            (channel_id, _) = _INDEX_HEADER.unpack_from(body)
            entries = list(_INDEX_ENTRY.iter_unpack(body[_INDEX_HEADER.size :]))
            return MessageIndex(channel_id, entries)
        return super()._read_record(opcode, length)

    def _whole_index(self, length: int) -> bool:
        if length > self._raw.size - self._raw.count:
            return False
        head = self._raw.peek(_INDEX_HEADER.size)
        if len(head) < _INDEX_HEADER.size:
            return False
        entries_length = _INDEX_HEADER.unpack(head)[1]
        return entries_length == length - len(head) and entries_length % _INDEX_ENTRY.size == 0


def _message_count(payload: bytes, chunk: Chunk) -> int | None:
    try:
        return sum(isinstance(r, Message) for r in _parse_chunk(payload, chunk))
    # Parsing damaged bytes can fail in any step (struct, UTF-8, lengths).
    except Exception:
        return None


def _chunk_payload(chunk: Chunk) -> bytes:
    """The bytes of a chunk's records, decompressed and checked against its CRC and size;
    raises :class:`_Damage`."""
    try:
        payload = _decompress(chunk)
    except _Damage:
        raise
    # zstandard and lz4 raise library-specific errors for corrupt frames.
    except Exception as exc:
        raise _Damage(DECODE_ERROR, f"chunk does not decompress: {exc}") from exc
    if chunk.uncompressed_crc:
        actual = zlib.crc32(payload)
        if actual != chunk.uncompressed_crc:
            raise _Damage(
                CRC_MISMATCH,
                f"chunk CRC {actual:#010x}, recorded {chunk.uncompressed_crc:#010x}",
                _message_count(payload, chunk),
            )
    if len(payload) != chunk.uncompressed_size:
        raise _Damage(
            DECODE_ERROR,
            f"chunk decompresses to {len(payload)} bytes, header says {chunk.uncompressed_size}",
        )
    return payload


def _chunk_records(payload: bytes, chunk: Chunk) -> list[McapRecord]:
    """The records of a chunk's ``payload`` (:func:`_chunk_payload`); raises :class:`_Damage`."""
    try:
        return breakup_chunk(replace(chunk, compression="", data=payload))
    except Exception as exc:
        raise _Damage(DECODE_ERROR, f"chunk records do not parse: {exc!r}") from exc


def _position(log_time: int, sequence: int, channel_id: int) -> str:
    return f"log_time={log_time} sequence={sequence} channel={channel_id}"


class _McapSource:
    """The channel and schema tables and decoders of one MCAP file, read front to back."""

    def __init__(self, path: Path, source: str, topics: Mapping[str, str]) -> None:
        self.path = path
        self.source = source
        self.topics = topics
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self._summary: Summary | None = None
        self._summary_read = False
        self._summary_chunks: dict[int, ChunkIndex] | None = None
        self._protobuf = DecoderFactory()
        self._decoders: dict[int, Callable[[bytes], Any] | str] = {}
        self._rejected: _RejectedChunk | None = None
        self._chunks = 0
        self._messages = 0
        self._chunk_starts: set[int] = set()
        self._chunk_indexes: list[ChunkIndex] = []  # as the summary section streams by
        self._data_end = False
        # channel id -> (kind, topic) of a JSON channel whose messages decoded: their payload
        # is the message's bytes, so the next ones need no lookups (cleared by any definition)
        self._json_channels: dict[int, tuple[str | None, str]] = {}

    def items(self, raw: _HashingFile) -> Iterator[Item]:
        self._raw = raw
        records = iter(_DataSectionReader(raw).records)
        start = len(MCAP_MAGIC)
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            # A cut or a corrupt record can break any step of parsing, not just McapError.
            except Exception as exc:
                yield from self._flush()
                yield self._stopped(exc, raw, start)
                return
            if not isinstance(record, MessageIndex):
                yield from self._flush()
            yield from self._record(record, start)
            start = raw.count
        yield from self._flush()
        yield from self._unread_chunks()

    def _stopped(self, exc: Exception, raw: _HashingFile, start: int) -> SourceIssue:
        """The issue for a parse failure: not MCAP, a cut (no bytes left) or corruption."""
        reason = f"{type(exc).__name__}: {exc}"
        if not MCAP_MAGIC.startswith(raw.head):
            message = f"not an MCAP file: it does not start with the MCAP magic ({reason})"
            return SourceIssue(NOT_MCAP, message, self.source, "offset=0", bytes_lost=raw.size)
        salvaged = f"{self._messages} messages salvaged from bytes 0..{start} of {raw.size}"
        # InvalidMagic here is the closing magic: bytes are there, but wrong.
        if raw.count < raw.size or isinstance(exc, InvalidMagic):
            return SourceIssue(
                UNREADABLE_FILE,
                f"corrupt record, rest of the file not read ({reason}); {salvaged}",
                self.source,
                f"offset={start}",
                bytes_lost=raw.size - start,
            )
        what = f"file cut at byte {raw.size}, inside a record"
        declared = self._declared_end(start, raw.size)
        missing = max(declared - raw.size, 0) if declared is not None else 0
        if declared is not None:
            what += f" whose header gives bytes {start}..{declared} ({missing} missing)"
        if self._data_end:
            what += ", after the data section's end: every message was read"
        return SourceIssue(
            TRUNCATED_FILE,
            f"{what} ({reason}); {salvaged}; what followed the cut is unknown",
            self.source,
            f"offset={start}",
            bytes_lost=raw.size - start,
            bytes_missing=missing,
        )

    def _declared_end(self, start: int, size: int) -> int | None:
        """Where the record at ``start`` ends by its header; None when the header is cut or
        gives a length no record may have."""
        if size - start < _RECORD_HEADER.size:
            return None
        with open(self.path, "rb") as fh:
            fh.seek(start)
            _, length = _RECORD_HEADER.unpack(fh.read(_RECORD_HEADER.size))
        if length > MCAP_RECORD_LIMIT_BYTES:
            return None
        return start + _RECORD_HEADER.size + length

    def _unread_chunks(self) -> Iterator[SourceIssue]:
        """One issue per chunk the summary's chunk index lists but the data section did not
        hold where it says (``mcap`` skips a record whose opcode is damaged, silently)."""
        for index in self._chunk_indexes:
            offset = index.chunk_start_offset
            if offset in self._chunk_starts:
                continue
            lost = self._indexed_messages(index)
            count = "its" if lost is None else f"its {lost}"
            yield SourceIssue(
                UNREADABLE_FILE,
                f"chunk at byte {offset} ({index.chunk_length} bytes by the chunk index) was "
                f"never read: no chunk record starts there; {count} messages are dropped",
                self.source,
                f"offset={offset}",
                messages_lost=lost,
                bytes_lost=index.chunk_length,
            )

    def _indexed_messages(self, index: ChunkIndex) -> int | None:
        """Messages of a chunk by its Message Index records; None when one does not read."""
        total = 0
        with open(self.path, "rb") as fh:
            for offset in index.message_index_offsets.values():
                fh.seek(offset)
                head = fh.read(_RECORD_HEADER.size + _INDEX_HEADER.size)
                if len(head) < _RECORD_HEADER.size + _INDEX_HEADER.size:
                    return None
                opcode, _ = _RECORD_HEADER.unpack_from(head)
                _, entries_length = _INDEX_HEADER.unpack_from(head, _RECORD_HEADER.size)
                if opcode != Opcode.MESSAGE_INDEX or entries_length % _INDEX_ENTRY.size:
                    return None
                total += entries_length // _INDEX_ENTRY.size
        return total

    def _record(self, record: McapRecord, start: int) -> Iterator[Item]:
        if isinstance(record, Schema):
            self.schemas[record.id] = record
            self._json_channels.clear()
        elif isinstance(record, Channel):
            self.channels[record.id] = record
            self._json_channels.clear()
        elif isinstance(record, Message):
            yield self._message(record)
        elif isinstance(record, Chunk):
            self._chunk_starts.add(start)
            yield from self._chunk(record, start)
        elif isinstance(record, MessageIndex):
            if self._rejected is not None:
                self._rejected.indexed = (self._rejected.indexed or 0) + len(record.records)
        elif isinstance(record, ChunkIndex):
            self._chunk_indexes.append(record)
        elif isinstance(record, DataEnd):
            self._data_end = True

    def _chunk(self, chunk: Chunk, start: int) -> Iterator[Item]:
        index = self._chunks
        self._chunks += 1
        try:
            payload = _chunk_payload(chunk)
            messages = _messages_only(payload)
            records = _chunk_records(payload, chunk) if messages is None else []
        except _Damage as exc:
            message = f"chunk {index} at byte {start}: {exc}; its messages are dropped"
            where = f"chunk={index} offset={start}"
            indexed = self._indexed_chunks().get(start)
            size = indexed.chunk_length if indexed else self._raw.count - start
            self._rejected = _RejectedChunk(exc.code, message, where, exc.counted, size)
            return
        json_channels = self._json_channels
        # Messages are the bulk of a chunk: no per-record generator or object for them.
        for channel_id, sequence, log_time, publish_time, data in messages or ():
            known = json_channels.get(channel_id)
            if known is None:
                yield self._message(Message(channel_id, log_time, data, publish_time, sequence))
                continue
            self._messages += 1
            position = _position(log_time, sequence, channel_id)
            yield RawRecord(known[0], known[1], data, self.source, position, log_time)
        for record in records:
            yield from self._record(record, start)

    def _flush(self) -> Iterator[SourceIssue]:
        if self._rejected is not None:
            yield self._rejected.issue(self.source)
            self._rejected = None

    def _message(self, message: Message) -> Item:
        position = _position(message.log_time, message.sequence, message.channel_id)
        try:
            channel = self._channel(message.channel_id)
            payload = self._decode(channel, message)
        except _Damage as exc:
            return SourceIssue(
                DECODE_ERROR,
                str(exc),
                self.source,
                position,
                1,
                _keepable(message.data),
                len(message.data),
            )
        self._messages += 1
        kind = self.topics.get(channel.topic)
        if channel.message_encoding == "json":
            self._json_channels[message.channel_id] = (kind, channel.topic)
        return RawRecord(kind, channel.topic, payload, self.source, position, message.log_time)

    def _summary_section(self) -> Summary | None:
        """The summary section, read by seeking, once; None when the file has none usable."""
        if not self._summary_read:
            self._summary_read = True
            try:
                with open(self.path, "rb") as fh:
                    self._summary = make_reader(fh).get_summary()
            # A damaged file may have no usable summary; the data section is all there is.
            except Exception:
                self._summary = None
        return self._summary

    def _summary_tables(self) -> tuple[dict[int, Schema], dict[int, Channel]]:
        """Schemas and channels of the summary section, for definitions lost with a chunk."""
        summary = self._summary_section()
        return (summary.schemas, summary.channels) if summary else ({}, {})

    def _indexed_chunks(self) -> dict[int, ChunkIndex]:
        """The summary's chunk index by chunk offset: a damaged chunk's size by the file."""
        if self._summary_chunks is None:
            summary = self._summary_section()
            indexes = summary.chunk_indexes if summary else []
            self._summary_chunks = {index.chunk_start_offset: index for index in indexes}
        return self._summary_chunks

    def _channel(self, channel_id: int) -> Channel:
        channel = self.channels.get(channel_id) or self._summary_tables()[1].get(channel_id)
        if channel is None:
            raise _Damage(DECODE_ERROR, f"no channel record with id {channel_id}")
        return channel

    def _schema(self, channel: Channel) -> Schema | None:
        if channel.schema_id == 0:
            return None
        schema = self.schemas.get(channel.schema_id)
        schema = schema or self._summary_tables()[0].get(channel.schema_id)
        if schema is None:
            raise _Damage(
                DECODE_ERROR,
                f"no schema record with id {channel.schema_id} for channel {channel.topic!r}",
            )
        return schema

    def _decode(self, channel: Channel, message: Message) -> bytes | dict[str, Any]:
        schema = self._schema(channel)
        encoding = channel.message_encoding
        if encoding == "json":
            if schema is not None and schema.encoding != "jsonschema":
                raise _Damage(
                    DECODE_ERROR,
                    f"json channel {channel.topic!r} has a {schema.encoding!r} schema, "
                    "expected 'jsonschema' or none",
                )
            return bytes(message.data)
        if encoding == "protobuf":
            decode = self._protobuf_decoder(channel, schema)
            try:
                return protobuf_to_dict(decode(message.data))
            except Exception as exc:
                raise _Damage(
                    DECODE_ERROR, f"protobuf message on {channel.topic!r} does not parse: {exc}"
                ) from exc
        raise _Damage(
            DECODE_ERROR,
            f"unsupported message encoding {encoding!r} on channel {channel.topic!r}",
        )

    def _protobuf_decoder(self, channel: Channel, schema: Schema | None) -> Callable[[bytes], Any]:
        if schema is None or schema.encoding != "protobuf":
            found = "no schema" if schema is None else f"a {schema.encoding!r} schema"
            raise _Damage(
                DECODE_ERROR,
                f"protobuf channel {channel.topic!r} has {found}, expected 'protobuf'",
            )
        if schema.id not in self._decoders:
            try:
                decoder = self._protobuf.decoder_for("protobuf", schema)
                self._decoders[schema.id] = decoder or f"no decoder for schema {schema.name!r}"
            except Exception as exc:
                self._decoders[schema.id] = f"schema {schema.name!r} is not a descriptor set: {exc}"
        decoder = self._decoders[schema.id]
        if isinstance(decoder, str):
            raise _Damage(DECODE_ERROR, decoder)
        return decoder
