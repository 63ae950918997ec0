"""The pipeline's stages, in DAG order."""

from __future__ import annotations

from pipeline.config import PipelineConfig
from pipeline.runner import Stage
from pipeline.stages import align, eval_lm, gate, ingest, offline, ope, rl, simulate


def build_stages(config: PipelineConfig) -> list[Stage]:
    """Every stage of the pipeline for this configuration."""
    return [
        simulate.STAGE,
        ingest.stage(config),
        *offline.stages(config),
        ope.stage(config),
        *align.stages(config),
        *rl.stages(config),
        *eval_lm.stages(config),
        gate.stage(config),
    ]
