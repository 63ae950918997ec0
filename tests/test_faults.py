"""Fault injection: each fault is present in the written logs exactly as its entry says."""

from __future__ import annotations

import copy
import io
import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.writer import Writer

from pipeline.config import FaultsConfig
from pipeline.io.readers import SourceReader
from pipeline.io.records import RawRecord
from pipeline.schemas import validator
from pipeline.simulate.faults import (
    LOG_FORMATS,
    apply_file_faults,
    conflicting,
    corrupt_chunk_crc,
    inject_record_faults,
    truncation_point,
    with_nan,
)
from pipeline.simulate.writers import FileInfo, LogMessage, write_part

T0 = 1_767_571_200_000_000_000
SECOND = 1_000_000_000
STEP, OUTCOME = "interaction.step", "interaction.outcome"
N_PARTS, EPISODES_PER_PART, STEPS_PER_EPISODE = 4, 5, 5
N_STEPS = N_PARTS * EPISODES_PER_PART * STEPS_PER_EPISODE

RECORD_FAULTS = FaultsConfig(
    schema_violation=0.1,
    nan=0.05,
    invalid_json=0.08,
    duplicate=0.07,
    conflict=0.1,
    orphan_outcome=0.04,
)
# round(fraction * 100) for the 100 steps of make_parts()
EXPECTED_COUNTS = {
    "schema_violation": 10,
    "nan": 5,
    "invalid_json": 8,
    "duplicate": 7,
    "conflict": 10,
    "orphan_outcome": 4,
}


def make_step(part: int, episode: int, step: int, time_ns: int) -> dict:
    action = (part + episode + step) % 3
    probs = [0.2, 0.3, 0.5]
    return {
        "event_id": f"ev-{part}-{episode}-{step}",
        "episode_id": f"ep-{part}-{episode}",
        "step": step,
        "user_id": f"u-{episode % 3}",
        "checkpoint": "ckpt-a",
        "timestamp_ns": time_ns,
        "observation": {"features": [0.1 * step, -0.5, float(episode)], "text": "x = 1"},
        "action": {"id": action},
        "propensity": probs[action],
        "action_probs": probs,
        "latency_ms": {"queue": 1.0, "prefill": 2.0, "decode": 3.0, "network": 4.0, "render": 5.0},
        "slices": {"language": "python"},
        "terminal": step == STEPS_PER_EPISODE - 1,
    }


def make_parts() -> list[list[LogMessage]]:
    """4 parts of 5 sessions × 5 steps; even steps get an accepted outcome 2 s later."""
    parts = []
    for p in range(N_PARTS):
        messages = []
        for e in range(EPISODES_PER_PART):
            for s in range(STEPS_PER_EPISODE):
                t = T0 + (p * 1000 + e * 100 + s * 10) * SECOND
                step = make_step(p, e, s, t)
                messages.append(LogMessage(STEP, t, step))
                if s % 2 == 0:
                    outcome = {
                        "event_id": step["event_id"],
                        "kind": "accepted",
                        "value": 1.0,
                        "timestamp_ns": t + 2 * SECOND,
                    }
                    messages.append(LogMessage(OUTCOME, t + 2 * SECOND, outcome))
        pair = {
            "pair_id": f"pp-{p}",
            "prompt": "p",
            "chosen": "a",
            "rejected": "b",
            "annotator_id": "an-1",
        }
        messages.append(LogMessage("preference.pair", T0 + p * SECOND, pair))
        prompt = {"prompt_id": f"pr-{p}", "prompt": "1+1", "answer": "2", "task_type": "arith"}
        messages.append(LogMessage("task.prompt", T0 + p * SECOND, prompt))
        parts.append(sorted(messages, key=lambda m: m.log_time_ns))
    return parts


def inject(fmt: str, seed: int = 7, faults: FaultsConfig = RECORD_FAULTS):
    return inject_record_faults(make_parts(), faults, np.random.default_rng(seed), fmt)


def write_all(out_dir: Path, parts: list[list[LogMessage]], fmt: str, **kw) -> list[FileInfo]:
    return [
        info for i, part in enumerate(parts) for info in write_part(out_dir, i, part, fmt, **kw)
    ]


def json_payloads(out_dir: Path, infos: list[FileInfo]) -> list[tuple[str, bytes]]:
    """(topic, payload) of every message in MCAP or JSONL files, in file order."""
    out = []
    for info in infos:
        if info.format == "mcap":
            with open(out_dir / info.path, "rb") as fh:
                reader = make_reader(fh, validate_crcs=True)
                out += [(c.topic, m.data) for _, c, m in reader.iter_messages(log_time_order=False)]
        else:
            [topic] = info.counts
            out += [(topic, line) for line in (out_dir / info.path).read_bytes().splitlines()]
    return out


def without_nulls(value):
    """A Parquet row as a JSON record: null fields are absent fields."""
    if isinstance(value, dict):
        return {k: without_nulls(v) for k, v in value.items() if v is not None}
    return value


def parquet_step_records(out_dir: Path, infos: list[FileInfo]) -> list[dict]:
    rows = []
    for info in infos:
        if STEP in info.counts:
            table = pq.read_table(out_dir / info.path)
            rows += [without_nulls(r) for r in table.to_pylist(maps_as_pydicts="strict")]
    return rows


def is_valid(topic: str, record: dict) -> bool:
    return not list(validator(topic).iter_errors(record))


def ids_of(entries: list[dict], kind: str) -> set[str]:
    return {e["event_id"] for e in entries if e["fault"] == kind}


def steps_by_id(parts: list[list[LogMessage]]) -> dict[str, list[tuple[int, LogMessage]]]:
    found: dict[str, list[tuple[int, LogMessage]]] = {}
    for p, part in enumerate(parts):
        for m in part:
            if m.topic == STEP:
                found.setdefault(m.record["event_id"], []).append((p, m))
    return found


@pytest.mark.parametrize("fmt", ["mcap", "jsonl", "parquet"])
def test_fault_counts_are_rounded_fractions_of_the_steps(fmt):
    _, entries = inject(fmt)
    expected = dict(EXPECTED_COUNTS, invalid_json=0) if fmt == "parquet" else EXPECTED_COUNTS
    assert Counter(e["fault"] for e in entries) == {k: v for k, v in expected.items() if v}


def test_a_step_gets_at_most_one_fault():
    _, entries = inject("mcap")
    step_ids = [e["event_id"] for e in entries if e["topic"] == STEP]
    assert len(step_ids) == len(set(step_ids)) == sum(EXPECTED_COUNTS.values()) - 4
    assert set(step_ids) <= set(steps_by_id(make_parts()))


def test_parts_stay_sorted_and_grow_by_the_added_messages():
    parts, _ = inject("mcap")
    for part in parts:
        times = [m.log_time_ns for m in part]
        assert times == sorted(times)
    added = EXPECTED_COUNTS["duplicate"] + EXPECTED_COUNTS["conflict"] + 4
    assert sum(map(len, parts)) == sum(map(len, make_parts())) + added


def test_injection_leaves_the_input_parts_untouched():
    parts = make_parts()
    before = copy.deepcopy(parts)
    inject_record_faults(parts, RECORD_FAULTS, np.random.default_rng(0), "mcap")
    assert parts == before


@pytest.mark.parametrize("fmt", ["mcap", "jsonl"])
def test_json_logs_hold_each_fault_as_its_entry_says(tmp_path, fmt):
    parts, entries = inject(fmt)
    payloads = json_payloads(tmp_path, write_all(tmp_path, parts, fmt, chunk_size=2048))
    violating, nan_ids = ids_of(entries, "schema_violation"), ids_of(entries, "nan")
    undecodable, decoded = [], []
    for topic, payload in payloads:
        try:
            decoded.append((topic, payload, json.loads(payload)))
        except ValueError:
            undecodable.append(payload)
    assert len(undecodable) == EXPECTED_COUNTS["invalid_json"]
    for payload in undecodable:
        with pytest.raises(orjson.JSONDecodeError):
            orjson.loads(payload)
    seen = Counter()
    for topic, payload, record in decoded:
        event_id = record.get("event_id")
        if topic == STEP and event_id in violating:
            seen["schema_violation"] += 1
            assert not is_valid(topic, record), record
        elif topic == STEP and event_id in nan_ids:
            seen["nan"] += 1
            assert b"NaN" in payload
            assert any(math.isnan(x) for x in record["observation"]["features"])
            with pytest.raises(orjson.JSONDecodeError):
                orjson.loads(payload)
        else:
            assert is_valid(topic, record), record
    assert seen == {"schema_violation": 10, "nan": 5}


def test_schema_violations_cycle_through_several_ways():
    _, entries = inject("jsonl")
    details = [e["detail"] for e in entries if e["fault"] == "schema_violation"]
    assert len(set(details)) >= 5
    assert any("missing required field checkpoint" in d for d in details)
    assert any("unknown top-level field" in d for d in details)


def test_steps_without_features_get_nan_propensity_and_other_conflicts():
    rng = np.random.default_rng(0)
    step = make_step(0, 0, 0, T0)
    step["observation"] = {"text": "x = 1"}
    record, detail = with_nan(step, rng)
    assert math.isnan(record["propensity"]) and detail == "propensity is NaN"
    step["action"] = {"vector": [0.5, 0.25]}
    record, detail = conflicting(step, 0, rng)
    assert record["action"]["vector"] != step["action"]["vector"]
    assert detail.startswith("action.vector[") and is_valid(STEP, record)
    step["action"] = {"text": "y"}
    record, detail = conflicting(step, 0, rng)
    assert record["observation"]["text"] == "x = 1 " and is_valid(STEP, record)


def test_parquet_holds_violations_that_fit_the_columns_and_nan_floats(tmp_path):
    parts, entries = inject("parquet")
    records = parquet_step_records(tmp_path, write_all(tmp_path, parts, "parquet"))
    violating, nan_ids = ids_of(entries, "schema_violation"), ids_of(entries, "nan")
    assert len(records) == N_STEPS + EXPECTED_COUNTS["duplicate"] + EXPECTED_COUNTS["conflict"]
    for record in records:
        valid = is_valid(STEP, record)
        assert valid == (record["event_id"] not in violating), record
        has_nan = any(math.isnan(x) for x in record["observation"]["features"])
        assert has_nan == (record["event_id"] in nan_ids)
    assert sum(r["event_id"] in violating for r in records) == 10


def test_duplicates_are_byte_identical_copies_at_the_same_time():
    parts, entries = inject("mcap")
    found = steps_by_id(parts)
    for entry in (e for e in entries if e["fault"] == "duplicate"):
        copies = found[entry["event_id"]]
        assert len(copies) == 2
        (_, a), (_, b) = copies
        assert a.payload() == b.payload() and a.log_time_ns == b.log_time_ns
        assert is_valid(STEP, a.record)
        assert entry["part"] in {p for p, _ in copies}


def test_conflicts_share_the_event_id_with_other_content():
    parts, entries = inject("mcap")
    found = steps_by_id(parts)
    conflicts = [e for e in entries if e["fault"] == "conflict"]
    for entry in conflicts:
        (_, a), (_, b) = found[entry["event_id"]]
        assert a.payload() != b.payload()
        assert is_valid(STEP, a.record) and is_valid(STEP, b.record)
        changed = {k for k in a.record if a.record[k] != b.record[k]}
        target = entry["detail"].split(".")[0]
        # a new action id keeps the copy consistent: its propensity is the new action's
        assert changed == ({target, "propensity"} if target == "action" else {target})
    details = {e["detail"].split("[")[0].split(" ")[0] for e in conflicts}
    assert details == {"action.id", "observation.features"}


def test_orphan_outcomes_match_no_step():
    parts, entries = inject("mcap")
    step_ids = set(steps_by_id(parts))
    outcomes = {m.record["event_id"]: m for part in parts for m in part if m.topic == OUTCOME}
    orphans = [e for e in entries if e["fault"] == "orphan_outcome"]
    assert len(orphans) == 4
    for entry in orphans:
        assert entry["event_id"].startswith("ev-orphan-") and entry["event_id"] not in step_ids
        message = outcomes[entry["event_id"]]
        assert message in parts[entry["part"]]
        assert message.record["kind"] == "accepted" and message.record["value"] == 1.0
        assert message.log_time_ns == message.record["timestamp_ns"]
        assert is_valid(OUTCOME, message.record)


def test_replaced_steps_keep_their_outcomes():
    parts, entries = inject("mcap")
    outcome_ids = Counter(
        m.record["event_id"] for part in parts for m in part if m.topic == OUTCOME
    )
    replaced = [e for e in entries if e["fault"] in ("schema_violation", "nan", "invalid_json")]
    assert replaced
    for entry in replaced:
        # make_parts() logs one outcome for even steps, none for odd ones
        step = int(entry["event_id"].rsplit("-", 1)[1])
        assert entry["outcomes_of_replaced_step"] == (1 if step % 2 == 0 else 0)
        assert outcome_ids[entry["event_id"]] == entry["outcomes_of_replaced_step"]


@pytest.mark.parametrize("fmt", ["mcap", "jsonl", "parquet"])
def test_injection_is_deterministic_given_the_seed(tmp_path, fmt):
    (parts_a, entries_a), (parts_b, entries_b) = inject(fmt, seed=3), inject(fmt, seed=3)
    assert entries_a == entries_b
    files_a = write_all(tmp_path / "a", parts_a, fmt)
    files_b = write_all(tmp_path / "b", parts_b, fmt)
    assert [f.sha256 for f in files_a] == [f.sha256 for f in files_b]
    assert inject(fmt, seed=4)[1] != entries_a


def test_more_faults_than_steps_is_refused():
    too_many = FaultsConfig(schema_violation=0.5, duplicate=0.5, conflict=0.1)
    with pytest.raises(ValueError, match="110 distinct interaction.step records, only 100"):
        inject("mcap", faults=too_many)


def chunk_message_counts(data: bytes) -> list[int]:
    """Messages per chunk, read with mcap's own stream reader."""
    records = StreamReader(io.BytesIO(data), emit_chunks=True).records
    chunks = [r for r in records if isinstance(r, Chunk)]
    return [sum(isinstance(r, Message) for r in breakup_chunk(c)) for c in chunks]


def read_until_failure(data: bytes, validate_crcs: bool) -> tuple[int, Exception | None]:
    reader = NonSeekingReader(io.BytesIO(data), validate_crcs=validate_crcs)
    n = 0
    try:
        for _ in reader.iter_messages(log_time_order=False):
            n += 1
    except Exception as exc:
        return n, exc
    return n, None


def mcap_logs(out_dir: Path, chunk_size: int = 1024) -> list[FileInfo]:
    return write_all(out_dir, make_parts(), "mcap", chunk_size=chunk_size)


def test_crc_validation_error_is_a_value_error_not_an_mcap_error():
    assert issubclass(CRCValidationError, ValueError)
    assert not issubclass(CRCValidationError, McapError)


def test_bad_crc_file_fails_only_with_crc_validation(tmp_path):
    files = mcap_logs(tmp_path)
    originals = {f.path: (tmp_path / f.path).read_bytes() for f in files}
    entries, updated = apply_file_faults(
        tmp_path, files, FaultsConfig(bad_crc_files=1), np.random.default_rng(1), "mcap"
    )
    [entry] = entries
    assert entry["fault"] == "bad_crc_file"
    [info] = [f for f in updated if f.path == entry["file"]]
    data = (tmp_path / info.path).read_bytes()
    original = originals[info.path]
    assert len(data) == len(original) == info.bytes and data != original
    assert info.sha256 != next(f for f in files if f.path == info.path).sha256
    assert [f for f in updated if f.path != info.path] == [f for f in files if f.path != info.path]

    per_chunk = chunk_message_counts(original)
    assert len(per_chunk) > 1
    assert entry["messages_in_chunk"] == per_chunk[entry["chunk_index"]]

    with open(tmp_path / info.path, "rb") as fh:
        assert len(list(make_reader(fh).iter_messages())) == sum(info.counts.values())
    with open(tmp_path / info.path, "rb") as fh:
        with pytest.raises(CRCValidationError):
            list(make_reader(fh, validate_crcs=True).iter_messages())
    n, error = read_until_failure(data, validate_crcs=True)
    assert isinstance(error, CRCValidationError)
    assert n == sum(per_chunk[: entry["chunk_index"]])
    assert read_until_failure(data, validate_crcs=False) == (sum(info.counts.values()), None)


def test_a_chunk_without_crc_gets_a_nonzero_wrong_one():
    buf = io.BytesIO()
    writer = Writer(buf, enable_crcs=False)
    writer.start()
    schema_id = writer.register_schema("s", "jsonschema", b"{}")
    channel_id = writer.register_channel("t", "json", schema_id)
    for k in range(3):
        writer.add_message(channel_id, log_time=k, data=b"{}", publish_time=k)
    writer.finish()
    data = buf.getvalue()
    assert read_until_failure(data, validate_crcs=True) == (3, None)
    corrupted, n_messages = corrupt_chunk_crc(data, 0)
    assert n_messages == 3
    _, error = read_until_failure(corrupted, validate_crcs=True)
    assert isinstance(error, CRCValidationError) and error.expected != 0


@pytest.mark.parametrize("chunk_size", [1024, 1 << 20])
def test_truncated_mcap_salvages_the_complete_chunks(tmp_path, chunk_size):
    files = mcap_logs(tmp_path, chunk_size)
    originals = {f.path: (tmp_path / f.path).read_bytes() for f in files}
    entries, updated = apply_file_faults(
        tmp_path, files, FaultsConfig(truncated_files=1), np.random.default_rng(2), "mcap"
    )
    [entry] = entries
    data = (tmp_path / entry["file"]).read_bytes()
    original = originals[entry["file"]]
    assert entry["original_bytes"] == len(original) and entry["kept_bytes"] == len(data)
    assert len(data) < len(original) and original.startswith(data)
    info = next(f for f in updated if f.path == entry["file"])
    assert info.bytes == len(data)

    # Without its footer the seeking reader parses whatever bytes end the file: any error.
    with open(tmp_path / entry["file"], "rb") as fh, pytest.raises(Exception):  # noqa: B017
        list(make_reader(fh).iter_messages())
    n, error = read_until_failure(data, validate_crcs=False)
    assert error is not None
    assert n == entry["salvageable_messages"] >= chunk_message_counts(original)[0] > 0
    assert sum(entry["salvageable_by_topic"].values()) == n
    assert set(entry["salvageable_by_topic"]) == set(info.counts)


def test_truncated_jsonl_keeps_complete_lines_and_a_partial_one(tmp_path):
    files = write_all(tmp_path, make_parts(), "jsonl")
    originals = {f.path: (tmp_path / f.path).read_bytes() for f in files}
    entries, _ = apply_file_faults(
        tmp_path, files, FaultsConfig(truncated_files=2), np.random.default_rng(5), "jsonl"
    )
    assert len({e["file"] for e in entries}) == 2
    for entry in entries:
        data = (tmp_path / entry["file"]).read_bytes()
        original_lines = originals[entry["file"]].splitlines(keepends=True)
        assert not data.endswith(b"\n")
        complete = data.splitlines(keepends=True)[:-1]
        assert complete == original_lines[: len(complete)]
        assert entry["salvageable_messages"] == len(complete)
        [topic] = entry["salvageable_by_topic"]
        assert entry["file"].endswith(f".{topic}.jsonl")


def test_truncated_parquet_is_unreadable(tmp_path):
    files = write_all(tmp_path, make_parts(), "parquet")
    [entry], _ = apply_file_faults(
        tmp_path, files, FaultsConfig(truncated_files=1), np.random.default_rng(0), "parquet"
    )
    assert entry["salvageable_messages"] == 0
    with pytest.raises(pa.ArrowInvalid):
        pq.read_table(tmp_path / entry["file"])


@pytest.mark.parametrize("fmt", LOG_FORMATS)
def test_ingest_reads_the_simulators_truncated_file_as_cut_with_its_kept_bytes(tmp_path, fmt):
    """``--faults-truncated-files`` files are what ingest calls ``truncated_file``: the bytes
    kept are the bytes read, and every salvageable message comes back."""
    files = write_all(
        tmp_path, make_parts(), fmt, **({"chunk_size": 1024} if fmt == "mcap" else {})
    )
    [entry], _ = apply_file_faults(
        tmp_path, files, FaultsConfig(truncated_files=1), np.random.default_rng(4), fmt
    )
    reader = SourceReader(tmp_path / entry["file"])

    records = [item for item in reader if isinstance(item, RawRecord)]

    assert (reader.report.bytes, reader.report.truncated) == (entry["kept_bytes"], True)
    assert [i.code for i in reader.report.issues] == ["truncated_file"]
    assert len(records) == entry["salvageable_messages"]


def test_truncation_point_known_answers():
    jsonl = b'{"a":1}\n{"a":2}\n'
    assert truncation_point(jsonl, "jsonl", 0.5) == 9
    assert truncation_point(jsonl, "jsonl", 0.4) == 6
    assert truncation_point(b"x" * 100, "parquet", 0.35) == 35


def test_file_faults_damage_distinct_files_deterministically(tmp_path):
    faults = FaultsConfig(truncated_files=2, bad_crc_files=1)
    runs = []
    for name in ("a", "b"):
        files = mcap_logs(tmp_path / name)
        entries, updated = apply_file_faults(
            tmp_path / name, files, faults, np.random.default_rng(9), "mcap"
        )
        runs.append((entries, [f.sha256 for f in updated]))
    assert runs[0] == runs[1]
    entries = runs[0][0]
    assert [e["fault"] for e in entries] == ["truncated_file"] * 2 + ["bad_crc_file"]
    assert len({e["file"] for e in entries}) == 3


def test_file_fault_misconfigurations_are_refused(tmp_path):
    files = write_all(tmp_path, make_parts(), "jsonl")
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="bad_crc_files needs format 'mcap'"):
        apply_file_faults(tmp_path, files, FaultsConfig(bad_crc_files=1), rng, "jsonl")
    with pytest.raises(ValueError, match="only 16 files hold messages"):
        apply_file_faults(tmp_path, files, FaultsConfig(truncated_files=17), rng, "jsonl")
