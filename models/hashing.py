"""One stable hash of a string to [0, 1), for every hash-based assignment (splits, held-out
documents, the judge's pairs): the same key always lands in the same place, on any machine."""

from __future__ import annotations

import hashlib


def unit_hash(key: str) -> float:
    """The first 8 bytes of sha256(key), big-endian, over 2⁶⁴: uniform in [0, 1)."""
    digest = hashlib.sha256(key.encode("utf-8", "surrogatepass")).digest()
    return int.from_bytes(digest[:8], "big") / 2**64
