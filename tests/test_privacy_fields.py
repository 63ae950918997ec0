"""Secrets beyond text, raw ids beyond tidy JSON: every string field that reaches an artifact
is screened, and the quarantine keeps only what was proven clean.

Identifiers (event, episode, checkpoint, slice keys and values, pair, prompt, task type) that
match a scrub pattern become their keyed hash, so steps still join their outcomes; without a
key such a record is quarantined (``secret_in_identifier``). Rejected payloads that do not
parse as a JSON object keep only their length and keyed digest.
"""

from __future__ import annotations

import hashlib
import hmac
import json
from pathlib import Path
from typing import Any

import pytest
from datasets import load_from_disk

from pipeline.cli import main
from pipeline.config import IngestConfig, RewardSpec
from pipeline.io import scan
from pipeline.io.ingest import IngestInputs, run_ingest
from pipeline.io.privacy import anonymise
from pipeline.simulate.writers import LogMessage, write_mcap

KEY = "privacy-fields-key"
T0 = 1_767_571_200_000_000_000
SECOND = 1_000_000_000
EMAIL = "dana.ops@corp.example"
API_KEY = "sk-live-Q7r2X9m4K8p1Z6w3"
GITHUB = "ghp_a1B2c3D4e5F6g7H8i9J0k1L2"
SECRETS = (EMAIL, API_KEY, GITHUB, "corp.example", "Q7r2X9m4K8p1Z6w3", "a1B2c3D4e5F6g7H8")
EPISODES, STEPS = 4, 3


def _ids(hostile: bool) -> dict[str, Any]:
    """Identifier makers: clean, or each holding a secret (every one distinct where it must)."""
    if not hostile:
        return {
            "event": lambda e, s: f"ev-{e}-{s}",
            "episode": lambda e: f"ep-{e}",
            "checkpoint": lambda e: f"assist-v{e % 2}",
            "slices": lambda e: {"language": "python", "team": f"team-{e}", "note": "x"},
            "pair": "pair-1",
            "prompt": "prompt-1",
            "task_type": "arithmetic",
        }
    return {
        "event": lambda e, s: f"ev-{e}-{s}-{API_KEY}",
        "episode": lambda e: f"{e}.{EMAIL}",
        "checkpoint": lambda e: f"assist-v{e % 2}@corp.example",
        "slices": lambda e: {
            "language": "python",
            "team": f"team-{e} {GITHUB}",
            f"note {API_KEY}": "x",
        },
        "pair": f"pair-1 {EMAIL}",
        "prompt": f"prompt-1 {API_KEY}",
        "task_type": f"arithmetic {GITHUB}",
    }


def _write_logs(log_dir: Path, hostile: bool) -> None:
    """JSONL logs of 4 episodes of 3 steps with one outcome each, a pair and a prompt: the
    same data but for the identifiers."""
    ids = _ids(hostile)
    log_dir.mkdir(parents=True)
    steps, outcomes = [], []
    for e in range(EPISODES):
        for s in range(STEPS):
            ts = T0 + (e * 10 + s) * SECOND
            text = f"ping {EMAIL} when done" if s == 0 else "def f(x):"
            steps.append(
                {
                    "event_id": ids["event"](e, s),
                    "episode_id": ids["episode"](e),
                    "step": s,
                    "user_id": f"user-{e}",
                    "checkpoint": ids["checkpoint"](e),
                    "timestamp_ns": ts,
                    "observation": {"features": [float(e), float(s)], "text": text},
                    "action": {"id": 1 + (e + s) % 2},
                    "propensity": 0.5,
                    "action_probs": [0.25, 0.5, 0.25] if (e + s) % 2 == 0 else [0.25, 0.25, 0.5],
                    "latency_ms": {
                        "queue": 1,
                        "prefill": 2,
                        "decode": 3,
                        "network": 4,
                        "render": 5,
                    },
                    "slices": ids["slices"](e),
                    "terminal": s == STEPS - 1,
                }
            )
            kind = "accepted" if (e + s) % 3 else "rejected"
            outcomes.append(
                {"event_id": ids["event"](e, s), "kind": kind, "value": 1.0, "timestamp_ns": ts + 1}
            )
    pair = {
        "pair_id": ids["pair"],
        "prompt": "2 + 2 =",
        "chosen": "4",
        "rejected": "5",
        "annotator_id": "ann-1",
        "prompt_id": ids["prompt"],
    }
    prompt = {
        "prompt_id": ids["prompt"],
        "prompt": "2+2",
        "answer": "4",
        "task_type": ids["task_type"],
    }
    for kind, records in (
        ("interaction.step", steps),
        ("interaction.outcome", outcomes),
        ("preference.pair", [pair]),
        ("task.prompt", [prompt]),
    ):
        lines = [json.dumps(r) for r in records]
        (log_dir / f"part-0000.{kind}.jsonl").write_text("\n".join(lines) + "\n")


def _ingest(log_dir: Path, tmp: Path, **config: Any) -> tuple[dict, Path]:
    out = tmp / "out"
    cfg = IngestConfig(**{"workers": 1, "max_quarantine_fraction": 1.0, **config})
    inputs = IngestInputs.from_specs([str(log_dir)], root=log_dir)
    return run_ingest(inputs, cfg, RewardSpec(), out, tmp / "work"), out


def _rows(out: Path) -> dict[str, list[dict]]:
    rows = {}
    for name in ("transitions", "preferences", "prompts", "quarantine"):
        data = load_from_disk(str(out / name))
        splits = {"all": data} if name == "quarantine" else data
        rows[name] = [row for split in splits.values() for row in split.to_list()]
    return rows


def _leaks(root: Path, text: str = "") -> list[str]:
    """Each secret found in the bytes of a file under ``root`` (or in ``text``)."""
    found = [f"output: {s}" for s in SECRETS if s in text]
    for path in sorted(root.rglob("*")):
        if path.is_file():
            blob = path.read_bytes()
            found += [f"{path.relative_to(root)}: {s}" for s in SECRETS if s.encode() in blob]
    return found


@pytest.fixture(autouse=True)
def _key(monkeypatch):
    monkeypatch.setenv("RLPIPE_ANON_KEY", KEY)


def test_hashed_identifiers_still_join_and_group_and_leave_no_secret(tmp_path, monkeypatch):
    """The same logs with clean and with secret-laden identifiers: equal rewards step by
    step (outcomes joined), the identifiers replaced by their keyed hashes, the secrets
    nowhere in any artifact file, and the same result from the column and precise paths."""
    _write_logs(tmp_path / "clean", hostile=False)
    _write_logs(tmp_path / "hostile", hostile=True)
    clean_manifest, clean_out = _ingest(tmp_path / "clean", tmp_path / "c")
    fast_manifest, fast_out = _ingest(tmp_path / "hostile", tmp_path / "f")
    monkeypatch.setattr(scan._Scanner, "_decoded", lambda self, raw: None)
    precise_manifest, precise_out = _ingest(tmp_path / "hostile", tmp_path / "p")
    assert fast_manifest == precise_manifest
    assert _rows(fast_out) == _rows(precise_out)
    assert _leaks(fast_out) == []

    key = KEY.encode()
    clean, hostile = _rows(clean_out), _rows(fast_out)
    assert clean["quarantine"] == hostile["quarantine"] == []
    by_time = {r["timestamp_ns"]: r for r in clean["transitions"]}
    assert len(hostile["transitions"]) == len(by_time) == EPISODES * STEPS
    ids = _ids(hostile=True)
    for row in hostile["transitions"]:
        e, s = divmod((row["timestamp_ns"] - T0) // SECOND, 10)
        twin = by_time[row["timestamp_ns"]]
        assert (row["reward"], row["reward_components"]) == (
            twin["reward"],
            twin["reward_components"],
        )
        assert row["event_id"] == anonymise(ids["event"](e, s), key)
        assert row["episode_id"] == anonymise(ids["episode"](e), key)
        assert row["checkpoint"] == anonymise(ids["checkpoint"](e), key)
        assert row["slices"] == {
            "language": "python",
            anonymise(f"note {API_KEY}", key): "x",
            "team": anonymise(f"team-{e} {GITHUB}", key),
        }
        assert row["obs_text"] == ("ping [EMAIL] when done" if s == 0 else "def f(x):")
    assert {r["reward_components"]["accepted"] for r in hostile["transitions"]} == {0.0, 1.0}
    (pair,) = hostile["preferences"]
    (prompt,) = hostile["prompts"]
    assert pair["pair_id"] == anonymise(ids["pair"], key)
    assert pair["prompt_id"] == prompt["prompt_id"] == anonymise(ids["prompt"], key)
    assert prompt["task_type"] == anonymise(ids["task_type"], key)

    n = EPISODES * STEPS
    assert fast_manifest["privacy"]["hashed_identifiers"] == {
        "interaction.outcome:event_id": n,
        "interaction.step:checkpoint": n,
        "interaction.step:episode_id": n,
        "interaction.step:event_id": n,
        "interaction.step:slices": 2 * n,
        "preference.pair:pair_id": 1,
        "preference.pair:prompt_id": 1,
        "task.prompt:prompt_id": 1,
        "task.prompt:task_type": 1,
    }
    assert clean_manifest["privacy"]["hashed_identifiers"] == {}
    scrubbed = {"interaction.step:observation.text": EPISODES}
    assert fast_manifest["privacy"]["scrubbed_fields"] == scrubbed
    assert clean_manifest["privacy"]["scrubbed_fields"] == scrubbed
    checkpoints = fast_manifest["reward_stats"]["checkpoint"]
    assert set(checkpoints) == {anonymise(f"assist-v{v}@corp.example", key) for v in (0, 1)}
    assert sorted(s["reward_mean"] for s in checkpoints.values()) == pytest.approx(
        sorted(s["reward_mean"] for s in clean_manifest["reward_stats"]["checkpoint"].values())
    )


def test_the_ingest_command_prints_and_writes_no_secret_of_an_identifier(tmp_path, capsys):
    _write_logs(tmp_path / "logs", hostile=True)
    args = ["ingest", str(tmp_path / "logs"), "--root", str(tmp_path / "r"), "--workers", "1"]
    assert main(args) == 0
    printed = capsys.readouterr()
    assert "reward by checkpoint:\n  anon-" in printed.out
    assert _leaks(tmp_path / "r", printed.out + printed.err) == []


def test_without_a_key_a_secret_in_an_identifier_quarantines_its_record(tmp_path, monkeypatch):
    """``anonymise = false``: no keyed hash can keep a secret-laden identifier joinable, so
    each such record is quarantined, the same on both paths, and the secret is still kept
    nowhere."""
    _write_logs(tmp_path / "hostile", hostile=True)
    fast_manifest, fast_out = _ingest(tmp_path / "hostile", tmp_path / "f", anonymise=False)
    monkeypatch.setattr(scan._Scanner, "_decoded", lambda self, raw: None)
    precise_manifest, precise_out = _ingest(tmp_path / "hostile", tmp_path / "p", anonymise=False)
    assert fast_manifest == precise_manifest
    assert _rows(fast_out) == _rows(precise_out)
    assert _leaks(fast_out) == []
    n = EPISODES * STEPS
    assert fast_manifest["quarantine"]["by_reason"] == {
        "interaction.outcome:secret_in_identifier": n,
        "interaction.step:secret_in_identifier": n,
        "preference.pair:secret_in_identifier": 1,
        "task.prompt:secret_in_identifier": 1,
    }
    messages = {(r["record_kind"], r["message"]) for r in _rows(fast_out)["quarantine"]}
    tail = (
        ": matches a scrub pattern; an identifier is kept only as its keyed hash, and there "
        "is no key with [ingest].anonymise = false"
    )
    assert messages == {
        ("interaction.step", "event_id" + tail),
        ("interaction.outcome", "event_id" + tail),
        ("preference.pair", "pair_id" + tail),
        ("task.prompt", "prompt_id" + tail),
    }


def test_the_outcome_of_a_rejected_step_with_a_secret_event_id_is_named_so(tmp_path):
    """A step refused at scan (no checkpoint) is remembered by its event id as hashed, so its
    outcome, whose event id is hashed alike, is ``outcome_of_rejected_step``, not an orphan;
    both quarantine rows keep that hash as ``record_id``."""
    _write_logs(tmp_path / "logs", hostile=True)
    steps = tmp_path / "logs" / "part-0000.interaction.step.jsonl"
    lines = steps.read_text().splitlines()
    first = json.loads(lines[0])
    del first["checkpoint"]
    steps.write_text("\n".join([json.dumps(first), *lines[1:]]) + "\n")
    manifest, out = _ingest(tmp_path / "logs", tmp_path)
    assert manifest["quarantine"]["by_reason"] == {
        "interaction.outcome:outcome_of_rejected_step": 1,
        "interaction.step:schema_violation": 1,
    }
    hashed = anonymise(first["event_id"], KEY.encode())
    assert [r["record_id"] for r in _rows(out)["quarantine"]] == [hashed, hashed]
    assert _leaks(out) == []


# ---- item 4: raw ids in the quarantine in every shape -------------------------------------

RAW_IDS = ("zorro-user-4711", "quux-annot-0815", "73915286401")


def _shapes(raw_id: str, valid: dict) -> list[bytes]:
    """A rejected step in each shape that kept an id raw: a cut payload with an escaped key,
    a cut payload with an array value, plain text, a wrongly typed id object, plus a JSON
    string, an id under a key in another case, one in a nested object, a number id."""
    rest = json.dumps({k: v for k, v in valid.items() if k != "user_id"})[1:-1]
    quoted = json.dumps(raw_id)
    number = raw_id if raw_id.isdigit() else "12"
    return [
        ('{"event_id": "ev-cut1", "user\\u005fid": ' + quoted + ', "step": 0').encode(),
        ('{"event_id": "ev-cut2", "user_id": [' + quoted + ', "').encode(),
        f"user_id={raw_id} checkpoint=assist-v1".encode(),
        ('{"user_id": {"raw": ' + quoted + "}, " + rest + "}").encode(),
        json.dumps(f"user_id={raw_id}").encode(),
        ('{"USER-ID": ' + quoted + ", " + rest + "}").encode(),
        ('{"user_id": "u", "debug": {"annotatorId": [' + quoted + "]}, " + rest + "}").encode(),
        ('{"user_id": ' + number + ", " + rest + "}").encode(),
    ]


def _valid_step(i: int) -> dict:
    return {
        "event_id": f"ev-ok-{i}",
        "episode_id": f"ep-ok-{i}",
        "step": 0,
        "user_id": f"user-ok-{i}",
        "checkpoint": "assist-v1",
        "timestamp_ns": T0 + i * SECOND,
        "observation": {"features": [0.5, 1.0]},
        "action": {"id": 1},
        "propensity": 0.5,
        "latency_ms": {"queue": 1, "prefill": 2, "decode": 3, "network": 4, "render": 5},
        "slices": {"language": "python"},
        "terminal": True,
    }


@pytest.mark.parametrize("fmt", ["jsonl", "mcap"])
def test_no_raw_id_or_secret_survives_in_any_shape_of_a_rejected_payload(tmp_path, capsys, fmt):
    """Each shape, with a plain id and with secrets as the id, through `rlpipe ingest`: the
    raw ids and secrets are in no file of the artifact's root and not in the output, and
    each quarantine row keeps its reason, source and position; an unparseable payload
    keeps its length and keyed digest only, a JSON object its sanitised copy."""
    valid = [_valid_step(i) for i in range(3)]
    payloads = [p for raw_id in (*RAW_IDS, EMAIL, API_KEY) for p in _shapes(raw_id, valid[0])]
    steps = [json.dumps(v).encode() for v in valid] + payloads
    log_dir = tmp_path / "logs"
    log_dir.mkdir()
    if fmt == "jsonl":
        source = "s.interaction.step.jsonl"
        (log_dir / source).write_bytes(b"\n".join(steps) + b"\n")
    else:
        source = "s.mcap"
        messages = [LogMessage("interaction.step", T0 + i, {}, raw=p) for i, p in enumerate(steps)]
        write_mcap(log_dir / source, messages)
    config = tmp_path / "c.toml"
    config.write_text("[ingest]\nmax_quarantine_fraction = 1.0\nworkers = 1\n")
    root = tmp_path / "r"
    assert main(["ingest", str(log_dir), "--root", str(root), "--config", str(config)]) == 0
    printed = capsys.readouterr()
    found = _leaks(root, printed.out + printed.err)
    blobs = [p.read_bytes() for p in root.rglob("*") if p.is_file()]
    found += [i for i in RAW_IDS if any(i.encode() in b for b in blobs) or i in printed.out]
    assert found == []

    (artifact,) = (root / "ingest").iterdir()
    rows = list(load_from_disk(str(artifact / "quarantine")))
    assert len(rows) == len(payloads) and {r["source"] for r in rows} == {str(log_dir / source)}
    key = KEY.encode()
    for row, payload in zip(rows, payloads, strict=True):
        assert row["position"] and row["reason"] in ("invalid_json", "schema_violation")
        assert (row["raw_bytes"], row["raw_sha256"]) == (
            len(payload),
            hmac.new(key, payload, hashlib.sha256).hexdigest(),
        )
        if row["raw_kept"] == "summary":
            assert (row["reason"], row["raw"], row["raw_prefix"]) == ("invalid_json", None, None)
        else:
            assert row["raw_kept"] == "sanitised" and row["reason"] == "schema_violation"
    kept = [r["raw_kept"] for r in rows[:8]]
    assert kept == ["summary"] * 3 + ["sanitised", "summary"] + ["sanitised"] * 3
    typed = json.loads(rows[3]["raw"])
    assert typed["user_id"] == anonymise(json.dumps({"raw": RAW_IDS[0]}), key)
    assert rows[3]["message"] == "user_id: an object is not of type 'string'"
    assert json.loads(rows[5]["raw"])["USER-ID"] == anonymise(RAW_IDS[0], key)
    nested = json.loads(rows[6]["raw"])["debug"]["annotatorId"]
    assert nested == anonymise(json.dumps([RAW_IDS[0]]), key)
    number = json.loads(rows[8 * 2 + 7]["raw"])["user_id"]
    assert number == anonymise(RAW_IDS[2], key)
