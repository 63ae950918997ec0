"""An artifact store at an fsspec URL (fsspec's in-memory filesystem and file://): artifacts are
built in a local copy and uploaded manifest last; another machine (another cache) sees them
published, skips them, and downloads the inputs it needs byte for byte."""

from __future__ import annotations

import hashlib
import json
import secrets
from pathlib import Path

import fsspec
import pytest

from pipeline.artifacts import MANIFEST, CorruptArtifact, MirroredStore, open_store
from pipeline.cli.common import runner_for
from pipeline.config import ConfigError, parse_config
from pipeline.runner import Runner
from tests.test_runner import BSection, Config, Wide


def tree(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture
def url() -> str:
    return f"memory://rlpipe-test-{secrets.token_hex(4)}"


def mirrored_runner(url: str, cache: Path, pipe: Wide, config: Config | None = None) -> Runner:
    store = MirroredStore(url, cache)
    return Runner(store, pipe.stages(), config or Config(), log=lambda line: None)


def test_a_second_machine_skips_what_the_first_published_and_downloads_its_inputs(url, tmp_path):
    pipe = Wide()
    record = mirrored_runner(url, tmp_path / "a", pipe).run()
    assert record.ok and pipe.calls == {n: 1 for n in "abcd"}
    fs = fsspec.filesystem("memory")
    for result in record.stages:
        local = Path(result.path)
        remote = f"{url}/{result.name}/{result.fingerprint}"
        assert fs.cat_file(f"{remote}/{MANIFEST}") == (local / MANIFEST).read_bytes()
        assert (
            fs.cat_file(f"{remote}/{result.name}.txt")
            == (local / f"{result.name}.txt").read_bytes()
        )
    assert fs.exists(f"{url}/runs/{record.run_id}.json")

    second = mirrored_runner(url, tmp_path / "b", pipe)
    assert [e.exists for e in second.explain()] == [True] * 4
    assert all(s.status == "skipped" for s in second.run().stages)
    rerun = mirrored_runner(url, tmp_path / "b", pipe, Config(b=BSection(offset=5))).run()
    assert pipe.calls == {"a": 1, "b": 2, "c": 2, "d": 1}
    a_fp = rerun.stages[0].fingerprint
    assert tree(tmp_path / "b" / "a" / a_fp) == tree(tmp_path / "a" / "a" / a_fp)
    assert (tmp_path / "b" / "b" / rerun.stages[1].fingerprint / "b.txt").read_text() == "26"


def test_an_upload_cut_before_its_manifest_is_not_published(url, tmp_path):
    store = MirroredStore(url, tmp_path / "cache")
    fs = fsspec.filesystem("memory")
    fs.pipe_file(f"{url}/train/0123456789abcdef0123/weights.bin", b"half")
    assert not store.exists("train", "0123456789abcdef0123")
    assert store.list() == []
    with store.publish("train", "0123456789abcdef0123") as staging:
        (staging.path / "weights.bin").write_bytes(b"whole")
    assert store.exists("train", "0123456789abcdef0123")
    assert fs.cat_file(f"{url}/train/0123456789abcdef0123/weights.bin") == b"whole"
    other = MirroredStore(url, tmp_path / "elsewhere")
    assert other.list() == [("train", "0123456789abcdef0123")]
    local = other.materialise("train", "0123456789abcdef0123")
    assert (local / "weights.bin").read_bytes() == b"whole"
    assert json.loads((local / MANIFEST).read_text())["files"]["weights.bin"]["bytes"] == 5


def test_real_stages_on_a_file_url_give_the_same_artifacts_as_a_directory(tmp_path):
    sections = {"simulate": {"sessions": 20, "prompts": 5, "pairs": 5}}
    local = parse_config({"run": {"root": str(tmp_path / "plain")}, **sections})
    remote_root = (tmp_path / "bucket").as_uri()
    remote = parse_config(
        {"run": {"root": remote_root, "cache_dir": str(tmp_path / "cache")}, **sections}
    )
    assert isinstance(open_store(remote_root), MirroredStore)
    plain = runner_for(local, None).run(["ingest"])
    mirrored = runner_for(remote, None).run(["ingest"])
    assert plain.ok and mirrored.ok
    for a, b in zip(plain.stages, mirrored.stages, strict=True):
        assert a.fingerprint == b.fingerprint
        assert tree(Path(a.path)) == tree(tmp_path / "bucket" / b.name / b.fingerprint)


def test_ingest_from_a_url_gives_the_datasets_it_gives_from_the_same_files_on_disk(tmp_path):
    from pipeline.cli import main

    logs = tmp_path / "logs"
    argv = ["simulate", "--out", str(logs), "--sessions", "30", "--files", "2", "--quiet"]
    assert main([*argv, "--format", "jsonl", "--prompts", "5", "--pairs", "5"]) == 0
    url = f"memory://rlpipe-logs-{secrets.token_hex(4)}"
    fs = fsspec.filesystem("memory")
    for path in sorted(logs.glob("*.jsonl")):
        fs.put_file(str(path), f"{url}/day-1/{path.name}")
    manifests = []
    for sources in ([str(logs)], [f"{url}/day-1/"]):
        config = parse_config(
            {
                "run": {"root": str(tmp_path / f"store{len(manifests)}")},
                "ingest": {"sources": sources},
            }
        )
        (result,) = runner_for(config, None).run(["ingest"]).stages
        assert result.status == "completed", result.error
        manifests.append(json.loads((Path(result.path) / MANIFEST).read_text()))
    on_disk, at_url = manifests
    for name in ("transitions", "preferences", "prompts"):
        assert at_url["datasets"][name] == on_disk["datasets"][name], name
    assert [s["source"] for s in at_url["sources"]] == [
        fs.unstrip_protocol(p) for p in sorted(fs.find(url))
    ]
    for ours, theirs in zip(at_url["sources"], on_disk["sources"], strict=True):
        assert {**ours, "source": None} == {**theirs, "source": None}
    assert at_url["totals"] == on_disk["totals"]
    missing = parse_config({"ingest": {"sources": [f"{url}/day-2/"]}})
    with pytest.raises(ConfigError, match=r"ingest: log source .*day-2/' matches no log file"):
        runner_for(missing, str(tmp_path / "store")).plan()


# ---- a remote manifest is untrusted input ----------------------------------------------------
FP = "0123456789abcdef0123"


def published(url: str, cache: Path) -> str:
    """Publish train/FP (weights.bin = b"whole", nested/config.json) from ``cache``; its remote
    directory."""
    with MirroredStore(url, cache).publish("train", FP) as staging:
        (staging.path / "weights.bin").write_bytes(b"whole")
        (staging.path / "nested").mkdir()
        (staging.path / "nested" / "config.json").write_text("{}")
    return f"{url}/train/{FP}"


def rewrite_manifest(remote: str, change) -> None:
    fs = fsspec.filesystem("memory")
    manifest = json.loads(fs.cat_file(f"{remote}/{MANIFEST}"))
    change(manifest)
    fs.pipe_file(f"{remote}/{MANIFEST}", json.dumps(manifest).encode())


def assert_nothing_cached(cache: Path) -> None:
    assert not (cache / "train").exists()
    assert list((cache / ".staging").glob("*")) == []


@pytest.mark.parametrize(
    "key",
    [
        "../../../../OUTSIDE.txt",
        "nested/../../../../../OUTSIDE.txt",
        "/tmp/OUTSIDE.txt",
        "..\\..\\OUTSIDE.txt",
        "nested//OUTSIDE.txt",
        "./OUTSIDE.txt",
        "nested/..",
        "",
        MANIFEST,
    ],
)
def test_a_manifest_key_that_leaves_the_artifact_is_refused_and_nothing_is_written(
    url, tmp_path, key
):
    remote = published(url, tmp_path / "first")
    payload = b"written outside the cache"
    if key not in ("", MANIFEST):  # the file the key points at exists, so only the key is wrong
        fsspec.filesystem("memory").pipe_file(f"{remote}/{key}", payload)
    entry = {"sha256": hashlib.sha256(payload).hexdigest(), "bytes": len(payload)}
    rewrite_manifest(remote, lambda manifest: manifest["files"].update({key: entry}))
    cache = tmp_path / "a" / "b" / "cache"
    store = MirroredStore(url, cache)
    with pytest.raises(CorruptArtifact) as caught:
        store.materialise("train", FP)
    assert str(caught.value).startswith(f"{remote}: file key {key!r} ")
    assert list(tmp_path.rglob("*OUTSIDE*")) == []
    assert_nothing_cached(cache)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"wholE", "weights.bin does not match the sha256 in manifest.json"),
        (b"whole!", "weights.bin has 6 bytes, manifest.json says 5"),
    ],
)
def test_a_downloaded_file_of_the_wrong_sha256_or_size_is_refused_naming_the_key(
    url, tmp_path, content, message
):
    remote = published(url, tmp_path / "first")
    fs = fsspec.filesystem("memory")
    fs.pipe_file(f"{remote}/weights.bin", content)
    cache = tmp_path / "second"
    with pytest.raises(CorruptArtifact) as caught:
        MirroredStore(url, cache).materialise("train", FP)
    assert str(caught.value) == f"{remote}: {message}"
    assert_nothing_cached(cache)
    fs.pipe_file(f"{remote}/weights.bin", b"whole")  # repaired: the cache was not poisoned
    local = MirroredStore(url, cache).materialise("train", FP)
    assert (local / "weights.bin").read_bytes() == b"whole"
    assert tree(local) == tree(tmp_path / "first" / "train" / FP)


def test_a_file_listed_but_missing_on_the_remote_is_named(url, tmp_path):
    remote = published(url, tmp_path / "first")
    fsspec.filesystem("memory").rm_file(f"{remote}/nested/config.json")
    cache = tmp_path / "second"
    with pytest.raises(CorruptArtifact) as caught:
        MirroredStore(url, cache).materialise("train", FP)
    assert (
        str(caught.value)
        == f"{remote}: nested/config.json is in manifest.json but not in the store"
    )
    assert_nothing_cached(cache)


@pytest.mark.parametrize(
    ("manifest", "message"),
    [
        (b"not json", "manifest.json is not valid JSON"),
        (b"[1, 2]", "manifest.json is not a JSON object with a 'files' mapping"),
        (
            b'{"files": ["weights.bin"]}',
            "manifest.json is not a JSON object with a 'files' mapping",
        ),
        (b'{"files": {"weights.bin": {"sha256": "x", "bytes": 5}}}', "weights.bin: manifest entry"),
        (b'{"files": {"w": {"sha256": "' + b"a" * 64 + b'", "bytes": -1}}}', "w: manifest entry"),
        (b'{"files": {"w": {"sha256": "' + b"a" * 64 + b'", "bytes": true}}}', "w: manifest entry"),
        (
            b'{"files": {"w": {"sha256": "'
            + b"a" * 64
            + b'", "bytes": 1}, "w/x": {"sha256": "'
            + b"a" * 64
            + b'", "bytes": 1}}}',
            "w is listed both as a file and as a directory",
        ),
    ],
)
def test_a_remote_manifest_not_of_the_store_shape_is_refused(url, tmp_path, manifest, message):
    remote = published(url, tmp_path / "first")
    fsspec.filesystem("memory").pipe_file(f"{remote}/{MANIFEST}", manifest)
    store = MirroredStore(url, tmp_path / "second")
    with pytest.raises(CorruptArtifact) as caught:
        store.read_manifest("train", FP)
    assert str(caught.value).startswith(f"{remote}: {message}")
    with pytest.raises(CorruptArtifact):
        store.materialise("train", FP)
    assert_nothing_cached(tmp_path / "second")


def test_a_tampered_input_fails_its_stage_in_one_line_naming_the_artifact_and_key(url, tmp_path):
    pipe = Wide()
    first = mirrored_runner(url, tmp_path / "a", pipe).run()
    a = first.stages[0]
    remote = f"{url}/a/{a.fingerprint}"
    fsspec.filesystem("memory").pipe_file(f"{remote}/a.txt", b"99")  # same size, other bytes
    lines: list[str] = []
    store = MirroredStore(url, tmp_path / "b")
    runner = Runner(store, pipe.stages(), Config(b=BSection(offset=5)), log=lines.append)
    record = runner.run(["b"])
    assert [s.status for s in record.stages] == ["skipped", "failed"]
    error = f"{remote}: a.txt does not match the sha256 in manifest.json"
    assert record.stages[1].error == error
    assert len(lines) == 2
    assert lines[1].startswith(f"[run] b {record.stages[1].fingerprint[:8]}…  failed in ")
    assert lines[1].endswith(f"s: {error}") and "\n" not in lines[1]
    assert not (tmp_path / "b" / "a").exists() and pipe.calls["b"] == 1


def test_listing_a_remote_leaves_out_names_this_store_never_makes(url, tmp_path):
    """Prefixes at the URL that no artifact directory could have (hidden, runs, a backslash)
    are not artifacts: they are left out, not an error."""
    remote = published(url, tmp_path / "first")
    fs = fsspec.filesystem("memory")
    manifest = fs.cat_file(f"{remote}/{MANIFEST}")
    for odd in (".hidden/x", "runs/y", "train/a\\b", "tr\\ain/z"):
        fs.pipe_file(f"{url}/{odd}/{MANIFEST}", manifest)
    assert MirroredStore(url, tmp_path / "second").list() == [("train", FP)]
