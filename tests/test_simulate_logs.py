"""Simulated log directories: determinism, schema validity in every format, MCAP readability,
propensities against empirical frequencies, and injected faults accounted for."""

from __future__ import annotations

import hashlib
import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

from pipeline.config import FaultsConfig, RewardSpec, SimulateConfig
from pipeline.reward import reward_from_components
from pipeline.schemas import RECORD_KINDS, validator
from pipeline.simulate.generate import load_simulation_manifest, simulate_logs, world_from_manifest

SMALL = dict(sessions=300, users=40, files=3, prompts=40, pairs=120, annotators=5)


def _simulate(path: Path, **overrides) -> dict:
    return simulate_logs(path, SimulateConfig(**{**SMALL, **overrides}), RewardSpec())


def _digests(path: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(path.iterdir())}


def _drop_none(value):
    if isinstance(value, dict):
        return {k: _drop_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_drop_none(v) for v in value]
    return value


def read_records(log_dir: Path, fmt: str) -> dict[str, list[dict]]:
    """Every record of a clean log directory, per topic, with the format's own readers."""
    out: dict[str, list[dict]] = defaultdict(list)
    for path in sorted(log_dir.iterdir()):
        if path.suffix == ".mcap":
            with open(path, "rb") as fh:
                for _, channel, message in make_reader(fh, validate_crcs=True).iter_messages():
                    out[channel.topic].append(json.loads(message.data))
        elif path.suffix == ".jsonl":
            topic = path.name.split(".", 1)[1].removesuffix(".jsonl")
            with open(path, encoding="utf-8") as fh:
                out[topic].extend(json.loads(line) for line in fh)
        elif path.suffix == ".parquet":
            topic = path.name.split(".", 1)[1].removesuffix(".parquet")
            rows = pq.read_table(path).to_pylist(maps_as_pydicts="strict")
            out[topic].extend(_drop_none(r) for r in rows)
    return out


@pytest.fixture(scope="module")
def mcap_logs(tmp_path_factory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("mcap") / "logs"
    return path, _simulate(path)


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path, mcap_logs):
    path, _ = mcap_logs
    again = tmp_path / "again"
    _simulate(again)
    assert _digests(again) == _digests(path)
    other = tmp_path / "other"
    _simulate(other, seed=1)
    differing = {k for k, v in _digests(other).items() if _digests(path).get(k) != v}
    assert differing == set(_digests(path))


@pytest.mark.parametrize("fmt", ["mcap", "jsonl", "parquet"])
def test_every_record_is_schema_valid(tmp_path, fmt, mcap_logs):
    path = tmp_path / fmt
    manifest = _simulate(path, format=fmt)
    records = read_records(path, fmt)
    for kind in RECORD_KINDS:
        check = validator(kind)
        assert records[kind], f"no {kind} records"
        for rec in records[kind]:
            errors = list(check.iter_errors(rec))
            assert not errors, (kind, rec, errors[0].message)
        assert len(records[kind]) == manifest["counts"]["by_topic_written"][kind]
    if fmt != "mcap":  # all formats carry the same records
        reference = read_records(mcap_logs[0], "mcap")
        for kind in RECORD_KINDS:
            dump = lambda r: json.dumps(r, sort_keys=True)  # noqa: E731
            assert sorted(map(dump, records[kind])) == sorted(map(dump, reference[kind]))


def test_mcap_files_match_what_was_written(mcap_logs):
    path, manifest = mcap_logs
    assert len(manifest["files"]) == 3
    for info in manifest["files"]:
        with open(path / info["path"], "rb") as fh:
            reader = make_reader(fh, validate_crcs=True)
            summary = reader.get_summary()
            counts = Counter()
            last_time = {}
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                counts[channel.topic] += 1
                assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
                record = json.loads(message.data)
                ts = record.get("timestamp_ns")
                assert message.log_time == message.publish_time == ts
                assert message.sequence == last_time.get(channel.id, -1) + 1
                last_time[channel.id] = message.sequence
        assert dict(counts) == info["counts"]
        assert summary.statistics.message_count == sum(info["counts"].values())
        compressions = {c.compression for c in summary.chunk_indexes}
        assert compressions == {"zstd"}
        assert hashlib.sha256((path / info["path"]).read_bytes()).hexdigest() == info["sha256"]


def test_sessions_are_well_formed_episodes(mcap_logs):
    path, manifest = mcap_logs
    steps = read_records(path, "mcap")["interaction.step"]
    by_episode = defaultdict(list)
    for rec in steps:
        by_episode[rec["episode_id"]].append(rec)
    assert len(by_episode) == SMALL["sessions"] == manifest["counts"]["episodes"]["sessions"]
    truncated = 0
    for recs in by_episode.values():
        recs.sort(key=lambda r: r["step"])
        assert [r["step"] for r in recs] == list(range(len(recs)))
        assert all(not r["terminal"] for r in recs[:-1])
        assert len({r["checkpoint"] for r in recs}) == 1
        assert len({r["user_id"] for r in recs}) == 1
        times = [r["timestamp_ns"] for r in recs]
        assert times == sorted(times)
        truncated += not recs[-1]["terminal"]
    assert truncated == manifest["counts"]["episodes"]["truncated"]
    assert 0 < truncated < len(by_episode)
    assert len({r["event_id"] for r in steps}) == len(steps)


def test_propensities_match_empirical_action_frequencies(tmp_path):
    manifest = _simulate(tmp_path / "logs", sessions=3000, files=1, prompts=0, pairs=0)
    steps = read_records(tmp_path / "logs", "mcap")["interaction.step"]
    assert len(steps) == manifest["counts"]["episodes"]["steps"]
    by_ckpt = defaultdict(list)
    for rec in steps:
        probs = rec["action_probs"]
        assert sum(probs) == pytest.approx(1.0, abs=1e-9)
        assert rec["propensity"] == probs[rec["action"]["id"]]
        by_ckpt[rec["checkpoint"]].append(rec)
    assert set(by_ckpt) == {"assist-v1", "assist-v2", "assist-v3"}
    for recs in by_ckpt.values():
        probs = np.array([r["action_probs"] for r in recs])
        taken = np.bincount([r["action"]["id"] for r in recs], minlength=4)
        expected = probs.sum(0)
        # Σ of independent Bernoulli(p_i): variance Σ p_i(1 − p_i)
        sd = np.sqrt((probs * (1 - probs)).sum(0))
        assert np.all(np.abs(taken - expected) < 4 * sd), (taken, expected, sd)


def test_outcome_records_reproduce_the_expected_reward(tmp_path):
    # Rewards re-derived from outcome records and latencies (as ingest will do) average to
    # the world's closed-form expected reward r̄(s, a) of the logged states and actions.
    manifest = _simulate(tmp_path / "logs", sessions=2000, files=1, prompts=0, pairs=0)
    recs = read_records(tmp_path / "logs", "mcap")
    spec = RewardSpec()
    window_ns = spec.persistence_window_s * 1e9
    steps = recs["interaction.step"]
    step_time = {r["event_id"]: r["timestamp_ns"] for r in steps}
    comps = {r["event_id"]: Counter() for r in steps}
    for o in recs["interaction.outcome"]:
        assert o["timestamp_ns"] > step_time[o["event_id"]]
        if o["timestamp_ns"] - step_time[o["event_id"]] <= window_ns:
            comps[o["event_id"]][o["kind"]] += 1
    names = ("accepted", "persisted", "reverted", "dissatisfied_followup", "tool_error")
    columns = {k: np.array([comps[r["event_id"]][k] for r in steps], float) for k in names}
    actions = np.array([r["action"]["id"] for r in steps])
    shown = (actions > 0).astype(float)
    latency = np.array([sum(r["latency_ms"].values()) / 1e3 for r in steps])
    assert np.all(
        columns["accepted"] + np.array([comps[r["event_id"]]["rejected"] for r in steps]) == shown
    ), "every shown suggestion is accepted or rejected, silence has no outcome"
    assert np.all(columns["persisted"] + columns["reverted"] <= columns["accepted"])
    realised = reward_from_components(
        spec, {"shown": shown, "latency_s": shown * latency, **columns}
    )
    world = world_from_manifest(manifest)
    obs = np.array([r["observation"]["features"] for r in steps], dtype=np.float32)
    users, tasks, _, fatigue, contexts = world.decode_observation(obs)
    expected = world.expected_reward(users, tasks, fatigue, contexts)[
        np.arange(len(steps)), actions
    ]
    se = realised.std(ddof=1) / np.sqrt(len(steps))
    assert abs(realised.mean() - expected.mean()) < 4 * se, (realised.mean(), expected.mean(), se)


def test_faults_are_injected_and_recorded(tmp_path):
    faults = FaultsConfig(
        schema_violation=0.02,
        nan=0.01,
        duplicate=0.02,
        conflict=0.01,
        orphan_outcome=0.01,
        invalid_json=0.01,
        truncated_files=1,
        bad_crc_files=1,
    )
    manifest = _simulate(tmp_path / "logs", faults=faults)
    n_steps = manifest["counts"]["episodes"]["steps"]
    expected = {
        "schema_violation": round(0.02 * n_steps),
        "nan": round(0.01 * n_steps),
        "duplicate": round(0.02 * n_steps),
        "conflict": round(0.01 * n_steps),
        "orphan_outcome": round(0.01 * n_steps),
        "invalid_json": round(0.01 * n_steps),
        "truncated_file": 1,
        "bad_crc_file": 1,
    }
    assert manifest["fault_counts"] == expected
    on_disk = load_simulation_manifest(tmp_path / "logs")
    assert on_disk["fault_counts"] == expected
    damaged = {e["file"] for e in manifest["faults"] if e["fault"].endswith("_file")}
    assert len(damaged) == 2
    for info in manifest["files"]:
        digest = hashlib.sha256((tmp_path / "logs" / info["path"]).read_bytes()).hexdigest()
        assert digest == info["sha256"], "file checksums describe the damaged bytes"


def test_ground_truth_in_manifest(mcap_logs):
    _, manifest = mcap_logs
    truth = manifest["truth"]
    values = list(truth["checkpoints"].values())
    sessions = {k: v["sessions"] for k, v in manifest["counts"]["by_checkpoint"].items()}
    mixture = sum(truth["checkpoints"][k] * n for k, n in sessions.items()) / sum(sessions.values())
    assert truth["behaviour_mixture"] == pytest.approx(mixture)
    assert truth["optimal"] > max(values)
    assert manifest["reward_spec"] == {"version": "v1", "hash": RewardSpec().spec_hash()}
