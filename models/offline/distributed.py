"""Data-parallel training of the offline learners (torch.distributed, gloo on CPU; launched by
Ray Train's ``TorchTrainer``).

Every one of the W workers builds the same algorithm from the same seed and draws the same
global batch of B rows from the same generator, then computes its loss on its own B/W rows;
``optimise`` averages the gradients over the workers (all-reduce), so every worker takes the
update a single process takes on the whole batch, and the weights stay equal everywhere. The
logged metrics are averaged over the workers the same way. Equal up to the order of float
additions, with one exception: a masked TD mean (rows without a next observation) is taken per
shard, so shards with different numbers of masked rows weigh them slightly differently.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

from models.offline.replay import Batch


def world() -> tuple[int, int]:
    """``(rank, size)`` of the current process group; ``(0, 1)`` outside one."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def shard(batch: Batch, rank: int, size: int) -> Batch:
    """Rows [rank·B/W, (rank+1)·B/W) of a global batch of B rows (B divisible by W)."""
    if size == 1:
        return batch
    n = batch.reward.shape[0]
    if n % size:
        raise ValueError(f"batch_size {n} is not divisible by the {size} data-parallel workers")
    part = slice(rank * n // size, (rank + 1) * n // size)
    return Batch(*(getattr(batch, f)[part] for f in Batch.__dataclass_fields__))


def average(tensors: list[torch.Tensor]) -> None:
    """Replace each tensor by its mean over the workers, in place (no-op outside a group)."""
    _, size = world()
    if size == 1:
        return
    for t in tensors:
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        t.div_(size)


def init_local_ray(num_cpus: int) -> None:
    """Start a Ray instance on this machine with ``num_cpus`` CPUs, its workers at normal
    priority: Ray's default (nice 15) lets any other busy process on the machine starve them
    (a 30 s DDP run took 6 minutes beside two busy processes)."""
    import ray

    ray.init(
        num_cpus=num_cpus,
        include_dashboard=False,
        log_to_driver=False,
        _system_config={"worker_niceness": 0},
    )


@dataclass(frozen=True)
class DataParallelResult:
    """The policy rank 0 saved, and the seconds ``fit`` took inside the workers (rank 0's
    clock: the training alone, without Ray Train's start-up and shut-down)."""

    policy: Any
    train_seconds: float


def _train_worker(job: dict[str, Any]) -> None:
    """Ray Train's per-worker loop: the usual ``fit``, rank 0 writing the policy, its log and
    how long ``fit`` took (``timing.json`` in Ray Train's run directory)."""
    from models.offline.train import fit

    rank, _ = world()
    out = Path(job["out"])
    metrics = out / "metrics.jsonl" if rank == 0 else None
    start = time.perf_counter()
    result = fit(job["algo"], job["data"], job["config"], job["loop"], metrics_path=metrics)
    seconds = time.perf_counter() - start
    if rank == 0:
        result.policy.save_pretrained(out)
        Path(job["timing"]).write_text(json.dumps({"train_seconds": seconds}))


def fit_data_parallel(
    algo: str, data, config, loop, workers: int, out: Path, storage: Path | None = None
) -> DataParallelResult:
    """Train ``algo`` with ``workers`` Ray Train workers (one CPU each); the policy that rank 0
    saved into ``out`` (with its ``metrics.jsonl``). ``out`` and ``storage`` (Ray Train's run
    directory) must be on a filesystem every node sees."""
    import ray
    from ray.train import RunConfig, ScalingConfig
    from ray.train.torch import TorchConfig, TorchTrainer

    from models.offline.policy import OfflinePolicy

    if not ray.is_initialized():
        init_local_ray(workers)
    out.mkdir(parents=True, exist_ok=True)
    run_dir = Path(storage or out / "ray")
    run_dir.mkdir(parents=True, exist_ok=True)
    timing = run_dir / "timing.json"
    job = {"algo": algo, "data": data, "config": config, "loop": loop, "out": str(out)}
    job["timing"] = str(timing)
    trainer = TorchTrainer(
        _train_worker,
        train_loop_config=job,
        torch_config=TorchConfig(backend="gloo"),
        scaling_config=ScalingConfig(num_workers=workers, use_gpu=False),
        run_config=RunConfig(storage_path=str(run_dir), name="train"),
    )
    trainer.fit()
    seconds = json.loads(timing.read_text())["train_seconds"]
    return DataParallelResult(OfflinePolicy.from_pretrained(out), seconds)
