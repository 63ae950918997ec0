"""Data parallelism on CPU: torch.distributed process groups (gloo) launched by Ray Train.

Every trainer here is written for one process; inside a process group of W workers each
worker runs the same code on its share of every batch, and ``average`` makes the gradients and
the logged metrics those of the whole batch. ``run_data_parallel`` starts such a group.

Ray's worker processes are not in the driver's process group: a SIGKILLed run's workers go on
training, checkpointing into the shared resume state, for the seconds Ray takes to notice. So a
run first waits, on the owner lock in Ray Train's run directory, until no worker of an earlier
run is alive, and writes its own token there; each worker holds the lock (shared) while it
trains and refuses to start under another run's token. The lock is ``flock``: it holds on one
machine's filesystem, not on NFS or an object store.
"""

from __future__ import annotations

import fcntl
import os
import secrets
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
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


OWNER_FILE = "owner.lock"
CLAIM_TIMEOUT_S = 120.0


class OwnerError(RuntimeError):
    """Another run's training workers hold the run directory, or a later run took it over."""


def claim(run_dir: Path, timeout: float = CLAIM_TIMEOUT_S) -> tuple[int, str]:
    """Wait until no worker of an earlier run on ``run_dir`` holds its owner lock, then write a
    fresh token into it; returns the lock's descriptor, held shared until the caller closes it,
    and the token its workers must find there."""
    path = run_dir / OWNER_FILE
    deadline = time.monotonic() + timeout
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            if time.monotonic() > deadline:
                raise OwnerError(
                    f"{path}: training workers of another run of this stage still hold it after "
                    f"{timeout:g} s; is the stage training elsewhere?"
                ) from None
            time.sleep(0.1)
            continue
        if path.exists() and os.stat(path).st_ino == os.fstat(fd).st_ino:
            break
        os.close(fd)
    token = secrets.token_hex(16)
    os.ftruncate(fd, 0)
    os.pwrite(fd, token.encode(), 0)
    fcntl.flock(fd, fcntl.LOCK_SH)
    return fd, token


@contextmanager
def member(run_dir: Path, token: str) -> Iterator[None]:
    """Hold ``run_dir``'s owner lock (shared) while the block runs, if ``token`` still owns it."""
    fd = os.open(run_dir / OWNER_FILE, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH)
        if os.pread(fd, 64, 0).decode() != token:
            raise OwnerError(f"{run_dir}: a later run of this stage owns it; this worker stops")
        yield
    finally:
        os.close(fd)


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
    Ray Train's run directory (on a filesystem every node sees), owned by this run (``claim``:
    waits up to ``CLAIM_TIMEOUT_S`` for the workers of an earlier run on it to exit)."""
    from ray.train import RunConfig, ScalingConfig
    from ray.train.torch import TorchConfig, TorchTrainer

    connect_ray(address, workers)
    run_dir.mkdir(parents=True, exist_ok=True)
    owner, token = claim(run_dir)
    try:
        TorchTrainer(
            _as_member,
            train_loop_config={"fn": fn, "job": job, "run_dir": str(run_dir), "owner": token},
            torch_config=TorchConfig(backend="gloo"),
            scaling_config=ScalingConfig(num_workers=workers, use_gpu=False),
            run_config=RunConfig(storage_path=str(run_dir), name="train"),
        ).fit()
    finally:
        os.close(owner)


def _as_member(config: dict[str, Any]) -> None:
    """A Ray Train worker: ``fn(job)`` while it holds the run directory's owner lock."""
    with member(Path(config["run_dir"]), config["owner"]):
        config["fn"](config["job"])
