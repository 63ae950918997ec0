"""Ingest on a bad day: hostile records stay in quarantine alone, scrubbing is linear in the
text, the quarantine keeps no raw id or secret, and unreadable input counts against the run."""

from __future__ import annotations

import hashlib
import hmac
import json
import re
import shutil
import time
from pathlib import Path

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from datasets import load_from_disk
from mcap.reader import make_reader

from pipeline.cli import main
from pipeline.config import (
    DEFAULT_SCRUB_PATTERNS,
    ConfigError,
    FaultsConfig,
    IngestConfig,
    RewardSpec,
    SimulateConfig,
    load_config,
)
from pipeline.io import scan
from pipeline.io.ingest import IngestError, IngestInputs, check_usable, run_ingest
from pipeline.io.privacy import QuarantineSanitiser, Scrubber, anonymise
from pipeline.io.readers import discover_sources, read_source
from pipeline.io.reasons import FIELD_TOO_LONG, TOO_DEEP
from pipeline.io.records import RawRecord
from pipeline.io.validate import (
    RecordValidator,
    Rejection,
    nesting_depth,
    parse_payload,
)
from pipeline.simulate.faults import mcap_chunks
from pipeline.simulate.generate import simulate_logs

KEY = b"rlpipe-test-key"
TINY = dict(sessions=40, users=12, files=2, prompts=10, pairs=20, annotators=4)
DEEP = "[" * 2000 + "]" * 2000


def simulate(path: Path, **overrides) -> dict:
    return simulate_logs(path, SimulateConfig(**{**TINY, **overrides}), RewardSpec())


def ingest(log_dir: Path, tmp: Path, **overrides) -> tuple[dict, Path]:
    out = tmp / "out"
    cfg = IngestConfig(**{"workers": 1, **overrides})
    inputs = IngestInputs.from_specs([str(log_dir)], root=log_dir.resolve())
    return run_ingest(inputs, cfg, RewardSpec(), out, tmp / "work"), out


def _transitions(out: Path) -> list[dict]:
    return [row for split in load_from_disk(str(out / "transitions")).values() for row in split]


def quarantine_rows(out: Path) -> list[dict]:
    return list(load_from_disk(str(out / "quarantine")))


def mcap_steps(path: Path) -> list[dict]:
    with open(path, "rb") as fh:
        return [
            orjson.loads(m.data)
            for _, channel, m in make_reader(fh).iter_messages()
            if channel.topic == "interaction.step"
        ]


def nested_object(levels: int) -> dict:
    value: dict = {"leaf": 1}
    for _ in range(levels - 1):
        value = {"x": value}
    return value


@pytest.fixture(scope="module")
def clean_logs(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("clean")
    return root / "logs", simulate(root / "logs")


# ---- 1. one deep record quarantines that record alone ------------------------------------


def test_nesting_depth_counts_levels_of_objects_and_arrays():
    assert nesting_depth(1, 32) == 0
    assert nesting_depth({}, 32) == 1
    assert nesting_depth({"a": [1, {"b": []}]}, 32) == 4
    assert nesting_depth(nested_object(10), 32) == 10
    assert nesting_depth(json.loads("[" * 500 + "]" * 500), 32) == 33, "stops past the limit"


def test_too_deep_payloads_are_rejected_whatever_their_form():
    for payload in (DEEP.encode(), json.dumps(nested_object(100)).encode()):
        validator = RecordValidator("interaction.step", timestamp_min_ns=0, timestamp_max_ns=2**62)
        with pytest.raises(Rejection) as caught:
            validator.validate(parse_payload(payload), decoded_json=True, size_bytes=len(payload))
        assert caught.value.code == TOO_DEEP
    with pytest.raises(Rejection) as caught:  # a decoded (Parquet/protobuf) record
        parse_payload(nested_object(40), max_depth=32)
    assert caught.value.code == TOO_DEEP


def test_deep_record_beside_a_clean_mcap_is_quarantined_alone(clean_logs, tmp_path, capsys):
    log_dir, sim = clean_logs
    d = tmp_path / "d"
    d.mkdir()
    for path in log_dir.glob("*.mcap"):
        (d / path.name).write_bytes(path.read_bytes())
    lines = [DEEP, json.dumps({"event_id": "e-deep", "observation": nested_object(60)})]
    (d / "x.interaction.step.jsonl").write_text("\n".join(lines) + "\n")
    code = main(["ingest", str(d), "--root", str(tmp_path / "r"), "--workers", "1"])
    assert code == 0
    assert "interaction.step:too_deep" in capsys.readouterr().out
    (artifact,) = (tmp_path / "r" / "ingest").iterdir()
    manifest = json.loads((artifact / "manifest.json").read_text())
    steps = sim["counts"]["episodes"]["steps"]
    assert manifest["totals"]["interaction.step"]["written"] == steps, "no good record lost"
    assert manifest["quarantine"]["by_reason"] == {"interaction.step:too_deep": 2}
    rows = quarantine_rows(artifact)
    assert [(r["position"], r["reason"], r["record_id"]) for r in rows] == [
        ("line=1", "too_deep", None),
        ("line=2", "too_deep", "e-deep"),
    ]


@pytest.mark.parametrize("stage", ["columns", "batch"])
def test_any_exception_a_record_provokes_quarantines_only_that_record(
    clean_logs, tmp_path, monkeypatch, stage
):
    """Steps are written in batches; a record that makes its batch raise (while its columns
    are built, or after the rule checks and privacy rules) is found by halving the batch,
    and only it is quarantined."""
    log_dir, sim = clean_logs
    victim = mcap_steps(next(iter(sorted(log_dir.glob("*.mcap")))))[0]["event_id"]

    def has_victim(records):
        if any(record.event_id == victim for record in records):
            raise KeyError("a field this code did not expect")

    if stage == "columns":
        original = scan.COLUMNS["interaction.step"]

        def fragile(records):
            has_victim(records)
            return original(records)

        monkeypatch.setitem(scan.COLUMNS, "interaction.step", fragile)
    else:
        original_batch = scan._Scanner._batch

        def fragile_batch(self, kind, rows, columns):
            if kind == "interaction.step":
                has_victim([row[0] for row in rows])
            return original_batch(self, kind, rows, columns)

        monkeypatch.setattr(scan._Scanner, "_batch", fragile_batch)
    manifest, out = ingest(log_dir, tmp_path)
    assert manifest["quarantine"]["by_reason"] == {
        "interaction.step:record_error": 1,
        "interaction.outcome:outcome_of_rejected_step": manifest["quarantine"]["records"] - 1,
    }
    (row,) = [r for r in quarantine_rows(out) if r["reason"] == "record_error"]
    assert row["record_id"] == victim and "KeyError" in row["message"]
    total = manifest["totals"]["interaction.step"]
    assert total["written"] == sim["counts"]["episodes"]["steps"] - 1
    assert total["read"] == total["written"] + total["quarantined"]


def test_integers_past_int64_and_lone_surrogates_quarantine_their_record_alone(
    clean_logs, tmp_path
):
    """A step number past int64 (valid for a schema without a maximum) once crashed the whole
    ingest when its batch became an Arrow column, and so did integer latencies summing past
    2**53 (Arrow refuses an inexact int -> float64); an escaped lone surrogate in an id crashed
    the quarantine (RE2, HMAC and Arrow take only UTF-8). Each now costs at most its record.
    A feature float32 rounds to infinity (1e39) is refused rather than written as inf."""
    log_dir, sim = clean_logs
    steps = mcap_steps(next(iter(sorted(log_dir.glob("*.mcap")))))
    huge = dict(steps[0], event_id="e-huge", episode_id="ep-huge", step=2**63)
    ok = dict(steps[0], event_id="e-ok", episode_id="ep-ok")
    features = [2**63, 1 + 2**-24, 2**53 + 1, *ok["observation"]["features"][3:]]
    ok["observation"] = dict(ok["observation"], features=features)
    ok["latency_ms"] = {name: 2**53 + 1 for name in ok["latency_ms"]}  # an exact int sum
    beyond = dict(steps[3], event_id="e-beyond", episode_id="ep-beyond")
    beyond["observation"] = dict(beyond["observation"], features=[1e39, *features[1:]])
    lines = [
        json.dumps(huge),
        json.dumps(ok),
        json.dumps(dict(steps[1], episode_id=None)).replace("null", '"ep-\\ud800"', 1),
        json.dumps(dict(steps[2], event_id="e-\ud800")),
        json.dumps(beyond),
    ]
    extra = tmp_path / "logs"
    shutil.copytree(log_dir, extra)
    (extra / "extra.interaction.step.jsonl").write_text("\n".join(lines) + "\n")
    manifest, out = ingest(extra, tmp_path)
    rows = {r["position"]: r for r in quarantine_rows(out) if r["source"].startswith("extra")}
    assert rows["line=1"]["reason"] == "schema_violation"
    assert (
        "9223372036854775808 is greater than the maximum of 9223372036854775807"
        in (rows["line=1"]["message"])
    )
    assert "line=2" not in rows  # a feature is any number float32 holds; the data holds that
    (obs,) = [r["obs"] for r in _transitions(out) if r["event_id"] == "e-ok"]
    assert obs == [float(np.float32(float(x))) for x in features]  # IEEE rounding: 1 + 2**-24 -> 1
    (latency,) = [r["latency_ms"] for r in _transitions(out) if r["event_id"] == "e-ok"]
    assert set(latency.values()) == {float(2**53 + 1)}
    assert rows["line=3"]["reason"] == rows["line=4"]["reason"] == "invalid_json"
    # a feature float32 rounds to infinity would be inf in obs
    assert rows["line=5"]["reason"] == "float32_out_of_range"
    assert rows["line=5"]["message"].startswith("observation.features[0]: 1e+39 is beyond")
    assert rows["line=4"]["record_id"] == "e-\\ud800"
    total = manifest["totals"]["interaction.step"]
    assert total["written"] == sim["counts"]["episodes"]["steps"] + 1
    assert total["read"] == total["written"] + total["quarantined"]


# ---- 2. scrubbing is linear; long fields are capped ---------------------------------------


ADVERSARIAL = {
    "letters": lambda n: "a" * n,
    "alnum": lambda n: "a1" * (n // 2),
    "dots": lambda n: "a." * (n // 2),
    "ats": lambda n: "a@" * (n // 2),
    "domain": lambda n: "x@" + "a.1" * (n // 3),
    "token_prefix": lambda n: "ghp_" + "a" * (n - 4),
    "bearer": lambda n: "Bearer " + "-" * (n - 7),
    "api_key": lambda n: "sk-live-" + "A" * (n - 8),
}


def reference_scrub(text: str) -> str:
    """The scrub as Python's backtracking ``re`` does it: the same answer, in quadratic time."""
    for name, pattern in DEFAULT_SCRUB_PATTERNS.items():
        text = re.sub(pattern, f"[{name.upper()}]", text)
    return text


@pytest.mark.parametrize("shape", list(ADVERSARIAL))
def test_a_1mb_adversarial_token_scrubs_in_well_under_a_second(shape):
    token = ADVERSARIAL[shape](1_000_000)
    scrubber = Scrubber(DEFAULT_SCRUB_PATTERNS)
    start = time.perf_counter()
    scrubber.scrub(token)
    elapsed = time.perf_counter() - start
    assert elapsed < 1.0, f"{elapsed:.2f} s for 1 MB: not linear"
    small = ADVERSARIAL[shape](3000)
    assert scrubber.scrub(small) == reference_scrub(small), "same matches as re"


def test_scrub_patterns_must_be_linear_time_and_say_why_not():
    with pytest.raises(ConfigError, match=r"scrub_patterns\.prefixed: .*RE2.*lookaround"):
        load_config(None, {"ingest.scrub_patterns": {"prefixed": r"(?<=key=)\w+"}})
    with pytest.raises(ConfigError, match=r"scrub_patterns\.repeat: .*backreferences"):
        load_config(None, {"ingest.scrub_patterns": {"repeat": r"(\w)\1"}})


def test_a_field_past_max_field_chars_is_quarantined_with_its_own_reason(clean_logs, tmp_path):
    log_dir, _ = clean_logs
    record = mcap_steps(next(iter(sorted(log_dir.glob("*.mcap")))))[0]
    record = dict(record, event_id="e-long", episode_id="ep-long")
    record["observation"] = dict(record["observation"], text="q" * 5000)
    d = tmp_path / "d"
    d.mkdir()
    (d / "x.interaction.step.jsonl").write_text(json.dumps(record) + "\n")
    validator = RecordValidator(
        "interaction.step", timestamp_min_ns=0, timestamp_max_ns=2**62, max_field_chars=4096
    )
    payload = json.dumps(record).encode()
    with pytest.raises(Rejection) as caught:
        validator.validate(orjson.loads(payload), decoded_json=True, size_bytes=len(payload))
    assert caught.value.code == FIELD_TOO_LONG
    assert caught.value.message == (
        "observation.text: 5000 characters, more than max_field_chars = 4096"
    )
    manifest, out = ingest(d, tmp_path, max_field_chars=4096)
    assert manifest["quarantine"]["by_reason"] == {"interaction.step:field_too_long": 1}
    manifest, out = ingest(d, tmp_path / "wide", max_field_chars=5000)
    assert manifest["quarantine"]["records"] == 0


def test_long_token_faults_ingest_with_the_token_kept_and_unscrubbed(tmp_path):
    faults = FaultsConfig(long_token=0.05, long_token_chars=40_000)
    sim = simulate(tmp_path / "logs", faults=faults)
    manifest, out = ingest(tmp_path / "logs", tmp_path)
    assert manifest["quarantine"]["records"] == 0
    n = sim["fault_counts"]["long_token"]
    texts = [
        t
        for split in ("train", "validation", "test")
        for t in load_from_disk(str(out / "transitions"))[split]["obs_text"]
        if t and len(t) > 40_000
    ]
    assert len(texts) == n > 0


# ---- 3. the quarantine keeps no raw id and no secret ---------------------------------------


SECRET_PATTERNS = [re.compile(p.encode()) for p in DEFAULT_SCRUB_PATTERNS.values()]


def _leaks(root: Path, raw_ids: set[str]) -> list[str]:
    found = []
    for path in root.rglob("*"):
        if not path.is_file():
            continue
        blob = path.read_bytes()
        found += [f"{path.name}: id {i}" for i in raw_ids if i.encode() in blob]
        found += [f"{path.name}: {p.pattern[:20]!r}" for p in SECRET_PATTERNS if p.search(blob)]
    return found


def _ids_in_logs(log_dir: Path) -> set[str]:
    """Every user and annotator id as logged (read back through the readers, cut files too)."""
    ids = set()
    pattern = re.compile(rb'"(?:user_id|annotator_id)":\s*"([^"]+)"')
    for path in discover_sources([str(log_dir)]):
        for item in read_source(path):
            if isinstance(item, RawRecord) and isinstance(item.payload, bytes):
                ids |= {m.group(1).decode() for m in pattern.finditer(item.payload)}
    return ids


@pytest.mark.parametrize("fmt", ["mcap", "jsonl"])
def test_no_raw_id_or_secret_anywhere_in_the_artifact(tmp_path, fmt):
    faults = FaultsConfig(
        secret_violation=0.05,
        schema_violation=0.03,
        nan=0.03,
        invalid_json=0.03,
        conflict=0.02,
        deep_nesting=0.01,
        truncated_files=1,
    )
    sim = simulate(tmp_path / "logs", faults=faults, format=fmt, files=3)
    raw_ids = _ids_in_logs(tmp_path / "logs")
    assert {i[:4] for i in raw_ids} == {"user", "ann-"}
    manifest, out = ingest(tmp_path / "logs", tmp_path, max_quarantine_fraction=1.0)
    assert _leaks(out, raw_ids) == []
    rows = quarantine_rows(out)
    assert {r["raw_kept"] for r in rows if r["record_kind"] != "file"} == {"sanitised", "summary"}
    sanitised = [json.loads(r["raw"]) for r in rows if r["raw_kept"] == "sanitised"]
    users = {anonymise(i, KEY) for i in raw_ids}
    assert {r["user_id"] for r in sanitised if "user_id" in r} <= users
    secret_ids = {e["event_id"] for e in sim["faults"] if e["fault"] == "secret_violation"}
    with_secrets = [r for r in sanitised if r.get("event_id") in secret_ids and "step" in r]
    assert len(with_secrets) > 0.7 * len(secret_ids) > 0, "most reach the quarantine (one cut)"
    for record in with_secrets:
        text = record["observation"]["text"]
        assert "[EMAIL]" in text and "[API_KEY]" in text and "[GITHUB_TOKEN]" in text, text
    assert manifest["privacy"]["quarantine_scrubbed"]["github_token"] >= len(with_secrets)
    assert manifest["warnings"] == []


def test_quarantine_raw_keeps_exact_payloads_and_warns(tmp_path):
    simulate(tmp_path / "logs", faults=FaultsConfig(secret_violation=0.05))
    manifest, out = ingest(tmp_path / "logs", tmp_path, quarantine_raw=True)
    rows = [r for r in quarantine_rows(out) if r["reason"] == "schema_violation"]
    assert rows and {r["raw_kept"] for r in rows} == {"exact"}
    assert all(b"ghp_" in r["raw"] and b'"user_id":"user-' in r["raw"] for r in rows)
    assert manifest["privacy"]["quarantine_raw"] is True
    assert any("quarantine_raw = true" in w for w in manifest["warnings"])


def test_sanitiser_keeps_only_length_and_keyed_digest_of_cut_and_binary_payloads():
    sanitiser = QuarantineSanitiser(KEY, Scrubber(DEFAULT_SCRUB_PATTERNS))
    cut = b'{"event_id": "e1", "user_id": "user-000042", "observation": {"text": "me@corp.io sk-'
    safe = sanitiser.payload(cut)
    keyed = hmac.new(KEY, cut, hashlib.sha256).hexdigest()
    assert (safe.raw, safe.kept, safe.prefix, safe.size, safe.sha256) == (
        None,
        "summary",
        None,
        len(cut),
        keyed,
    )
    binary = sanitiser.payload(bytes(range(256)) * 4)
    assert (binary.kept, binary.prefix, binary.size) == ("summary", None, 1024)


# ---- 4. unreadable input counts against the run --------------------------------------------


def test_a_bad_chunk_is_counted_in_bytes_and_fails_past_max_lost_fraction(tmp_path, capsys):
    simulate(tmp_path / "logs", faults=FaultsConfig(bad_crc_files=1), chunk_size=8192, files=2)
    manifest, _ = ingest(tmp_path / "logs", tmp_path)
    (damaged,) = [s for s in manifest["sources"] if s["status"] == "damaged"]
    (issue,) = damaged["issues"]
    data = (tmp_path / "logs" / damaged["source"]).read_bytes()
    chunk_sizes = {c.end - c.start for c in mcap_chunks(data)}
    assert issue["code"] == "crc_mismatch" and issue["bytes_lost"] in chunk_sizes
    loss = manifest["loss"]
    total = sum(s["bytes"] for s in manifest["sources"])
    assert (loss["bytes"], loss["bytes_lost"]) == (total, issue["bytes_lost"])
    assert loss["fraction"] == pytest.approx(issue["bytes_lost"] / total)
    assert loss["messages_lost_known"] == issue["messages_lost"] > 0
    assert loss["fraction"] > 0.01
    with pytest.raises(IngestError, match=r"unreadable .* more than max_lost_fraction = 1\.0%"):
        check_usable(manifest)
    check_usable(dict(manifest, loss=dict(loss, max_fraction=0.5)))
    code = main(["ingest", str(tmp_path / "logs"), "--root", str(tmp_path / "r")])
    assert code == 1
    assert "max_lost_fraction" in capsys.readouterr().err
    assert not (tmp_path / "r" / "ingest").exists() or not any(
        (tmp_path / "r" / "ingest").iterdir()
    )


def test_unreadable_files_count_their_whole_size(clean_logs, tmp_path):
    log_dir, _ = clean_logs
    d = tmp_path / "d"
    d.mkdir()
    for path in log_dir.glob("*.mcap"):
        (d / path.name).write_bytes(path.read_bytes())
    (d / "junk.mcap").write_bytes(b"this is not an mcap file at all" * 100)
    (d / "broken.interaction.step.parquet").write_bytes(b"PAR1" + b"\x00" * 3000)
    pq.write_table(pa.table({"x": [1]}), d / "fine.task.prompt.parquet")
    manifest, _ = ingest(d, tmp_path, max_quarantine_fraction=1.0)
    lost = {s["source"]: s["bytes_lost"] for s in manifest["sources"] if s["bytes_lost"]}
    assert lost == {"junk.mcap": 3100, "broken.interaction.step.parquet": 3004}
    assert manifest["loss"]["unreadable_sources"] == 2


def test_a_huge_rejected_record_leaves_a_summary_not_a_copy(clean_logs, tmp_path):
    log_dir, _ = clean_logs
    record = mcap_steps(next(iter(sorted(log_dir.glob("*.mcap")))))[0]
    record = dict(record, event_id="e-" + "9" * 300_000)
    record["observation"] = dict(record["observation"], text="x" * 2_000_000)
    line = json.dumps(record)
    d = tmp_path / "d"
    d.mkdir()
    (d / "x.interaction.step.jsonl").write_text(line + "\n")
    manifest, out = ingest(d, tmp_path)
    (row,) = quarantine_rows(out)
    assert row["reason"] == "field_too_long"
    assert (
        row["message"]
        == "observation.text: 2000000 characters, more than max_field_chars = 1000000"
    )
    assert (row["raw"], row["raw_kept"], row["raw_bytes"]) == (None, "summary", len(line))
    assert len(row["raw_prefix"]) == 256 and len(row["record_id"]) == 256
