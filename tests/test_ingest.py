"""Ingest: simulator logs in every format → identical datasets; every bad record quarantined
with its reason; exact row accounting; determinism; privacy; no leakage into obs."""

from __future__ import annotations

import gzip
import hmac
import json
from collections import Counter
from hashlib import sha256
from pathlib import Path

import numpy as np
import orjson
import pytest
from _proto.interaction import OUTCOME_TYPE, STEP_TYPE, to_proto
from datasets import load_from_disk
from mcap.reader import make_reader
from mcap_protobuf.writer import Writer as ProtobufWriter

from pipeline.cli import main
from pipeline.config import FaultsConfig, IngestConfig, RewardSpec, SimulateConfig
from pipeline.io.ingest import IngestError, IngestInputs, check_usable, run_ingest
from pipeline.io.privacy import PrivacyError
from pipeline.reward import reward_from_components
from pipeline.simulate.generate import simulate_logs

KEY = b"rlpipe-test-key"
SMALL = dict(sessions=200, users=30, files=3, prompts=30, pairs=90, annotators=5)


def simulate(path: Path, **overrides) -> dict:
    return simulate_logs(path, SimulateConfig(**{**SMALL, **overrides}), RewardSpec())


def ingest(
    log_dir: Path, tmp: Path, reward: RewardSpec | None = None, **overrides
) -> tuple[dict, Path]:
    out = tmp / "out"
    cfg = IngestConfig(**{"workers": 1, **overrides})
    inputs = IngestInputs.from_specs([str(log_dir)], root=log_dir.resolve())
    manifest = run_ingest(inputs, cfg, reward or RewardSpec(), out, tmp / "work")
    return manifest, out


def load(out: Path, name: str, split: str | None = None):
    ds = load_from_disk(str(out / name))
    return ds if split is None else ds[split]


def all_rows(out: Path, name: str) -> list[dict]:
    ds = load(out, name)
    return [row for split in ("train", "validation", "test") for row in ds[split]]


def raw_records(log_dir: Path) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for path in sorted(log_dir.glob("*.mcap")):
        with open(path, "rb") as fh:
            for _, channel, message in make_reader(fh).iter_messages():
                out.setdefault(channel.topic, []).append(orjson.loads(message.data))
    return out


def reasons(manifest: dict) -> dict[str, int]:
    return manifest["quarantine"]["by_reason"]


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    root = tmp_path_factory.mktemp("clean")
    sim = simulate(root / "logs")
    manifest, out = ingest(root / "logs", root)
    return root / "logs", sim, manifest, out


# ---- round trip ---------------------------------------------------------------------------


def test_clean_logs_lose_nothing_and_match_the_simulation(clean):
    log_dir, sim, manifest, out = clean
    steps = sim["counts"]["episodes"]["steps"]
    totals = manifest["totals"]
    assert totals["interaction.step"] == {
        "read": steps,
        "written": steps,
        "quarantined": 0,
        "duplicates": 0,
        "late": 0,
    }
    assert manifest["quarantine"]["records"] == 0 and len(load(out, "quarantine")) == 0
    assert sum(len(load(out, "transitions", s)) for s in ("train", "validation", "test")) == steps
    assert manifest["episodes"]["episodes"] == SMALL["sessions"]
    assert manifest["episodes"]["truncated_episodes"] == sim["counts"]["episodes"]["truncated"]
    assert manifest["episodes"]["gaps"] == 0
    assert totals["preference.pair"]["written"] == SMALL["pairs"]
    assert totals["task.prompt"]["written"] == SMALL["prompts"]
    assert manifest["action_space"] == {
        "action_type": "discrete",
        "feature_dim": 25,
        "n_actions": 4,
        "vector_dim": None,
    }


def test_rewards_are_the_spec_applied_to_outcomes_within_the_window(clean):
    log_dir, _, manifest, out = clean
    raw = raw_records(log_dir)
    spec = RewardSpec()
    step_time = {r["event_id"]: r["timestamp_ns"] for r in raw["interaction.step"]}
    expected = {r["event_id"]: Counter() for r in raw["interaction.step"]}
    late = 0
    for o in raw["interaction.outcome"]:
        if o["timestamp_ns"] - step_time[o["event_id"]] <= spec.persistence_window_s * 1e9:
            expected[o["event_id"]][o["kind"]] += 1
        else:
            late += 1
    assert manifest["totals"]["interaction.outcome"]["late"] == late
    by_id = {r["event_id"]: r for r in raw["interaction.step"]}
    for row in all_rows(out, "transitions"):
        c = expected[row["event_id"]]
        rec = by_id[row["event_id"]]
        shown = float(rec["action"]["id"] != spec.silent_action)
        comps = {
            "shown": shown,
            "accepted": c["accepted"],
            "persisted": c["persisted"],
            "reverted": c["reverted"],
            "dissatisfied_followup": c["dissatisfied_followup"],
            "tool_error": c["tool_error"],
            "latency_s": shown * sum(rec["latency_ms"].values()) / 1e3,
        }
        assert row["reward_components"] == pytest.approx(comps)
        assert row["reward"] == pytest.approx(reward_from_components(spec, comps))


def test_reward_statistics_per_checkpoint_and_slice_match_the_rows(clean):
    """The manifest's reward statistics, recomputed from the written transitions."""
    _, _, manifest, out = clean
    rows = all_rows(out, "transitions")
    stats = manifest["reward_stats"]
    groups = {"checkpoint": lambda r: r["checkpoint"]}
    for key in rows[0]["slices"]:
        groups[f"slice.{key}"] = lambda r, key=key: r["slices"][key]
    assert set(stats) == set(groups)
    for group, value_of in groups.items():
        by_value: dict[str, list[dict]] = {}
        for r in rows:
            by_value.setdefault(str(value_of(r)), []).append(r)
        assert set(stats[group]) == set(by_value)
        for value, members in by_value.items():
            shown = sum(m["reward_components"]["shown"] for m in members)
            accepted = sum(m["reward_components"]["accepted"] for m in members)
            s = stats[group][value]
            assert s["steps"] == len(members)
            assert s["reward_mean"] == pytest.approx(np.mean([m["reward"] for m in members]))
            assert s["shown_rate"] == pytest.approx(shown / len(members))
            assert s["accept_rate"] == pytest.approx(accepted / shown)


def test_transitions_chain_next_obs_and_mark_episode_ends(clean):
    _, _, _, out = clean
    rows = sorted(all_rows(out, "transitions"), key=lambda r: (r["episode_id"], r["step"]))
    by_episode: dict[str, list[dict]] = {}
    for row in rows:
        by_episode.setdefault(row["episode_id"], []).append(row)
    for episode in by_episode.values():
        for a, b in zip(episode, episode[1:], strict=False):
            assert a["next_obs"] == b["obs"] and a["has_next_obs"]
            assert not a["terminated"] and not a["truncated"]
        last = episode[-1]
        assert last["terminated"] != last["truncated"], "an episode ends one way or the other"
        assert not last["has_next_obs"]
    truncated = sum(ep[-1]["truncated"] for ep in by_episode.values())
    assert 0 < truncated < len(by_episode)


def test_no_leakage_obs_is_exactly_the_logged_features(clean):
    log_dir, _, _, out = clean
    features = {
        r["event_id"]: r["observation"]["features"]
        for r in raw_records(log_dir)["interaction.step"]
    }
    for row in all_rows(out, "transitions"):
        assert row["obs"] == pytest.approx(features[row["event_id"]], abs=1e-6)
    from pipeline.simulate.world import FEATURE_NAMES

    telemetry = (
        "latency",
        "queue",
        "prefill",
        "decode",
        "accepted",
        "persisted",
        "reverted",
        "dissatisfied",
        "tool_error",
        "reward",
        "propensity",
    )
    assert not [f for f in FEATURE_NAMES if any(t in f for t in telemetry)]
    assert load(out, "transitions", "train").features["obs"].length == len(FEATURE_NAMES)


def _jsonl_copy(src: Path, dst: Path) -> None:
    """The same records as JSONL, one file per topic and part."""
    dst.mkdir()
    for path in sorted(src.glob("*.mcap")):
        per_topic: dict[str, list[bytes]] = {}
        with open(path, "rb") as fh:
            for _, channel, message in make_reader(fh).iter_messages():
                per_topic.setdefault(channel.topic, []).append(message.data)
        for topic, lines in per_topic.items():
            opener = gzip.open if topic == "preference.pair" else open
            suffix = ".jsonl.gz" if topic == "preference.pair" else ".jsonl"
            with opener(dst / f"{path.stem}.{topic}{suffix}", "wb") as fh:
                fh.write(b"".join(line + b"\n" for line in lines))


def _protobuf_copy(src: Path, dst: Path) -> None:
    """Steps and outcomes as protobuf MCAP; pairs and prompts as JSONL beside them."""
    dst.mkdir()
    for path in sorted(src.glob("*.mcap")):
        text: dict[str, list[bytes]] = {}
        with (
            open(path, "rb") as fh,
            open(dst / path.name, "wb") as out,
            ProtobufWriter(out) as writer,
        ):
            for _, channel, message in make_reader(fh).iter_messages():
                record = orjson.loads(message.data)
                if channel.topic in ("interaction.step", "interaction.outcome"):
                    proto = to_proto(
                        STEP_TYPE if channel.topic == "interaction.step" else OUTCOME_TYPE, record
                    )
                    writer.write_message(
                        channel.topic, proto, message.log_time, message.publish_time
                    )
                else:
                    text.setdefault(channel.topic, []).append(message.data)
        for topic, lines in text.items():
            (dst / f"{path.stem}.{topic}.jsonl").write_bytes(b"".join(x + b"\n" for x in lines))


@pytest.mark.parametrize("fmt", ["jsonl", "parquet", "protobuf"])
def test_every_format_gives_identical_datasets(clean, tmp_path, fmt):
    log_dir, _, manifest, _ = clean
    other = tmp_path / "logs"
    if fmt == "parquet":
        simulate(other, format="parquet")
    elif fmt == "jsonl":
        _jsonl_copy(log_dir, other)
    else:
        _protobuf_copy(log_dir, other)
    theirs, _ = ingest(other, tmp_path)
    for name in ("transitions", "preferences", "prompts"):
        assert theirs["datasets"][name] == manifest["datasets"][name], name
    assert theirs["quarantine"]["records"] == 0


# ---- determinism ------------------------------------------------------------------------


def test_two_ingests_are_identical_and_workers_do_not_matter(clean, tmp_path):
    """Nor do the partition count and batch size (100 rows: many batches, each split over
    the partitions)."""
    log_dir, _, manifest, out = clean
    again, out2 = ingest(log_dir, tmp_path / "a")
    assert again == manifest
    parallel, out3 = ingest(
        log_dir, tmp_path / "b", workers=2, partition_bytes=1 << 20, batch_size=100
    )
    for name in ("transitions", "preferences", "prompts", "quarantine"):
        assert parallel["datasets"][name] == manifest["datasets"][name]
    for f in sorted((out / "transitions").rglob("*.arrow")):
        assert f.read_bytes() == (out2 / f.relative_to(out)).read_bytes()


def test_batches_bounded_by_bytes_give_the_same_datasets(clean, tmp_path, monkeypatch):
    """Long payloads make batches of fewer rows: the scan checks at most CHECK_BATCH_BYTES of
    payloads at a time and a partition writer holds at most FLUSH_BYTES (an Arrow binary
    column holds at most 2 GiB). With bounds of a few records, the same datasets."""
    from pipeline.io import partitions, scan

    log_dir, _, manifest, out = clean
    monkeypatch.setattr(scan, "CHECK_BATCH_BYTES", 5_000)
    monkeypatch.setattr(partitions, "FLUSH_BYTES", 50_000)
    checked, flushed = [], []
    spill_rows = scan._Scanner._spill_rows
    flush_partitioned = partitions.PartitionWriter._flush_partitioned

    def counted_spill(self, result, kind, rows):
        checked.append(len(rows))
        return spill_rows(self, result, kind, rows)

    def counted_flush(self, table, held):
        flushed.append(sum(batch.num_rows for batch, _ in held))
        return flush_partitioned(self, table, held)

    monkeypatch.setattr(scan._Scanner, "_spill_rows", counted_spill)
    monkeypatch.setattr(partitions.PartitionWriter, "_flush_partitioned", counted_flush)
    bounded, _ = ingest(log_dir, tmp_path)
    assert bounded["datasets"] == manifest["datasets"]
    assert bounded["totals"] == manifest["totals"]
    assert 1 < max(checked) <= 60 and len(checked) > 100  # outcomes are ~150 bytes
    assert len(flushed) > 20 and max(flushed) < IngestConfig().batch_size


def test_rows_of_long_payloads_are_flushed_by_bytes(tmp_path, monkeypatch):
    """Pairs (like quarantined records) are buffered as rows; their payload bytes count
    towards the writer's FLUSH_BYTES, not only their number."""
    from pipeline.io import partitions

    logs = tmp_path / "logs"
    logs.mkdir()
    pairs = [
        {
            "pair_id": f"pair-{i}",
            "prompt": "p" * 1000,
            "chosen": "c",
            "rejected": "r",
            "annotator_id": "ann-1",
            "timestamp_ns": 1_767_571_200_000_000_000,
        }
        for i in range(300)
    ]
    (logs / "preference.pair.jsonl").write_text("".join(json.dumps(p) + "\n" for p in pairs))
    monkeypatch.setattr(partitions, "FLUSH_BYTES", 50_000)
    flushed = []
    flush_rows = partitions.PartitionWriter._flush

    def counted_rows(self, key):
        if key[0] == "pairs":
            flushed.append(self.buffers[key].rows)
        return flush_rows(self, key)

    monkeypatch.setattr(partitions.PartitionWriter, "_flush", counted_rows)
    manifest, out = ingest(logs, tmp_path, anonymise=False)
    assert manifest["totals"]["preference.pair"]["written"] == 300
    assert sum(flushed) == 300 and 0 < max(flushed) <= 50


def test_adding_a_file_changes_only_what_it_should(clean, tmp_path):
    log_dir, _, _, out = clean
    extra = tmp_path / "extra"
    simulate(extra, seed=9, files=1, prompts=0, pairs=0)
    both = tmp_path / "both"
    both.mkdir()
    for path in log_dir.glob("*.mcap"):
        (both / path.name).write_bytes(path.read_bytes())
    (both / "part-extra.mcap").write_bytes((extra / "part-0000.mcap").read_bytes())
    manifest, out2 = ingest(both, tmp_path)
    before = {r["event_id"]: r for r in all_rows(out, "transitions")}
    after = {r["event_id"]: r for r in all_rows(out2, "transitions")}
    assert set(before) < set(after)
    for split in ("train", "validation", "test"):
        ids_before = set(load(out, "transitions", split)["event_id"])
        assert ids_before <= set(load(out2, "transitions", split)["event_id"]), "splits are stable"
    assert all(after[k] == v for k, v in before.items())
    assert (
        load(out2, "preferences")["train"]["pair_id"]
        == load(out, "preferences")["train"]["pair_id"]
    )


# ---- faults from the simulator ----------------------------------------------------------


def test_accounting_identity_with_every_fault_injected(tmp_path):
    faults = FaultsConfig(
        schema_violation=0.02,
        nan=0.02,
        duplicate=0.02,
        conflict=0.02,
        orphan_outcome=0.02,
        invalid_json=0.02,
        truncated_files=1,
        bad_crc_files=1,
    )
    simulate(tmp_path / "logs", faults=faults, chunk_size=16384, files=4)
    manifest, out = ingest(tmp_path / "logs", tmp_path, max_quarantine_fraction=1.0)
    for source in manifest["sources"]:
        for kind, row in source["kinds"].items():
            assert (
                row["read"] == row["written"] + row["quarantined"] + row["duplicates"] + row["late"]
            ), (source["source"], kind)
    quarantine = load(out, "quarantine")
    record_rows = [r for r in quarantine if r["record_kind"] != "file"]
    assert len(record_rows) == manifest["quarantine"]["records"]
    assert {s["status"] for s in manifest["sources"]} == {"ok", "damaged"}
    assert all(r["raw"] or r["raw_sha256"] for r in record_rows), "a safe payload or its digest"


@pytest.fixture(scope="module")
def faulty(tmp_path_factory):
    root = tmp_path_factory.mktemp("faulty")
    faults = FaultsConfig(
        schema_violation=0.02,
        nan=0.02,
        duplicate=0.02,
        conflict=0.02,
        orphan_outcome=0.02,
        invalid_json=0.02,
    )
    sim = simulate(root / "logs", faults=faults)
    manifest, out = ingest(root / "logs", root, max_quarantine_fraction=1.0)
    clean_sim = simulate(root / "clean")
    clean_manifest, clean_out = ingest(root / "clean", root / "c")
    return sim, manifest, out, clean_sim, clean_out


def _entries(sim: dict, fault: str) -> list[dict]:
    return [e for e in sim["faults"] if e["fault"] == fault]


def _outcomes_per_event(log_dir: Path) -> Counter:
    counts: Counter = Counter()
    for path in sorted(log_dir.glob("*.mcap")):
        with open(path, "rb") as fh:
            for _, channel, message in make_reader(fh).iter_messages():
                if channel.topic == "interaction.outcome":
                    counts[orjson.loads(message.data)["event_id"]] += 1
    return counts


def test_schema_violations_nan_and_undecodable_records(faulty, tmp_path_factory):
    sim, manifest, out, _, _ = faulty
    r = reasons(manifest)
    assert r["interaction.step:schema_violation"] == len(_entries(sim, "schema_violation"))
    assert r["interaction.step:non_finite_number"] == len(_entries(sim, "nan"))
    undecodable = r.get("interaction.step:invalid_json", 0) + r.get(
        "interaction.step:invalid_utf8", 0
    )
    assert undecodable == len(_entries(sim, "invalid_json"))
    # Outcomes of a quarantined step whose id is readable are told apart from orphans;
    # outcomes of an undecodable step cannot be and count as orphans.
    readable = _entries(sim, "schema_violation") + _entries(sim, "nan")
    per_event = _outcomes_per_event(out.parent / "logs")
    conflict_outcomes = sum(per_event[e["event_id"]] for e in _entries(sim, "conflict"))
    assert r["interaction.outcome:outcome_of_rejected_step"] == (
        sum(e["outcomes_of_replaced_step"] for e in readable) + conflict_outcomes
    )
    assert r["interaction.outcome:orphan_outcome"] == len(_entries(sim, "orphan_outcome")) + sum(
        e["outcomes_of_replaced_step"] for e in _entries(sim, "invalid_json")
    )
    replaced = {e["event_id"] for e in readable + _entries(sim, "invalid_json")}
    kept = {row["event_id"] for row in all_rows(out, "transitions")}
    assert not kept & replaced


def test_duplicates_dropped_and_conflicts_quarantined_both_copies(faulty):
    sim, manifest, out, _, _ = faulty
    n_dup = len(_entries(sim, "duplicate"))
    n_conflict = len(_entries(sim, "conflict"))
    assert manifest["totals"]["interaction.step"]["duplicates"] == n_dup
    assert reasons(manifest)["interaction.step:duplicate_conflict"] == 2 * n_conflict
    conflicted = {e["event_id"] for e in _entries(sim, "conflict")}
    q = load(out, "quarantine")
    rows = [r for r in q if r["reason"] == "duplicate_conflict"]
    assert Counter(r["record_id"] for r in rows) == {eid: 2 for eid in conflicted}
    kept = {row["event_id"] for row in all_rows(out, "transitions")}
    assert not kept & conflicted
    dup_ids = {e["event_id"] for e in _entries(sim, "duplicate")}
    assert dup_ids <= kept, "the first copy of an exact duplicate survives"


def test_orphan_outcomes_quarantined(faulty):
    sim, manifest, out, _, _ = faulty
    orphans = {e["event_id"] for e in _entries(sim, "orphan_outcome")}
    q = [r for r in load(out, "quarantine") if r["reason"] == "orphan_outcome"]
    assert {r["record_id"] for r in q} >= orphans


def test_every_good_record_survives_the_faults(faulty):
    sim, manifest, out, clean_sim, clean_out = faulty
    bad = {
        e["event_id"]
        for e in sim["faults"]
        if e["fault"] in ("schema_violation", "nan", "invalid_json", "conflict")
    }
    clean_rows = {r["event_id"]: r for r in all_rows(clean_out, "transitions")}
    rows = {r["event_id"]: r for r in all_rows(out, "transitions")}
    assert set(rows) == set(clean_rows) - bad
    # Episodes that lost a step get a gap; others are untouched apart from next_obs there.
    same = [k for k in rows if rows[k]["reward"] == clean_rows[k]["reward"]]
    assert len(same) == len(rows)


# ---- hand-built damaged input -----------------------------------------------------------


def _step(event: str, episode: str, step: int, **over) -> dict:
    record = {
        "event_id": event,
        "episode_id": episode,
        "step": step,
        "user_id": "user-1",
        "checkpoint": "v1",
        "timestamp_ns": 1_767_600_000_000_000_000 + step * 10**9,
        "observation": {"features": [0.5, 1.0, float(step)], "text": "def f():"},
        "action": {"id": step % 2},
        "propensity": 0.5,
        "action_probs": [0.5, 0.5],
        "latency_ms": {"queue": 1.0, "prefill": 2.0, "decode": 3.0, "network": 4.0, "render": 5.0},
        "slices": {"language": "python"},
        "terminal": False,
    }
    record.update(over)
    return record


def _write_jsonl(path: Path, records: list, topic: str = "interaction.step") -> Path:
    path.mkdir(parents=True, exist_ok=True)
    lines = [r if isinstance(r, bytes) else json.dumps(r).encode() for r in records]
    (path / f"part-0000.{topic}.jsonl").write_bytes(b"".join(x + b"\n" for x in lines))
    return path


def _episode(name: str, n: int, **last) -> list[dict]:
    steps = [_step(f"{name}-{i}", name, i) for i in range(n)]
    steps[-1].update(terminal=True, **last)
    return steps


def test_bad_records_each_get_their_reason_and_good_ones_survive(tmp_path):
    good = _episode("good", 4)
    bad = [
        _step("p0", "bad", 0, propensity=0.0),
        _step("p15", "bad", 1, propensity=1.5),
        _step("dim", "bad", 2, observation={"features": [1.0, 2.0]}),
        _step("probs", "bad", 3, action_probs=[0.2, 0.3, 0.5], propensity=0.3),
        b'{"event_id": "utf", "text": "\xff\xfe"}',
        json.dumps(_step("nan", "bad", 4))
        .replace('"propensity": 0.5', '"propensity": NaN')
        .encode(),
        _step("far", "bad", 5, timestamp_ns=10),
    ]
    logs = _write_jsonl(tmp_path / "logs", good + bad)
    manifest, out = ingest(logs, tmp_path, max_quarantine_fraction=1.0)
    assert reasons(manifest) == {
        "interaction.step:propensity_out_of_range": 2,
        "interaction.step:action_space_mismatch": 2,
        "interaction.step:invalid_utf8": 1,
        "interaction.step:non_finite_number": 1,
        "interaction.step:timestamp_out_of_range": 1,
    }
    rows = all_rows(out, "transitions")
    assert sorted(r["event_id"] for r in rows) == [f"good-{i}" for i in range(4)]
    q = {r["record_id"]: r for r in load(out, "quarantine")}
    assert "observation.features has 2 values" in q["dim"]["message"]
    assert "action_probs has 3 entries" in q["probs"]["message"]


def test_gaps_and_repeated_steps_are_reported(tmp_path):
    gap = [s for s in _episode("gap", 5) if s["step"] != 2]
    repeated = _episode("rep", 3) + [_step("rep-1-again", "rep", 1)]
    logs = _write_jsonl(tmp_path / "logs", gap + repeated)
    manifest, out = ingest(logs, tmp_path, max_quarantine_fraction=1.0)
    assert manifest["episodes"]["gaps"] == 1 and manifest["episodes"]["episodes_with_gaps"] == 1
    assert manifest["episodes"]["repeated_steps"] == 1
    assert reasons(manifest) == {"interaction.step:repeated_step": 1}
    rows = {r["event_id"]: r for r in all_rows(out, "transitions")}
    assert rows["gap-1"]["truncated"] and not rows["gap-1"]["has_next_obs"]
    assert rows["gap-3"]["has_next_obs"] and rows["gap-4"]["terminated"]
    assert "rep-1-again" not in rows and rows["rep-1"]["has_next_obs"]


def test_steps_quarantined_in_assembly_keep_their_payloads_and_the_rest_is_untouched(tmp_path):
    """Repeated steps and steps after an episode's terminal step are found in phase 3, whose
    partitions carry no payloads: each quarantined row gets its bytes back from the scan
    partition of its event id (several here), exactly as logged. A terminal step that is
    itself repeated does not end its episode twice, and other episodes keep every step."""
    records = []
    for k in range(1200):
        episode = _episode(f"e{k}", 4)
        if k % 100 == 7:
            episode.append(_step(f"again-{k}", f"e{k}", 1))  # repeats step 1
        if k % 100 == 42:
            episode.append(_step(f"after-{k}", f"e{k}", 4))  # after the terminal step 3
        if k % 100 == 77:
            episode.append(_step(f"end-again-{k}", f"e{k}", 3, terminal=True))
        records += episode
    lines = {r["event_id"]: json.dumps(r).encode() for r in records}
    logs = _write_jsonl(tmp_path / "logs", list(lines.values()))
    manifest, out = ingest(
        logs, tmp_path, max_quarantine_fraction=1.0, quarantine_raw=True, partition_bytes=1 << 20
    )
    assert sum(f.stat().st_size for f in logs.iterdir()) > 1 << 20  # 2 event partitions
    assert manifest["episodes"]["repeated_steps"] == 24
    assert manifest["episodes"]["steps_after_terminal"] == 12
    rows = load(out, "quarantine")
    assert len(rows) == 36
    assert {r["reason"] for r in rows} == {"repeated_step", "step_after_terminal"}
    for row in rows:
        assert row["raw"] == lines[row["record_id"]] and row["raw_kept"] == "exact"
    kept = {r["event_id"] for r in all_rows(out, "transitions")}
    assert kept == {f"e{k}-{i}" for k in range(1200) for i in range(4)}


def test_late_orphan_and_early_outcomes(tmp_path):
    steps = _episode("e", 2)
    t0 = steps[0]["timestamp_ns"]
    outcomes = [
        {"event_id": "e-0", "kind": "accepted", "value": 1.0, "timestamp_ns": t0 + 10**9},
        {"event_id": "e-0", "kind": "persisted", "value": 1.0, "timestamp_ns": t0 + 700 * 10**9},
        {"event_id": "nope", "kind": "accepted", "value": 1.0, "timestamp_ns": t0},
        {"event_id": "e-1", "kind": "rejected", "value": 1.0, "timestamp_ns": t0 - 10**9},
    ]
    logs = _write_jsonl(tmp_path / "logs", steps)
    _write_jsonl(logs, outcomes, topic="interaction.outcome")
    manifest, out = ingest(logs, tmp_path, max_quarantine_fraction=1.0)
    assert manifest["totals"]["interaction.outcome"] == {
        "read": 4,
        "written": 1,
        "quarantined": 2,
        "duplicates": 0,
        "late": 1,
    }
    assert reasons(manifest) == {
        "interaction.outcome:orphan_outcome": 1,
        "interaction.outcome:outcome_before_step": 1,
    }
    rows = {r["event_id"]: r for r in all_rows(out, "transitions")}
    assert rows["e-0"]["reward_components"]["accepted"] == 1.0
    assert rows["e-0"]["reward_components"]["persisted"] == 0.0, "700 s > 600 s window"


def test_damaged_files_never_stop_the_run(tmp_path):
    logs = tmp_path / "logs"
    simulate(logs, files=2, prompts=0, pairs=0, chunk_size=8192)
    (logs / "junk.mcap").write_bytes(b"this is not an mcap file\n")
    data = (logs / "part-0001.mcap").read_bytes()
    (logs / "part-0001.mcap").write_bytes(data[: len(data) // 2])
    manifest, out = ingest(logs, tmp_path, max_quarantine_fraction=1.0)
    status = {s["source"]: s["status"] for s in manifest["sources"]}
    assert status == {
        "junk.mcap": "unreadable",
        "part-0000.mcap": "ok",
        "part-0001.mcap": "damaged",
    }
    codes = {i["source"]: [x["code"] for x in i["issues"]] for i in manifest["file_issues"]}
    assert codes == {"junk.mcap": ["not_mcap"], "part-0001.mcap": ["truncated_file"]}
    first = manifest["sources"][1]["kinds"]["interaction.step"]
    assert first["quarantined"] == 0 and first["written"] == first["read"] > 0


def test_no_readable_file_is_an_error(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "a.mcap").write_bytes(b"nope")
    with pytest.raises(IngestError, match="no readable log file"):
        ingest(logs, tmp_path)


def test_too_much_quarantine_fails_with_the_reasons(tmp_path):
    records = _episode("ok", 3) + [_step(f"b{i}", "bad", i, propensity=2.0) for i in range(3)]
    manifest, _ = ingest(
        _write_jsonl(tmp_path / "logs", records), tmp_path, max_quarantine_fraction=1.0
    )
    manifest["quarantine"]["max_fraction"] = 0.05
    with pytest.raises(IngestError, match=r"50\.0%.*propensity_out_of_range=3"):
        check_usable(manifest)


def test_cli_exit_codes(tmp_path, capsys):
    records = _episode("ok", 3) + [_step(f"b{i}", "bad", i, propensity=2.0) for i in range(3)]
    logs = _write_jsonl(tmp_path / "logs", records)
    assert main(["ingest", str(logs), "--root", str(tmp_path / "store")]) == 1
    assert "max_quarantine_fraction" in capsys.readouterr().err
    good = _write_jsonl(tmp_path / "good", _episode("ok", 3))
    assert main(["ingest", str(good), "--root", str(tmp_path / "store")]) == 0
    assert "records (read = written" in capsys.readouterr().out


# ---- privacy ----------------------------------------------------------------------------


def test_user_ids_anonymised_and_secrets_scrubbed(clean):
    log_dir, _, manifest, out = clean
    raw = raw_records(log_dir)["interaction.step"]
    users = {r["user_id"] for r in raw}
    rows = all_rows(out, "transitions")
    expected = {"anon-" + hmac.new(KEY, u.encode(), sha256).hexdigest()[:24] for u in users}
    assert {r["user_id"] for r in rows} == expected
    blob = b"".join(p.read_bytes() for p in out.rglob("*") if p.is_file())
    assert b"user-0000" not in blob and KEY not in blob
    assert b"@example.com" not in blob and b"sk-live-" not in blob and b"ghp_" not in blob
    emails = sum(r["observation"].get("text", "").count("@example.com") for r in raw)
    assert manifest["privacy"]["scrubbed"]["email"] >= emails > 0
    assert any("[EMAIL]" in (r["obs_text"] or "") for r in rows)


def test_refuses_without_a_key_unless_anonymise_is_off(clean, tmp_path, monkeypatch):
    log_dir = clean[0]
    monkeypatch.delenv("RLPIPE_ANON_KEY")
    with pytest.raises(PrivacyError, match="RLPIPE_ANON_KEY"):
        ingest(log_dir, tmp_path / "a")
    manifest, out = ingest(log_dir, tmp_path / "b", anonymise=False)
    assert not manifest["privacy"]["anonymised"]
    assert all(r["user_id"].startswith("user-") for r in load(out, "transitions", "test"))


def test_drop_fields(clean, tmp_path):
    manifest, out = ingest(clean[0], tmp_path, drop_fields=["observation.text", "action.text"])
    rows = load(out, "transitions", "train")
    assert set(rows["obs_text"]) == {None} and set(rows["action_text"]) == {None}
    assert manifest["privacy"]["dropped_fields"] == ["observation.text", "action.text"]


def test_rewards_rederive_from_stored_components(clean):
    _, _, _, out = clean
    spec = RewardSpec(tau=0.1)
    ds = load(out, "transitions", "train")
    comps = {
        k: np.array([c[k] for c in ds["reward_components"]]) for k in ds[0]["reward_components"]
    }
    rederived = reward_from_components(spec, comps)
    assert not np.allclose(rederived, ds["reward"])
    shown = comps["shown"]
    assert np.allclose(rederived - np.array(ds["reward"]), 0.2 * shown)


def test_action_space_is_the_majority_with_deterministic_ties():
    from pipeline.io.assemble import resolve_action_space

    dims = Counter(
        {
            ("action_type", 0): 5,
            ("feature_dim", 3): 3,
            ("feature_dim", 2): 3,
            ("n_actions", 4): 4,
            ("n_actions", 3): 1,
        }
    )
    space = resolve_action_space(dims)
    assert (space.action_type, space.feature_dim, space.n_actions) == ("discrete", 2, 4)
    no_probs = Counter(
        {
            ("action_type", 0): 3,
            ("feature_dim", 3): 3,
            ("max_action_id", 0): 1,
            ("max_action_id", 5): 1,
        }
    )
    assert resolve_action_space(no_probs).n_actions == 6
    continuous = Counter(
        {
            ("action_type", 1): 2,
            ("action_type", 0): 1,
            ("vector_dim", 2): 2,
            ("n_actions", 2): 1,
            ("feature_dim", 3): 3,
        }
    )
    space = resolve_action_space(continuous)
    assert (space.action_type, space.vector_dim, space.n_actions) == ("continuous", 2, None)


def test_continuous_actions_and_a_wrong_vector_dimension(tmp_path):
    def cont(i: int, dim: int = 2) -> dict:
        rec = _step(f"c{i}", "cont", i, action={"vector": [0.1] * dim}, propensity=1.7)
        rec.pop("action_probs")
        return rec

    records = [cont(i) for i in range(4)] + [cont(4, dim=3)]
    records[3]["terminal"] = True
    manifest, out = ingest(
        _write_jsonl(tmp_path / "logs", records), tmp_path, max_quarantine_fraction=1.0
    )
    assert manifest["action_space"]["action_type"] == "continuous"
    assert reasons(manifest) == {"interaction.step:action_space_mismatch": 1}
    rows = all_rows(out, "transitions")
    assert len(rows) == 4 and all(len(r["action"]) == 2 for r in rows)
    assert load(out, "transitions", "train").features["action"].length == 2


def test_parquet_export_matches_the_datasets(clean, tmp_path):
    import pyarrow.parquet as pq

    _, out = ingest(clean[0], tmp_path, export_parquet=True)
    for split in ("train", "validation", "test"):
        table = pq.read_table(out / "parquet" / "transitions" / f"{split}.parquet")
        assert table.column("event_id").to_pylist() == load(out, "transitions", split)["event_id"]
    assert (out / "parquet" / "quarantine.parquet").exists()
