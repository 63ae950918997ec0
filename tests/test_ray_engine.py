"""Ray, on a local cluster started inside the tests: ingest's phases on Ray Data give the
datasets, quarantine and accounting of the local process pool on logs with faults injected,
and an offline learner trained by 2 Ray Train workers (DDP, gloo) follows the single process."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import pipeline.io.ingest as ingest_module
from models.offline.config import CQLConfig, LoopConfig
from models.offline.data import ActionSpace, Transitions
from models.offline.distributed import fit_data_parallel
from models.offline.policy import OfflinePolicy
from models.offline.replay import Batch, shard
from models.offline.train import fit
from pipeline.cli import main
from pipeline.cli.common import runner_for
from pipeline.config import parse_config
from pipeline.io.pool import RayDataPool, ordered_map, worker_pool

ray = pytest.importorskip("ray")  # the optional `ray` extra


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
            "ingest": {
                "sources": [str(logs)],
                "workers": 2,
                "max_lost_fraction": 0.5,
                "max_truncated_files": 1,
            },
        }
    )
    runner = runner_for(config, None)
    (result,) = runner.run(["ingest"]).stages
    assert result.status == "completed", result.error
    return json.loads((Path(result.path) / "manifest.json").read_text())


def test_ray_ingest_matches_the_local_pool_on_faulty_logs(
    ray_cluster, faulty_logs, tmp_path, monkeypatch
):
    pools, ray_jobs = [], []

    def recorded(*args):
        pools.append(worker_pool(*args))
        if isinstance(pools[-1], RayDataPool):
            imap = pools[-1].imap

            def counted(fn, jobs):
                jobs = list(jobs)
                ray_jobs.append(len(jobs))
                return imap(fn, jobs)

            pools[-1].imap = counted
        return pools[-1]

    monkeypatch.setattr(ingest_module, "worker_pool", recorded)
    local = ingest_manifest(faulty_logs, tmp_path / "local", "local")
    on_ray = ingest_manifest(faulty_logs, tmp_path / "ray", "ray")
    assert [type(p).__name__ for p in pools] == ["Pool", "RayDataPool"]
    assert ray_jobs[0] == 4  # the scan of every file was a Ray Data job
    assert on_ray["fingerprint"] == local["fingerprint"]  # the engine is not in the fingerprint
    assert on_ray["datasets"] == local["datasets"]  # every split's content fingerprint
    for key in ("totals", "sources", "quarantine", "file_issues", "episodes", "splits"):
        assert on_ray[key] == local[key], key
    assert on_ray["files"] == local["files"]  # byte-identical artifacts
    assert local["quarantine"]["by_reason"]["interaction.step:schema_violation"] > 0
    assert local["totals"]["interaction.step"]["duplicates"] > 0 and local["file_issues"]
    assert ray.is_initialized()


def test_ray_data_runs_the_jobs_in_job_order_on_the_cluster_and_reraises_a_failure(ray_cluster):
    """Results come back in job order though they finish out of order; every job is a Ray
    task on this cluster; a job that raises re-raises its own exception, in its turn, with the
    worker's traceback as the cause."""
    import os
    import time

    def sleep_then_say(seconds: float) -> tuple[float, float, int]:
        time.sleep(seconds)
        return seconds, time.monotonic(), os.getpid()

    def fails_on_two(x: int) -> int:
        if x == 2:
            raise ValueError(f"job {x} is bad")
        return 10 * x

    pool = worker_pool("ray", 2)
    assert isinstance(pool, RayDataPool)
    assert list(ordered_map(abs, [(-3,), (1,), (-2,), (5,)], pool, "abs", False)) == [3, 1, 2, 5]
    durations = [1.5, 0.0, 0.0, 0.0, 0.0]
    results = pool.map(sleep_then_say, durations)
    assert [seconds for seconds, _, _ in results] == durations
    assert results[0][1] > results[-1][1]  # the first job finished last
    assert len({pid for _, _, pid in results}) == 2 and os.getpid() not in {r[2] for r in results}
    nodes = pool.map(lambda _: ray.get_runtime_context().get_node_id(), range(2))
    assert set(nodes) == {ray.get_runtime_context().get_node_id()}
    failing = pool.imap(fails_on_two, range(4))
    assert [next(failing), next(failing)] == [0, 10]
    with pytest.raises(ValueError, match="^job 2 is bad$") as raised:
        next(failing)
    assert "in fails_on_two" in str(raised.value.__cause__)
    assert pool.map(abs, []) == []
    pool.terminate()
    pool.join()
    assert worker_pool("ray", 1) is None


def test_ray_data_runs_on_the_existing_cluster_at_ray_address(ray_cluster):
    """Another driver given ``ray_address`` joins this cluster instead of starting its own Ray:
    its jobs run on this cluster's node, in order; ``release_ray`` then only disconnects it."""
    import subprocess

    code = (
        "import json, sys, ray\n"
        "from models.distributed import release_ray\n"
        "from pipeline.io.pool import worker_pool\n"
        "pool = worker_pool('ray', 2, sys.argv[1])\n"
        "node = lambda x: (abs(x), ray.get_runtime_context().get_node_id())\n"
        "print(json.dumps([pool.map(node, [-1, -2, 3]), release_ray(), ray.is_initialized()]))\n"
    )
    context = ray.get_runtime_context()
    driver = subprocess.run(
        [sys.executable, "-c", code, context.gcs_address],
        cwd=Path(__file__).resolve().parents[1],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert driver.returncode == 0, driver.stderr
    node = context.get_node_id()
    assert json.loads(driver.stdout) == [[[1, node], [2, node], [3, node]], [], False]
    assert worker_pool("ray", 2).map(abs, [-4]) == [4]  # leaving did not stop this cluster


def small_transitions(n: int = 2000, seed: int = 0) -> Transitions:
    """Random 4-feature states, 3 actions, reward = feature 0 when action 1 is taken."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 4)).astype(np.float32)
    action = rng.integers(3, size=n)
    return Transitions(
        obs=obs,
        action=action,
        reward=(obs[:, 0] * (action == 1)).astype(np.float32),
        next_obs=np.roll(obs, -1, 0),
        terminated=np.zeros(n, bool),
        truncated=np.zeros(n, bool),
        has_next_obs=np.ones(n, bool),
        episode=np.arange(n) // 20,
        action_space=ActionSpace("discrete", n=3),
    )


def test_cql_on_two_ray_train_workers_follows_the_single_process_run(ray_cluster, tmp_path):
    """DDP (gloo) over 2 Ray Train workers, each on half of the same 64-row batches: the loss
    curve and the final weights of a single process on the whole batches, to float32 rounding."""
    data = small_transitions()
    config = CQLConfig(hidden_sizes=[32, 32], batch_size=64)
    loop = LoopConfig(steps=60, log_every=10, seed=3)
    single = fit("cql", data, config, loop, metrics_path=tmp_path / "single.jsonl")
    run = fit_data_parallel("cql", data, config, loop, 2, tmp_path / "ddp")
    parallel = run.policy
    ours = [json.loads(x) for x in (tmp_path / "single.jsonl").read_text().splitlines()]
    theirs = [json.loads(x) for x in (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in theirs] == [10, 20, 30, 40, 50, 60]
    for a, b in zip(ours, theirs, strict=True):
        for key in ("losses/td", "losses/cql_penalty", "q/mean"):
            assert b[key] == pytest.approx(a[key], rel=1e-5), (a["step"], key)
    expected = single.policy.network.state_dict()
    for name, value in parallel.network.state_dict().items():
        assert torch.allclose(value, expected[name], atol=1e-6), name
    assert not torch.equal(expected["net.members.0.0.weight"], fresh_weights(data, config))
    assert 0 < run.train_seconds


def fresh_weights(data: Transitions, config: CQLConfig) -> torch.Tensor:
    return fit("cql", data, config, LoopConfig(steps=1, seed=3)).policy.network.state_dict()[
        "net.members.0.0.weight"
    ]


def test_a_global_batch_is_split_evenly_or_refused():
    batch = Batch(*(torch.arange(6.0) for _ in Batch.__dataclass_fields__))
    assert shard(batch, 1, 3).reward.tolist() == [2.0, 3.0]
    assert shard(batch, 0, 1) is batch
    with pytest.raises(ValueError, match="batch_size 6 is not divisible by the 4"):
        shard(batch, 0, 4)


def test_the_cql_stage_on_two_ray_train_workers_publishes_what_one_process_does(
    ray_cluster, tiny_dag, tmp_path
):
    """``[offline.loop].workers = 2`` on the Ray engine: the same selection curve, the same
    published step, the same log and weights as the one-process artifact, to float rounding;
    nothing of Ray Train's is left in the artifact or beside it."""
    store = tmp_path / "store"
    shutil.copytree(tiny_dag.parent / "store", store)
    text = tiny_dag.read_text().replace(str(tiny_dag.parent / "store"), str(store))
    text = text.replace("[run]\n", '[run]\nengine = "ray"\n', 1)
    config = tmp_path / "pipeline.toml"
    config.write_text(text.replace("[offline.loop]\n", "[offline.loop]\nworkers = 2\n", 1))
    before = {p.name for p in (store / "train_cql").iterdir()}
    assert main(["run", "--config", str(config), "--only", "train_cql"]) == 0
    (single,) = [store / "train_cql" / name for name in before if not name.startswith(".")]
    (parallel,) = [p for p in (store / "train_cql").iterdir() if p.name not in before]
    assert sorted(p.name for p in parallel.iterdir()) == sorted(p.name for p in single.iterdir())
    ours, theirs = (json.loads((d / "selection.json").read_text()) for d in (single, parallel))
    assert theirs["selected_step"] == ours["selected_step"]
    for a, b in zip(ours["curve"], theirs["curve"], strict=True):
        assert b["value"] == pytest.approx(a["value"], rel=1e-4, abs=1e-5)
    logs = [
        [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
        for d in (single, parallel)
    ]
    assert [x["step"] for x in logs[1]] == [x["step"] for x in logs[0]]
    for a, b in zip(*logs, strict=True):
        assert b["losses/td"] == pytest.approx(a["losses/td"], rel=1e-4)
    one, two = (OfflinePolicy.from_pretrained(d).network.state_dict() for d in (single, parallel))
    for name, value in two.items():
        assert torch.allclose(value, one[name], atol=1e-5), name
    assert not any(p.name.endswith((".ddp", ".resume")) for p in (store / "train_cql").iterdir())


def test_data_parallel_workers_without_the_ray_engine_is_a_config_error(tiny_dag, tmp_path, capsys):
    config = tmp_path / "pipeline.toml"
    text = tiny_dag.read_text().replace(str(tiny_dag.parent / "store"), str(tmp_path / "store"))
    config.write_text(text.replace("[offline.loop]\n", "[offline.loop]\nworkers = 2\n", 1))
    shutil.copytree(tiny_dag.parent / "store", tmp_path / "store")
    assert main(["run", "--config", str(config), "--only", "train_cql"]) != 0
    assert "[offline.loop].workers = 2 trains on Ray Train" in capsys.readouterr().err


def _reward_job(job: dict) -> None:
    """One Ray Train worker: the reward model from the same causal checkpoint and seed, trained
    on its share of every batch; rank 0 saves the weights."""
    from safetensors.torch import save_file

    from models.alignment.factory import load_reward_model
    from models.alignment.trainers import train_reward_model
    from models.distributed import world

    torch.manual_seed(0)
    model = load_reward_model(job["checkpoint"])
    train_reward_model(model, job["pairs"], None, job["pad"], job["config"], job["metrics"])
    if world()[0] == 0:
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, job["weights"])


def test_the_reward_model_on_two_ray_train_workers_follows_the_single_process_run(
    ray_cluster, tmp_path
):
    """Bradley–Terry training, global batch 4 (2 pairs a worker) with 2 micro-batches of
    accumulation: the loss curve, metrics and weights of one process, to float rounding."""
    from safetensors.torch import load_file

    from models.alignment.config import LMLoopConfig, RewardConfig, TokenizerConfig
    from models.alignment.data import SkipReport, encode_pairs
    from models.alignment.factory import build_causal_lm, build_tokenizer, load_reward_model
    from models.alignment.trainers import train_reward_model
    from models.distributed import run_data_parallel
    from tests.test_align_training import CHOSEN, PROMPTS, REJECTED, model_config

    tokenizer = build_tokenizer(PROMPTS + CHOSEN + REJECTED, TokenizerConfig(vocab_size=300))
    ids = [f"p{i}" for i in range(len(PROMPTS))]
    pairs, _ = encode_pairs(tokenizer, PROMPTS, CHOSEN, REJECTED, ids, 64, SkipReport())
    build_causal_lm(model_config(), tokenizer).save_pretrained(tmp_path / "lm")
    loop = LMLoopConfig(steps=6, batch_size=8, grad_accum=2, log_every=2, warmup_steps=1)
    config = RewardConfig(loop=loop)
    torch.manual_seed(0)
    single = load_reward_model(tmp_path / "lm")
    pad = tokenizer.pad_token_id
    train_reward_model(single, pairs, None, pad, config, tmp_path / "single.jsonl")
    job = {
        "checkpoint": str(tmp_path / "lm"),
        "pairs": pairs,
        "pad": pad,
        "config": config,
        "metrics": tmp_path / "ddp.jsonl",
        "weights": str(tmp_path / "ddp.safetensors"),
    }
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers can't import tests
    run_data_parallel(_reward_job, job, 2, tmp_path / "ray")
    ours, theirs = (
        [json.loads(x) for x in (tmp_path / f"{name}.jsonl").read_text().splitlines()]
        for name in ("single", "ddp")
    )
    assert [x["step"] for x in theirs] == [2, 4, 6]
    for a, b in zip(ours, theirs, strict=True):
        for key in ("loss", "accuracy", "rewards/margins", "grad_norm"):
            assert b[key] == pytest.approx(a[key], rel=1e-4, abs=1e-6), (a["step"], key)
    expected = single.state_dict()
    for name, value in load_file(tmp_path / "ddp.safetensors").items():
        assert torch.allclose(value, expected[name], atol=1e-5), name
    torch.manual_seed(0)
    fresh = load_reward_model(tmp_path / "lm").state_dict()
    assert not torch.allclose(fresh["score.weight"], expected["score.weight"], atol=1e-4)


def test_the_dpo_stage_on_two_ray_train_workers_publishes_what_one_process_does(
    ray_cluster, tiny_dag, tmp_path
):
    """``[align.dpo.loop].workers = 2``: the same log and weights as the one-process artifact
    (plain DPO's loss is a mean over pairs, so sharding pairs changes only float rounding; RPO's
    token-mean NLL would be a per-shard mean), the same files, and no scratch left beside the
    store."""
    from safetensors.torch import load_file

    store = tmp_path / "store"
    shutil.copytree(tiny_dag.parent / "store", store)
    text = tiny_dag.read_text().replace(str(tiny_dag.parent / "store"), str(store))
    text = text.replace("[run]\n", '[run]\nengine = "ray"\n', 1)
    text = text.replace("[align.dpo.loop]\n", "[align.dpo]\nrpo_alpha = 0.0\n[align.dpo.loop]\n", 1)
    config = tmp_path / "pipeline.toml"
    config.write_text(text)

    def published_by(argv: list[str]) -> Path:
        before = set((store / "train_dpo").iterdir())
        assert main(["run", "--config", str(config), *argv]) == 0
        (new,) = set((store / "train_dpo").iterdir()) - before
        return new

    single = published_by(["--only", "train_dpo"])
    config.write_text(text.replace("[align.dpo.loop]\n", "[align.dpo.loop]\nworkers = 2\n", 1))
    parallel = published_by(["--only", "train_dpo"])
    assert sorted(p.name for p in parallel.iterdir()) == sorted(p.name for p in single.iterdir())
    logs = [
        [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
        for d in (single, parallel)
    ]
    assert [x["step"] for x in logs[1]] == [x["step"] for x in logs[0]]
    for a, b in zip(*logs, strict=True):
        for key in ("loss", "rewards/margins", "grad_norm"):
            assert b[key] == pytest.approx(a[key], rel=1e-4, abs=1e-6), (a["step"], key)
    one, two = (load_file(d / "model.safetensors") for d in (single, parallel))
    for name, value in two.items():
        assert torch.allclose(value, one[name], atol=1e-5), name
    assert not any(p.name.endswith((".ddp", ".resume")) for p in (store / "train_dpo").iterdir())


def test_training_joins_the_cluster_at_ray_address_and_starts_a_local_one_without(
    monkeypatch, tmp_path
):
    """``connect_ray`` (ingest's Ray Data pool and every Ray Train run): ``[run].ray_address``
    is joined as given, and ``release_ray`` only disconnects from it; without it a local
    instance with the workers' CPUs is started, which ``release_ray`` shuts down; an instance
    already up is used as it is, and left up."""
    import models.distributed as distributed

    calls: list = []
    started = SimpleNamespace(address_info={"session_dir": str(tmp_path / "session")})
    monkeypatch.setattr(distributed, "_opened_by_connect", False)
    monkeypatch.setattr(distributed, "_local_session", None)
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", lambda **kw: calls.append(kw) or started)
    monkeypatch.setattr(ray, "shutdown", lambda: calls.append("shutdown"))
    distributed.connect_ray("ray://head:10001", 2)
    assert distributed.release_ray() == [] and distributed.release_ray() == []
    distributed.connect_ray(None, 3)
    assert distributed.release_ray() == []
    assert calls[0] == {"address": "ray://head:10001", "log_to_driver": False}
    assert calls[2]["num_cpus"] == 3 and calls[2]["_system_config"] == {"worker_niceness": 0}
    assert calls[1::2] == ["shutdown", "shutdown"]
    monkeypatch.setattr(ray, "is_initialized", lambda: True)
    distributed.connect_ray("ray://head:10001", 2)
    assert distributed.release_ray() == [] and len(calls) == 4
