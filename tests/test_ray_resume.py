"""The CQL stage on 2 Ray Train workers, SIGKILLed (the whole process group: driver, Ray's
services and the training workers) after a resume checkpoint and started again, publishes the
bytes of an uninterrupted 2-worker run and leaves nothing behind: no staging or scratch
directory, no resume state, no Ray process."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from models.distributed import OWNER_FILE, OwnerError, claim, end_processes, member, ray_processes
from models.state import META_FILE
from pipeline.artifacts import STAGING_DIR, ArtifactStore
from pipeline.cli import main
from tests.test_run_kill import REPO_ROOT, SEED, artifact_bytes

STEPS, CHECKPOINT_EVERY = 300, 20


def pipeline_toml(root: Path) -> str:
    return (
        f'[run]\nroot = "{root}"\nengine = "ray"\n'
        "[simulate]\nsessions = 20\nprompts = 4\npairs = 4\n"
        "[ingest]\nworkers = 1\n"
        '[offline]\nalgos = ["cql"]\n'
        f"[offline.loop]\nworkers = 2\nsteps = {STEPS}\nlog_every = 10\n"
        f"checkpoint_every = {CHECKPOINT_EVERY}\neval_every = 100\n"
        "selection_fqe_steps = 50\nselection_fqe_hidden_sizes = [8]\n"
        "[offline.cql]\nhidden_sizes = [16]\nbatch_size = 32\n"
    )


def train_cql(config: Path, ray_tmp: Path) -> subprocess.Popen:
    """``rlpipe run --only train_cql`` in its own process group, its Ray instance under
    ``ray_tmp`` (where every Ray process it starts keeps its log files open)."""
    ray_tmp.mkdir()
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "run",
            "--config",
            str(config),
            "--only",
            "train_cql",
        ],
        cwd=REPO_ROOT,
        env={**os.environ, "RAY_TMPDIR": str(ray_tmp)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def wait_for(condition, timeout: float, process: subprocess.Popen | None = None):
    """``condition()`` once it is true (polled), or its last value after ``timeout`` seconds;
    fails if ``process`` exits first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        assert process is None or process.poll() is None, f"exited with {process.returncode}"
        time.sleep(0.05)
    return condition()


def no_ray_left(ray_tmp: Path, timeout: float = 60) -> bool:
    return bool(wait_for(lambda: not ray_processes(ray_tmp), timeout))


def test_killed_after_a_resume_checkpoint_the_ray_train_stage_resumes_to_the_same_bytes(
    tmp_path, monkeypatch
):
    """The uninterrupted run and the killed one side by side; after the kill Ray's workers,
    which are outside the killed process group, must exit by themselves before the state is
    read, and the rerun resumes from the last checkpoint they wrote."""
    monkeypatch.setenv("RLPIPE_ANON_KEY", os.environ.get("RLPIPE_ANON_KEY", "test-key"))
    stores = {name: tmp_path / name for name in ("unbroken", "killed")}
    configs = {name: tmp_path / f"{name}.toml" for name in stores}
    for name, store in stores.items():
        configs[name].write_text(pipeline_toml(store))
    assert main(["run", "--config", str(configs["unbroken"]), "ingest"]) == 0
    shutil.copytree(stores["unbroken"], stores["killed"])
    ray_tmp = Path(os.environ["RAY_TMPDIR"])  # the suite's (conftest): socket paths stay short
    staging = stores["killed"] / STAGING_DIR
    runs: list[subprocess.Popen] = []
    try:
        runs.append(train_cql(configs["unbroken"], ray_tmp / "unbroken"))
        runs.append(train_cql(configs["killed"], ray_tmp / "killed"))
        try:
            assert wait_for(lambda: list(staging.glob(f"*.resume/{META_FILE}")), 300, runs[1])
            time.sleep(np.random.default_rng(SEED).uniform(0.0, 1.0))
        finally:
            os.killpg(runs[1].pid, signal.SIGKILL)
            runs[1].wait()
        assert runs[1].returncode == -signal.SIGKILL
        assert no_ray_left(ray_tmp / "killed")
        assert ArtifactStore(stores["killed"]).list("train_cql") == []
        (state,) = [p for p in staging.glob("*.resume*") if (p / META_FILE).is_file()]
        checkpoint = json.loads((state / META_FILE).read_text())["step"]
        assert 0 < checkpoint < STEPS and checkpoint % CHECKPOINT_EVERY == 0

        runs.append(train_cql(configs["killed"], ray_tmp / "resumed"))
        assert runs[2].wait(timeout=300) == 0
        assert runs[0].wait(timeout=300) == 0
        assert no_ray_left(ray_tmp / "unbroken") and no_ray_left(ray_tmp / "resumed")
    finally:
        for run in runs:
            if run.poll() is None:
                os.killpg(run.pid, signal.SIGKILL)
                run.wait()
        for name in ("unbroken", "killed", "resumed"):
            end_processes(ray_tmp / name, 60)
            shutil.rmtree(ray_tmp / name, ignore_errors=True)

    expected, got = (artifact_bytes(store) for store in stores.values())
    assert sorted(got) == sorted(expected)
    assert [path for path in expected if got[path] != expected[path]] == []
    assert any(path.startswith("train_cql/") for path in expected)
    record = json.loads(max((stores["killed"] / "runs").glob("*.json")).read_text())
    (stage,) = [s for s in record["stages"] if s["name"] == "train_cql"]
    assert stage["runtime"]["resumed_from_step"] == checkpoint
    assert sorted(os.listdir(staging)) == []
    assert sorted(p.name for p in (stores["killed"] / "train_cql").iterdir()) == sorted(
        p.name for p in (stores["unbroken"] / "train_cql").iterdir()
    )


def hold_shared(path: Path) -> subprocess.Popen:
    """A process that holds ``path`` locked shared, as a training worker does, until killed."""
    code = (
        "import fcntl, os, sys; fd = os.open(sys.argv[1], os.O_RDONLY); "
        "fcntl.flock(fd, fcntl.LOCK_SH); print('held', flush=True); sys.stdin.read()"
    )
    child = subprocess.Popen(
        [sys.executable, "-c", code, str(path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE
    )
    assert child.stdout.readline() == b"held\n"
    return child


def test_a_run_waits_for_the_live_workers_of_a_killed_run_and_supersedes_the_others(tmp_path):
    """A killed driver's lock goes with it; a worker of its run still alive keeps the next run
    from starting until it exits; a worker of that run that starts late is refused."""
    driver, old = claim(tmp_path)
    worker = hold_shared(tmp_path / OWNER_FILE)
    os.close(driver)
    try:
        with pytest.raises(OwnerError, match="still hold it after 0.3 s"):
            claim(tmp_path, timeout=0.3)
    finally:
        worker.kill()
        worker.wait()
    driver, new = claim(tmp_path, timeout=5)
    try:
        assert new != old and (tmp_path / OWNER_FILE).read_text() == new
        with pytest.raises(OwnerError, match="a later run of this stage owns it"):
            with member(tmp_path, old):
                pytest.fail("a superseded worker ran")
        with member(tmp_path, new):
            with member(tmp_path, new):
                pass
    finally:
        os.close(driver)
