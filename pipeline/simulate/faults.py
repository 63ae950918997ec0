"""Malformed input for testing ingest: faulty records in the log parts, damaged files on disk.

Record fault counts are ``round(fraction * n_steps)`` over all ``interaction.step`` messages;
a step gets at most one fault. Every fault is reported as an entry (a dict) that says what
was done where, so that tests and ingest reports can check the quarantine against it.
"""

from __future__ import annotations

import copy
import io
import json
import struct
import zlib
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import lz4.frame
import numpy as np
import zstandard
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader

from pipeline.config import FaultsConfig
from pipeline.schemas import RECORD_KINDS
from pipeline.simulate.writers import FileInfo, LogMessage, encode_json, file_info

STEP = "interaction.step"
OUTCOME = "interaction.outcome"
LOG_FORMATS = ("mcap", "jsonl", "parquet")
REPLACING_FAULTS = (
    "schema_violation",
    "nan",
    "invalid_json",
    "deep_nesting",
    "long_token",
    "secret_violation",
)
JSON_ONLY_FAULTS = ("invalid_json", "deep_nesting")
DEEP_NESTING_LEVELS = 2000
TOKEN_CHARS = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789"
ADDING_FAULTS = ("duplicate", "conflict")
TRUNCATE_FRACTION = (0.35, 0.8)
MCAP_MAGIC_SIZE = 8
_RECORD_HEADER = struct.Struct("<BQ")
_CHUNK_TIMES_AND_SIZE = 24

Record = dict[str, Any]
Violation = Callable[[Record], tuple[Record, str]]


def _drop_checkpoint(record: Record) -> tuple[Record, str]:
    out = copy.deepcopy(record)
    del out["checkpoint"]
    return out, "missing required field checkpoint"


def _step_as_string(record: Record) -> tuple[Record, str]:
    out = copy.deepcopy(record)
    out["step"] = str(record["step"])
    return out, f"wrong type: step is the string {out['step']!r}"


def _negative_step(record: Record) -> tuple[Record, str]:
    out = copy.deepcopy(record)
    out["step"] = -1 - record["step"]
    return out, f"negative step {out['step']}"


def _terminal_string(record: Record) -> tuple[Record, str]:
    out = copy.deepcopy(record)
    out["terminal"] = "yes"
    return out, "wrong type: terminal is the string 'yes'"


def _unknown_field(record: Record) -> tuple[Record, str]:
    out = copy.deepcopy(record)
    out["debug_trace"] = "t-0"
    return out, "unknown top-level field debug_trace"


def _zero_propensity(record: Record) -> tuple[Record, str]:
    out = copy.deepcopy(record)
    out["propensity"] = 0.0
    return out, "propensity 0.0 (must be > 0)"


JSON_VIOLATIONS: tuple[Violation, ...] = (
    _drop_checkpoint,
    _step_as_string,
    _negative_step,
    _terminal_string,
    _unknown_field,
)
# Parquet columns are typed: only violations that still fit the column types.
PARQUET_VIOLATIONS: tuple[Violation, ...] = (_drop_checkpoint, _negative_step, _zero_propensity)


def nan_json(record: Record) -> bytes:
    """Compact JSON that writes NaN floats as the literal ``NaN`` (not valid strict JSON)."""
    return json.dumps(record, allow_nan=True, separators=(",", ":"), ensure_ascii=False).encode()


def with_nan(record: Record, rng: np.random.Generator) -> tuple[Record, str]:
    """A copy with one observation feature (or, without features, the propensity) set to NaN."""
    out = copy.deepcopy(record)
    features = out.get("observation", {}).get("features")
    if features:
        j = int(rng.integers(len(features)))
        features[j] = float("nan")
        return out, f"observation.features[{j}] is NaN"
    out["propensity"] = float("nan")
    return out, "propensity is NaN"


def undecodable(record: Record, way: int, rng: np.random.Generator) -> tuple[bytes, str]:
    """Bytes no JSON parser accepts: a cut-off object (way 0) or a non-UTF-8 byte (way 1)."""
    payload = encode_json(record)
    if way % 2 == 0:
        cut = int(rng.integers(1, len(payload)))
        return payload[:cut], f"JSON object cut after {cut} of {len(payload)} bytes"
    return b"\xff" + payload[1:], "first byte 0xff: not UTF-8"


def deeply_nested() -> tuple[bytes, str]:
    """Valid JSON nested past any sane depth: 2,000 arrays, the line of the ingest report."""
    n = DEEP_NESTING_LEVELS
    return b"[" * n + b"]" * n, f"{n} nested arrays (valid JSON, too deep for a record)"


def random_token(rng: np.random.Generator, n: int) -> str:
    """``n`` letters and digits with no break: the worst case of a backtracking scrub pattern."""
    return "".join(np.array(list(TOKEN_CHARS))[rng.integers(len(TOKEN_CHARS), size=n)])


def with_long_token(record: Record, n: int, rng: np.random.Generator) -> tuple[Record, str]:
    """A copy whose observation.text ends with one unbroken ``n``-character token (still valid)."""
    out = copy.deepcopy(record)
    observation = out.setdefault("observation", {})
    observation["text"] = (observation.get("text") or "") + " " + random_token(rng, n)
    return out, f"observation.text gained an unbroken {n}-character token"


def secrets_text(rng: np.random.Generator) -> str:
    """Text holding an e-mail address, an API key and a GitHub token, as pasted by a user."""
    return (
        f"ping dev{int(rng.integers(1000))}@example.org; "
        f'api_key="sk-live-{random_token(rng, 24)}"; token ghp_{random_token(rng, 36)}'
    )


def with_secrets(record: Record, rng: np.random.Generator) -> tuple[Record, str]:
    """A copy without its required checkpoint and with secrets in observation.text: a record
    the quarantine receives, which must keep none of its raw ids or secrets."""
    out, detail = _drop_checkpoint(record)
    observation = out.setdefault("observation", {})
    observation["text"] = (observation.get("text") or "") + "\n" + secrets_text(rng)
    return out, f"{detail}; e-mail, API key and GitHub token in observation.text"


def conflicting(record: Record, way: int, rng: np.random.Generator) -> tuple[Record, str]:
    """A schema-valid copy with different content: another action id or a shifted number."""
    out = copy.deepcopy(record)
    action, observation = out.get("action", {}), out.get("observation", {})
    candidates = [
        name
        for name, present in (
            ("action.id", "id" in action),
            ("observation.features", bool(observation.get("features"))),
            ("action.vector", bool(action.get("vector"))),
        )
        if present
    ]
    if not candidates:
        observation["text"] = observation.get("text", "") + " "
        return out, "observation.text gained a trailing space"
    target = candidates[way % len(candidates)]
    if target == "action.id":
        old = action["id"]
        n_actions = len(out.get("action_probs") or [])
        others = [a for a in range(n_actions) if a != old] or [old + 1]
        action["id"] = int(others[int(rng.integers(len(others)))])
        if "propensity" in out and out.get("action_probs"):
            out["propensity"] = out["action_probs"][action["id"]]
        return out, f"action.id {old} -> {action['id']}"
    values = observation["features"] if target == "observation.features" else action["vector"]
    j = int(rng.integers(len(values)))
    old = values[j]
    values[j] = old + float(rng.uniform(0.5, 1.5))
    return out, f"{target}[{j}] {old:.6g} -> {values[j]:.6g}"


def orphan_outcome(
    anchor: LogMessage, taken: set[str], rng: np.random.Generator
) -> tuple[LogMessage, str]:
    """An accepted outcome, logged 1–60 s after ``anchor``, whose event_id is not in ``taken``."""
    event_id = f"ev-orphan-{rng.bytes(8).hex()}"
    while event_id in taken:
        event_id = f"ev-orphan-{rng.bytes(8).hex()}"
    delay_s = int(rng.integers(1, 61))
    time_ns = anchor.log_time_ns + delay_s * 1_000_000_000
    record = {"event_id": event_id, "kind": "accepted", "value": 1.0, "timestamp_ns": time_ns}
    detail = f"no step has this event_id; logged {delay_s}s after {anchor.record.get('event_id')}"
    return LogMessage(OUTCOME, time_ns, record), detail


def fault_counts(n_steps: int, faults: FaultsConfig, fmt: str) -> dict[str, int]:
    """Records per fault kind: ``round(fraction * n_steps)``; Parquet gets no raw-bytes faults
    (invalid JSON, deep nesting)."""
    counts = {
        kind: round(getattr(faults, kind) * n_steps)
        for kind in (*REPLACING_FAULTS, *ADDING_FAULTS, "orphan_outcome")
    }
    if fmt == "parquet":
        counts.update(dict.fromkeys(JSON_ONLY_FAULTS, 0))
    return counts


def faulty_step(
    kind: str,
    message: LogMessage,
    way: int,
    rng: np.random.Generator,
    fmt: str,
    faults: FaultsConfig | None = None,
) -> tuple[LogMessage, str]:
    """The faulty message for a step fault (replacing or added) and what it changed.

    ``way`` cycles through a kind's variants; Parquet gets no raw bytes. ``faults`` gives the
    sizes of size-dependent faults (the long token's length).
    """
    json_format = fmt != "parquet"
    if kind == "deep_nesting":
        raw, detail = deeply_nested()
        return replace(message, raw=raw), detail
    if kind == "long_token":
        n = (faults or FaultsConfig()).long_token_chars
        record, detail = with_long_token(message.record, n, rng)
        return replace(message, record=record, raw=None), detail
    if kind == "secret_violation":
        record, detail = with_secrets(message.record, rng)
        return replace(message, record=record, raw=None), detail
    if kind == "schema_violation":
        violations = JSON_VIOLATIONS if json_format else PARQUET_VIOLATIONS
        record, detail = violations[way % len(violations)](message.record)
        return replace(message, record=record, raw=None), detail
    if kind == "nan":
        record, detail = with_nan(message.record, rng)
        return replace(
            message, record=record, raw=nan_json(record) if json_format else None
        ), detail
    if kind == "invalid_json":
        raw, detail = undecodable(message.record, way, rng)
        return replace(message, raw=raw), detail
    if kind == "duplicate":
        return replace(message, record=copy.deepcopy(message.record)), "exact copy"
    if kind == "conflict":
        record, detail = conflicting(message.record, way, rng)
        return replace(message, record=record), detail
    raise ValueError(f"unknown step fault {kind!r}")


def inject_record_faults(
    parts: list[list[LogMessage]], faults: FaultsConfig, rng: np.random.Generator, fmt: str
) -> tuple[list[list[LogMessage]], list[dict[str, Any]]]:
    """Replace or add faulty records; returns new parts (sorted by log time) and fault entries.

    Replaced steps (every fault of ``REPLACING_FAULTS``) keep their outcomes in the log;
    duplicates, conflicts and orphan outcomes are added to a random part.
    """
    if fmt not in LOG_FORMATS:
        raise ValueError(f"unknown log format {fmt!r}; allowed: {', '.join(LOG_FORMATS)}")
    steps = [(p, i) for p, part in enumerate(parts) for i, m in enumerate(part) if m.topic == STEP]
    counts = fault_counts(len(steps), faults, fmt)
    n_step_faults = sum(counts[kind] for kind in (*REPLACING_FAULTS, *ADDING_FAULTS))
    if n_step_faults > len(steps):
        raise ValueError(
            f"faults need {n_step_faults} distinct interaction.step records, "
            f"only {len(steps)} were logged; lower the fault fractions"
        )
    outcomes_per_event = Counter(
        m.record.get("event_id") for part in parts for m in part if m.topic == OUTCOME
    )
    new_parts = [list(part) for part in parts]
    entries: list[dict[str, Any]] = []
    chosen = rng.choice(len(steps), size=n_step_faults, replace=False)
    start = 0
    for kind in (*REPLACING_FAULTS, *ADDING_FAULTS):
        selected = sorted(int(s) for s in chosen[start : start + counts[kind]])
        start += counts[kind]
        for way, s in enumerate(selected):
            p, i = steps[s]
            event_id = parts[p][i].record["event_id"]
            faulty, detail = faulty_step(kind, parts[p][i], way, rng, fmt, faults)
            entry = {"fault": kind, "topic": STEP, "event_id": event_id, "part": p}
            if kind in REPLACING_FAULTS:
                new_parts[p][i] = faulty
                entry |= {
                    "detail": detail,
                    "outcomes_of_replaced_step": outcomes_per_event[event_id],
                }
            else:
                target = int(rng.integers(len(parts)))
                new_parts[target].append(faulty)
                entry |= {"part": target, "source_part": p, "detail": detail}
            entries.append(entry)
    step_ids = {parts[p][i].record.get("event_id") for p, i in steps}
    for _ in range(counts["orphan_outcome"]):
        p, i = steps[int(rng.integers(len(steps)))]
        message, detail = orphan_outcome(parts[p][i], step_ids, rng)
        step_ids.add(message.record["event_id"])
        target = int(rng.integers(len(parts)))
        new_parts[target].append(message)
        entries.append(
            {
                "fault": "orphan_outcome",
                "topic": OUTCOME,
                "event_id": message.record["event_id"],
                "part": target,
                "detail": detail,
            }
        )
    return [sorted(part, key=lambda m: m.log_time_ns) for part in new_parts], entries


@dataclass(frozen=True, slots=True)
class ChunkSpan:
    """Where one MCAP chunk record lies in a file and what its header says."""

    start: int
    end: int
    crc_offset: int
    uncompressed_crc: int
    uncompressed_size: int
    compression: str
    records_offset: int
    records_length: int


def mcap_records(data: bytes) -> list[tuple[int, int, int]]:
    """``(opcode, start, end)`` of each complete top-level record after the leading magic."""
    spans = []
    pos = MCAP_MAGIC_SIZE
    while pos + _RECORD_HEADER.size <= len(data):
        opcode, length = _RECORD_HEADER.unpack_from(data, pos)
        end = pos + _RECORD_HEADER.size + length
        if end > len(data):
            break
        spans.append((opcode, pos, end))
        pos = end
        if opcode == Opcode.FOOTER:
            break
    return spans


def mcap_chunks(data: bytes) -> list[ChunkSpan]:
    """The chunk records of an MCAP file, in file order.

    Chunk content: message_start_time u64, message_end_time u64, uncompressed_size u64,
    uncompressed_crc u32, compression (u32 length + bytes), records (u64 length + bytes).
    """
    chunks = []
    for opcode, start, end in mcap_records(data):
        if opcode != Opcode.CHUNK:
            continue
        content = start + _RECORD_HEADER.size
        (size,) = struct.unpack_from("<Q", data, content + 16)
        crc_offset = content + _CHUNK_TIMES_AND_SIZE
        crc, name_length = struct.unpack_from("<II", data, crc_offset)
        name_offset = crc_offset + 8
        compression = data[name_offset : name_offset + name_length].decode()
        (records_length,) = struct.unpack_from("<Q", data, name_offset + name_length)
        records_offset = name_offset + name_length + 8
        chunks.append(
            ChunkSpan(
                start, end, crc_offset, crc, size, compression, records_offset, records_length
            )
        )
    return chunks


def chunk_payload(data: bytes, chunk: ChunkSpan) -> bytes:
    """The decompressed records of a chunk."""
    body = data[chunk.records_offset : chunk.records_offset + chunk.records_length]
    if chunk.compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(
            body, max_output_size=chunk.uncompressed_size
        )
    if chunk.compression == "lz4":
        return lz4.frame.decompress(body)
    if chunk.compression == "":
        return body
    raise ValueError(f"unsupported chunk compression {chunk.compression!r}")


def count_chunk_messages(payload: bytes) -> int:
    """Message records in a decompressed chunk."""
    count, pos = 0, 0
    while pos < len(payload):
        opcode, length = _RECORD_HEADER.unpack_from(payload, pos)
        count += opcode == Opcode.MESSAGE
        pos += _RECORD_HEADER.size + length
    return count


def corrupt_chunk_crc(data: bytes, chunk_index: int) -> tuple[bytes, int]:
    """Overwrite one chunk's uncompressed_crc with a wrong nonzero value (0 means "unchecked").

    The chunk still decompresses; only a reader validating CRCs rejects it. Returns the new
    file bytes and the number of messages in the chunk.
    """
    chunk = mcap_chunks(data)[chunk_index]
    payload = chunk_payload(data, chunk)
    actual = zlib.crc32(payload)
    wrong = actual ^ 0xFFFFFFFF or 1
    out = bytearray(data)
    struct.pack_into("<I", out, chunk.crc_offset, wrong)
    return bytes(out), count_chunk_messages(payload)


def salvageable_mcap_messages(data: bytes) -> dict[str, int]:
    """Messages per topic that a non-seeking reader yields, in file order, before it fails."""
    counts: Counter[str] = Counter()
    reader = NonSeekingReader(io.BytesIO(data))
    try:
        for _, channel, _ in reader.iter_messages(log_time_order=False):
            counts[channel.topic] += 1
    # A cut can break any step of parsing (struct, decompression, UTF-8), not just McapError.
    except Exception:
        pass
    return dict(counts)


def truncation_point(data: bytes, fmt: str, fraction: float) -> int:
    """Bytes to keep when cutting a file to ``fraction`` of its size.

    MCAP keeps at least the first complete chunk; JSONL always ends inside a line.
    """
    kept = int(len(data) * fraction)
    if fmt == "mcap":
        chunks = mcap_chunks(data)
        if chunks:
            kept = max(kept, chunks[0].end)
    elif fmt == "jsonl" and 0 < kept < len(data) and data[kept - 1 : kept] == b"\n":
        kept += 1
    return min(kept, len(data) - 1)


def truncate_file(
    out_dir: Path, info: FileInfo, rng: np.random.Generator
) -> tuple[dict[str, Any], FileInfo]:
    """Cut a file short in place; returns the fault entry and the updated file info."""
    path = Path(out_dir) / info.path
    data = path.read_bytes()
    kept = truncation_point(data, info.format, float(rng.uniform(*TRUNCATE_FRACTION)))
    data_kept = data[:kept]
    path.write_bytes(data_kept)
    if info.format == "mcap":
        found = salvageable_mcap_messages(data_kept)
    elif info.format == "jsonl":
        found = {topic: data_kept.count(b"\n") for topic in info.counts}
    else:
        found = {}
    by_topic = {topic: found.get(topic, 0) for topic in RECORD_KINDS if topic in info.counts}
    entry = {
        "fault": "truncated_file",
        "file": info.path,
        "original_bytes": len(data),
        "kept_bytes": kept,
        "salvageable_messages": sum(by_topic.values()),
        "salvageable_by_topic": by_topic,
    }
    return entry, file_info(out_dir, info.path, info.format, info.counts)


def bad_crc_file(
    out_dir: Path, info: FileInfo, rng: np.random.Generator
) -> tuple[dict[str, Any], FileInfo]:
    """Corrupt the CRC of one random chunk of an MCAP file in place."""
    if info.format != "mcap":
        raise ValueError(f"{info.path}: bad CRC faults need an MCAP file, not {info.format}")
    path = Path(out_dir) / info.path
    data = path.read_bytes()
    chunk_index = int(rng.integers(len(mcap_chunks(data))))
    corrupted, n_messages = corrupt_chunk_crc(data, chunk_index)
    path.write_bytes(corrupted)
    entry = {
        "fault": "bad_crc_file",
        "file": info.path,
        "chunk_index": chunk_index,
        "messages_in_chunk": n_messages,
    }
    return entry, file_info(out_dir, info.path, info.format, info.counts)


def apply_file_faults(
    out_dir: Path,
    files: Sequence[FileInfo],
    faults: FaultsConfig,
    rng: np.random.Generator,
    fmt: str,
) -> tuple[list[dict[str, Any]], list[FileInfo]]:
    """Truncate ``faults.truncated_files`` files and corrupt a chunk CRC in ``bad_crc_files``.

    Distinct files are drawn from those holding messages, in path order. Returns the fault
    entries and ``files`` with the damaged ones' bytes and sha256 updated.
    """
    if faults.bad_crc_files and fmt != "mcap":
        raise ValueError(f"faults.bad_crc_files needs format 'mcap', not {fmt!r}")
    eligible = sorted((f for f in files if sum(f.counts.values()) > 0), key=lambda f: f.path)
    n_damaged = faults.truncated_files + faults.bad_crc_files
    if n_damaged > len(eligible):
        raise ValueError(
            f"faults: {n_damaged} files to damage, only {len(eligible)} files hold messages"
        )
    picked = [eligible[int(j)] for j in rng.choice(len(eligible), size=n_damaged, replace=False)]
    truncated = sorted(picked[: faults.truncated_files], key=lambda f: f.path)
    bad_crc = sorted(picked[faults.truncated_files :], key=lambda f: f.path)
    plan = [(info, truncate_file) for info in truncated] + [
        (info, bad_crc_file) for info in bad_crc
    ]
    updated = {info.path: info for info in files}
    entries = []
    for info, damage in plan:
        entry, updated[info.path] = damage(out_dir, info, rng)
        entries.append(entry)
    return entries, [updated[info.path] for info in files]
