"""What every ``rlpipe`` command shares: exit codes, config loading, options from config
models, atomic output directories (with the manifest of a direct ``--out`` artifact) and the
stage runner."""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import tempfile
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel

from pipeline.artifacts import (
    MANIFEST,
    ArtifactStore,
    LockHolder,
    canonical_json,
    exclusive_lock,
    file_sha256,
    fingerprint,
    open_store,
)
from pipeline.config import ConfigError, PipelineConfig, load_config, strip_optional
from pipeline.runner import RUNTIME_KEY, Runner
from pipeline.version import code_version

# 64 is sysexits EX_USAGE: never 2, which is the gate's "inconclusive", so a scheduler can tell
# a candidate that may not ship yet from a call that was wrong.
EXIT_CONFIG = 64
EXIT_FAILED = 1
EXIT_INTERRUPTED = 130


def add_command(
    sub: argparse._SubParsersAction, name: str, help_: str, description: str
) -> argparse.ArgumentParser:
    """A subcommand parser with its one-line help and its description."""
    return sub.add_parser(name, help=help_, description=description)


def config_opt(p: argparse.ArgumentParser) -> None:
    """The ``--config TOML`` option every stage command takes."""
    p.add_argument(
        "--config",
        "-c",
        metavar="TOML",
        default=None,
        help="pipeline config file (TOML); `rlpipe config` prints every key with its default",
    )


def force_opt(p: argparse.ArgumentParser, help_: str) -> None:
    """``--force`` (alias ``--overwrite``, the name ``simulate`` uses): re-run the stage, or
    replace a non-empty ``--out`` directory."""
    p.add_argument("--force", "--overwrite", dest="force", action="store_true", help=help_)


def option_name(prefix: str, field: str) -> str:
    return "--" + (prefix + field).replace("_", "-")


def add_model_options(
    parser: argparse.ArgumentParser, model: type[BaseModel], dest_prefix: str, opt_prefix: str = ""
) -> None:
    """One option per field of ``model`` (nested sections get ``--<section>-<field>``)."""
    for name, field in model.model_fields.items():
        ann = strip_optional(field.annotation)[0]  # X | None takes an X
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            add_model_options(parser, ann, f"{dest_prefix}{name}.", f"{opt_prefix}{name}_")
            continue
        dest = f"{dest_prefix}{name}"
        help_ = f"{field.description} (default: {field.default!r})"
        flag = option_name(opt_prefix, name)
        if ann is bool:
            parser.add_argument(
                flag, dest=dest, action=argparse.BooleanOptionalAction, default=None, help=help_
            )
        elif typing.get_origin(ann) is Literal:
            choices = typing.get_args(ann)
            parser.add_argument(flag, dest=dest, choices=choices, default=None, help=help_)
        else:
            parser.add_argument(
                flag, dest=dest, type=ann, default=None, metavar=name.upper(), help=help_
            )


def overrides_with(args: argparse.Namespace, prefix: str) -> dict[str, Any]:
    return {k: v for k, v in vars(args).items() if k.startswith(prefix) and v is not None}


def load(args: argparse.Namespace, overrides: dict[str, Any] | None = None) -> PipelineConfig:
    return load_config(getattr(args, "config", None), overrides)


def artifact_fingerprint(path: Path) -> str | None:
    """The fingerprint in a directory's ``manifest.json`` (a store artifact, or a direct
    ``--out`` one), None when it has none."""
    manifest = path / MANIFEST
    if not manifest.is_file():
        return None
    try:
        value = json.loads(manifest.read_text()).get("fingerprint")
    except (UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        return None
    return value if isinstance(value, str) and value else None


def input_identity(name: str, path: Path) -> dict[str, str]:
    """How an input enters a direct artifact's fingerprint: ``{name: fingerprint}`` when it
    has a manifest, else ``{name/<file>: sha256}`` for each of its files (a user's checkpoint;
    a file input is its own one entry). A path that is not there adds nothing: the stage that
    reads it fails with its own message."""
    found = artifact_fingerprint(path) if path.is_dir() else None
    if found is not None:
        return {name: found}
    if path.is_file():
        return {name: file_sha256(path)}
    files = sorted(f for f in path.rglob("*") if f.is_file()) if path.is_dir() else []
    return {f"{name}/{f.relative_to(path).as_posix()}": file_sha256(f) for f in files}


@dataclass(frozen=True)
class DirectArtifact:
    """What the manifest of a direct ``--out`` artifact records, in the runner's shape: the
    stage, its config section, the run seed and its inputs (name → directory or file). Its
    fingerprint is the runner's :func:`~pipeline.artifacts.fingerprint` of those, each input
    counted by :func:`input_identity`."""

    stage: str
    section: Any
    inputs: Mapping[str, Path]
    seed: int

    def manifest(self) -> tuple[str, dict[str, Any]]:
        """(fingerprint, the manifest fields the store's writer completes)."""
        inputs: dict[str, str] = {}
        for name, path in self.inputs.items():
            inputs.update(input_identity(name, Path(path)))
        version = code_version()
        config = {"section": self.section, "seed": self.seed}
        fp = fingerprint(self.stage, config, inputs, version)
        return fp, {
            "code_version": version,
            "config": self.section,
            "config_sha256": hashlib.sha256(canonical_json(self.section)).hexdigest(),
            "inputs": inputs,
            "seed": self.seed,
        }


def publish_direct(root: Path, artifact: DirectArtifact, write: Callable[[Path], Any]):
    """Run ``write`` in a staging directory of a one-artifact store at ``root`` and publish it
    there, so the store writes its manifest (the writer's result but ``runtime``, files and
    their checksums, last); (the result, the published directory)."""
    fp, manifest = artifact.manifest()
    store = ArtifactStore(root)
    with store.publish(artifact.stage, fp, manifest=manifest) as staging:
        result = write(staging.path)
        if isinstance(result, Mapping):
            staging.manifest.update({k: v for k, v in result.items() if k != RUNTIME_KEY})
    return result, store.path(artifact.stage, fp)


def write_atomically(
    out: Path,
    overwrite: bool,
    write,
    scratch: Path | None = None,
    *,
    flag: str = "--force",
    artifact: DirectArtifact | None = None,
) -> Any:
    """Run ``write(tmp_dir)`` then rename the directory to ``out``; nothing partial is left.

    The whole write holds the exclusive lock ``.<name>.lock`` beside ``out``, so two processes
    writing one directory take turns: the second waits (saying once who holds it), then finds
    the first one's output and, without ``overwrite`` (the command's ``flag``), refuses it.
    ``scratch`` (the resume directory a trainer keeps beside ``out``) belongs to the same lock
    and is removed once ``out`` is in place. With ``artifact`` the directory gets the store's
    ``manifest.json`` (:func:`publish_direct`), so later stages and the gate know its
    fingerprint.
    """
    from models.state import discard_resume

    out.parent.mkdir(parents=True, exist_ok=True)

    def waiting(holder: LockHolder) -> None:
        print(f"rlpipe: waiting for the process writing {out} ({holder})", file=sys.stderr)

    lock = out.parent / f".{out.name}.lock"
    busy = f"{out} is being written"
    with exclusive_lock(lock, busy, "try again later", on_wait=waiting, about={"output": str(out)}):
        if out.exists() and any(out.iterdir()) and not overwrite:
            raise ConfigError(f"{out}: exists and is not empty (pass {flag} to replace it)")
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
        try:
            if artifact is None:
                result, written = write(tmp), tmp
            else:
                result, written = publish_direct(tmp, artifact, write)
            if out.exists():
                shutil.rmtree(out)
            os.rename(written, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        shutil.rmtree(tmp, ignore_errors=True)  # what is left of a one-artifact store
        if scratch is not None:
            discard_resume(scratch)
        return result


def runner_for(
    cfg: PipelineConfig, root: str | None, debug: bool = False, *, wait: bool = True
) -> Runner:
    """A runner over every stage; with ``debug`` it logs the traceback of any failure; without
    ``wait`` a stage another run is building fails at once naming that run."""
    from pipeline.stages import build_stages
    from pipeline.tracking import trackers_for

    store = open_store(root or cfg.run.root, cfg.run.cache_dir)
    trackers = trackers_for(cfg.run.tracking, store.root)
    return Runner(
        store,
        build_stages(cfg),
        cfg,
        seed=cfg.run.seed,
        debug=debug,
        trackers=trackers,
        engine=cfg.run.engine,
        ray_address=cfg.run.ray_address,
        wait=wait,
    )


def run_one_stage(cfg: PipelineConfig, args: argparse.Namespace, name: str) -> Path | None:
    """Run stage ``name`` (and what it needs); its artifact path, or None after printing why."""
    runner = runner_for(cfg, args.root, args.debug)
    record = runner.run([name], force=args.force)
    if not record.ok:
        failed = next(s for s in record.stages if s.status == "failed")
        print(f"rlpipe {args.command}: stage {failed.name} failed: {failed.error}", file=sys.stderr)
        return None
    result = next(s for s in record.stages if s.name == name)
    return runner.store.materialise(name, result.fingerprint)


def ingest_artifact(path: str) -> tuple[Path, dict[str, Any]]:
    """An ingest artifact's transitions directory and manifest; a ConfigError if it is not one."""
    data = Path(path)
    if not (data / "manifest.json").is_file() or not (data / "transitions").is_dir():
        raise ConfigError(f"{data}: not an ingest artifact (needs manifest.json and transitions/)")
    return data / "transitions", json.loads((data / "manifest.json").read_text())
