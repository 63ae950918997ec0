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

from pipeline.artifacts import MANIFEST, MirroredStore, open_store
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
