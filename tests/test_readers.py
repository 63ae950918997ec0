"""Readers: every record once, exact bytes and positions; damage becomes issues, never raises."""

from __future__ import annotations

import gzip
import hashlib
import inspect
import io
import struct
import zlib
from dataclasses import replace
from importlib.metadata import version
from pathlib import Path

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from _proto.interaction import OUTCOME_TYPE, STEP_TYPE, to_proto
from google.protobuf import json_format
from mcap.data_stream import ReadDataStream
from mcap.exceptions import InvalidMagic, McapError
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, MessageIndex
from mcap.stream_reader import (
    CRCValidationError,
    StreamReader,
    breakup_chunk,
    get_chunk_data_stream,
)
from mcap.writer import Writer
from mcap_protobuf.schema import build_file_descriptor_set
from mcap_protobuf.writer import Writer as ProtobufWriter

from pipeline.io import readers
from pipeline.io.readers import (
    MCAP_MAGIC,
    SourceReader,
    discover_sources,
    read_source,
    source_format,
    topic_of_file,
)
from pipeline.io.records import RawRecord, SourceIssue, SourceReport
from pipeline.schemas import validator
from pipeline.simulate.faults import (
    bad_crc_file,
    chunk_payload,
    corrupt_chunk_crc,
    count_chunk_messages,
    mcap_chunks,
    mcap_records,
    salvageable_mcap_messages,
    truncation_point,
)
from pipeline.simulate.writers import (
    LogMessage,
    arrow_schema,
    encode_json,
    write_jsonl,
    write_mcap,
    write_parquet,
    write_part,
)

T0 = 1_767_571_200_000_000_000
SECOND = 1_000_000_000
STEP = "interaction.step"
OUTCOME = "interaction.outcome"
SMALL_CHUNKS = 2048


def step_record(i: int) -> dict:
    """Step ``i``; every third lacks the optional propensity, action_probs and texts."""
    record = {
        "event_id": f"ev-{i}",
        "episode_id": f"ep-{i // 4}",
        "step": i % 4,
        "user_id": f"u-{i % 3}",
        "checkpoint": "ckpt-a",
        "timestamp_ns": T0 + i * SECOND,
        "observation": {"features": [0.25 * i, -1.5, 3.0]},
        "action": {"id": i % 3},
        "latency_ms": {"queue": 1.0, "prefill": 2.5, "decode": 0.0, "network": 4.0, "render": 5.0},
        "slices": {"language": "python", "task_type": "completion"},
        "terminal": i % 4 == 3,
    }
    if i % 3:
        record["observation"]["text"] = f"def f{i}(x):"
        record["propensity"] = 0.5
        record["action_probs"] = [0.2, 0.3, 0.5]
    if i % 3 == 1:
        record["action"]["text"] = "    return x"
    return record


def outcome_record(i: int) -> dict:
    return {"event_id": f"ev-{i}", "kind": "accepted", "value": 1.0, "timestamp_ns": T0 + i}


def log_messages(n_steps: int = 60) -> list[LogMessage]:
    """Steps one second apart, an outcome after every even step, one pair and one prompt."""
    messages = []
    for i in range(n_steps):
        messages.append(LogMessage(STEP, T0 + i * SECOND, step_record(i)))
        if i % 2 == 0:
            t = T0 + i * SECOND + SECOND // 2
            messages.append(LogMessage(OUTCOME, t, outcome_record(i) | {"timestamp_ns": t}))
    pair = {"pair_id": "pp-1", "prompt": "p", "chosen": "a", "rejected": "b", "annotator_id": "x"}
    prompt = {"prompt_id": "pr-1", "prompt": "1+1", "answer": "2", "task_type": "arithmetic"}
    t_end = T0 + n_steps * SECOND
    messages.append(LogMessage("preference.pair", t_end, pair))
    messages.append(LogMessage("task.prompt", t_end + 1, prompt))
    return messages


def read_all(path: Path, **kwargs) -> tuple[list[RawRecord], list[SourceIssue], SourceReport]:
    reader = SourceReader(path, **kwargs)
    items = list(reader)
    records = [i for i in items if isinstance(i, RawRecord)]
    issues = [i for i in items if isinstance(i, SourceIssue)]
    assert reader.report.issues == issues
    return records, issues, reader.report


def mcap_view(data: bytes) -> list[tuple[str, bytes, str]]:
    """(topic, payload, position) of every message as mcap's non-seeking reader sees it."""
    reader = NonSeekingReader(io.BytesIO(data))
    return [
        (c.topic, m.data, f"log_time={m.log_time} sequence={m.sequence} channel={m.channel_id}")
        for _, c, m in reader.iter_messages(log_time_order=False)
    ]


def chunk_counts(data: bytes) -> list[int]:
    """Messages in each chunk of an MCAP file, in file order."""
    return [count_chunk_messages(chunk_payload(data, c)) for c in mcap_chunks(data)]


def assert_checksum(report: SourceReport, path: Path) -> None:
    data = path.read_bytes()
    assert (report.bytes, report.sha256) == (len(data), hashlib.sha256(data).hexdigest())


@pytest.fixture
def mcap_file(tmp_path: Path) -> Path:
    """A zstd MCAP of ``log_messages()`` in many small chunks."""
    path = tmp_path / "part-0000.mcap"
    write_mcap(path, log_messages(), chunk_size=SMALL_CHUNKS)
    assert len(mcap_chunks(path.read_bytes())) >= 8
    return path


# --- MCAP with JSON messages -----------------------------------------------------------------


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_mcap_json_messages_come_back_once_in_file_order_with_exact_bytes(tmp_path, compression):
    messages = log_messages()
    path = tmp_path / "part-0000.mcap"
    counts = write_mcap(path, messages, compression=compression, chunk_size=SMALL_CHUNKS)
    assert len(mcap_chunks(path.read_bytes())) > 3

    records, issues, report = read_all(path)

    assert issues == []
    assert [(r.topic, r.payload) for r in records] == [(m.topic, m.payload()) for m in messages]
    assert [(r.topic, r.payload, r.position) for r in records] == mcap_view(path.read_bytes())
    assert [r.log_time_ns for r in records] == [m.log_time_ns for m in messages]
    assert all(r.kind == r.topic and r.source == str(path) for r in records)
    assert records[0].position == f"log_time={T0} sequence=0 channel=1"
    assert (report.format, report.records, report.status) == ("mcap", counts, "ok")
    assert_checksum(report, path)


def test_source_name_and_read_source(mcap_file):
    reader = SourceReader(mcap_file, source_name="logs/part-0000.mcap")
    items = list(reader)
    assert {i.source for i in items} == {"logs/part-0000.mcap"}
    assert reader.report.source == "logs/part-0000.mcap"
    assert list(read_source(mcap_file, source_name="logs/part-0000.mcap")) == items


def test_messages_outside_chunks_are_read(tmp_path):
    path = tmp_path / "unchunked.mcap"
    payloads = [encode_json(outcome_record(i)) for i in range(5)]
    with open(path, "wb") as fh:
        writer = Writer(fh, use_chunking=False)
        writer.start()
        channel = writer.register_channel(OUTCOME, "json", schema_id=0)
        for i, payload in enumerate(payloads):
            writer.add_message(channel, log_time=T0 + i, data=payload, publish_time=T0 + i)
        writer.finish()

    records, issues, report = read_all(path)

    assert issues == []
    assert [r.payload for r in records] == payloads
    assert [r.position for r in records] == [
        f"log_time={T0 + i} sequence=0 channel={channel}" for i in range(5)
    ]
    assert report.records == {OUTCOME: 5}


def test_unmapped_topics_keep_kind_none_and_unknown_encodings_are_decode_errors(tmp_path):
    path = tmp_path / "mixed.mcap"
    with open(path, "wb") as fh:
        writer = Writer(fh, chunk_size=256)
        writer.start()
        custom = writer.register_channel("assistant.step", "json", schema_id=0)
        heartbeat = writer.register_channel("telemetry.heartbeat", "json", schema_id=0)
        cdr_schema = writer.register_schema("std_msgs/String", "ros2msg", b"string data")
        cdr = writer.register_channel("ros.chatter", "cdr", schema_id=cdr_schema)
        for i in range(3):
            writer.add_message(custom, log_time=3 * i, data=b'{"a":1}', publish_time=0)
            writer.add_message(heartbeat, log_time=3 * i + 1, data=b"{}", publish_time=0)
            writer.add_message(cdr, log_time=3 * i + 2, data=b"\x00\x01", publish_time=0)
        writer.finish()

    records, issues, report = read_all(path, topics={"assistant.step": STEP})

    assert [(r.topic, r.kind) for r in records] == [
        ("assistant.step", STEP),
        ("telemetry.heartbeat", None),
    ] * 3
    assert [(i.code, i.messages_lost, i.raw) for i in issues] == [
        ("decode_error", 1, b"\x00\x01")
    ] * 3
    assert [i.position for i in issues] == [
        f"log_time={3 * i + 2} sequence=0 channel={cdr}" for i in range(3)
    ]
    assert "unsupported message encoding 'cdr'" in issues[0].message
    assert report.records == {"assistant.step": 3, "telemetry.heartbeat": 3}
    assert report.status == "damaged"


def test_reading_streams_through_the_file(tmp_path):
    path = tmp_path / "big.mcap"
    write_mcap(path, log_messages(2000), chunk_size=SMALL_CHUNKS)
    size = path.stat().st_size
    reader = SourceReader(path)
    items = iter(reader)

    first = next(items)

    assert isinstance(first, RawRecord)
    assert reader.bytes_read < size // 50
    assert sum(1 for _ in items) == 2000 + 1000 + 2 - 1
    assert reader.bytes_read == size == reader.report.bytes


# --- MCAP with protobuf messages -------------------------------------------------------------


def write_protobuf_mcap(path: Path, steps: list[dict], outcomes: list[dict]) -> None:
    with open(path, "wb") as fh, ProtobufWriter(fh, chunk_size=SMALL_CHUNKS) as writer:
        for i, (step, outcome) in enumerate(zip(steps, outcomes, strict=True)):
            t = step["timestamp_ns"]
            writer.write_message(STEP, to_proto(STEP_TYPE, step), t, t, sequence=i)
            writer.write_message(OUTCOME, to_proto(OUTCOME_TYPE, outcome), t + 1, t + 1, i)


def test_protobuf_messages_decode_to_the_json_records_they_were_built_from(tmp_path):
    steps = [step_record(i) for i in range(30)]
    outcomes = [outcome_record(i) for i in range(30)]
    path = tmp_path / "proto.mcap"
    write_protobuf_mcap(path, steps, outcomes)

    records, issues, report = read_all(path)

    assert issues == []
    expected = [r for pair in zip(steps, outcomes, strict=True) for r in pair]
    assert [r.payload for r in records] == expected
    for record in records:
        assert not list(validator(record.kind).iter_errors(record.payload))
    first = records[0].payload
    # step 0 of action 0: proto3 defaults that must still be present, as ints and bools.
    assert (first["step"], first["action"], first["terminal"]) == (0, {"id": 0}, False)
    assert type(first["timestamp_ns"]) is int and first["timestamp_ns"] == T0
    assert "propensity" not in first and "action_probs" not in first
    assert "text" not in first["observation"]
    as_json = json_format.MessageToDict(to_proto(STEP_TYPE, steps[0]))
    assert as_json["timestamp_ns"] == str(T0) and "step" not in as_json
    assert report.records == {STEP: 30, OUTCOME: 30}


def test_a_protobuf_message_that_does_not_parse_is_one_decode_error(tmp_path):
    path = tmp_path / "proto.mcap"
    proto = to_proto(OUTCOME_TYPE, outcome_record(1))
    schema_data = build_file_descriptor_set(type(proto)).SerializeToString()
    with open(path, "wb") as fh:
        writer = Writer(fh)
        writer.start()
        schema = writer.register_schema(OUTCOME_TYPE, "protobuf", schema_data)
        channel = writer.register_channel(OUTCOME, "protobuf", schema_id=schema)
        for i, data in enumerate([proto.SerializeToString(), b"\xff\xff\xff", b""]):
            writer.add_message(channel, log_time=i, data=data, publish_time=i, sequence=i)
        writer.finish()

    records, issues, _ = read_all(path)

    empty = {"event_id": "", "kind": "", "value": 0.0, "timestamp_ns": 0}
    assert [r.payload for r in records] == [outcome_record(1), empty]
    assert [(i.code, i.position, i.raw) for i in issues] == [
        ("decode_error", f"log_time=1 sequence=1 channel={channel}", b"\xff\xff\xff")
    ]


def test_chunks_of_messages_alone_parse_as_mcap_parses_them(mcap_file):
    """Message-only chunks take a struct fast path; a chunk holding schemas or channels, or
    one whose last record is cut or mislabelled, is read by ``breakup_chunk`` itself."""
    chunks = [
        record
        for record in StreamReader(io.BytesIO(mcap_file.read_bytes()), emit_chunks=True).records
        if isinstance(record, Chunk)
    ]
    fast = 0
    for chunk in chunks:
        payload = readers._decompress(chunk)
        plain = replace(chunk, compression="", data=payload)
        assert readers._parse_chunk(payload, chunk) == breakup_chunk(plain)
        fast += readers._messages_only(payload) is not None
        for damaged in (payload[:-1], payload[:-40], payload[:1] + b"\xff" * 8 + payload[9:]):
            assert readers._messages_only(damaged) is None
    assert 0 < fast < len(chunks)


def stream_records(reader_type: type, path: Path) -> tuple[list, str | None]:
    """The records a data-section reader yields from ``path``, and the error it stops with."""
    records: list = []
    try:
        records += reader_type(readers._HashingFile(path)).records
    except Exception as exc:
        return records, f"{type(exc).__name__}: {exc}"
    return records, None


def test_message_indexes_are_read_as_mcap_reads_them_whole_or_damaged(mcap_file, tmp_path):
    """A well-formed index takes one read; a cut one, or one whose lengths disagree, is read
    by ``mcap`` itself and fails the same way."""
    data = mcap_file.read_bytes()
    indexes = [(a, b) for opcode, a, b in mcap_records(data) if opcode == Opcode.MESSAGE_INDEX]
    assert len(indexes) >= 8
    start, end = indexes[2]
    entries_at = start + 9 + 2  # record header, channel id
    short = bytearray(data)
    short[entries_at : entries_at + 4] = struct.pack("<I", end - entries_at - 4 - 16)
    for i, variant in enumerate((data, data[: (start + end) // 2], data[: start + 12], short)):
        path = tmp_path / f"variant-{i}.mcap"
        path.write_bytes(variant)
        assert stream_records(readers._DataSectionReader, path) == stream_records(
            lambda raw: StreamReader(
                raw, emit_chunks=True, record_size_limit=readers.MCAP_RECORD_LIMIT_BYTES
            ),
            path,
        )


def test_the_private_mcap_parts_the_data_section_reader_overrides_are_unchanged(
    mcap_file, monkeypatch
):
    """``_DataSectionReader`` overrides ``StreamReader._read_record(opcode, length)``, which
    ``records`` calls once per record, and reads the body from ``self._stream`` (a
    ``ReadDataStream``: ``read``, ``count``). These are private to ``mcap`` (pinned in
    pyproject.toml): an upgrade that changes them must fail here, not switch the fast index
    read off silently or misread files."""
    changed = (
        f"the private mcap internals changed (mcap {version('mcap')}): re-check "
        "pipeline/io/readers.py _DataSectionReader against mcap.stream_reader.StreamReader, "
        "then the mcap pin in pyproject.toml"
    )
    assert list(inspect.signature(StreamReader._read_record).parameters) == [
        "self",
        "opcode",
        "length",
    ], changed
    reader = readers._DataSectionReader(readers._HashingFile(mcap_file))
    assert isinstance(getattr(reader, "_stream", None), ReadDataStream), changed
    assert list(inspect.signature(ReadDataStream.read).parameters) == ["self", "length"], changed
    assert isinstance(reader._stream.count, int), changed
    whole_index, fast = readers._DataSectionReader._whole_index, []

    def counted(self, length: int) -> bool:
        fast.append(whole_index(self, length))
        return fast[-1]

    monkeypatch.setattr(readers._DataSectionReader, "_whole_index", counted)
    indexes = [r for r in reader.records if isinstance(r, MessageIndex)]
    assert len(indexes) >= 8 and fast.count(True) == len(indexes), changed


# --- damaged MCAP ----------------------------------------------------------------------------


def cut_inside_chunk(data: bytes, index: int) -> int:
    chunk = mcap_chunks(data)[index]
    return (chunk.start + chunk.end) // 2


def test_mcap_library_behaviours_this_reader_works_around(mcap_file):
    data = mcap_file.read_bytes()
    counts = chunk_counts(data)
    cut = data[: cut_inside_chunk(data, 2)]

    with pytest.raises(McapError):
        list(make_reader(io.BytesIO(cut)).iter_messages())
    ordered = []
    with pytest.raises((McapError, struct.error)):
        ordered += NonSeekingReader(io.BytesIO(cut)).iter_messages(log_time_order=True)
    assert ordered == []
    in_file_order = []
    with pytest.raises((McapError, struct.error)):
        in_file_order += NonSeekingReader(io.BytesIO(cut)).iter_messages(log_time_order=False)
    assert len(in_file_order) == counts[0] + counts[1]

    bad_crc, _ = corrupt_chunk_crc(data, 1)
    assert len(mcap_view(bad_crc)) == sum(counts)
    with pytest.raises(CRCValidationError) as raised:
        list(NonSeekingReader(io.BytesIO(bad_crc), validate_crcs=True).iter_messages())
    assert isinstance(raised.value, ValueError) and not isinstance(raised.value, McapError)

    stream, length = get_chunk_data_stream(Chunk("zsta", b"\x28\xb5\x2f\xfd", 0, 0, 0, 4))
    assert (stream.read(length), length) == (b"\x28\xb5\x2f\xfd", 4)
    assert len(mcap_view(with_compression(data, 3, b"zsta"))) == sum(counts) - counts[3]

    with pytest.raises(InvalidMagic):
        NonSeekingReader(io.BytesIO(b"event_id,kind\nev-1,accepted\n")).get_header()


@pytest.mark.parametrize(
    "where", ["first_chunk_end", "inside_chunk_2", "inside_last_chunk", "simulator_cut"]
)
def test_truncated_mcap_salvages_every_message_before_the_cut(mcap_file, where):
    data = mcap_file.read_bytes()
    chunks, counts = mcap_chunks(data), chunk_counts(data)
    kept = {
        "first_chunk_end": chunks[0].end,
        "inside_chunk_2": cut_inside_chunk(data, 2),
        "inside_last_chunk": cut_inside_chunk(data, len(chunks) - 1),
        "simulator_cut": truncation_point(data, "mcap", 0.5),
    }[where]
    mcap_file.write_bytes(data[:kept])
    complete = [i for i, c in enumerate(chunks) if c.end <= kept]
    salvageable = sum(counts[i] for i in complete)
    assert sum(salvageable_mcap_messages(data[:kept]).values()) == salvageable

    records, issues, report = read_all(mcap_file)

    expected = [(m.topic, m.payload()) for m in log_messages()][:salvageable]
    assert [(r.topic, r.payload) for r in records] == expected
    assert [(i.code, i.messages_lost) for i in issues] == [("truncated_file", None)]
    last_record_end = max(end for _, _, end in mcap_records(data) if end <= kept)
    assert issues[0].position == f"offset={last_record_end}"
    assert f"{salvageable} messages salvaged" in issues[0].message
    assert report.status == "damaged"
    assert_checksum(report, mcap_file)


def cut_record(data: bytes, kept: int) -> tuple[int, int, int]:
    """``(opcode, start, end)`` of the record a cut at ``kept`` falls in (or starts at)."""
    return next((op, s, e) for op, s, e in mcap_records(data) if s <= kept < e)


@pytest.mark.parametrize(
    "where", ["inside_chunk_2", "inside_a_record_header", "on_a_record_boundary", "summary"]
)
def test_a_cut_mcap_loses_the_record_cut_through_with_the_bytes_its_header_declares(
    mcap_file, where
):
    """The bytes before the cut are read; the record the cut falls in is lost whole: its
    present part (``bytes_lost``) and the rest its header declares (``bytes_missing``)."""
    data = mcap_file.read_bytes()
    chunk = mcap_chunks(data)[2]
    summary_record = next(s for op, s, _ in mcap_records(data) if op == Opcode.CHUNK_INDEX)
    kept = {
        "inside_chunk_2": cut_inside_chunk(data, 2),
        "inside_a_record_header": chunk.start + 5,
        "on_a_record_boundary": chunk.start,
        "summary": summary_record + 20,
    }[where]
    mcap_file.write_bytes(data[:kept])
    _, start, end = cut_record(data, kept)
    header_read = kept - start >= 9

    _, issues, report = read_all(mcap_file)

    [issue] = issues
    assert (issue.code, issue.position) == ("truncated_file", f"offset={start}")
    assert issue.bytes_lost == kept - start
    assert issue.bytes_missing == (end - kept if header_read else 0)
    assert (report.bytes, report.truncated) == (kept, True)
    assert (f"bytes {start}..{end} ({end - kept} missing)" in issue.message) == header_read
    assert ("every message was read" in issue.message) == (where == "summary")


def with_opcode(data: bytes, index: int, opcode: int) -> bytes:
    """The file with one chunk record's opcode byte replaced."""
    start = mcap_chunks(data)[index].start
    return data[:start] + bytes([opcode]) + data[start + 1 :]


def test_a_chunk_mcap_skips_is_found_by_the_chunk_index_with_its_bytes_and_messages(mcap_file):
    """``mcap`` skips a record of unknown opcode without a word; the summary's chunk index
    still lists the chunk there, so its bytes and messages (by its message index) are lost."""
    data = mcap_file.read_bytes()
    counts, chunks = chunk_counts(data), mcap_chunks(data)
    mcap_file.write_bytes(with_opcode(data, 3, 0x80))
    assert len(mcap_view(mcap_file.read_bytes())) == sum(counts) - counts[3]

    records, issues, report = read_all(mcap_file)

    assert len(records) == sum(counts) - counts[3]
    assert [(i.code, i.position, i.messages_lost, i.bytes_lost) for i in issues] == [
        ("unreadable_file", f"offset={chunks[3].start}", counts[3], chunks[3].end - chunks[3].start)
    ]
    assert (report.status, report.truncated) == ("damaged", False)


def with_indexed_length(data: bytes, offset: int, extra: int) -> bytes:
    """The file with the chunk index entry of the chunk at ``offset`` ``extra`` bytes longer.

    Chunk Index content: message start and end time, chunk start offset, chunk length (u64s).
    """
    out = bytearray(data)
    for opcode, start, _ in mcap_records(data):
        content = start + 9
        if (
            opcode == Opcode.CHUNK_INDEX
            and struct.unpack_from("<Q", data, content + 16)[0] == offset
        ):
            (length,) = struct.unpack_from("<Q", data, content + 24)
            struct.pack_into("<Q", out, content + 24, length + extra)
    return bytes(out)


def test_a_damaged_chunk_counts_the_bytes_the_chunk_index_gives_it(mcap_file):
    """The file's own index says how long the chunk is; here it says 7 bytes more than the
    chunk record holds, and the issue takes the index's word for it."""
    data = mcap_file.read_bytes()
    chunk = mcap_chunks(data)[4]
    corrupted, n_lost = corrupt_chunk_crc(data, 4)
    mcap_file.write_bytes(with_indexed_length(corrupted, chunk.start, 7))
    [indexed] = [
        c
        for c in make_reader(io.BytesIO(mcap_file.read_bytes())).get_summary().chunk_indexes
        if c.chunk_start_offset == chunk.start
    ]
    assert indexed.chunk_length == chunk.end - chunk.start + 7

    _, issues, _ = read_all(mcap_file)

    assert [(i.code, i.messages_lost, i.bytes_lost) for i in issues] == [
        ("crc_mismatch", n_lost, chunk.end - chunk.start + 7)
    ]


@pytest.mark.parametrize("index", [0, 4, -1])
def test_a_bad_crc_chunk_is_one_issue_and_every_other_chunk_is_read(mcap_file, index):
    data = mcap_file.read_bytes()
    chunks = mcap_chunks(data)
    index %= len(chunks)
    corrupted, n_lost = corrupt_chunk_crc(data, index)
    mcap_file.write_bytes(corrupted)
    before = sum(chunk_counts(data)[:index])

    records, issues, report = read_all(mcap_file)

    payloads = [m.payload() for m in log_messages()]
    assert [r.payload for r in records] == payloads[:before] + payloads[before + n_lost :]
    assert [(i.code, i.messages_lost, i.position) for i in issues] == [
        ("crc_mismatch", n_lost, f"chunk={index} offset={chunks[index].start}")
    ]
    assert sum(report.records.values()) + n_lost == len(payloads)


def test_channels_lost_with_a_bad_first_chunk_come_from_the_summary_if_there_is_one(mcap_file):
    data = mcap_file.read_bytes()
    counts = chunk_counts(data)
    corrupted, _ = corrupt_chunk_crc(data, 0)
    mcap_file.write_bytes(corrupted[: cut_inside_chunk(corrupted, 4)])

    records, issues, _ = read_all(mcap_file)

    lost_channel = [i for i in issues if i.code == "decode_error"]
    assert [i.code for i in issues if i not in lost_channel] == ["crc_mismatch", "truncated_file"]
    assert all("no channel record with id 1" in i.message for i in lost_channel)
    assert lost_channel and len(records) + len(lost_channel) == sum(counts[1:4])


def test_the_simulators_bad_crc_fault_loses_exactly_the_chunk_it_names(tmp_path):
    [info] = write_part(tmp_path, 0, log_messages(), "mcap", chunk_size=SMALL_CHUNKS)
    entry, damaged = bad_crc_file(tmp_path, info, np.random.default_rng(3))

    records, issues, report = read_all(tmp_path / info.path)

    assert [(i.code, i.messages_lost) for i in issues] == [
        ("crc_mismatch", entry["messages_in_chunk"])
    ]
    assert issues[0].position.startswith(f"chunk={entry['chunk_index']} ")
    assert len(records) == len(log_messages()) - entry["messages_in_chunk"]
    assert (report.bytes, report.sha256) == (damaged.bytes, damaged.sha256)


def with_compression(data: bytes, index: int, name: bytes) -> bytes:
    """The file with one chunk's 4-byte compression string replaced by ``name``."""
    chunk = mcap_chunks(data)[index]
    assert chunk.compression == "zstd" and len(name) == 4
    offset = chunk.crc_offset + 8
    return data[:offset] + name + data[offset + 4 :]


def test_an_unknown_compression_is_an_issue_not_silently_uncompressed(mcap_file):
    data = mcap_file.read_bytes()
    counts = chunk_counts(data)
    mcap_file.write_bytes(with_compression(data, 3, b"zsta"))

    records, issues, _ = read_all(mcap_file)

    assert [(i.code, i.messages_lost) for i in issues] == [("unknown_compression", counts[3])]
    assert "'zsta'" in issues[0].message
    assert len(records) == sum(counts) - counts[3]


@pytest.mark.parametrize(
    "content",
    [b'{"event_id": "ev-1"}\n', b"abc", MCAP_MAGIC[:4] + b"XXXXXXXX", b"\x00" * 100],
    ids=["jsonl", "short_text", "wrong_magic", "zeros"],
)
def test_a_file_that_is_not_mcap_is_one_not_mcap_issue(tmp_path, content):
    path = tmp_path / "renamed.mcap"
    path.write_bytes(content)

    records, issues, report = read_all(path)

    assert records == []
    assert [(i.code, i.position) for i in issues] == [("not_mcap", "offset=0")]
    assert report.status == "unreadable"
    assert_checksum(report, path)


@pytest.mark.parametrize("content", [b"", MCAP_MAGIC[:5], MCAP_MAGIC])
def test_an_empty_or_magic_only_mcap_is_a_truncated_file(tmp_path, content):
    """Every byte present is the start of an MCAP file: it was cut, not mislabelled."""
    path = tmp_path / "cut.mcap"
    path.write_bytes(content)

    records, issues, report = read_all(path)

    assert records == []
    assert [i.code for i in issues] == ["truncated_file"]
    assert report.status == "unreadable"


def test_a_corrupt_closing_magic_keeps_every_message(mcap_file):
    data = mcap_file.read_bytes()
    mcap_file.write_bytes(data[:-8] + b"NOTMAGIC")

    records, issues, _ = read_all(mcap_file)

    assert len(records) == len(log_messages())
    assert [i.code for i in issues] == ["unreadable_file"]


# --- JSONL -----------------------------------------------------------------------------------


def step_messages(n: int = 25) -> list[LogMessage]:
    return [LogMessage(STEP, T0 + i, step_record(i)) for i in range(n)]


@pytest.mark.parametrize("gzipped", [False, True])
def test_jsonl_lines_come_back_with_exact_bytes_and_line_numbers(tmp_path, gzipped):
    messages = step_messages()
    path = tmp_path / "part-0003.interaction.step.jsonl"
    write_jsonl(path, messages)
    if gzipped:
        path = path.with_name(path.name + ".gz")
        path.write_bytes(gzip.compress(path.with_suffix("").read_bytes()))

    records, issues, report = read_all(path)

    assert issues == []
    assert [r.payload for r in records] == [m.payload() for m in messages]
    assert [r.position for r in records] == [f"line={i}" for i in range(1, 26)]
    assert {(r.kind, r.topic, r.log_time_ns) for r in records} == {(STEP, STEP, None)}
    assert (report.format, report.records, report.status) == ("jsonl", {STEP: 25}, "ok")
    assert_checksum(report, path)


def test_blank_lines_are_skipped_and_undecodable_lines_are_records(tmp_path):
    path = tmp_path / "interaction.outcome.jsonl"
    path.write_bytes(b'{"a": 1}\r\n\n   \n\xff{not json\n{"b": 2}\n')

    records, issues, _ = read_all(path)

    assert issues == []
    assert [(r.position, r.payload) for r in records] == [
        ("line=1", b'{"a": 1}\r'),
        ("line=4", b"\xff{not json"),
        ("line=5", b'{"b": 2}'),
    ]
    assert {r.kind for r in records} == {OUTCOME}


def test_lines_longer_than_a_read_block_are_whole(tmp_path, monkeypatch):
    monkeypatch.setattr(readers, "READ_BLOCK_BYTES", 7)
    path = tmp_path / "interaction.step.jsonl"
    write_jsonl(path, step_messages(3))

    records, _, _ = read_all(path)

    assert [r.payload for r in records] == [m.payload() for m in step_messages(3)]


def test_truncated_jsonl_yields_complete_lines_and_the_partial_one_as_an_issue(tmp_path):
    path = tmp_path / "part-0000.interaction.step.jsonl"
    write_jsonl(path, step_messages())
    data = path.read_bytes()
    kept = data[: truncation_point(data, "jsonl", 0.5)]
    path.write_bytes(kept)
    complete, partial = kept.count(b"\n"), kept[kept.rindex(b"\n") + 1 :]

    records, issues, report = read_all(path)

    assert [r.payload for r in records] == [m.payload() for m in step_messages()[:complete]]
    assert [(i.code, i.position, i.raw) for i in issues] == [
        ("truncated_file", f"line={complete + 1}", partial)
    ]
    assert report.status == "damaged"


def test_truncated_gzip_jsonl_yields_what_decompresses(tmp_path):
    lines = b"".join(m.payload() + b"\n" for m in step_messages(200))
    path = tmp_path / "interaction.step.jsonl.gz"
    compressed = gzip.compress(lines)
    cut = compressed[: len(compressed) // 2]
    path.write_bytes(cut)
    readable = zlib.decompressobj(wbits=31).decompress(cut)
    complete, partial = readable.count(b"\n"), readable[readable.rindex(b"\n") + 1 :]

    records, issues, report = read_all(path)

    assert [r.payload for r in records] == lines.split(b"\n")[:complete]
    assert [(i.code, i.position, i.raw) for i in issues] == [
        ("truncated_file", f"line={complete + 1}", partial)
    ]
    assert_checksum(report, path)


def test_a_gzip_file_that_is_not_gzip_is_unreadable(tmp_path):
    path = tmp_path / "interaction.step.jsonl.gz"
    path.write_bytes(b'{"a": 1}\n')

    records, issues, report = read_all(path)

    assert records == [] and [i.code for i in issues] == ["unreadable_file"]
    assert report.status == "unreadable"


# --- Parquet ---------------------------------------------------------------------------------


@pytest.mark.parametrize("batch_rows", [1024, 7])
def test_parquet_rows_are_the_records_with_nulls_as_absent_fields(
    tmp_path, monkeypatch, batch_rows
):
    monkeypatch.setattr(readers, "PARQUET_BATCH_ROWS", batch_rows)
    messages = step_messages()
    path = tmp_path / "part-0001.interaction.step.parquet"
    write_parquet(path, messages)

    records, issues, report = read_all(path)

    assert issues == []
    assert [r.payload for r in records] == [orjson.loads(m.payload()) for m in messages]
    assert "propensity" not in records[0].payload and "text" not in records[0].payload["action"]
    assert [r.position for r in records] == [f"row={i}" for i in range(25)]
    assert {r.kind for r in records} == {STEP}
    assert (report.format, report.records) == ("parquet", {STEP: 25})
    assert_checksum(report, path)


def test_a_corrupt_row_group_is_one_issue_and_the_other_row_groups_are_read(tmp_path):
    messages = step_messages()
    path = tmp_path / "part-0001.interaction.step.parquet"
    table = pa.Table.from_pylist([m.record for m in messages], schema=arrow_schema(STEP))
    pq.write_table(table, path, row_group_size=5, compression="zstd")
    data = bytearray(path.read_bytes())
    group = pq.ParquetFile(path).metadata.row_group(2)
    for c in range(group.num_columns):
        column = group.column(c)
        start = column.dictionary_page_offset or column.data_page_offset
        data[start + 10 : start + column.total_compressed_size] = b"\x55" * (
            column.total_compressed_size - 10
        )
    path.write_bytes(bytes(data))

    records, issues, report = read_all(path)

    assert [r.position for r in records] == [f"row={i}" for i in [*range(10), *range(15, 25)]]
    assert [r.payload["event_id"] for r in records] == [
        r.position.replace("row=", "ev-") for r in records
    ]
    assert [(i.code, i.position, i.messages_lost) for i in issues] == [
        ("unreadable_file", "row=10", 5)
    ]
    assert report.status == "damaged"


def test_truncated_parquet_is_a_cut_file_with_every_byte_lost(tmp_path):
    """A cut Parquet file has lost its footer: nothing in it is readable, and it was cut."""
    path = tmp_path / "part-0001.interaction.step.parquet"
    write_parquet(path, step_messages())
    path.write_bytes(path.read_bytes()[:-100])

    records, issues, report = read_all(path)

    assert records == []
    assert [(i.code, i.position, i.bytes_lost) for i in issues] == [
        ("truncated_file", "row=0", path.stat().st_size)
    ]
    assert (report.status, report.truncated) == ("unreadable", True)
    assert_checksum(report, path)


@pytest.mark.parametrize(
    ("content", "code"),
    [(b"PAR", "truncated_file"), (b"PAR1" + b"\x00" * 30, "truncated_file")]
    + [
        (b"not parquet at all", "unreadable_file"),
        (b"PAR1" + b"\x00" * 30 + b"PAR1", "unreadable_file"),
    ],
    ids=["part_of_magic", "no_closing_magic", "no_magic", "both_magics_no_footer"],
)
def test_only_a_parquet_start_without_its_end_is_a_cut_file(tmp_path, content, code):
    path = tmp_path / "x.interaction.step.parquet"
    path.write_bytes(content)

    records, issues, report = read_all(path)

    assert records == []
    assert [(i.code, i.bytes_lost) for i in issues] == [(code, len(content))]
    assert report.truncated == (code == "truncated_file")


@pytest.mark.parametrize(
    "name",
    ["a.mcap", "interaction.step.jsonl", "interaction.step.jsonl.gz", "x.task.prompt.parquet"],
)
def test_an_empty_file_of_any_format_is_one_truncated_file_issue(tmp_path, name):
    """0 bytes say nothing of what a file held: it is cut (or never written), never "ok"."""
    path = tmp_path / name
    path.write_bytes(b"")

    records, issues, report = read_all(path)

    assert records == []
    assert [(i.code, i.bytes_lost, i.bytes_missing) for i in issues] == [("truncated_file", 0, 0)]
    assert issues[0].message.startswith("empty file (0 bytes)")
    assert (report.status, report.truncated, report.bytes) == ("unreadable", True, 0)


# --- discovery and names ---------------------------------------------------------------------


@pytest.fixture
def log_dir(tmp_path: Path) -> Path:
    for name in [
        "b/part-0001.mcap",
        "a/part-0000.interaction.step.jsonl",
        "a/part-0000.interaction.step.jsonl.gz",
        "a/deep/part-0000.task.prompt.parquet",
        "a/README.md",
        "a/part-0000.json",
    ]:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"")
    return tmp_path


def test_discover_sources_takes_log_files_from_directories_and_globs(log_dir):
    root = log_dir.resolve()
    expected = [
        root / "a/deep/part-0000.task.prompt.parquet",
        root / "a/part-0000.interaction.step.jsonl",
        root / "a/part-0000.interaction.step.jsonl.gz",
        root / "b/part-0001.mcap",
    ]
    assert discover_sources([str(log_dir)]) == expected
    assert discover_sources([str(log_dir / "b"), str(log_dir / "a")]) == expected
    assert discover_sources([str(log_dir / "**" / "*.jsonl*"), str(log_dir / "a")]) == expected[:3]
    assert discover_sources([str(log_dir / "*" / "*.mcap")]) == expected[3:]
    single = log_dir / "b/part-0001.mcap"
    assert discover_sources([str(single), str(log_dir / "b")]) == [single.resolve()]


def test_discover_sources_names_the_spec_that_matches_nothing(log_dir):
    for spec in [log_dir / "missing", log_dir / "c*", log_dir / "a/*.md"]:
        with pytest.raises(FileNotFoundError, match=str(spec.name).replace("*", r"\*")):
            discover_sources([str(log_dir), str(spec)])
    (log_dir / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="empty"):
        discover_sources([str(log_dir / "empty")])
    with pytest.raises(ValueError, match="README.md"):
        discover_sources([str(log_dir / "a/README.md")])


def test_exclude_leaves_out_files_by_name_or_path_and_says_so_when_nothing_is_left(log_dir):
    root = log_dir.resolve()
    (log_dir / "a/pair_truth.jsonl").write_bytes(b"")
    every = discover_sources([str(log_dir)])
    assert root / "a/pair_truth.jsonl" in every

    assert discover_sources([str(log_dir)], ["pair_truth.jsonl"]) == [
        p for p in every if p.name != "pair_truth.jsonl"
    ]
    assert discover_sources([str(log_dir)], ["*/a/*"]) == [root / "b/part-0001.mcap"]
    assert discover_sources([str(log_dir)], ["*.JSONL"]) == every, "case-sensitive"
    with pytest.raises(FileNotFoundError, match=r"matches no log file not left out by \[ingest\]"):
        discover_sources([str(log_dir / "b")], ["part-*"])


@pytest.mark.parametrize(
    ("name", "fmt", "topic"),
    [
        ("part-0000.interaction.step.jsonl", "jsonl", STEP),
        ("part-0000.interaction.outcome.jsonl.gz", "jsonl", OUTCOME),
        ("part-0002.task.prompt.parquet", "parquet", "task.prompt"),
        ("interaction.step.jsonl", "jsonl", STEP),
        ("preference.pair.parquet", "parquet", "preference.pair"),
        ("events.jsonl", "jsonl", "events"),
        ("part-0000.mcap", "mcap", None),
    ],
)
def test_format_and_topic_come_from_the_file_name(name, fmt, topic):
    assert source_format(Path(name)) == fmt
    assert topic_of_file(Path(name)) == topic


def test_known_topics_decide_whether_the_whole_stem_is_the_topic():
    assert topic_of_file(Path("assistant.step.jsonl")) == "step"
    assert topic_of_file(Path("assistant.step.jsonl"), {"assistant.step": STEP}) == "assistant.step"


def test_an_unmapped_file_topic_gives_kind_none(tmp_path):
    path = tmp_path / "part-0000.telemetry.heartbeat.jsonl"
    path.write_bytes(b"{}\n")

    [record], _, report = read_all(path)

    assert (record.topic, record.kind) == ("telemetry.heartbeat", None)
    assert report.records == {"telemetry.heartbeat": 1}


@pytest.mark.parametrize("name", ["part-0000.json", "part-0000.jsonl.zst", "part-0000.csv"])
def test_unsupported_suffixes_are_rejected(name):
    with pytest.raises(ValueError, match=name):
        source_format(Path(name))
    with pytest.raises(ValueError, match=name):
        SourceReader(Path(name))
