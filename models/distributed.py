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

A local Ray instance that ``connect_ray`` starts is stopped by ``release_ray`` (the CLI calls it
as each command ends; at exit too), which waits until no process of it is left.
"""

from __future__ import annotations

import atexit
import fcntl
import logging
import os
import secrets
import signal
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


STOP_TIMEOUT_S = 30.0
_local_session: Path | None = None  # the session directory of the instance init_local_ray started
_opened_by_connect = False  # connect_ray started or joined the Ray this process is on
logger = logging.getLogger(__name__)


def init_local_ray(num_cpus: int) -> Path:
    """Start a Ray instance on this machine with ``num_cpus`` CPUs, its workers at normal
    priority: Ray's default (nice 15) lets any other busy process on the machine starve them
    (a 30 s DDP run took 6 minutes beside two busy processes). Its session directory, which
    ``stop_ray`` finds its processes by."""
    global _local_session
    import ray

    context = ray.init(
        num_cpus=num_cpus,
        include_dashboard=False,
        log_to_driver=False,
        _system_config={"worker_niceness": 0},
    )
    _local_session = Path(context.address_info["session_dir"])
    return _local_session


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
    (``init_local_ray``) when there is no address; nothing when Ray is already up. What it
    opens ``release_ray`` ends, at exit if not before."""
    global _opened_by_connect
    import ray

    if ray.is_initialized():
        return
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        init_local_ray(num_cpus)
    _opened_by_connect = True
    atexit.unregister(release_ray)
    atexit.register(release_ray)  # after Ray's own handler, so it runs first


def ray_processes(directory: Path) -> dict[int, str]:
    """The live processes other than this one with a file open under ``directory`` (a Ray
    session directory, or the temp directory above sessions), by pid: their command lines.
    Every process of a Ray instance (GCS, raylet, agents, ``ray::`` workers) keeps its log
    files open in its session directory."""
    return {pid: command for pid, (_, _, command) in _processes_under(directory).items()}


def _processes_under(directory: Path) -> dict[int, tuple[int, int, str]]:
    """pid → (parent pid, start time, command line) of ``ray_processes(directory)``."""
    prefix = os.path.join(os.path.realpath(directory), "")
    found = {}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            stat = (proc / "stat").read_text().rsplit(")", 1)[1].split()
            if stat[0] == "Z" or not any(
                os.readlink(fd).startswith(prefix) for fd in (proc / "fd").iterdir()
            ):
                continue
            command = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        found[int(proc.name)] = (int(stat[1]), int(stat[19]), command.strip())
    return found


def end_processes(
    directory: Path, timeout_s: float, seen: dict[int, tuple[int, int, str]] | None = None
) -> list[str]:
    """Wait up to ``timeout_s`` seconds for every process with a file open under ``directory``
    (``ray_processes``) to exit, then SIGKILL those left and wait as long again; ``"<pid>
    <command line>"`` of each killed. Meanwhile it reaps the ones that are this process's
    children (and those of ``seen``, an earlier scan, that died since): a raylet left a zombie
    keeps its workers alive, and ``ray.shutdown()`` gives up reaping it after 1 s."""
    children = {pid: t for pid, (parent, t, _) in (seen or {}).items() if parent == os.getpid()}
    left = _wait_until_gone(directory, timeout_s, children)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    _wait_until_gone(directory, timeout_s, children)
    return [f"{pid} {command}" for pid, (_, _, command) in left.items()]


def _wait_until_gone(
    directory: Path, timeout_s: float, children: dict[int, int]
) -> dict[int, tuple[int, int, str]]:
    """Poll ``_processes_under(directory)``, reaping exited ``children`` (pid → start time,
    updated), until none is left or ``timeout_s`` seconds have passed; those left."""
    deadline = time.monotonic() + timeout_s
    while True:
        live = _processes_under(directory)
        children |= {pid: t for pid, (parent, t, _) in live.items() if parent == os.getpid()}
        _reap(children)
        if not live or time.monotonic() > deadline:
            return live
        time.sleep(0.2)


def _reap(children: dict[int, int]) -> None:
    """``waitpid`` each exited child (pid → start time) still of that start time; forget those
    reaped or gone."""
    for pid, start in list(children.items()):
        try:
            stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            if int(stat[19]) != start or os.waitpid(pid, os.WNOHANG)[0] == pid:
                del children[pid]
        except OSError:
            del children[pid]


def stop_ray(timeout_s: float = STOP_TIMEOUT_S) -> list[str]:
    """Disconnect from Ray; if ``init_local_ray`` started the instance, shut it down and wait
    until no process of it is left (``end_processes``): those SIGKILLed after ``timeout_s``
    seconds, ``"<pid> <command line>"`` each (none unless Ray's shutdown left them)."""
    global _local_session
    import ray

    session, _local_session = _local_session, None
    seen = _processes_under(session) if session else {}
    ray.shutdown()
    return end_processes(session, timeout_s, seen) if session else []


def release_ray() -> list[str]:
    """End what ``connect_ray`` opened: disconnect from the cluster it joined, or stop the local
    instance it started (``stop_ray``); nothing when Ray was already up when it ran. The
    processes ``stop_ray`` had to kill."""
    global _opened_by_connect
    if not _opened_by_connect:
        return []
    _opened_by_connect = False
    killed = stop_ray()
    if killed:
        logger.warning("killed Ray processes left after shutdown: %s", "; ".join(killed))
    return killed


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
