"""Runner: DAG order, skip of published artifacts, failures, run records, and kill-safety."""

from __future__ import annotations

import hashlib
import json
import os
import select
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from pydantic import BaseModel

from pipeline.artifacts import ArtifactStore
from pipeline.runner import MissingArtifact, Runner, Stage, StageContext, StageFailed, UnknownStage

REPO_ROOT = Path(__file__).resolve().parents[1]
SLOW_RUN = REPO_ROOT / "tests" / "_artifact_helpers" / "slow_run.py"


class ASection(BaseModel):
    value: int


class BSection(BaseModel):
    offset: int


class Config(BaseModel):
    seed: int = 7
    a: ASection = ASection(value=3)
    b: BSection = BSection(offset=1)


class Pipeline:
    """Stage a writes value * seed; stage b writes a's number plus offset. Counts calls."""

    def __init__(self, fail_b: bool = False) -> None:
        self.calls: Counter[str] = Counter()
        self.fail_b = fail_b

    def a(self, ctx: StageContext) -> None:
        self.calls["a"] += 1
        (ctx.out / "a.txt").write_text(str(ctx.config.value * ctx.seed))

    def b(self, ctx: StageContext) -> None:
        self.calls["b"] += 1
        upstream = int((ctx.inputs["a"] / "a.txt").read_text())
        (ctx.out / "b.txt").write_text(str(upstream + ctx.config.offset))
        if self.fail_b:
            raise RuntimeError("disk full")
        ctx.manifest["upstream_value"] = upstream

    def stages(self) -> list[Stage]:
        return [Stage("a", "a", (), self.a), Stage("b", "b", ("a",), self.b)]

    def runner(self, root: Path, config: Config | None = None, **kwargs) -> Runner:
        kwargs.setdefault("log", lambda line: None)
        return Runner(ArtifactStore(root), self.stages(), config or Config(), **kwargs)


def statuses(record) -> dict[str, str]:
    return {result.name: result.status for result in record.stages}


def fingerprints(record) -> dict[str, str]:
    return {result.name: result.fingerprint for result in record.stages}


def test_first_run_completes_and_second_run_skips_without_calling_stages(tmp_path):
    pipe = Pipeline()
    first = pipe.runner(tmp_path).run()
    assert first.ok and statuses(first) == {"a": "completed", "b": "completed"}
    store = ArtifactStore(tmp_path)
    fp = fingerprints(first)
    assert (store.path("a", fp["a"]) / "a.txt").read_text() == "21"
    assert (store.path("b", fp["b"]) / "b.txt").read_text() == "22"
    manifest = store.read_manifest("b", fp["b"])
    assert manifest["inputs"] == {"a": fp["a"]}
    assert manifest["seed"] == 7 and manifest["config"] == {"offset": 1}
    assert manifest["upstream_value"] == 21

    second = pipe.runner(tmp_path).run()
    assert second.ok and statuses(second) == {"a": "skipped", "b": "skipped"}
    assert fingerprints(second) == fp
    assert pipe.calls == {"a": 1, "b": 1}


def test_changing_upstream_config_reruns_both_stages(tmp_path):
    pipe = Pipeline()
    before = fingerprints(pipe.runner(tmp_path).run())
    changed = pipe.runner(tmp_path, Config(a=ASection(value=4))).run()
    after = fingerprints(changed)
    assert after["a"] != before["a"] and after["b"] != before["b"]
    assert statuses(changed) == {"a": "completed", "b": "completed"}
    assert (ArtifactStore(tmp_path).path("b", after["b"]) / "b.txt").read_text() == "29"
    assert pipe.calls == {"a": 2, "b": 2}


def test_changing_downstream_config_reruns_only_the_downstream_stage(tmp_path):
    pipe = Pipeline()
    before = fingerprints(pipe.runner(tmp_path).run())
    changed = pipe.runner(tmp_path, Config(b=BSection(offset=5))).run()
    assert fingerprints(changed)["a"] == before["a"]
    assert statuses(changed) == {"a": "skipped", "b": "completed"}
    assert pipe.calls == {"a": 1, "b": 2}


def test_seed_and_code_version_are_part_of_every_fingerprint(tmp_path):
    pipe = Pipeline()
    base = fingerprints(pipe.runner(tmp_path).run())
    reseeded = fingerprints(pipe.runner(tmp_path, Config(seed=8)).run())
    new_code = fingerprints(pipe.runner(tmp_path, code_version="0.1.0+other").run())
    for name in ("a", "b"):
        assert len({base[name], reseeded[name], new_code[name]}) == 3
    assert pipe.calls == {"a": 3, "b": 3}


def test_mapping_config_gives_the_same_fingerprints_as_the_model(tmp_path):
    pipe = Pipeline()
    from_model = pipe.runner(tmp_path).plan()
    mapping = {"seed": 7, "a": {"value": 3}, "b": {"offset": 1}}
    from_mapping = pipe.runner(tmp_path, mapping).plan()
    assert [fp for _, fp, _ in from_mapping] == [fp for _, fp, _ in from_model]


def test_target_runs_only_it_and_its_dependencies(tmp_path):
    pipe = Pipeline()
    record = pipe.runner(tmp_path).run(["a"])
    assert statuses(record) == {"a": "completed"}
    record = pipe.runner(tmp_path).run(["b"])
    assert statuses(record) == {"a": "skipped", "b": "completed"}


def test_plan_reports_order_fingerprints_and_existence(tmp_path):
    pipe = Pipeline()
    runner = pipe.runner(tmp_path)
    planned = runner.plan(["b"])
    assert [(stage.name, exists) for stage, _, exists in planned] == [("a", False), ("b", False)]
    record = runner.run()
    assert [(stage.name, fp, exists) for stage, fp, exists in runner.plan()] == [
        (result.name, result.fingerprint, True) for result in record.stages
    ]
    assert pipe.calls == {"a": 1, "b": 1}


def test_force_reruns_existing_stages_with_the_same_result(tmp_path):
    pipe = Pipeline()
    first = pipe.runner(tmp_path).run()
    forced = pipe.runner(tmp_path).run(force=True)
    assert statuses(forced) == {"a": "completed", "b": "completed"}
    assert fingerprints(forced) == fingerprints(first)
    assert pipe.calls == {"a": 2, "b": 2}
    assert ArtifactStore(tmp_path).list() == sorted(fingerprints(first).items())


class Wide(Pipeline):
    """a → b → c, and d on its own (it reads the seed only)."""

    def c(self, ctx: StageContext) -> None:
        self.calls["c"] += 1
        (ctx.out / "c.txt").write_text((ctx.inputs["b"] / "b.txt").read_text() + "!")

    def d(self, ctx: StageContext) -> None:
        self.calls["d"] += 1
        (ctx.out / "d.txt").write_text(str(ctx.seed))

    def runner(self, root: Path, config: Config | None = None, **kwargs) -> Runner:
        kwargs.setdefault("code_version", "0.1.0+test")
        return super().runner(root, config, **kwargs)

    def stages(self) -> list[Stage]:
        return [
            *super().stages(),
            Stage("c", "b", ("b",), self.c),
            Stage("d", "a", (), self.d),
        ]


def plan_lines(runner: Runner) -> dict[str, tuple[bool, tuple[str, ...]]]:
    return {e.stage.name: (e.exists, e.reasons) for e in runner.explain()}


def test_dry_run_names_the_changed_key_and_only_the_stages_downstream_of_it(tmp_path):
    pipe = Wide()
    pipe.runner(tmp_path).run()
    assert plan_lines(pipe.runner(tmp_path)) == {n: (True, ()) for n in "abcd"}
    changed = pipe.runner(tmp_path, Config(b=BSection(offset=5)))
    assert plan_lines(changed) == {
        "a": (True, ()),
        "b": (False, ("config b.offset: 1 -> 5",)),
        "c": (False, ("config b.offset: 1 -> 5", "input b changed")),
        "d": (True, ()),
    }
    reseeded = plan_lines(pipe.runner(tmp_path, Config(seed=8), code_version="0.1.0+other"))
    assert reseeded["a"] == (False, ("seed: 7 -> 8", "code version: 0.1.0+test -> 0.1.0+other"))
    assert reseeded["b"][1][0] == "input a changed"
    assert plan_lines(pipe.runner(tmp_path / "empty"))["a"] == (False, ("no earlier artifact",))
    assert pipe.calls == {n: 1 for n in "abcd"}


def test_dry_run_compares_with_the_last_run_not_an_older_artifact(tmp_path):
    pipe = Wide()
    pipe.runner(tmp_path).run()
    pipe.runner(tmp_path, Config(b=BSection(offset=5))).run()
    back = pipe.runner(tmp_path, Config(b=BSection(offset=9)))
    assert plan_lines(back)["b"] == (False, ("config b.offset: 5 -> 9",))


def test_only_runs_one_stage_on_published_inputs_and_names_a_missing_one(tmp_path):
    pipe = Wide()
    with pytest.raises(MissingArtifact, match=r"stage c needs the a artifact .*run a first"):
        pipe.runner(tmp_path).run(only="c")
    assert pipe.calls == {}
    pipe.runner(tmp_path).run(["b"])
    record = pipe.runner(tmp_path).run(only="c")
    assert statuses(record) == {"a": "skipped", "b": "skipped", "c": "completed", "d": "not_run"}
    assert record.ok, "a stage left out by --only is not a failure"
    assert pipe.calls == {"a": 1, "b": 1, "c": 1}
    with pytest.raises(UnknownStage, match="unknown stage 'e'"):
        pipe.runner(tmp_path).run(only="e")
    with pytest.raises(UnknownStage, match="stage 'd' is not among the stages to run"):
        pipe.runner(tmp_path).run(["c"], only="d")


def test_from_reruns_the_stage_and_everything_downstream_with_identical_artifacts(tmp_path):
    pipe = Wide()
    first = pipe.runner(tmp_path).run()
    before = {r.name: tree_sha256(Path(r.path)) for r in first.stages}
    record = pipe.runner(tmp_path).run(start="b")
    assert statuses(record) == {"a": "skipped", "b": "completed", "c": "completed", "d": "skipped"}
    assert pipe.calls == {"a": 1, "b": 2, "c": 2, "d": 1}
    assert fingerprints(record) == fingerprints(first)
    assert {r.name: tree_sha256(Path(r.path)) for r in record.stages} == before


def test_unknown_target_is_named(tmp_path):
    with pytest.raises(ValueError, match="unknown stage.*: nope"):
        Pipeline().runner(tmp_path).run(["a", "nope"])


def test_unknown_input_and_duplicate_names_are_rejected(tmp_path):
    store = ArtifactStore(tmp_path)
    with pytest.raises(ValueError, match="'b' has unknown input.*: ghost"):
        Runner(store, [Stage("b", "b", ("ghost",), print)], Config())
    with pytest.raises(ValueError, match="duplicate stage name: 'a'"):
        Runner(store, [Stage("a", "a", (), print), Stage("a", "b", (), print)], Config())


def test_cycle_is_rejected_naming_its_stages(tmp_path):
    stages = [
        Stage("a", "a", ("c",), print),
        Stage("b", "b", ("a",), print),
        Stage("c", "a", ("b",), print),
    ]
    with pytest.raises(ValueError, match="cycle: a -> c -> b -> a"):
        Runner(ArtifactStore(tmp_path), stages, Config())


def test_missing_config_section_is_named(tmp_path):
    stages = [Stage("a", "train", (), print)]
    with pytest.raises(ValueError, match="no section 'train' for stage 'a'"):
        Runner(ArtifactStore(tmp_path), stages, Config()).plan()


def test_failure_stops_the_run_and_keeps_the_error(tmp_path):
    pipe = Pipeline(fail_b=True)
    stages = pipe.stages() + [Stage("c", "a", ("b",), pipe.a)]
    runner = Runner(ArtifactStore(tmp_path), stages, Config(), log=lambda line: None)
    record = runner.run()
    assert not record.ok
    assert statuses(record) == {"a": "completed", "b": "failed", "c": "not_run"}
    failed = record.stages[1]
    assert failed.error == "RuntimeError: disk full"
    store = ArtifactStore(tmp_path)
    assert not store.exists("b", failed.fingerprint)
    assert not Path(failed.path).exists()
    assert list(store.staging_root.iterdir()) == []
    assert pipe.calls == {"a": 1, "b": 1}


def test_raise_on_failure_raises_with_the_written_record(tmp_path):
    pipe = Pipeline(fail_b=True)
    with pytest.raises(StageFailed, match="stage 'b' failed.*disk full") as raised:
        pipe.runner(tmp_path).run(raise_on_failure=True)
    record = raised.value.record
    assert statuses(record) == {"a": "completed", "b": "failed"}
    assert (tmp_path / "runs" / f"{record.run_id}.json").is_file()


def test_run_record_file_lists_each_stage(tmp_path):
    pipe = Pipeline()
    record = pipe.runner(tmp_path, code_version="0.1.0+abc").run()
    files = list((tmp_path / "runs").iterdir())
    assert [path.name for path in files] == [f"{record.run_id}.json"]
    saved = json.loads(files[0].read_text())
    assert saved["run_id"] == record.run_id
    assert saved["code_version"] == "0.1.0+abc"
    assert saved["started_at"] <= saved["finished_at"]
    assert [
        (stage["name"], stage["fingerprint"], stage["status"], stage["error"])
        for stage in saved["stages"]
    ] == [(name, fp, "completed", None) for name, fp in fingerprints(record).items()]
    assert all(stage["duration_s"] >= 0 for stage in saved["stages"])
    assert saved["stages"][1]["path"] == str(
        ArtifactStore(tmp_path).path("b", record.stages[1].fingerprint)
    )


def test_log_prints_one_line_per_stage(tmp_path):
    lines: list[str] = []
    pipe = Pipeline()
    pipe.runner(tmp_path, log=lines.append).run()
    pipe.runner(tmp_path, log=lines.append).run()
    assert len(lines) == 4
    assert lines[0].startswith("[run] a ") and " completed in " in lines[0]
    assert lines[3].startswith("[run] b ") and lines[3].endswith("skipped (artifact exists)")


def slow_run_env(delay_s: float, pause_at: str = "") -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    env["SLOW_RUN_DELAY_S"] = str(delay_s)
    env["SLOW_RUN_PAUSE_AT"] = pause_at
    env["SLOW_RUN_CODE_VERSION"] = "0.1.0+killtest"
    return env


def slow_run_to_completion(root: Path) -> dict:
    done = subprocess.run(
        [sys.executable, str(SLOW_RUN), str(root)],
        cwd=REPO_ROOT,
        env=slow_run_env(0),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


def wait_for_marker(process: subprocess.Popen, marker: bytes, timeout_s: float = 20) -> None:
    seen = b""
    deadline = time.monotonic() + timeout_s
    while marker not in seen.splitlines():
        ready, _, _ = select.select([process.stdout], [], [], max(0, deadline - time.monotonic()))
        chunk = os.read(process.stdout.fileno(), 4096) if ready else b""
        if not chunk:
            raise AssertionError(f"no {marker!r} from the run; got {seen!r}")
        seen += chunk


def tree_sha256(root: Path) -> dict[str, str]:
    return {
        path.relative_to(root).as_posix(): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(root.rglob("*"))
        if path.is_file()
    }


@pytest.fixture(scope="module")
def never_killed(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("never-killed")
    record = slow_run_to_completion(root)
    assert [stage["status"] for stage in record["stages"]] == ["completed", "completed"]
    return root


@pytest.mark.parametrize("marker", ["WRITING", "HALFWAY", "MANIFEST", "RENAME"])
def test_killed_run_leaves_no_partial_artifact_and_rerun_is_identical(
    tmp_path, never_killed, marker
):
    process = subprocess.Popen(
        [sys.executable, str(SLOW_RUN), str(tmp_path)],
        cwd=REPO_ROOT,
        env=slow_run_env(0.01, pause_at=marker),
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        bufsize=0,
    )
    try:
        wait_for_marker(process, marker.encode())
        process.send_signal(signal.SIGKILL)
    finally:
        process.kill()
        process.wait()
        process.stdout.close()
    assert process.returncode == -signal.SIGKILL

    store = ArtifactStore(tmp_path)
    reference = ArtifactStore(never_killed)
    assert store.list() == reference.list("prepare")
    assert not any((tmp_path / "slow").glob("*"))
    leftovers = list(store.staging_root.iterdir())
    assert [path.name.split("-")[-2] for path in leftovers] == [str(process.pid)]
    assert (leftovers[0] / "manifest.json").exists() == (marker == "RENAME")
    assert not (tmp_path / "runs").exists()

    record = slow_run_to_completion(tmp_path)
    assert [(stage["name"], stage["status"]) for stage in record["stages"]] == [
        ("prepare", "skipped"),
        ("slow", "completed"),
    ]
    assert store.list() == reference.list()
    for stage, fp in reference.list():
        ours, theirs = store.path(stage, fp), reference.path(stage, fp)
        assert (ours / "manifest.json").read_bytes() == (theirs / "manifest.json").read_bytes()
        assert tree_sha256(ours) == tree_sha256(theirs)
    slow_fp = record["stages"][1]["fingerprint"]
    assert store.read_manifest("slow", slow_fp)["chunks"] == 40
    assert list(store.staging_root.iterdir()) == []
