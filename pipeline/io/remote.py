"""Log sources at fsspec URLs (``s3://bucket/logs/``, ``memory://…``, ``file:///…``).

A URL names a file, a directory (searched recursively) or a glob, as a local spec does. Ingest
reads local files (MCAP's seeking reader, zero-copy Parquet), so the matched objects are
downloaded into the ingest's work directory first and reported under their URLs; their
checksums are still computed from the bytes read, so a dataset ingested from a URL has the
fingerprint it has from the same files on disk.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

from pipeline.io.readers import GLOB_CHARS, _suffix, is_excluded, no_match_message


def is_url(spec: str) -> bool:
    return "://" in str(spec)


def _filesystem(url: str):
    import fsspec

    return fsspec.core.url_to_fs(url)


def remote_log_files(spec: str, exclude: Sequence[str] = ()) -> list[str]:
    """The URLs of the log files (known suffixes) ``spec`` names, sorted, less those whose
    name or URL an ``exclude`` pattern matches; FileNotFoundError naming ``spec`` when it
    names none."""
    fs, path = _filesystem(spec)
    if GLOB_CHARS & set(path):
        matches = [m for hit in fs.glob(path) for m in (fs.find(hit) if fs.isdir(hit) else [hit])]
    elif fs.isdir(path):
        matches = fs.find(path)
    elif fs.exists(path):
        matches = [path]
    else:
        matches = []
    urls = [fs.unstrip_protocol(m) for m in sorted({m for m in matches if _suffix(Path(m))})]
    kept = [u for u in urls if not is_excluded(Path(u).name, u, exclude)]
    if not urls:
        raise FileNotFoundError(f"log source {spec!r} matches no log file")
    if not kept:
        raise FileNotFoundError(no_match_message(spec, len(urls)))
    return kept


def remote_identity(url: str) -> str:
    """A digest of what the filesystem says of the object (size, modification, ETag): it
    changes when the object does, without downloading it."""
    fs, path = _filesystem(url)
    return "ukey:" + hashlib.sha256(str(fs.ukey(path)).encode()).hexdigest()


def download_log_files(urls: Sequence[str], directory: Path) -> list[Path]:
    """Local copies of ``urls`` under ``directory`` (one sub-directory per URL, keeping the
    file name, so its format and topic still follow from it)."""
    local = []
    for url in urls:
        fs, path = _filesystem(url)
        target = directory / hashlib.sha256(url.encode()).hexdigest()[:16] / Path(path).name
        target.parent.mkdir(parents=True, exist_ok=True)
        fs.get_file(path, str(target))
        local.append(target)
    return local
