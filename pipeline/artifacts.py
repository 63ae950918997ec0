"""Content-addressed artifact directories with atomic publish and manifests.

Layout under the store root::

    <stage>/<fingerprint>/   published artifacts, each with manifest.json
    .staging/                temporary directories, named <stage>-<fp>-<pid>-<random>, and a
                             stage's scratch (<stage>-<fp>.resume, .ddp) kept across kills
    .locks/                  <stage>-<fp>.lock: who builds that artifact now (see ``lock``)
    runs/                    run records written by the runner

A stage writes into a staging directory; ``manifest.json`` is written last and the directory is
published with one ``os.rename``. A published directory is therefore always complete, and a
process killed at any moment leaves only a staging directory that is cleaned up later.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import re
import secrets
import shutil
import socket
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path, PurePath
from typing import Any

from pipeline.errors import ExpectedError
from pipeline.version import code_version as current_code_version

MANIFEST = "manifest.json"
STAGING_DIR = ".staging"
LOCKS_DIR = ".locks"
RUNS_DIR = "runs"
FINGERPRINT_CHARS = 20
SHA256_HEX = re.compile(r"[0-9a-f]{64}")
HOLDER_READ_TRIES = 20  # a holder writes its record right after locking: wait that long for it
HOLDER_READ_PAUSE_S = 0.01
KEY_SHOWN_CHARS = 200


class ArtifactLocked(ExpectedError):
    """Another process holds the lock of the artifact, and the caller asked not to wait."""


class CorruptArtifact(ExpectedError):
    """A manifest that is not of the store's shape, a file key that would leave the artifact
    directory, or a file whose size or sha256 differs from its manifest entry."""


def _json_default(obj: Any) -> Any:
    if hasattr(obj, "model_dump"):
        return obj.model_dump(mode="json")
    if isinstance(obj, PurePath):
        return obj.as_posix()
    raise TypeError(f"cannot serialise {type(obj).__name__} to JSON: {obj!r}")


def canonical_json(obj: Any) -> bytes:
    """Sorted-key, whitespace-free UTF-8 JSON: equal values give equal bytes, so hashes agree.

    Pydantic models are dumped in JSON mode, paths become POSIX strings, tuples become lists;
    NaN and infinity are rejected because they have no JSON form.
    """
    return json.dumps(
        obj,
        sort_keys=True,
        separators=(",", ":"),
        ensure_ascii=False,
        allow_nan=False,
        default=_json_default,
    ).encode()


def fingerprint(stage: str, config: Any, inputs: Mapping[str, str], code_version: str) -> str:
    """First 20 hex of sha256 over the canonical JSON of stage, config, input fingerprints and code.

    ``config`` is a mapping or a pydantic model; key order does not matter.
    """
    payload = {
        "stage": stage,
        "config": config,
        "inputs": dict(inputs),
        "code_version": code_version,
    }
    return hashlib.sha256(canonical_json(payload)).hexdigest()[:FINGERPRINT_CHARS]


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file, streamed so large checkpoints do not fill memory."""
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def _check_component(kind: str, name: str) -> None:
    if not name or name.startswith(".") or "/" in name or "\\" in name or name == RUNS_DIR:
        raise ValueError(f"invalid {kind} name for an artifact directory: {name!r}")


def _check_file_key(where: str, key: object) -> str:
    """``key`` if it names a file strictly inside an artifact directory, else CorruptArtifact.

    Refused: non-strings, absolute paths, backslashes, NUL, empty, ``.`` or ``..`` components,
    and the manifest itself (the store writes it).
    """
    if (
        not isinstance(key, str)
        or key.startswith("/")
        or "\\" in key
        or "\0" in key
        or any(part in ("", ".", "..") for part in key.split("/"))
    ):
        raise CorruptArtifact(f"{where}: file key {key!r} does not name a file inside the artifact")
    if key == MANIFEST:
        raise CorruptArtifact(f"{where}: file key {key!r} is the manifest itself")
    return key


def checked_manifest(where: str, text: str | bytes) -> dict[str, Any]:
    """The manifest parsed from ``text``; CorruptArtifact naming ``where`` unless it is a JSON
    object whose ``files`` maps safe relative keys to ``{"sha256": 64 hex, "bytes": int >= 0}``
    and no key is also the directory of another."""
    try:
        manifest = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CorruptArtifact(f"{where}: {MANIFEST} is not valid JSON ({error})") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict):
        raise CorruptArtifact(f"{where}: {MANIFEST} is not a JSON object with a 'files' mapping")
    for key, entry in manifest["files"].items():
        _check_file_key(where, key)
        if (
            not isinstance(entry, dict)
            or not isinstance(entry.get("sha256"), str)
            or not SHA256_HEX.fullmatch(entry["sha256"])
            or type(entry.get("bytes")) is not int
            or entry["bytes"] < 0
        ):
            raise CorruptArtifact(
                f"{where}: {_printable(key, KEY_SHOWN_CHARS)}: manifest entry is not "
                "{'sha256': 64 hex, 'bytes': int >= 0}"
            )
    directories = {
        key.rsplit("/", i)[0] for key in manifest["files"] for i in range(1, key.count("/") + 1)
    }
    clash = sorted(directories & set(manifest["files"]))
    if clash:
        shown = _printable(clash[0], KEY_SHOWN_CHARS)
        raise CorruptArtifact(f"{where}: {shown} is listed both as a file and as a directory")
    return manifest


@dataclass(frozen=True)
class LockHolder:
    """Who holds an artifact's lock, as recorded in its lock file (for messages only)."""

    pid: int | None
    host: str
    started_at: str

    def __str__(self) -> str:
        pid = "an unknown process" if self.pid is None else f"pid {self.pid}"
        return f"{pid} on {self.host}, started {self.started_at}"


def _printable(value: object, limit: int = 80) -> str:
    text = "".join(char if char.isprintable() else "?" for char in str(value))
    return text[:limit]


def _read_holder(fd: int) -> LockHolder:
    """The record a lock holder wrote into its lock file; fields it lacks read as unknown."""
    record: Any = None
    for _ in range(HOLDER_READ_TRIES):
        try:
            record = json.loads(os.pread(fd, 4096, 0))
            break
        except (UnicodeDecodeError, json.JSONDecodeError):
            time.sleep(HOLDER_READ_PAUSE_S)
    record = record if isinstance(record, dict) else {}
    pid = record.get("pid")
    return LockHolder(
        pid if type(pid) is int else None,
        _printable(record.get("host", "an unknown host")),
        _printable(record.get("started_at", "at an unknown time")),
    )


def _same_file(fd: int, path: Path) -> bool:
    try:
        here, there = os.fstat(fd), os.stat(path)
    except FileNotFoundError:
        return False
    return (here.st_dev, here.st_ino) == (there.st_dev, there.st_ino)


@dataclass(frozen=True)
class ArtifactLock:
    """A held artifact lock; ``waited_for`` is the holder this process waited for, or None."""

    path: Path
    waited_for: LockHolder | None


@contextmanager
def exclusive_lock(
    path: Path,
    busy: str,
    advice: str,
    *,
    wait: bool = True,
    on_wait: Callable[[LockHolder], None] | None = None,
    about: Mapping[str, str] | None = None,
) -> Iterator[ArtifactLock]:
    """Hold an exclusive ``fcntl.flock`` on ``path`` (created if missing) while the block runs.

    The kernel drops the lock when its holder exits or is killed, so a killed process never
    blocks the next. The file records the holder (pid, host, start time, and ``about``: what it
    builds) for messages and is
    removed while still held, so no waiter locks a stale file. When another process holds it,
    ``on_wait`` is called once with that holder and the call blocks until it is free, or, with
    ``wait=False``, raises :class:`ArtifactLocked`: "``busy`` (holder); ``advice``".
    """
    waited_for = None
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                if not wait:
                    raise ArtifactLocked(f"{busy} ({holder}); {advice}") from None
                if waited_for is None:
                    waited_for = holder
                    if on_wait is not None:
                        on_wait(holder)
                fcntl.flock(fd, fcntl.LOCK_EX)
        except BaseException:
            os.close(fd)
            raise
        if _same_file(fd, path):
            break
        os.close(fd)  # the holder removed that file as it let go: lock the current one
    try:
        record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started_at": datetime.now(UTC).isoformat(timespec="seconds"),
            **(about or {}),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(record, sort_keys=True).encode() + b"\n", 0)
        yield ArtifactLock(path, waited_for)
    finally:
        path.unlink(missing_ok=True)
        os.close(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _staging_pid(name: str) -> int | None:
    """The pid in ``<stage>-<fp>-<pid>-<random>``, or None for names the store did not make."""
    parts = name.rsplit("-", 2)
    if len(parts) != 3 or not parts[1].isdigit():
        return None
    return int(parts[1])


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_json(path: Path, obj: Any) -> None:
    """``obj`` as UTF-8 JSON; as ASCII JSON when a string holds a lone surrogate (a hostile name
    from the logs or the command line), whose ``\\u`` escape reads back as the same string."""
    options = {"indent": 2, "sort_keys": True, "allow_nan": False, "default": _json_default}
    try:
        data = json.dumps(obj, ensure_ascii=False, **options).encode()
    except UnicodeEncodeError:
        data = json.dumps(obj, ensure_ascii=True, **options).encode()
    with open(path, "wb") as handle:
        handle.write(data + b"\n")
        handle.flush()
        os.fsync(handle.fileno())


@dataclass
class Staging:
    """A staging directory being filled by a stage, and the manifest fields it adds."""

    path: Path
    manifest: dict[str, Any] = field(default_factory=dict)


class ArtifactStore:
    """Artifacts keyed by (stage, fingerprint) under one root directory."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.staging_root = self.root / STAGING_DIR
        self.runs_dir = self.root / RUNS_DIR

    def path(self, stage: str, fp: str) -> Path:
        """Directory of the published artifact (which may not exist yet)."""
        _check_component("stage", stage)
        _check_component("fingerprint", fp)
        return self.root / stage / fp

    def exists(self, stage: str, fp: str) -> bool:
        """True only for a published artifact: the directory exists and holds its manifest."""
        return (self.path(stage, fp) / MANIFEST).is_file()

    def read_manifest(self, stage: str, fp: str) -> dict[str, Any]:
        """The artifact's manifest; FileNotFoundError names the path when it is not published,
        CorruptArtifact when it is not of the store's shape (see :func:`checked_manifest`)."""
        manifest_path = self.path(stage, fp) / MANIFEST
        if not manifest_path.is_file():
            raise FileNotFoundError(f"no published artifact: {manifest_path} does not exist")
        return checked_manifest(str(manifest_path.parent), manifest_path.read_bytes())

    def materialise(self, stage: str, fp: str) -> Path:
        """The directory of a published artifact on this machine (here: where it is)."""
        return self.path(stage, fp)

    def list(self, stage: str | None = None) -> list[tuple[str, str]]:
        """Sorted ``(stage, fingerprint)`` pairs of published artifacts, optionally of one stage."""
        if not self.root.is_dir():
            return []
        if stage is None:
            stages = [
                entry.name
                for entry in self.root.iterdir()
                if entry.is_dir() and not entry.name.startswith(".") and entry.name != RUNS_DIR
            ]
        else:
            _check_component("stage", stage)
            stages = [stage]
        found = []
        for name in stages:
            stage_dir = self.root / name
            if not stage_dir.is_dir():
                continue
            found.extend(
                (name, entry.name) for entry in stage_dir.iterdir() if (entry / MANIFEST).is_file()
            )
        return sorted(found)

    def clean_staging(self, prefix: str = "") -> list[Path]:
        """Remove staging directories (matching ``prefix``) whose owning process has died."""
        if not self.staging_root.is_dir():
            return []
        removed = []
        for entry in sorted(self.staging_root.iterdir()):
            pid = _staging_pid(entry.name)
            if not entry.name.startswith(prefix) or pid is None or _pid_alive(pid):
                continue
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
        return removed

    @contextmanager
    def lock(
        self,
        stage: str,
        fp: str,
        *,
        wait: bool = True,
        on_wait: Callable[[LockHolder], None] | None = None,
    ) -> Iterator[ArtifactLock]:
        """Hold the exclusive lock of artifact (stage, fp) while building it.

        The lock covers everything under that key: its staging directories and its scratch
        beside them (``.staging/<stage>-<fp>.resume``, ``.ddp``), so two runs never write one
        staging key. It is :func:`exclusive_lock` on ``.locks/<stage>-<fp>.lock``. The lock is
        local to this machine's file system: a :class:`MirroredStore` locks its cache,
        so runs on two machines are not serialised (their uploads of equal content agree).
        """
        self.path(stage, fp)
        locks = self.root / LOCKS_DIR
        locks.mkdir(parents=True, exist_ok=True)
        with exclusive_lock(
            locks / f"{stage}-{fp}.lock",
            f"another run is building {stage}/{fp}",
            "run again to reuse its artifact once published",
            wait=wait,
            on_wait=on_wait,
            about={"stage": stage, "fingerprint": fp},
        ) as held:
            yield held

    def _new_staging_dir(self, stage: str, fp: str) -> Path:
        self.staging_root.mkdir(parents=True, exist_ok=True)
        path = self.staging_root / f"{stage}-{fp}-{os.getpid()}-{secrets.token_hex(4)}"
        path.mkdir()
        return path

    @contextmanager
    def publish(
        self,
        stage: str,
        fp: str,
        *,
        manifest: Mapping[str, Any] | None = None,
        replace: bool = False,
    ) -> Iterator[Staging]:
        """Yield a staging dir; on normal exit write the manifest last, then rename it into place.

        The manifest is ``manifest`` plus the fields the stage adds to ``Staging.manifest``, plus
        ``stage``, ``fingerprint``, ``code_version`` (unless given) and ``files`` (sha256 and size
        of every file). It holds no timestamps, so equal content gives byte-identical artifacts.
        If another process published the same artifact first, its copy is kept and ours dropped;
        with ``replace`` ours replaces it. On an exception the staging directory is removed.
        """
        final = self.path(stage, fp)
        self.clean_staging(prefix=f"{stage}-{fp}-")
        staging = Staging(self._new_staging_dir(stage, fp), dict(manifest or {}))
        try:
            yield staging
            self._write_manifest(staging, stage, fp)
            self._rename_into_place(staging.path, final, stage, fp, replace)
        except BaseException:
            shutil.rmtree(staging.path, ignore_errors=True)
            raise
        self._published(stage, fp, replace)

    def _published(self, stage: str, fp: str, replace: bool) -> None:
        """Called once an artifact is in place (a mirrored store uploads it here)."""

    def _write_manifest(self, staging: Staging, stage: str, fp: str) -> None:
        files: dict[str, dict[str, Any]] = {}
        directories = []
        for dirpath, dirnames, filenames in os.walk(staging.path):
            directory = Path(dirpath)
            directories.append(directory)
            dirnames.sort()
            for name in dirnames + filenames:
                entry = directory / name
                relative = entry.relative_to(staging.path).as_posix()
                if entry.is_symlink() or not (entry.is_dir() or entry.is_file()):
                    raise ValueError(f"artifact {stage}/{fp}: {relative} is not a regular file")
                if entry.is_dir():
                    continue
                if relative == MANIFEST:
                    raise ValueError(f"artifact {stage}/{fp}: {MANIFEST} is written by the store")
                with open(entry, "rb") as handle:
                    os.fsync(handle.fileno())
                    sha256 = hashlib.file_digest(handle, "sha256").hexdigest()
                files[relative] = {"sha256": sha256, "bytes": entry.stat().st_size}
        record = {**staging.manifest}
        record.setdefault("code_version", current_code_version())
        record.update(stage=stage, fingerprint=fp, files=dict(sorted(files.items())))
        _write_json(staging.path / MANIFEST, record)
        for directory in reversed(directories):
            _fsync_path(directory)

    def _rename_into_place(
        self, staging: Path, final: Path, stage: str, fp: str, replace: bool
    ) -> None:
        final.parent.mkdir(parents=True, exist_ok=True)
        if replace and final.exists():
            displaced = self._new_staging_dir(stage, fp)
            os.rename(final, displaced / "old")
            shutil.rmtree(displaced, ignore_errors=True)
        try:
            os.rename(staging, final)
        except OSError as error:
            if error.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                raise
            if not self.exists(stage, fp):
                raise FileExistsError(
                    f"{final} exists but has no {MANIFEST}; this store did not make it, remove it"
                ) from error
            shutil.rmtree(staging, ignore_errors=True)
            return
        _fsync_path(final.parent)

    def write_run_record(self, run_id: str, record: Mapping[str, Any]) -> Path:
        """Write ``runs/<run_id>.json`` atomically and return its path."""
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        path = self.runs_dir / f"{run_id}.json"
        temporary = self.runs_dir / f".{run_id}.json.{os.getpid()}.tmp"
        _write_json(temporary, record)
        os.replace(temporary, path)
        return path


def is_url(root: str | Path) -> bool:
    """True for an fsspec URL (``s3://…``, ``memory://…``, ``file://…``), not a plain path."""
    return "://" in str(root)


def default_cache_dir(url: str) -> Path:
    """Where a store at ``url`` keeps its local copies: one directory per URL."""
    base = Path(os.environ.get("RLPIPE_CACHE", Path.home() / ".cache" / "rlpipe"))
    return base / hashlib.sha256(url.encode()).hexdigest()[:16]


class MirroredStore(ArtifactStore):
    """An artifact store at an fsspec URL, worked on through a local copy.

    Stages read and write local directories (checkpoints, Arrow datasets, plots need real
    paths), so each artifact is built in the local cache exactly as in :class:`ArtifactStore`
    and then uploaded: every file first, ``manifest.json`` last. An artifact is published on
    the remote when its manifest is there, which is what :meth:`exists` asks, so no reader ever
    takes a partial upload for an artifact. What an object store weakens: there is no atomic
    rename of a directory, so a kill during an upload leaves manifest-less files under the final
    prefix (invisible to :meth:`exists`, overwritten by the next publish of the same content);
    and a ``replace`` removes the remote manifest before uploading, so the artifact is briefly
    unpublished instead of switching in one step. Input artifacts are downloaded into the cache
    on first use (they are immutable: a fingerprint names one content) and checked against
    their manifest. Run records are uploaded beside the artifacts. :meth:`lock` is inherited:
    it serialises runs that share this cache on one machine, not runs on two machines.
    """

    def __init__(self, url: str, cache_dir: str | Path | None = None) -> None:
        import fsspec

        super().__init__(cache_dir or default_cache_dir(url))
        self.url = url.rstrip("/")
        self.fs, self.base = fsspec.core.url_to_fs(self.url)

    def _remote(self, *parts: str) -> str:
        return "/".join([self.base.rstrip("/"), *parts])

    def exists(self, stage: str, fp: str) -> bool:
        return super().exists(stage, fp) or self.fs.exists(self._remote(stage, fp, MANIFEST))

    def read_manifest(self, stage: str, fp: str) -> dict[str, Any]:
        if super().exists(stage, fp):
            return super().read_manifest(stage, fp)
        remote = self._remote(stage, fp, MANIFEST)
        if not self.fs.exists(remote):
            raise FileNotFoundError(f"no published artifact: {self.url}/{stage}/{fp}/{MANIFEST}")
        return checked_manifest(f"{self.url}/{stage}/{fp}", self.fs.cat_file(remote))

    def list(self, stage: str | None = None) -> list[tuple[str, str]]:
        found = set(super().list(stage))
        for manifest in self.fs.glob(self._remote(stage or "*", "*", MANIFEST)):
            *_, name, fp, _ = manifest.split("/")
            try:
                self.path(name, fp)
            except ValueError:  # not a name this store makes: never an artifact of it
                continue
            found.add((name, fp))
        return sorted(found)

    def materialise(self, stage: str, fp: str) -> Path:
        """The local copy of a published artifact, downloaded (manifest last) if missing.

        Every key of the remote manifest must name a file inside the artifact (see
        :func:`checked_manifest`) and every downloaded file must have the size and sha256 its
        entry gives; otherwise :class:`CorruptArtifact` names the artifact and the key, and the
        cache keeps nothing of it.
        """
        local = self.path(stage, fp)
        if super().exists(stage, fp):
            return local
        where = f"{self.url}/{stage}/{fp}"
        manifest = self.read_manifest(stage, fp)
        staging = self._new_staging_dir(stage, fp)
        try:
            for relative, entry in manifest["files"].items():
                shown = _printable(relative, KEY_SHOWN_CHARS)
                target = staging / relative
                if not target.resolve().is_relative_to(staging.resolve()):
                    raise CorruptArtifact(f"{where}: file key {relative!r} leaves the artifact")
                target.parent.mkdir(parents=True, exist_ok=True)
                try:
                    self.fs.get_file(self._remote(stage, fp, relative), str(target))
                except FileNotFoundError:
                    raise CorruptArtifact(
                        f"{where}: {shown} is in {MANIFEST} but not in the store"
                    ) from None
                size = target.stat().st_size
                if size != entry["bytes"]:
                    raise CorruptArtifact(
                        f"{where}: {shown} has {size} bytes, {MANIFEST} says {entry['bytes']}"
                    )
                if file_sha256(target) != entry["sha256"]:
                    raise CorruptArtifact(
                        f"{where}: {shown} does not match the sha256 in {MANIFEST}"
                    )
            _write_json(staging / MANIFEST, manifest)
            self._rename_into_place(staging, local, stage, fp, replace=False)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        return local

    def _published(self, stage: str, fp: str, replace: bool) -> None:
        """Upload the artifact just published locally: every file, then the manifest."""
        local = self.path(stage, fp)
        remote_manifest = self._remote(stage, fp, MANIFEST)
        if self.fs.exists(remote_manifest):
            if not replace:
                return
            self.fs.rm_file(remote_manifest)
        manifest = json.loads((local / MANIFEST).read_text(encoding="utf-8"))
        for relative in manifest["files"]:
            remote = self._remote(stage, fp, relative)
            self.fs.makedirs(remote.rsplit("/", 1)[0], exist_ok=True)
            self.fs.put_file(str(local / relative), remote)
        self.fs.put_file(str(local / MANIFEST), remote_manifest)

    def write_run_record(self, run_id: str, record: Mapping[str, Any]) -> Path:
        path = super().write_run_record(run_id, record)
        self.fs.makedirs(self._remote(RUNS_DIR), exist_ok=True)
        self.fs.put_file(str(path), self._remote(RUNS_DIR, path.name))
        return path


def open_store(root: str | Path, cache_dir: str | Path | None = None) -> ArtifactStore:
    """A local :class:`ArtifactStore` for a path, a :class:`MirroredStore` for an fsspec URL."""
    return MirroredStore(str(root), cache_dir) if is_url(root) else ArtifactStore(root)
