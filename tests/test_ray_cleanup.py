"""``rlpipe run`` on the Ray engine stops the local Ray instance it started before it returns,
whether the run completes or a stage fails after Ray started: no process of it (GCS, raylet,
agents, ``ray::`` workers) is left, and this process is no longer connected."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

import pipeline.io.ingest as ingest_module
from models.distributed import ray_processes
from pipeline.cli import main
from pipeline.io.pool import worker_pool
from tests.test_ray_resume import pipeline_toml

ray = pytest.importorskip("ray")  # the optional `ray` extra


@pytest.mark.parametrize("fail", [False, True], ids=["completed", "failed"])
def test_a_ray_run_leaves_no_process_of_the_ray_instance_it_started(tmp_path, monkeypatch, fail):
    """``rlpipe run ingest``, the simulator's 4 files scanned as Ray Data jobs on 2 workers, its
    Ray instance under a ``RAY_TMPDIR`` of its own; failing, the stage raises as soon as Ray is
    up. The instance's processes are seen while it runs and none is left when ``main``
    returns."""
    ray_tmp = Path(os.environ["RAY_TMPDIR"]) / f"run-{fail:d}"  # the suite's: short socket paths
    ray_tmp.mkdir()
    monkeypatch.setenv("RAY_TMPDIR", str(ray_tmp))
    seen: set[str] = set()

    def pool_on_ray(*args):
        pool = worker_pool(*args)
        seen.update(ray_processes(ray_tmp).values())
        if fail:
            raise RuntimeError("the stage failed after Ray started")
        return pool

    monkeypatch.setattr(ingest_module, "worker_pool", pool_on_ray)
    config = tmp_path / "pipeline.toml"
    toml = pipeline_toml(tmp_path / "store")
    config.write_text(toml.replace("[ingest]\nworkers = 1", "[ingest]\nworkers = 2"))
    assert main(["run", "--config", str(config), "ingest"]) == (1 if fail else 0)
    assert ray_processes(ray_tmp) == {}
    assert not ray.is_initialized()
    assert any("raylet" in command for command in seen), seen
    assert any("gcs_server" in command for command in seen), seen
