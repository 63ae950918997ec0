"""Data parallelism on CPU: torch.distributed process groups (gloo) launched by Ray Train.

Every trainer here is written for one process; inside a process group of W workers each
worker runs the same code on its share of every batch, and ``average`` makes the gradients and
the logged metrics those of the whole batch. ``run_data_parallel`` starts such a group.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist


def world() -> tuple[int, int]:
    """``(rank, size)`` of the current process group; ``(0, 1)`` outside one."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def average(tensors: list[torch.Tensor]) -> None:
    """Replace each tensor by its mean over the workers, in place (no-op outside a group)."""
    _, size = world()
    if size == 1:
        return
    for t in tensors:
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        t.div_(size)


def total(tensors: list[torch.Tensor]) -> None:
    """Replace each tensor by its sum over the workers, in place (no-op outside a group)."""
    if world()[1] == 1:
        return
    for t in tensors:
        dist.all_reduce(t, op=dist.ReduceOp.SUM)


def gather(tensor: torch.Tensor) -> torch.Tensor:
    """The workers' tensors (one shape on every worker) concatenated along dim 0 in rank
    order; ``tensor`` itself outside a group."""
    _, size = world()
    if size == 1:
        return tensor
    parts = [torch.empty_like(tensor) for _ in range(size)]
    dist.all_gather(parts, tensor.contiguous())
    return torch.cat(parts)


def sum_gradients(params: list[torch.nn.Parameter]) -> None:
    """Replace each gradient by its sum over the workers, in place (no-op outside a group), for
    losses each worker has already weighted by its share of the whole batch. A worker without a
    gradient for a parameter (no rows of a minibatch) adds zeros; a parameter no worker has a
    gradient for keeps none, so AdamW skips it as one process would."""
    if world()[1] == 1:
        return
    present = torch.tensor([float(p.grad is not None) for p in params])
    total([present])
    for p, flag in zip(params, present.tolist(), strict=True):
        if flag:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            dist.all_reduce(p.grad, op=dist.ReduceOp.SUM)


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


def connect_ray(address: str | None, num_cpus: int) -> None:
    """Join the Ray cluster at ``address``, or start a local instance with ``num_cpus`` CPUs
    (``init_local_ray``) when there is no address; nothing when Ray is already up."""
    import ray

    if ray.is_initialized():
        return
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        init_local_ray(num_cpus)


def run_data_parallel(
    fn: Callable[[dict[str, Any]], None],
    job: dict[str, Any],
    workers: int,
    run_dir: Path,
    address: str | None = None,
) -> None:
    """Call ``fn(job)`` on ``workers`` Ray Train workers (one CPU each, torch DDP over gloo) on
    the cluster at ``address``, or on a local Ray instance (``connect_ray``); ``run_dir`` is
    Ray Train's run directory (on a filesystem every node sees)."""
    from ray.train import RunConfig, ScalingConfig
    from ray.train.torch import TorchConfig, TorchTrainer

    connect_ray(address, workers)
    run_dir.mkdir(parents=True, exist_ok=True)
    TorchTrainer(
        fn,
        train_loop_config=job,
        torch_config=TorchConfig(backend="gloo"),
        scaling_config=ScalingConfig(num_workers=workers, use_gpu=False),
        run_config=RunConfig(storage_path=str(run_dir), name="train"),
    ).fit()
