"""Running rlpipe from a scheduler: every stage is one CLI call on published artifacts."""

from __future__ import annotations

import shlex
from pathlib import Path

from pipeline.config import load_config
from pipeline.stages import build_stages


def stage_commands(config_path: str | Path, rlpipe: str = "rlpipe") -> dict[str, str]:
    """One shell command per stage of the configured DAG, in DAG order.

    Each is ``rlpipe run --config C --only STAGE``: it reads its inputs' published artifacts
    (named by fingerprint) from the store, does nothing when its own artifact exists, and exits
    0 (done), 1 (failed, or an input artifact missing) or 64 (a usage or config error). The gate
    is ``rlpipe gate --config C``, whose exit code is the decision: 0 ship, 1 block, 2
    inconclusive.
    """
    config = shlex.quote(str(config_path))
    return {
        stage.name: (
            f"{rlpipe} gate --config {config}"
            if stage.name == "gate"
            else f"{rlpipe} run --config {config} --only {stage.name}"
        )
        for stage in build_stages(load_config(config_path))
    }


def stage_edges(config_path: str | Path) -> list[tuple[str, str]]:
    """``(upstream, downstream)`` for every input of every stage of the configured DAG."""
    return [
        (upstream, stage.name)
        for stage in build_stages(load_config(config_path))
        for upstream in stage.inputs
    ]
