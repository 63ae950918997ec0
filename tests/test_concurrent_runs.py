"""Two runs on one root: a stage builds under a lock on its (stage, fingerprint), so a second
run waits and reuses the first's artifact (or, with --no-wait, names the holder), concurrent
runs publish exactly the bytes of a solo run, and a killed holder never blocks the next run."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from pipeline.artifacts import ArtifactLocked, ArtifactStore
from pipeline.cli import main
from pipeline.runner import Runner, Stage, StageContext
from tests.test_run_kill import artifact_bytes

REPO_ROOT = Path(__file__).resolve().parents[1]
FP = "0123456789abcdef0123"
HOLD_LOCK = (
    "import sys\n"
    "from pipeline.artifacts import ArtifactStore\n"
    "with ArtifactStore(sys.argv[1]).lock('train', sys.argv[2]):\n"
    "    print('LOCKED', flush=True)\n"
    "    sys.stdin.readline()\n"
)
TINY = (
    "[simulate]\nsessions = 40\nprompts = 3\npairs = 6\n"
    "[offline.loop]\nsteps = {steps}\nlog_every = 1\ncheckpoint_every = 4\n"
    "selection_fqe_steps = 20\n"
    "[offline.iql]\nhidden_sizes = [8]\n"
)


def tiny_config(directory: Path, root: Path, steps: int = 12) -> Path:
    config = directory / f"{root.name}.toml"
    config.write_text(f'[run]\nroot = "{root}"\n' + TINY.format(steps=steps))
    return config


def hold_lock(root: Path, fp: str = FP) -> subprocess.Popen:
    """A process that holds the lock of train/<fp> until a line arrives on its stdin."""
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(root), fp],
        cwd=REPO_ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout.readline() == "LOCKED\n"
    return holder


def rlpipe(*argv: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", *argv],
        cwd=REPO_ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def together(*commands: tuple[str, ...]) -> list[str]:
    """Start every command at once; each one's stderr once all exited 0."""
    processes = [rlpipe(*argv) for argv in commands]
    logs = [process.communicate(timeout=300)[1] for process in processes]
    for process, log in zip(processes, logs, strict=True):
        assert process.returncode == 0, log
    return logs


def statuses(root: Path) -> dict[str, list[str]]:
    """Each stage's statuses over every run record of the store, sorted."""
    found: dict[str, list[str]] = {}
    for path in (root / "runs").glob("*.json"):
        for stage in json.loads(path.read_text())["stages"]:
            found.setdefault(stage["name"], []).append(stage["status"])
    return {name: sorted(values) for name, values in found.items()}


def leftovers(root: Path) -> list[str]:
    """What runs that finished left beside the artifacts: nothing, when all went well."""
    return sorted(p.name for d in (".staging", ".locks") for p in (root / d).glob("*"))


@pytest.fixture(scope="module")
def solo(tmp_path_factory) -> Path:
    """simulate, ingest and train_iql run alone, once: the store whose bytes others match."""
    directory = tmp_path_factory.mktemp("solo")
    config = tiny_config(directory, directory / "store")
    assert main(["run", "--config", str(config), "train_iql"]) == 0
    return directory / "store"


# ---- the lock itself -------------------------------------------------------------------------
def test_without_wait_a_second_process_fails_at_once_naming_the_holder(tmp_path):
    holder = hold_lock(tmp_path)
    try:
        with pytest.raises(ArtifactLocked) as caught:
            with ArtifactStore(tmp_path).lock("train", FP, wait=False):
                pass
    finally:
        holder.communicate("\n", timeout=20)
    message = str(caught.value)
    assert message.startswith(
        f"another run is building train/{FP} (pid {holder.pid} on {socket.gethostname()}, started "
    )
    assert "\n" not in message


def test_a_waiting_process_names_the_holder_once_and_gets_the_lock_when_it_lets_go(tmp_path):
    holder = hold_lock(tmp_path)
    seen = []

    def waiting(who) -> None:
        seen.append(who)
        holder.stdin.write("\n")  # the holder lets go (and removes its lock file) only now
        holder.stdin.flush()

    with ArtifactStore(tmp_path).lock("train", FP, on_wait=waiting) as held:
        assert holder.wait(timeout=20) == 0
        record = json.loads(held.path.read_text())
    assert [who.pid for who in seen] == [holder.pid]
    assert seen[0].host == socket.gethostname()
    assert held.waited_for == seen[0]
    assert (record["pid"], record["stage"], record["fingerprint"]) == (os.getpid(), "train", FP)
    assert not held.path.exists()


def test_the_lock_of_a_killed_process_does_not_block_the_next(tmp_path):
    holder = hold_lock(tmp_path)
    holder.send_signal(signal.SIGKILL)
    holder.wait(timeout=20)
    lock_file = tmp_path / ".locks" / f"train-{FP}.lock"
    assert json.loads(lock_file.read_text())["pid"] == holder.pid  # stale, never removed
    with ArtifactStore(tmp_path).lock("train", FP, wait=False) as held:
        assert held.waited_for is None
        assert json.loads(lock_file.read_text())["pid"] == os.getpid()
    assert not lock_file.exists()


def test_locks_of_different_artifacts_do_not_conflict(tmp_path):
    holder = hold_lock(tmp_path)
    try:
        with ArtifactStore(tmp_path).lock("train", "f" * 20, wait=False) as held:
            assert held.waited_for is None
    finally:
        holder.communicate("\n", timeout=20)


# ---- the runner under the lock ---------------------------------------------------------------
class Blocking:
    """One stage that signals when it starts and finishes only when released; counts calls."""

    def __init__(self) -> None:
        self.calls = 0
        self.started, self.release = threading.Event(), threading.Event()

    def build(self, ctx: StageContext) -> None:
        self.calls += 1
        self.started.set()
        assert self.release.wait(timeout=20)
        (ctx.out / "out.txt").write_text("built once")

    def runner(self, root: Path, log: list[str], wait: bool = True) -> Runner:
        stages = [Stage("build", "build", (), self.build)]
        config = {"seed": 1, "build": {"n": 1}}
        return Runner(ArtifactStore(root), stages, config, log=log.append, wait=wait)


def run_beside_a_first_run(tmp_path: Path, force: bool) -> tuple[list[str], list[str], Blocking]:
    """A first run starts building; a second (``force``) starts while it holds the lock."""
    stage, first_log, second_log = Blocking(), [], []
    first = threading.Thread(target=lambda: stage.runner(tmp_path, first_log).run())
    first.start()
    assert stage.started.wait(timeout=20)
    second = []
    thread = threading.Thread(
        target=lambda: second.append(stage.runner(tmp_path, second_log).run(force=force))
    )
    thread.start()
    deadline = time.monotonic() + 20
    while not second_log and time.monotonic() < deadline:
        time.sleep(0.01)
    stage.release.set()
    first.join(timeout=20)
    thread.join(timeout=20)
    assert [result.status for result in second[0].stages] == ["skipped"]
    return first_log, second_log, stage


@pytest.mark.parametrize("force", [False, True])
def test_a_second_run_waits_then_skips_what_the_first_published(tmp_path, force):
    first_log, second_log, stage = run_beside_a_first_run(tmp_path, force)
    assert stage.calls == 1
    assert first_log[0].startswith("[run] build ") and " completed in " in first_log[0]
    holder = f"pid {os.getpid()} on {socket.gethostname()}, started "
    assert len(second_log) == 2
    assert second_log[0].startswith("[run] build ")
    assert f"…  waiting for the run building it ({holder}" in second_log[0]
    assert f"…  skipped (published by the run it waited for: {holder}" in second_log[1]
    assert leftovers(tmp_path) == []


def test_a_second_run_without_wait_fails_in_one_line_naming_the_holder(tmp_path):
    stage, first_log, second_log = Blocking(), [], []
    first = threading.Thread(target=lambda: stage.runner(tmp_path, first_log).run())
    first.start()
    assert stage.started.wait(timeout=20)
    try:
        record = stage.runner(tmp_path, second_log, wait=False).run()
    finally:
        stage.release.set()
        first.join(timeout=20)
    (result,) = record.stages
    assert result.status == "failed" and stage.calls == 1
    assert f"(pid {os.getpid()} on {socket.gethostname()}, started " in result.error
    (line,) = second_log
    assert line.startswith(f"[run] build {result.fingerprint[:8]}…  failed in ")
    assert line.endswith(f"s: {result.error}") and "\n" not in line


# ---- real `rlpipe` processes -----------------------------------------------------------------
def test_two_concurrent_runs_of_a_training_stage_publish_the_bytes_of_a_solo_run(solo, tmp_path):
    root = tmp_path / "store"
    config = str(tiny_config(tmp_path, root))
    logs = together(
        ("run", "--config", config, "train_iql"), ("run", "--config", config, "train_iql")
    )
    assert artifact_bytes(root) == artifact_bytes(solo)
    assert len(artifact_bytes(root)) > 0
    # each stage was built by one run and reused by the other, never built twice
    assert statuses(root) == {
        name: ["completed", "skipped"] for name in ("simulate", "ingest", "train_iql")
    }
    assert any("skipped" in log for log in logs)
    metrics = next((root / "train_iql").glob("*/metrics.jsonl")).read_text().splitlines()
    assert [json.loads(line)["step"] for line in metrics] == list(range(1, 13))
    assert leftovers(root) == []


def test_two_concurrent_ingests_publish_the_bytes_of_a_solo_ingest(solo, tmp_path):
    logs_dir = next((solo / "simulate").glob("*/logs"))
    config = tiny_config(tmp_path, tmp_path / "unused")
    alone = tmp_path / "alone"
    assert main(["ingest", "--config", str(config), "--root", str(alone), str(logs_dir)]) == 0
    root = tmp_path / "store"
    argv = ("ingest", "--config", str(config), "--root", str(root), str(logs_dir))
    together(argv, argv)
    assert artifact_bytes(root) == artifact_bytes(alone)
    assert [stage for stage, _ in ArtifactStore(root).list()] == ["ingest"]
    assert statuses(root) == {"ingest": ["completed", "skipped"]}
    assert leftovers(root) == []


def test_a_run_killed_while_holding_its_lock_does_not_block_the_next_run(solo, tmp_path):
    root = tmp_path / "store"
    shutil.copytree(solo, root, ignore=shutil.ignore_patterns("train_iql", "runs"))
    config = str(tiny_config(tmp_path, root, steps=400))
    process = rlpipe("run", "--config", config, "train_iql")
    lock_file = None
    deadline = time.monotonic() + 120
    while lock_file is None and time.monotonic() < deadline:
        for path in (root / ".locks").glob("train_iql-*.lock"):
            try:
                if json.loads(path.read_text())["pid"] == process.pid:
                    lock_file = path
            except (OSError, ValueError):
                pass
        time.sleep(0.02)
    os.killpg(process.pid, signal.SIGKILL)
    process.communicate(timeout=20)
    assert lock_file is not None and lock_file.exists()
    assert ArtifactStore(root).list("train_iql") == []
    assert main(["run", "--no-wait", "--config", config, "train_iql"]) == 0
    assert statuses(root)["train_iql"] == ["completed"]
    assert len(ArtifactStore(root).list("train_iql")) == 1


HOLD_OUTPUT = (
    "import sys\n"
    "from pathlib import Path\n"
    "from pipeline.cli.common import write_atomically\n"
    "def write(tmp):\n"
    "    (tmp / 'weights').write_text('first')\n"
    "    print('WRITING', flush=True)\n"
    "    sys.stdin.readline()\n"
    "write_atomically(Path(sys.argv[1]), False, write, scratch=Path(sys.argv[1] + '.resume'))\n"
)


def test_two_writers_of_one_output_directory_take_turns(tmp_path, capsys):
    """`rlpipe train --out X` and the other direct outputs hold a lock beside X: a second writer
    waits while the first writes (and may not touch X.resume), then finds X and refuses it
    without --force; with it, it replaces X whole."""
    out = tmp_path / "policy"
    resume = tmp_path / "policy.resume"
    resume.mkdir()
    first = subprocess.Popen(
        [sys.executable, "-c", HOLD_OUTPUT, str(out)],
        cwd=REPO_ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert first.stdout.readline() == "WRITING\n"
        from pipeline.cli.common import write_atomically
        from pipeline.config import ConfigError

        errors = []

        def second(overwrite: bool) -> None:
            try:
                write_atomically(out, overwrite, lambda tmp: (tmp / "weights").write_text("2nd"))
            except ConfigError as error:
                errors.append(str(error))

        waiter = threading.Thread(target=second, args=(False,))
        waiter.start()
        said, deadline = "", time.monotonic() + 60
        while "waiting" not in said and time.monotonic() < deadline:
            time.sleep(0.05)
            said += capsys.readouterr().err
        assert waiter.is_alive() and not out.exists()
        first.stdin.write("go\n")
        first.stdin.flush()
        assert first.wait(timeout=60) == 0
        waiter.join(timeout=60)
    finally:
        first.kill()
    assert errors == [f"{out}: exists and is not empty (pass --force to replace it)"]
    assert (out / "weights").read_text() == "first" and not resume.exists()
    assert said.startswith(f"rlpipe: waiting for the process writing {out} (pid {first.pid} on ")
    second(True)
    assert (out / "weights").read_text() == "2nd"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy"]
