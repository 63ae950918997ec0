"""The pipeline's stages, in DAG order."""

from __future__ import annotations

from pipeline.runner import Stage
from pipeline.stages import simulate

STAGES: tuple[Stage, ...] = (simulate.STAGE,)
