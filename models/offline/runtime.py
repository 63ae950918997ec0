"""Process settings that make CPU training faster without changing a single number it computes."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
from collections.abc import Iterator

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD_BYTES = 64 << 20
TRIM_THRESHOLD_BYTES = 1 << 30


@functools.cache
def keep_large_allocations() -> bool:
    """Ask glibc to serve big blocks from its heap instead of fresh ``mmap`` calls.

    CQL's sampled-action batches allocate activations of several MB per layer and step; by
    default glibc maps and unmaps each one, and the kernel zero-fills its pages on every step
    (a third of a continuous-CQL step on this hardware). Raising the mmap and trim thresholds
    keeps those blocks for reuse, as jemalloc/tcmalloc would. Returns False where the C library
    is not glibc (nothing changes there).
    """
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(
        mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
        and mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
    )


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads, then restore the previous count."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
