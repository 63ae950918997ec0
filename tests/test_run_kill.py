"""`rlpipe run` killed at random points (SIGKILL to the whole process group, pool workers
included) and started again publishes the same bytes as a run that was never interrupted."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from pipeline.artifacts import ArtifactStore
from tests._lm import tiny_pipeline_toml

REPO_ROOT = Path(__file__).resolve().parents[1]
KILLS = 3
STARTUP_S = 4.0  # a fresh `rlpipe run` process importing torch, transformers, datasets
SEED = int(os.environ.get("RLPIPE_KILL_SEED", "20261218"))


def rlpipe_run(config: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", "run", "--config", str(config)],
        cwd=REPO_ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def artifact_bytes(root: Path) -> dict[str, str]:
    """sha256 of every file of every published artifact, by store-relative path."""
    store = ArtifactStore(root)
    digests = {}
    for stage, fp in store.list():
        for path in sorted(store.path(stage, fp).rglob("*")):
            if path.is_file():
                key = path.relative_to(root).as_posix()
                digests[key] = hashlib.sha256(path.read_bytes()).hexdigest()
    return digests


def test_killed_at_random_points_and_rerun_gives_byte_identical_artifacts(tiny_dag, tmp_path):
    unbroken = tiny_dag.parent / "store"
    runs = [json.loads(p.read_text()) for p in sorted((unbroken / "runs").glob("*.json"))]
    duration = sum(s["duration_s"] for s in runs[0]["stages"]) + STARTUP_S

    config = tmp_path / "killed.toml"
    config.write_text(tiny_pipeline_toml(tmp_path / "killed"))
    # progress accumulates over the kills (finished stages are skipped), so KILLS slices of up
    # to half a run each land at random points spread over the whole DAG
    kill_after = np.random.default_rng(SEED).uniform(1.0, duration / 2, KILLS)
    for seconds in kill_after:
        process = rlpipe_run(config)
        try:
            process.wait(timeout=float(seconds))
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    assert rlpipe_run(config).wait(timeout=600) == 0

    expected = artifact_bytes(unbroken)
    got = artifact_bytes(tmp_path / "killed")
    where = f"killed after {', '.join(f'{s:.1f}' for s in kill_after)} s (seed {SEED})"
    assert sorted(got) == sorted(expected), where
    differing = [path for path in expected if got[path] != expected[path]]
    assert not differing, f"{where}: {differing}"
    assert len({path.split("/")[0] for path in expected}) == 17
