"""Log writers: what is written reads back, through mcap and pyarrow, as the records given."""

from __future__ import annotations

import hashlib
import io
from collections import defaultdict
from pathlib import Path

import orjson
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader

from pipeline.schemas import RECORD_KINDS, schemas_dir, validator
from pipeline.simulate.writers import (
    FileInfo,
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
LATENCY = {"queue": 3.0, "prefill": 41.5, "decode": 120.25, "network": 18.0, "render": 2.0}

STEPS = [
    {
        "event_id": "ev-1",
        "episode_id": "ep-1",
        "step": 0,
        "user_id": "u-7",
        "checkpoint": "ckpt-a",
        "timestamp_ns": T0,
        "observation": {"features": [0.5, -1.25, 3.0], "text": "def add(a, b):"},
        "action": {"id": 2, "text": "    return a + b"},
        "propensity": 0.6,
        "action_probs": [0.1, 0.3, 0.6],
        "latency_ms": LATENCY,
        "slices": {"language": "python", "task_type": "completion"},
        "terminal": False,
    },
    {
        "event_id": "ev-2",
        "episode_id": "ep-1",
        "step": 1,
        "user_id": "u-7",
        "checkpoint": "ckpt-a",
        "timestamp_ns": T0 + 5 * SECOND,
        "observation": {"features": [0.25, 0.0, 1.0]},
        "action": {"id": 0},
        "propensity": 0.3,
        "action_probs": [0.3, 0.3, 0.4],
        "latency_ms": LATENCY,
        "slices": {"language": "python"},
        "terminal": True,
    },
    {
        "event_id": "ev-3",
        "episode_id": "ep-2",
        "step": 0,
        "user_id": "u-9 ünïcode",
        "checkpoint": "ckpt-b",
        "timestamp_ns": T0 + 7 * SECOND,
        "observation": {"text": "fn main() {"},
        "action": {"vector": [0.1, -0.2]},
        "latency_ms": LATENCY,
        "slices": {},
        "terminal": False,
    },
]
OUTCOMES = [
    {"event_id": "ev-1", "kind": "accepted", "value": 1.0, "timestamp_ns": T0 + 2 * SECOND},
    {"event_id": "ev-1", "kind": "persisted", "value": 1.0, "timestamp_ns": T0 + 60 * SECOND},
]
PAIRS = [
    {
        "pair_id": "pp-1",
        "prompt": "Sort a list",
        "chosen": "sorted(xs)",
        "rejected": "xs.sort",
        "annotator_id": "a-1",
        "margin": 2.0,
        "prompt_id": "pr-1",
    },
    {
        "pair_id": "pp-2",
        "prompt": "Reverse",
        "chosen": "s[::-1]",
        "rejected": "",
        "annotator_id": "a-2",
    },
]
PROMPTS = [
    {"prompt_id": "pr-1", "prompt": "2 + 3 =", "answer": "5", "task_type": "arithmetic"},
    {"prompt_id": "pr-2", "prompt": "upper('ab')", "answer": "AB", "task_type": "string_edit"},
]
RECORDS = {
    "interaction.step": STEPS,
    "interaction.outcome": OUTCOMES,
    "preference.pair": PAIRS,
    "task.prompt": PROMPTS,
}


def _time(topic: str, record: dict, k: int) -> int:
    return record.get("timestamp_ns", T0 + (100 + k) * SECOND)


MESSAGES = sorted(
    (
        LogMessage(topic, _time(topic, r, k), r)
        for topic, records in RECORDS.items()
        for k, r in enumerate(records)
    ),
    key=lambda m: m.log_time_ns,
)


def test_hand_written_records_are_schema_valid():
    for topic, records in RECORDS.items():
        for record in records:
            assert not list(validator(topic).iter_errors(record)), (topic, record)


def test_encode_json_is_compact_orjson():
    assert encode_json({"a": 1, "b": [1.5, "x"]}) == b'{"a":1,"b":[1.5,"x"]}'


@pytest.mark.parametrize(
    "compression, chunk_compression", [("zstd", "zstd"), ("lz4", "lz4"), ("none", "")]
)
def test_mcap_reads_back_with_crc_validation(tmp_path, compression, chunk_compression):
    path = tmp_path / "log.mcap"
    counts = write_mcap(path, MESSAGES, compression=compression)
    assert counts == {topic: len(records) for topic, records in RECORDS.items()}

    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        read = list(reader.iter_messages(log_time_order=False))
        summary = reader.get_summary()
        metadata = list(reader.iter_metadata())
        header = reader.get_header()

    assert [(c.topic, orjson.loads(m.data)) for _, c, m in read] == [
        (m.topic, m.record) for m in MESSAGES
    ]
    assert [(m.log_time, m.publish_time) for _, _, m in read] == [
        (m.log_time_ns, m.log_time_ns) for m in MESSAGES
    ]
    sequences = defaultdict(list)
    for _, channel, message in read:
        sequences[channel.topic].append(message.sequence)
    assert sequences == {topic: list(range(len(r))) for topic, r in RECORDS.items()}

    topics_in_order = list(dict.fromkeys(m.topic for m in MESSAGES))
    assert [c.topic for c in summary.channels.values()] == topics_in_order
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        assert channel.message_encoding == "json"
        assert channel.metadata == {}
        assert schema.name == channel.topic
        assert schema.encoding == "jsonschema"
        assert schema.data == (schemas_dir() / f"{channel.topic}.schema.json").read_bytes()

    stats = summary.statistics
    assert stats.message_count == len(MESSAGES)
    by_topic = {summary.channels[cid].topic: n for cid, n in stats.channel_message_counts.items()}
    assert by_topic == counts
    assert header.profile == ""
    assert [(m.name, m.metadata) for m in metadata] == [
        ("rlpipe", {"writer": "rlpipe.simulate", "schema_version": "1"})
    ]

    assert {ci.compression for ci in summary.chunk_indexes} == {chunk_compression}
    chunks = [
        r
        for r in StreamReader(io.BytesIO(path.read_bytes()), emit_chunks=True).records
        if isinstance(r, Chunk)
    ]
    assert chunks and {c.compression for c in chunks} == {chunk_compression}
    assert all(c.uncompressed_crc != 0 for c in chunks)


def test_mcap_chunk_size_splits_chunks_and_keeps_all_messages(tmp_path):
    path = tmp_path / "small-chunks.mcap"
    write_mcap(path, MESSAGES, chunk_size=256)
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        assert len(reader.get_summary().chunk_indexes) > 1
        assert len(list(reader.iter_messages())) == len(MESSAGES)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_mcap_is_byte_identical_on_rewrite(tmp_path, compression):
    write_mcap(tmp_path / "a.mcap", MESSAGES, compression=compression)
    write_mcap(tmp_path / "b.mcap", MESSAGES, compression=compression)
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_mcap_writes_raw_payload_verbatim(tmp_path):
    raw = b'{"event_id":"ev-'
    write_mcap(tmp_path / "raw.mcap", [LogMessage("interaction.step", T0, STEPS[0], raw)])
    with open(tmp_path / "raw.mcap", "rb") as fh:
        [(_, _, message)] = make_reader(fh).iter_messages()
    assert message.data == raw


def test_unknown_topic_is_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown topic 'clicks'"):
        write_mcap(tmp_path / "x.mcap", [LogMessage("clicks", T0, {})])


def test_jsonl_round_trip_one_line_per_record(tmp_path):
    path = tmp_path / "steps.jsonl"
    messages = [LogMessage("interaction.step", r["timestamp_ns"], r) for r in STEPS]
    messages[1] = LogMessage("interaction.step", T0, STEPS[1], raw=b'{"step":NaN}')
    assert write_jsonl(path, messages) == 3
    data = path.read_bytes()
    assert data.endswith(b"\n") and data.count(b"\n") == 3
    lines = data.splitlines()
    assert [orjson.loads(lines[0]), lines[1], orjson.loads(lines[2])] == [
        STEPS[0],
        b'{"step":NaN}',
        STEPS[2],
    ]


def test_jsonl_refuses_two_topics_in_one_file(tmp_path):
    mixed = [LogMessage("interaction.step", T0, STEPS[0]), LogMessage("task.prompt", T0, {})]
    with pytest.raises(ValueError, match="one topic per file"):
        write_jsonl(tmp_path / "mixed.jsonl", mixed)


def test_arrow_schema_follows_the_json_schema():
    step = arrow_schema("interaction.step")
    floats = pa.list_(pa.float64())
    assert step.field("observation").type == pa.struct(
        [("features", floats), ("text", pa.string())]
    )
    assert step.field("action").type == pa.struct(
        [("id", pa.int64()), ("vector", floats), ("text", pa.string())]
    )
    assert step.field("latency_ms").type == pa.struct(
        [(k, pa.float64()) for k in ("queue", "prefill", "decode", "network", "render")]
    )
    assert step.field("slices").type == pa.map_(pa.string(), pa.string())
    assert step.field("propensity").type == pa.float64()
    assert step.field("terminal").type == pa.bool_()
    assert step.names[:3] == ["event_id", "episode_id", "step"]
    assert arrow_schema("preference.pair").field("margin").type == pa.float64()
    assert arrow_schema("task.prompt").field("timestamp_ns").type == pa.int64()


def _with_nulls(value, arrow_type):
    """The value as pyarrow reads it back: absent struct fields become None."""
    if value is None or not pa.types.is_struct(arrow_type):
        return value
    return {f.name: _with_nulls(value.get(f.name), f.type) for f in arrow_type}


@pytest.mark.parametrize("topic", RECORD_KINDS)
def test_parquet_round_trip(tmp_path, topic):
    path = tmp_path / f"{topic}.parquet"
    records = RECORDS[topic]
    assert write_parquet(path, [LogMessage(topic, T0, r) for r in records]) == len(records)
    table = pq.read_table(path)
    struct = pa.struct(list(arrow_schema(topic)))
    assert table.to_pylist(maps_as_pydicts="strict") == [_with_nulls(r, struct) for r in records]
    assert not any(pa.types.is_null(f.type) for f in table.schema)


def test_parquet_missing_optional_fields_read_back_as_none(tmp_path):
    path = tmp_path / "steps.parquet"
    write_parquet(path, [LogMessage("interaction.step", T0, STEPS[2])])
    [row] = pq.read_table(path).to_pylist(maps_as_pydicts="strict")
    assert row["propensity"] is None and row["action_probs"] is None
    assert row["observation"] == {"features": None, "text": "fn main() {"}
    assert row["action"] == {"id": None, "vector": [0.1, -0.2], "text": None}
    assert row["slices"] == {}


def test_parquet_all_missing_optional_column_keeps_its_type(tmp_path):
    path = tmp_path / "prompts.parquet"
    write_parquet(path, [LogMessage("task.prompt", T0, r) for r in PROMPTS])
    schema = pq.read_schema(path)
    assert schema.field("timestamp_ns").type == pa.int64()
    assert pq.read_table(path).column("timestamp_ns").to_pylist() == [None, None]


def test_parquet_is_byte_identical_on_rewrite(tmp_path):
    messages = [LogMessage("interaction.step", T0, r) for r in STEPS]
    write_parquet(tmp_path / "a.parquet", messages)
    write_parquet(tmp_path / "b.parquet", messages)
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()


def _check_info(out_dir: Path, info: FileInfo) -> None:
    data = (out_dir / info.path).read_bytes()
    assert info.bytes == len(data)
    assert info.sha256 == hashlib.sha256(data).hexdigest()


def test_write_part_mcap_is_one_file_with_all_topics(tmp_path):
    [info] = write_part(tmp_path, 3, MESSAGES, "mcap", compression="lz4")
    assert info.path == "part-0003.mcap" and info.format == "mcap"
    assert info.counts == {topic: len(r) for topic, r in RECORDS.items()}
    _check_info(tmp_path, info)
    assert info.to_dict() == {
        "path": "part-0003.mcap",
        "format": "mcap",
        "counts": info.counts,
        "bytes": info.bytes,
        "sha256": info.sha256,
    }


@pytest.mark.parametrize("fmt", ["jsonl", "parquet"])
def test_write_part_splits_topics_in_record_kind_order(tmp_path, fmt):
    no_pairs = [m for m in MESSAGES if m.topic != "preference.pair"]
    infos = write_part(tmp_path, 12, no_pairs, fmt)
    assert [i.path for i in infos] == [
        f"part-0012.interaction.step.{fmt}",
        f"part-0012.interaction.outcome.{fmt}",
        f"part-0012.task.prompt.{fmt}",
    ]
    assert [i.counts for i in infos] == [
        {"interaction.step": 3},
        {"interaction.outcome": 2},
        {"task.prompt": 2},
    ]
    for info in infos:
        _check_info(tmp_path, info)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(i.path for i in infos)
