"""The ordered map that ingest's phases and the ope stage's targets run in a process pool.

Pool workers unpickle ``_call`` (and Ray Data's tasks ``_run_job``) by module path, so this
module imports only what that needs: a worker then loads the phase modules (scan, assemble)
and not HF ``datasets``.
"""

from __future__ import annotations

import logging
import traceback
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any

from tqdm import tqdm


def _call(job: tuple[Callable, tuple]) -> Any:
    fn, args = job
    return fn(*args)


def ordered_map(fn: Callable, items: Iterable[tuple], pool, desc: str, show: bool):
    """Ordered map over argument tuples: in ``pool`` when there is one and more than one job."""
    jobs = [(fn, args) for args in items]
    bar = tqdm(total=len(jobs), desc=desc, unit="part", disable=not show, leave=False)
    results = map(_call, jobs) if pool is None or len(jobs) <= 1 else pool.imap(_call, jobs)
    for result in results:
        bar.update()
        yield result
    bar.close()


class JobError(RuntimeError):
    """A job on Ray Data raised an exception that cannot be rebuilt here; its traceback."""


class RemoteTraceback(Exception):
    """The traceback of a job that raised on a Ray worker (the ``__cause__`` of its error)."""

    def __str__(self) -> str:
        return str(self.args[0])


def _run_job(row: dict[str, Any]) -> dict[str, Any]:
    """One Ray Data row: a pickled ``(fn, arg)`` job in, its pickled result or error out."""
    from ray import cloudpickle

    result, error, trace = b"", b"", ""
    try:
        fn, arg = cloudpickle.loads(row["job"])
        result = cloudpickle.dumps(fn(arg))
    except Exception as exc:
        trace = traceback.format_exc()
        try:
            error = cloudpickle.dumps(exc)
        except Exception:
            error = cloudpickle.dumps(JobError(f"{type(exc).__name__}: {exc}"))
    return {"index": row["index"], "result": result, "error": error, "traceback": trace}


def _unpack(row: dict[str, Any]) -> Any:
    from ray import cloudpickle

    if not row["error"]:
        return cloudpickle.loads(row["result"])
    cause = RemoteTraceback(f'\n"""\n{row["traceback"]}"""')
    try:
        error = cloudpickle.loads(row["error"])
    except Exception:
        error = JobError(f"job {row['index']} failed on Ray:\n{row['traceback']}")
    raise error from cause


@contextmanager
def _quiet_ray_data() -> Iterator[None]:
    """Ray Data's console log at WARNING (its file log in the Ray session keeps everything),
    and no notice that progress bars are off: ingest shows its own bar per phase."""
    from ray.util.debug import log_once

    log_once("ray_data_progress_manager_disabled")
    console = [
        h
        for h in logging.getLogger("ray.data").handlers
        if isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler)
    ]
    levels = [h.level for h in console]
    for handler in console:
        handler.setLevel(max(handler.level, logging.WARNING))
    try:
        yield
    finally:
        for handler, level in zip(console, levels, strict=True):
            handler.setLevel(level)


class RayDataPool:
    """Ray Data in the place of a process pool: ``imap(fn, jobs)`` runs the jobs as one
    Dataset, one block and one task (``num_cpus=1``, at most ``workers`` at a time) per job,
    and yields the results in job order as they arrive; a job that raises re-raises its
    exception here, in its turn, with the worker's traceback as the cause. With one operator
    there is nothing to reserve resources for: Ray Data's per-operator reservation (half the
    CPUs) staggered the tasks, 8 one-second jobs on 2 CPUs taking 5.5 s instead of 4.1 s."""

    def __init__(self, workers: int) -> None:
        self.workers = workers

    def imap(self, fn: Callable, jobs: Iterable) -> Iterator[Any]:
        import ray.data
        from ray import cloudpickle

        rows = [{"index": i, "job": cloudpickle.dumps((fn, job))} for i, job in enumerate(jobs)]
        if not rows:
            return
        dataset = ray.data.from_items(rows, override_num_blocks=len(rows)).map(
            _run_job, num_cpus=1, compute=ray.data.TaskPoolStrategy(size=self.workers)
        )
        context = dataset.context
        context.execution_options.preserve_order = True
        context.op_resource_reservation_enabled = False
        context.enable_progress_bars = False
        context.print_on_execution_start = False
        context.enable_auto_log_stats = False
        arrived: dict[int, dict[str, Any]] = {}
        following = 0
        with _quiet_ray_data():
            for row in dataset.iter_rows():
                arrived[int(row["index"])] = dict(row)
                while following in arrived:
                    yield _unpack(arrived.pop(following))
                    following += 1
        if following != len(rows):
            raise JobError(f"Ray Data returned {following} of {len(rows)} job results")

    def map(self, fn: Callable, jobs: Iterable) -> list[Any]:
        return list(self.imap(fn, jobs))

    def terminate(self) -> None:
        """Nothing to stop: the tasks end with each ``imap``; Ray stays up until the command
        ends (``models.distributed.release_ray``)."""

    def join(self) -> None:
        """See ``terminate``."""


def worker_pool(engine: str, workers: int, ray_address: str | None = None):
    """A pool with an ordered ``imap`` for ``workers`` > 1 (None for one): local ``spawn``
    processes, or Ray Data (``RayDataPool``) on the cluster at ``ray_address``, or on a local
    Ray instance started with ``workers`` CPUs when none is running. The jobs and their order
    are the same, so the results are too."""
    if workers <= 1:
        return None
    if engine == "local":
        import multiprocessing

        return multiprocessing.get_context("spawn").Pool(workers)
    try:
        import ray.data  # noqa: F401
    except ImportError as exc:
        from pipeline.config import ConfigError

        raise ConfigError("[run].engine = 'ray' needs Ray: pip install 'rlpipe[ray]'") from exc
    from models.distributed import connect_ray

    connect_ray(ray_address, workers)
    return RayDataPool(workers)
