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
