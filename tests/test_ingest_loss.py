"""The loss gate measures loss: a cut or empty file fails the run unless accepted by
``[ingest].max_truncated_files``, every byte a file's own records declare and that could not
be read counts, and a file whose name maps to no topic is named with how to leave it out."""

from __future__ import annotations

import gzip
import json
import re
import secrets
import shutil
from pathlib import Path

import fsspec
import pytest

from pipeline.cli import build_parser, main
from pipeline.config import IngestConfig, RewardSpec, SimulateConfig
from pipeline.io.ingest import IngestError, IngestInputs, check_usable, run_ingest
from pipeline.io.remote import remote_log_files
from pipeline.simulate.faults import mcap_chunks, mcap_records, salvageable_mcap_messages
from pipeline.simulate.generate import simulate_logs

# 4 files of ~100 KB in chunks of ~1 KB: one lost chunk is well under max_lost_fraction (1%)
LOGS = dict(sessions=80, users=12, files=4, prompts=10, pairs=20, annotators=4, chunk_size=1024)
CUT = "part-0001.mcap"


@pytest.fixture(scope="module")
def intact(tmp_path_factory) -> Path:
    logs = tmp_path_factory.mktemp("intact") / "logs"
    simulate_logs(logs, SimulateConfig(**LOGS), RewardSpec())
    (logs / "simulation.json").unlink()
    return logs


def copy_logs(intact: Path, to: Path) -> Path:
    shutil.copytree(intact, to)
    return to


def ingest(logs: Path, tmp: Path, **overrides) -> dict:
    """The manifest of an ingest of ``logs`` (as the stage writes it, before the gates)."""
    cfg = IngestConfig(**{"workers": 1, **overrides})
    inputs = IngestInputs.from_specs([str(logs)], root=logs.resolve())
    return run_ingest(inputs, cfg, RewardSpec(), tmp / "out", tmp / "work")


def source(manifest: dict, name: str) -> dict:
    return next(s for s in manifest["sources"] if s["source"] == name)


def cut_message(*files: tuple[str, int], accept: int | None = None) -> str:
    listed = ", ".join(f"{name} ({n} bytes read)" if n else f"{name} (empty)" for name, n in files)
    return (
        f"{len(files)} source file(s) cut short or empty, more than max_truncated_files = 0: "
        f"{listed}; what followed a cut is unknown, so max_lost_fraction cannot count it; set "
        f"[ingest].max_truncated_files = {accept or len(files)} to accept them"
    )


@pytest.mark.parametrize("fraction", [0.10, 0.50, 0.90, 0.99])
def test_a_cut_mcap_is_reported_with_its_bytes_and_fails_unless_accepted(
    intact, tmp_path, fraction
):
    """Cut to 10/50/90/99 %: the bytes before the cut are read, the record the cut falls in
    is lost whole (present part + the rest its header declares), and what followed is
    unknown: the run fails on max_truncated_files = 0 and passes with 1."""
    logs = copy_logs(intact, tmp_path / "logs")
    data = (logs / CUT).read_bytes()
    kept = int(len(data) * fraction)
    (logs / CUT).write_bytes(data[:kept])
    start, end = next((s, e) for _, s, e in mcap_records(data) if s <= kept < e)
    missing = end - kept if kept - start >= 9 else 0  # a cut header gives no length
    others = sum(p.stat().st_size for p in logs.glob("*.mcap") if p.name != CUT)

    manifest = ingest(logs, tmp_path, max_truncated_files=1)

    cut = source(manifest, CUT)
    assert (cut["bytes"], cut["truncated"], cut["status"]) == (kept, True, "damaged")
    assert (cut["bytes_missing"], cut["bytes_lost"]) == (missing, kept - start + missing)
    assert cut["salvaged"] == sum(salvageable_mcap_messages(data[:kept]).values())
    assert [i["code"] for i in cut["issues"]] == ["truncated_file"]
    loss = manifest["loss"]
    assert (loss["bytes"], loss["bytes_missing"], loss["bytes_lost"]) == (
        others + kept,
        missing,
        kept - start + missing,
    )
    assert loss["fraction"] == (kept - start + missing) / (others + kept + missing) < 0.01
    assert (loss["truncated_files"], loss["truncated_sources"]) == (1, [CUT])
    check_usable(manifest)  # accepted: max_truncated_files = 1
    with pytest.raises(IngestError) as failed:
        check_usable(dict(manifest, loss=dict(loss, max_truncated_files=0)))
    assert str(failed.value) == cut_message((CUT, kept))


def test_ingest_exits_1_naming_every_cut_or_empty_file_and_0_once_they_are_accepted(
    intact, tmp_path, capsys
):
    logs = copy_logs(intact, tmp_path / "logs")
    data = (logs / CUT).read_bytes()
    kept = len(data) // 2
    (logs / CUT).write_bytes(data[:kept])
    (logs / "empty.mcap").write_bytes(b"")
    (logs / "part-0009.interaction.step.jsonl").write_bytes(b"")

    code = main(["ingest", str(logs), "--root", str(tmp_path / "r1"), "--workers", "1"])

    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    root = logs.resolve()
    files = [
        (root / "empty.mcap", 0),
        (root / CUT, kept),
        (root / "part-0009.interaction.step.jsonl", 0),
    ]
    assert err[-1] == "rlpipe ingest: " + cut_message(*((str(p), n) for p, n in files))
    assert not (tmp_path / "r1" / "ingest").exists() or not any(
        (tmp_path / "r1" / "ingest").iterdir()
    )

    config = tmp_path / "accept.toml"
    config.write_text("[ingest]\nmax_truncated_files = 3\n")
    code = main(
        [
            "ingest",
            "--config",
            str(config),
            str(logs),
            "--root",
            str(tmp_path / "r2"),
            "--workers",
            "1",
        ]
    )

    assert code == 0
    [published] = (tmp_path / "r2" / "ingest").iterdir()
    manifest = json.loads((published / "manifest.json").read_text())
    loss = manifest["loss"]
    assert (loss["truncated_files"], loss["max_truncated_files"]) == (3, 3)
    assert loss["truncated_sources"] == [str(p) for p, _ in files]
    for path, n in files:
        entry = source(manifest, str(path))
        assert (entry["bytes"], entry["truncated"]) == (n, True)
    empty = source(manifest, str(root / "empty.mcap"))
    assert (empty["status"], empty["bytes_lost"], empty["issues"][0]["code"]) == (
        "unreadable",
        0,
        "truncated_file",
    )
    assert "cut short or empty: 3 file(s) (limit 3)" in capsys.readouterr().out


def test_cut_jsonl_and_gzip_files_count_as_truncated_with_the_partial_line_lost(tmp_path):
    logs = tmp_path / "logs"
    simulate_logs(logs, SimulateConfig(**{**LOGS, "format": "jsonl"}), RewardSpec())
    plain = logs / "part-0000.interaction.step.jsonl"
    data = plain.read_bytes()
    kept = data.index(b"\n", len(data) // 2) + 1 + 40
    plain.write_bytes(data[:kept])
    zipped = logs / "part-0001.interaction.step.jsonl.gz"
    whole = gzip.compress((logs / "part-0001.interaction.step.jsonl").read_bytes())
    (logs / "part-0001.interaction.step.jsonl").unlink()
    zipped.write_bytes(whole[: len(whole) // 2])

    manifest = ingest(logs, tmp_path, max_truncated_files=2, max_lost_fraction=1.0)

    assert manifest["loss"]["truncated_sources"] == [plain.name, zipped.name]
    entry = source(manifest, plain.name)
    assert (entry["bytes"], entry["bytes_lost"], entry["bytes_missing"]) == (kept, 40, 0)
    assert entry["kinds"]["interaction.step"]["read"] == data[:kept].count(b"\n")
    with pytest.raises(IngestError, match=r"^2 source file\(s\) cut short"):
        check_usable(dict(manifest, loss=dict(manifest["loss"], max_truncated_files=1)))


def test_a_chunk_only_the_chunk_index_knows_counts_against_max_lost_fraction(intact, tmp_path):
    """A chunk record with a damaged opcode is skipped by ``mcap`` in silence; the file's
    chunk index says it was there, so its bytes and messages are lost, not ignored."""
    logs = copy_logs(intact, tmp_path / "logs")
    data = (logs / CUT).read_bytes()
    chunk = max(mcap_chunks(data), key=lambda c: c.end - c.start)
    (logs / CUT).write_bytes(data[: chunk.start] + b"\x80" + data[chunk.start + 1 :])

    manifest = ingest(logs, tmp_path, max_lost_fraction=0.001)

    entry = source(manifest, CUT)
    [issue] = entry["issues"]
    assert (issue["code"], issue["position"]) == ("unreadable_file", f"offset={chunk.start}")
    assert entry["bytes_lost"] == chunk.end - chunk.start == manifest["loss"]["bytes_lost"]
    assert manifest["loss"]["messages_lost_known"] == issue["messages_lost"] > 0
    assert (entry["truncated"], manifest["loss"]["truncated_files"]) == (False, 0)
    with pytest.raises(IngestError, match=r"more than max_lost_fraction = 0\.1%"):
        check_usable(manifest)


# --- a file whose name maps to no topic ----------------------------------------------------


def test_a_stray_file_is_named_with_its_topic_and_exclude_gives_the_datasets_without_it(
    intact, tmp_path, capsys
):
    logs = copy_logs(intact, tmp_path / "logs")
    assert main(["ingest", str(logs), "--root", str(tmp_path / "clean"), "--workers", "1"]) == 0
    [clean] = (tmp_path / "clean" / "ingest").iterdir()
    clean_manifest = json.loads((clean / "manifest.json").read_text())
    read = sum(t["read"] for t in clean_manifest["totals"].values())
    stray = logs / "pair_truth.jsonl"
    stray.write_text(
        "".join(json.dumps({"pair_id": f"pp-{i}", "p": 0.5}) + "\n" for i in range(400))
    )
    capsys.readouterr()

    assert main(["ingest", str(logs), "--root", str(tmp_path / "r1"), "--workers", "1"]) == 1

    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (
        f"rlpipe ingest: 400 of the records read were quarantined ({400 / (read + 400):.1%}), "
        "more than max_quarantine_fraction = 5.0%; most common reasons: unknown:unknown_topic=400; "
        f"records on topics that map to no record kind: {stray.resolve()} (topic 'pair_truth', "
        "from its file name: 400 records); map a topic to a record kind in [ingest].topics, or "
        'leave a file out with [ingest].exclude = ["pair_truth.jsonl"] or by naming the log '
        "files to read"
    )

    config = tmp_path / "exclude.toml"
    config.write_text('[ingest]\nexclude = ["pair_truth.jsonl"]\n')
    assert (
        main(
            [
                "ingest",
                "--config",
                str(config),
                str(logs),
                "--root",
                str(tmp_path / "r2"),
                "--workers",
                "1",
            ]
        )
        == 0
    )
    [excluded] = (tmp_path / "r2" / "ingest").iterdir()
    manifest = json.loads((excluded / "manifest.json").read_text())
    assert [s["source"] for s in manifest["sources"]] == [
        s["source"] for s in clean_manifest["sources"]
    ]
    assert manifest["datasets"] == clean_manifest["datasets"]
    assert manifest["totals"] == clean_manifest["totals"]


def test_unknown_topics_under_the_quarantine_limit_are_a_named_warning(intact, tmp_path):
    logs = copy_logs(intact, tmp_path / "logs")
    (logs / "pair_truth.jsonl").write_text('{"pair_id": "pp-1"}\n')

    manifest = ingest(logs, tmp_path)

    assert source(manifest, "pair_truth.jsonl")["unknown_topics"] == {"pair_truth": 1}
    assert manifest["warnings"] == [
        "pair_truth.jsonl: 1 records on topic 'pair_truth' (from its file name) map to no "
        "record kind and are quarantined as unknown_topic; map the topic in [ingest].topics or "
        "leave the file out with [ingest].exclude"
    ]
    check_usable(manifest)


def test_ingest_help_names_every_gate_and_every_number_of_the_loss_section(intact, tmp_path):
    """``rlpipe ingest --help`` says when it exits 1 and what each number of ``loss`` means."""
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices["ingest"]
    text = " ".join(sub.format_help().split())
    for gate in ("max_truncated_files", "max_quarantine_fraction", "max_lost_fraction"):
        assert f"more than [ingest].{gate}" in text
    assert '[ingest].exclude = ["pair_truth.jsonl"]' in text
    manifest = ingest(copy_logs(intact, tmp_path / "logs"), tmp_path)
    words = set(re.findall(r"[a-z_]+", sub.epilog))
    assert set(manifest["loss"]) <= words


def test_exclude_applies_to_files_at_urls_by_name_or_url():
    bucket = f"rlpipe-exclude-{secrets.token_hex(4)}"
    url = f"memory://{bucket}"
    for name in ("a/pair_truth.jsonl", "a/part-0000.mcap", "b/part-0001.mcap"):
        fsspec.filesystem("memory").pipe_file(f"{url}/{name}", b"x")

    def found(*exclude: str) -> list[str]:
        return [u.split(bucket + "/", 1)[1] for u in remote_log_files(url, exclude)]

    assert found() == ["a/pair_truth.jsonl", "a/part-0000.mcap", "b/part-0001.mcap"]
    assert found("pair_truth.jsonl") == ["a/part-0000.mcap", "b/part-0001.mcap"]
    assert found("*/b/*") == ["a/pair_truth.jsonl", "a/part-0000.mcap"]
    with pytest.raises(FileNotFoundError, match=r"no log file not left out by \[ingest\]\.exclude"):
        remote_log_files(f"{url}/b", ["*.mcap"])
