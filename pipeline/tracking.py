"""Experiment tracking: each completed stage's metrics as TensorBoard event files and MLflow runs.

Trackers run after a stage is published and read only its artifact: the training curves of
``metrics.jsonl`` under the very names logged there (``losses/td``, ``loss``, ``rewards/chosen``,
``objective/kl``, …, at their steps) and the metric records of ``metrics.json`` as
``<name>/<target>/<method>`` (slices appended), so what a dashboard shows is what the artifact
says. They write outside the artifacts (TensorBoard under ``<root>/tracking/tensorboard/``), so
turning tracking on changes no fingerprint and no artifact byte. A tracker that fails (a
tracking server down) prints one warning line and the run goes on.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Protocol

from evals.records import read_records
from pipeline.config import ConfigError

TRAINING_LOG = "metrics.jsonl"
RECORDS = "metrics.json"
MLFLOW_BATCH = 100  # MLflow's limit of params per log_batch call
MLFLOW_PARAM_CHARS = 6000


class Tracker(Protocol):
    def log_stage(
        self, stage: str, fingerprint: str, section: Any, artifact: Path, run_id: str
    ) -> None: ...


def training_curve(artifact: Path) -> Iterator[tuple[int, str, float]]:
    """``(step, name, value)`` of every number in the artifact's ``metrics.jsonl``."""
    path = artifact / TRAINING_LOG
    if not path.is_file():
        return
    for line in path.read_text(encoding="utf-8").splitlines():
        row = json.loads(line)
        step = int(row.pop("step"))
        for name, value in row.items():
            if isinstance(value, int | float) and not isinstance(value, bool):
                yield step, name, float(value)


def record_values(artifact: Path) -> Iterator[tuple[str, float]]:
    """``(key, value)`` of every metric record in the artifact's ``metrics.json``."""
    path = artifact / RECORDS
    if not path.is_file():
        return
    for record in read_records(path):
        if record.value is None:
            continue
        parts = [record.name, record.target, record.method]
        parts += [f"{k}={v}" for k, v in sorted(record.slice.items())]
        if "step" in record.extras:
            parts.append(f"step={record.extras['step']}")
        yield "/".join(str(p) for p in parts if p not in (None, "")), record.value


def flat_params(section: Any, prefix: str = "") -> dict[str, str]:
    """A config section (JSON-like) as dotted keys → strings (MLflow params)."""
    if hasattr(section, "model_dump"):
        section = section.model_dump(mode="json")
    if isinstance(section, dict):
        out: dict[str, str] = {}
        for key, value in section.items():
            out.update(flat_params(value, f"{prefix}.{key}" if prefix else str(key)))
        return out
    text = section if isinstance(section, str) else json.dumps(section, default=str)
    return {prefix or "value": text[:MLFLOW_PARAM_CHARS]}


class TensorBoardTracker:
    """Event files under ``<directory>/<stage>/<fingerprint>/``."""

    def __init__(self, directory: Path) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as exc:
            raise ConfigError(
                "[run.tracking].tensorboard = true needs TensorBoard: "
                "pip install 'rlpipe[tracking]'"
            ) from exc
        self.directory = Path(directory)
        self.writer_class = SummaryWriter

    def log_stage(
        self, stage: str, fingerprint: str, section: Any, artifact: Path, run_id: str
    ) -> None:
        writer = self.writer_class(str(self.directory / stage / fingerprint))
        try:
            for step, name, value in training_curve(artifact):
                writer.add_scalar(name, value, step)
            for key, value in record_values(artifact):
                writer.add_scalar(key, value, 0)
            writer.add_text("rlpipe", f"stage {stage}, fingerprint {fingerprint}, run {run_id}")
        finally:
            writer.close()


MLFLOW_KEY = re.compile(r"[^0-9A-Za-z_\-. :/]")


class MLflowTracker:
    """One MLflow run per completed stage in ``experiment``: the stage's config as params, its
    fingerprint, stage and rlpipe run id as tags, the training curve and the records as metrics."""

    def __init__(self, uri: str, experiment: str) -> None:
        try:
            from mlflow.tracking import MlflowClient
        except ImportError as exc:
            raise ConfigError(
                "[run.tracking].mlflow_uri needs MLflow: pip install 'rlpipe[tracking]'"
            ) from exc
        self.client = MlflowClient(tracking_uri=uri)
        self.experiment = experiment

    def _experiment_id(self) -> str:
        found = self.client.get_experiment_by_name(self.experiment)
        return found.experiment_id if found else self.client.create_experiment(self.experiment)

    def log_stage(
        self, stage: str, fingerprint: str, section: Any, artifact: Path, run_id: str
    ) -> None:
        from mlflow.entities import Metric, Param

        tags = {"rlpipe.stage": stage, "rlpipe.fingerprint": fingerprint, "rlpipe.run": run_id}
        run = self.client.create_run(
            self._experiment_id(), tags=tags, run_name=f"{stage}-{fingerprint[:8]}"
        )
        rid = run.info.run_id
        params = [Param(MLFLOW_KEY.sub("_", k), v) for k, v in flat_params(section).items()]
        metrics = [
            Metric(MLFLOW_KEY.sub("_", name), value, 0, step)
            for step, name, value in training_curve(artifact)
        ]
        metrics += [
            Metric(MLFLOW_KEY.sub("_", key), value, 0, 0) for key, value in record_values(artifact)
        ]
        for i in range(0, max(len(params), len(metrics)), MLFLOW_BATCH):
            self.client.log_batch(
                rid, metrics=metrics[i : i + MLFLOW_BATCH], params=params[i : i + MLFLOW_BATCH]
            )
        self.client.set_terminated(rid)


def trackers_for(tracking: Any, root: Path) -> list[Tracker]:
    """The trackers ``[run.tracking]`` turns on (none by default)."""
    out: list[Tracker] = []
    if tracking.tensorboard:
        out.append(TensorBoardTracker(root / "tracking" / "tensorboard"))
    if tracking.mlflow_uri:
        out.append(MLflowTracker(tracking.mlflow_uri, tracking.mlflow_experiment))
    return out
