"""Code version: the package version plus a hash of the source, part of every fingerprint."""

from __future__ import annotations

import hashlib
from functools import cache
from pathlib import Path

import pipeline

SOURCE_PACKAGES: tuple[str, ...] = ("pipeline", "models", "evals")
REPO_ROOT = Path(__file__).resolve().parent.parent


def source_hash(root: Path, packages: tuple[str, ...] = SOURCE_PACKAGES) -> str:
    """First 12 hex of sha256 over the sorted relative paths and bytes of ``*.py`` in ``packages``.

    Each file contributes ``path NUL size NUL bytes`` so that moving bytes between files or
    renaming a file changes the hash.
    """
    files = sorted(
        (path.relative_to(root).as_posix(), path)
        for package in packages
        for path in (root / package).rglob("*.py")
        if path.is_file()
    )
    digest = hashlib.sha256()
    for relative, path in files:
        data = path.read_bytes()
        digest.update(f"{relative}\0{len(data)}\0".encode())
        digest.update(data)
    return digest.hexdigest()[:12]


@cache
def code_version() -> str:
    """``"<pipeline.__version__>+<source hash>"``: any code edit changes every fingerprint."""
    return f"{pipeline.__version__}+{source_hash(REPO_ROOT)}"
