"""Stage ``ingest``: logs (the simulate stage's, or configured sources) → datasets."""

from __future__ import annotations

import os
import shutil

from pipeline.artifacts import file_sha256
from pipeline.config import ConfigError, PipelineConfig
from pipeline.io.ingest import IngestInputs, check_usable, run_ingest
from pipeline.io.privacy import anonymisation_key, key_fingerprint
from pipeline.io.readers import discover_sources
from pipeline.io.remote import is_url, remote_identity, remote_log_files
from pipeline.runner import Stage, StageContext
from pipeline.stages.simulate import LOG_DIR


def run(ctx: StageContext) -> None:
    """Ingest into the staging dir; fail (publishing nothing) when the input is unusable."""
    cfg, reward = ctx.config["ingest"], ctx.config["reward"]
    downloads = ctx.out.parent / f"{ctx.out.name}.sources"
    try:
        if cfg.sources:
            inputs = IngestInputs.from_specs(
                cfg.sources, download_dir=downloads, exclude=cfg.exclude
            )
        else:
            logs = ctx.inputs["simulate"] / LOG_DIR
            inputs = IngestInputs.from_specs([str(logs)], root=logs, exclude=cfg.exclude)
        work = ctx.out.parent / f"{ctx.out.name}.work"
        manifest = run_ingest(
            inputs,
            cfg,
            reward,
            ctx.out,
            work,
            progress=os.isatty(2),
            engine=ctx.engine,
            ray_address=ctx.ray_address,
        )
    finally:
        shutil.rmtree(downloads, ignore_errors=True)
    check_usable(manifest)
    ctx.manifest.update(manifest)


def external_inputs(section: dict) -> dict[str, str]:
    """Checksums of configured source files and the anonymisation key's id (never the key).

    Runs while the runner fingerprints, before anything is written, so a source that names no
    log file is reported here as a ConfigError (a usage error) rather than as a crash.
    """
    cfg = section["ingest"]
    out = {"anonymisation_key": key_fingerprint(_key_or_none(cfg))}
    if cfg.sources:
        local = [s for s in cfg.sources if not is_url(s)]
        try:
            paths = discover_sources(local, cfg.exclude) if local else []
            urls = [u for s in cfg.sources if is_url(s) for u in remote_log_files(s, cfg.exclude)]
        except (FileNotFoundError, ValueError) as exc:
            raise ConfigError(f"ingest: {exc}") from None
        for path in paths:
            out[str(path)] = file_sha256(path)
        for url in urls:
            out[url] = remote_identity(url)
    return out


def _key_or_none(cfg) -> bytes | None:
    try:
        return anonymisation_key(cfg.anonymise_key_env, cfg.anonymise)
    except ValueError:
        return None  # run() raises the clear error; planning must not


def stage(config: PipelineConfig) -> Stage:
    """The ingest stage; it depends on ``simulate`` only when no sources are configured."""
    return Stage(
        name="ingest",
        section=("ingest", "reward"),
        inputs=() if config.ingest.sources else ("simulate",),
        fn=run,
        description="Validated, anonymised transitions/preferences/prompts/quarantine datasets.",
        external_inputs=external_inputs,
    )
