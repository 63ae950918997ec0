"""Artifact store: canonical hashing, fingerprints, atomic publish with the manifest last."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import BaseModel

import pipeline
import pipeline.artifacts
from pipeline.artifacts import (
    ArtifactStore,
    CorruptArtifact,
    canonical_json,
    file_sha256,
    fingerprint,
)
from pipeline.version import code_version, source_hash

SHA256_HELLO = "2cf24dba5fb0a30e26e83b2ac5b9e29e1b161e5c1fa7425e73043362938b9824"
SHA256_ABC = "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"


class Section(BaseModel):
    lr: float
    layers: tuple[int, ...]


def dead_pid() -> int:
    """A pid that has exited and been reaped, so no process owns it (barring reuse)."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def publish_example(store: ArtifactStore, fp: str = "f00d") -> Path:
    with store.publish("train", fp, manifest={"code_version": "v1", "rows": 3}) as staging:
        (staging.path / "hello.txt").write_bytes(b"hello")
        (staging.path / "nested").mkdir()
        (staging.path / "nested" / "abc.bin").write_bytes(b"abc")
        staging.manifest["seed"] = 7
    return store.path("train", fp)


def test_canonical_json_sorts_keys_drops_whitespace_and_keeps_unicode():
    obj = {"b": 1, "a": [1, (2, 3)], "path": Path("logs/day1"), "é": "ü"}
    assert canonical_json(obj) == '{"a":[1,[2,3]],"b":1,"path":"logs/day1","é":"ü"}'.encode()


def test_canonical_json_is_independent_of_insertion_order():
    assert canonical_json({"x": {"q": 1, "p": 2}, "y": 0}) == canonical_json(
        {"y": 0, "x": {"p": 2, "q": 1}}
    )


def test_canonical_json_dumps_pydantic_models_in_json_mode():
    section = Section(lr=0.001, layers=(64, 64))
    assert canonical_json(section) == b'{"layers":[64,64],"lr":0.001}'
    assert canonical_json({"train": section}) == canonical_json(
        {"train": {"lr": 0.001, "layers": [64, 64]}}
    )


def test_canonical_json_rejects_nan_and_unknown_types():
    with pytest.raises(ValueError):
        canonical_json({"loss": float("nan")})
    with pytest.raises(TypeError, match="set"):
        canonical_json({"ids": {1, 2}})


def test_fingerprint_is_the_first_20_hex_of_sha256_of_canonical_json():
    expected = hashlib.sha256(
        b'{"code_version":"v1","config":{"x":1},"inputs":{"up":"abc"},"stage":"s"}'
    ).hexdigest()[:20]
    assert fingerprint("s", {"x": 1}, {"up": "abc"}, "v1") == expected


def test_fingerprint_ignores_key_order_and_config_type():
    config = {"lr": 0.001, "layers": [64, 64]}
    reordered = {"layers": [64, 64], "lr": 0.001}
    base = fingerprint("train", config, {"data": "aa", "rm": "bb"}, "v1")
    assert fingerprint("train", reordered, {"rm": "bb", "data": "aa"}, "v1") == base
    assert (
        fingerprint("train", Section(lr=0.001, layers=(64, 64)), {"data": "aa", "rm": "bb"}, "v1")
        == base
    )


@pytest.mark.parametrize(
    "changed",
    [
        ("other", {"lr": 0.001}, {"data": "aa"}, "v1"),
        ("train", {"lr": 0.002}, {"data": "aa"}, "v1"),
        ("train", {"lr": 0.001}, {"data": "ab"}, "v1"),
        ("train", {"lr": 0.001}, {"dataset": "aa"}, "v1"),
        ("train", {"lr": 0.001}, {"data": "aa"}, "v2"),
    ],
    ids=["stage", "config", "input-fingerprint", "input-name", "code-version"],
)
def test_fingerprint_changes_when_any_part_changes(changed):
    assert fingerprint(*changed) != fingerprint("train", {"lr": 0.001}, {"data": "aa"}, "v1")


def test_file_sha256_matches_the_known_digest(tmp_path):
    (tmp_path / "abc").write_bytes(b"abc")
    assert file_sha256(tmp_path / "abc") == SHA256_ABC


def test_source_hash_tracks_python_sources_only(tmp_path):
    for package in ("pipeline", "models", "evals"):
        (tmp_path / package).mkdir()
    (tmp_path / "pipeline" / "a.py").write_text("x = 1\n")
    (tmp_path / "models" / "b.py").write_text("y = 2\n")
    base = source_hash(tmp_path)
    (tmp_path / "evals" / "notes.txt").write_text("not code")
    (tmp_path / "tests.py").write_text("outside the packages")
    assert source_hash(tmp_path) == base
    (tmp_path / "models" / "b.py").write_text("y = 3\n")
    edited = source_hash(tmp_path)
    assert edited != base
    (tmp_path / "models" / "b.py").rename(tmp_path / "models" / "c.py")
    assert source_hash(tmp_path) not in (base, edited)


def test_code_version_is_package_version_plus_source_hash():
    repo = Path(__file__).resolve().parents[1]
    assert code_version() == f"{pipeline.__version__}+{source_hash(repo)}"


def test_publish_writes_a_manifest_listing_every_file(tmp_path):
    store = ArtifactStore(tmp_path)
    final = publish_example(store)
    assert final == tmp_path / "train" / "f00d"
    assert store.exists("train", "f00d")
    assert store.read_manifest("train", "f00d") == {
        "code_version": "v1",
        "fingerprint": "f00d",
        "files": {
            "hello.txt": {"sha256": SHA256_HELLO, "bytes": 5},
            "nested/abc.bin": {"sha256": SHA256_ABC, "bytes": 3},
        },
        "rows": 3,
        "seed": 7,
        "stage": "train",
    }
    assert list(store.staging_root.iterdir()) == []


def test_publish_renames_only_after_the_manifest_is_written(tmp_path, monkeypatch):
    store = ArtifactStore(tmp_path)
    seen_at_rename = []
    real_rename = os.rename

    def spy(source, destination):
        seen_at_rename.append(sorted(p.name for p in Path(source).iterdir()))
        real_rename(source, destination)

    monkeypatch.setattr(pipeline.artifacts.os, "rename", spy)
    with store.publish("train", "f00d") as staging:
        (staging.path / "weights.bin").write_bytes(b"\x00" * 10)
        assert not store.path("train", "f00d").exists()
        assert not (staging.path / "manifest.json").exists()
    assert seen_at_rename == [["manifest.json", "weights.bin"]]
    assert store.read_manifest("train", "f00d")["code_version"] == code_version()


def test_exception_inside_publish_leaves_no_final_and_no_staging_dir(tmp_path):
    store = ArtifactStore(tmp_path)
    with pytest.raises(RuntimeError, match="boom"):
        with store.publish("train", "f00d") as staging:
            (staging.path / "half.bin").write_bytes(b"partial")
            raise RuntimeError("boom")
    assert not store.path("train", "f00d").exists()
    assert list(store.staging_root.iterdir()) == []
    assert store.list() == []


def test_directory_without_manifest_is_not_an_artifact(tmp_path):
    store = ArtifactStore(tmp_path)
    (tmp_path / "train" / "f00d").mkdir(parents=True)
    (tmp_path / "train" / "f00d" / "weights.bin").write_bytes(b"x")
    assert not store.exists("train", "f00d")
    assert store.list() == []
    with pytest.raises(FileNotFoundError, match="manifest.json"):
        store.read_manifest("train", "f00d")
    with pytest.raises(FileExistsError, match="no manifest.json"):
        publish_example(store)


def test_two_independent_publishes_are_byte_identical(tmp_path):
    first = publish_example(ArtifactStore(tmp_path / "one"))
    second = publish_example(ArtifactStore(tmp_path / "two"))
    for name in ("manifest.json", "hello.txt", "nested/abc.bin"):
        assert (first / name).read_bytes() == (second / name).read_bytes()


def test_publishing_an_existing_artifact_keeps_the_first(tmp_path):
    store = ArtifactStore(tmp_path)
    publish_example(store)
    with store.publish("train", "f00d") as staging:
        (staging.path / "hello.txt").write_bytes(b"late")
    assert (store.path("train", "f00d") / "hello.txt").read_bytes() == b"hello"
    assert list(store.staging_root.iterdir()) == []


def test_publish_with_replace_swaps_in_the_new_content(tmp_path):
    store = ArtifactStore(tmp_path)
    publish_example(store)
    with store.publish("train", "f00d", replace=True) as staging:
        (staging.path / "hello.txt").write_bytes(b"abc")
    assert (store.path("train", "f00d") / "hello.txt").read_bytes() == b"abc"
    assert store.read_manifest("train", "f00d")["files"] == {
        "hello.txt": {"sha256": SHA256_ABC, "bytes": 3}
    }
    assert list(store.staging_root.iterdir()) == []


def test_list_returns_published_artifacts_sorted(tmp_path):
    store = ArtifactStore(tmp_path)
    publish_example(store, "bb")
    publish_example(store, "aa")
    with store.publish("ingest", "cc"):
        pass
    store.write_run_record("r1", {"ok": True})
    assert store.list() == [("ingest", "cc"), ("train", "aa"), ("train", "bb")]
    assert store.list("train") == [("train", "aa"), ("train", "bb")]
    assert store.list("missing") == []


def test_clean_staging_removes_only_dirs_of_dead_processes(tmp_path):
    store = ArtifactStore(tmp_path)
    dead = store.staging_root / f"train-f00d-{dead_pid()}-0a0b"
    alive = store.staging_root / f"train-f00d-{os.getpid()}-0c0d"
    foreign = store.staging_root / "notes"
    for path in (dead, alive, foreign):
        path.mkdir(parents=True)
    assert store.clean_staging() == [dead]
    assert sorted(store.staging_root.iterdir()) == sorted([alive, foreign])


def test_publish_cleans_stale_staging_of_the_same_artifact(tmp_path):
    store = ArtifactStore(tmp_path)
    pid = dead_pid()
    same = store.staging_root / f"train-f00d-{pid}-0a0b"
    other = store.staging_root / f"train-beef-{pid}-0a0b"
    for path in (same, other):
        (path / "half.bin").parent.mkdir(parents=True)
        (path / "half.bin").write_bytes(b"partial")
    publish_example(store)
    assert list(store.staging_root.iterdir()) == [other]


def test_publish_rejects_a_stage_written_manifest_and_symlinks(tmp_path):
    store = ArtifactStore(tmp_path)
    with pytest.raises(ValueError, match="written by the store"):
        with store.publish("train", "f00d") as staging:
            (staging.path / "manifest.json").write_text("{}")
    with pytest.raises(ValueError, match="link.txt is not a regular file"):
        with store.publish("train", "f00d") as staging:
            (staging.path / "link.txt").symlink_to(tmp_path)
    assert store.list() == []
    assert list(store.staging_root.iterdir()) == []


@pytest.mark.parametrize("stage", ["", ".staging", "runs", "a/b"])
def test_invalid_stage_names_are_rejected(tmp_path, stage):
    with pytest.raises(ValueError, match="invalid stage name"):
        ArtifactStore(tmp_path).path(stage, "f00d")


def test_run_records_are_written_as_json(tmp_path):
    path = ArtifactStore(tmp_path).write_run_record("20250101T000000-abcdef", {"ok": True})
    assert path == tmp_path / "runs" / "20250101T000000-abcdef.json"
    assert json.loads(path.read_text()) == {"ok": True}
    assert [p.name for p in path.parent.iterdir()] == [path.name]


def test_a_local_manifest_not_of_the_store_shape_is_refused_naming_it(tmp_path):
    store = ArtifactStore(tmp_path)
    path = publish_example(store)
    assert store.read_manifest("train", "f00d")["files"]["nested/abc.bin"]["bytes"] == 3
    (path / "manifest.json").write_text('{"files": {"../up.txt": {"sha256": "x", "bytes": 1}}}')
    with pytest.raises(CorruptArtifact, match=r"train/f00d: file key '\.\./up\.txt' does not"):
        store.read_manifest("train", "f00d")
