"""The ordered map that ingest's phases and the ope stage's targets run in a process pool.

Pool workers unpickle ``_call`` by module path, so this module imports only what that needs:
a spawned worker then loads the phase modules (scan, assemble) and not HF ``datasets``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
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


def worker_pool(engine: str, workers: int, ray_address: str | None = None):
    """A pool with an ordered ``imap`` for ``workers`` > 1 (None for one): local ``spawn``
    processes, or Ray tasks (``ray.util.multiprocessing.Pool``) on the cluster at
    ``ray_address``, or on a local Ray instance started with ``workers`` CPUs when none is
    running. The jobs and their order are the same, so the results are too."""
    if workers <= 1:
        return None
    if engine == "local":
        import multiprocessing

        return multiprocessing.get_context("spawn").Pool(workers)
    try:
        import ray
        from ray.util.multiprocessing import Pool as RayPool
    except ImportError as exc:
        from pipeline.config import ConfigError

        raise ConfigError("[run].engine = 'ray' needs Ray: pip install 'rlpipe[ray]'") from exc
    if not ray.is_initialized():
        if ray_address:
            ray.init(address=ray_address, log_to_driver=False)
        else:
            from models.distributed import init_local_ray

            init_local_ray(workers)
    return RayPool(processes=workers)
