"""`[run].engine = "ray"`: ingest's phases as Ray tasks on a local Ray cluster started inside the
test give the datasets, quarantine and accounting of the local process pool, on logs with
record and file faults injected."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import ray

import pipeline.io.ingest as ingest_module
from pipeline.cli import main
from pipeline.cli.common import runner_for
from pipeline.config import parse_config
from pipeline.io.pool import worker_pool


@pytest.fixture(scope="module")
def ray_cluster():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def faulty_logs(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("faulty") / "logs"
    argv = ["simulate", "--out", str(out), "--sessions", "60", "--files", "4", "--quiet"]
    faults = ["--faults-duplicate", "0.02", "--faults-schema-violation", "0.02"]
    faults += ["--faults-truncated-files", "1", "--faults-bad-crc-files", "1"]
    assert main([*argv, "--prompts", "10", "--pairs", "20", *faults]) == 0
    return out


def ingest_manifest(logs: Path, root: Path, engine: str) -> dict:
    config = parse_config(
        {
            "run": {"root": str(root), "engine": engine},
            "ingest": {"sources": [str(logs)], "workers": 2, "max_lost_fraction": 0.5},
        }
    )
    runner = runner_for(config, None)
    (result,) = runner.run(["ingest"]).stages
    assert result.status == "completed", result.error
    return json.loads((Path(result.path) / "manifest.json").read_text())


def test_ray_ingest_matches_the_local_pool_on_faulty_logs(
    ray_cluster, faulty_logs, tmp_path, monkeypatch
):
    pools = []

    def recorded(*args):
        pools.append(worker_pool(*args))
        return pools[-1]

    monkeypatch.setattr(ingest_module, "worker_pool", recorded)
    local = ingest_manifest(faulty_logs, tmp_path / "local", "local")
    on_ray = ingest_manifest(faulty_logs, tmp_path / "ray", "ray")
    assert [type(p).__module__ for p in pools] == [
        "multiprocessing.pool",
        "ray.util.multiprocessing.pool",
    ]
    assert on_ray["fingerprint"] == local["fingerprint"]  # the engine is not in the fingerprint
    assert on_ray["datasets"] == local["datasets"]  # every split's content fingerprint
    for key in ("totals", "sources", "quarantine", "file_issues", "episodes", "splits"):
        assert on_ray[key] == local[key], key
    assert on_ray["files"] == local["files"]  # byte-identical artifacts
    assert local["quarantine"]["by_reason"]["interaction.step:schema_violation"] > 0
    assert local["totals"]["interaction.step"]["duplicates"] > 0 and local["file_issues"]
    assert ray.is_initialized()


def test_the_ray_pool_runs_jobs_in_order_on_the_cluster(ray_cluster):
    pool = worker_pool("ray", 2)
    try:
        assert list(pool.imap(abs, [-3, 1, -2, 5])) == [3, 1, 2, 5]
        nodes = pool.map(lambda _: ray.get_runtime_context().get_node_id(), range(2))
        assert set(nodes) == {ray.get_runtime_context().get_node_id()}
    finally:
        pool.terminate()
    assert worker_pool("ray", 1) is None
