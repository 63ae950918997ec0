"""Tracking: each completed stage's training curve and metric records in TensorBoard event files
and an MLflow run (local file store), under the names of the artifact's own logs."""

from __future__ import annotations

import json

from mlflow.tracking import MlflowClient
from pydantic import BaseModel
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from pipeline.artifacts import ArtifactStore
from pipeline.cli.common import runner_for
from pipeline.config import parse_config
from pipeline.runner import Runner, Stage, StageContext
from pipeline.tracking import MLflowTracker, TensorBoardTracker

CURVE = [
    {"step": 10, "losses/td": 0.5, "q/mean": -1.25},
    {"step": 20, "losses/td": 0.25, "q/mean": -1.5},
]
RECORDS = [
    {"name": "policy_value", "value": 1.5, "target": "cql", "method": "dr+normal", "n": 9},
    {
        "name": "pass_rate",
        "value": 0.75,
        "target": "sft",
        "method": "verifier",
        "n": 4,
        "slice": {"task_type": "code"},
    },
]


class Train(BaseModel):
    learning_rate: float = 3e-4
    hidden_sizes: list[int] = [16, 16]


class Config(BaseModel):
    train: Train = Train()


def train(ctx: StageContext) -> None:
    (ctx.out / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in CURVE))
    (ctx.out / "metrics.json").write_text(json.dumps(RECORDS))


class Broken:
    def log_stage(self, *args) -> None:
        raise ConnectionError("tracking server unreachable")


def test_a_stage_is_tracked_in_tensorboard_and_mlflow_under_its_own_names(tmp_path, monkeypatch):
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")
    uri = (tmp_path / "mlruns").as_uri()
    lines = []
    trackers = [
        TensorBoardTracker(tmp_path / "tb"),
        MLflowTracker(uri, "tests"),
        Broken(),
    ]
    runner = Runner(
        ArtifactStore(tmp_path / "store"),
        [Stage("train_cql", "train", (), train)],
        Config(),
        log=lines.append,
        trackers=trackers,
    )
    record = runner.run()
    assert record.ok, "a failing tracker does not fail the run"
    assert any("warning: Broken failed: ConnectionError" in line for line in lines)
    fp = record.stages[0].fingerprint

    events = EventAccumulator(str(tmp_path / "tb" / "train_cql" / fp))
    events.Reload()
    assert [(e.step, e.value) for e in events.Scalars("losses/td")] == [(10, 0.5), (20, 0.25)]
    assert [(e.step, e.value) for e in events.Scalars("q/mean")] == [(10, -1.25), (20, -1.5)]
    assert events.Scalars("policy_value/cql/dr+normal")[0].value == 1.5
    assert events.Scalars("pass_rate/sft/verifier/task_type=code")[0].value == 0.75

    client = MlflowClient(uri)
    (run,) = client.search_runs([client.get_experiment_by_name("tests").experiment_id])
    assert run.data.tags["rlpipe.fingerprint"] == fp
    assert run.data.tags["rlpipe.run"] == record.run_id
    assert run.data.params == {"learning_rate": "0.0003", "hidden_sizes": "[16, 16]"}
    history = client.get_metric_history(run.info.run_id, "losses/td")
    assert [(m.step, m.value) for m in history] == [(10, 0.5), (20, 0.25)]
    assert run.data.metrics["policy_value/cql/dr_normal"] == 1.5

    runner.run()  # skipped: nothing new to track
    assert len(client.search_runs([run.info.experiment_id])) == 1


def test_tracking_changes_no_fingerprint_and_needs_its_extra_only_when_on(tmp_path):
    plain = parse_config({"run": {"root": str(tmp_path)}})
    tracked = parse_config({"run": {"root": str(tmp_path), "tracking": {"tensorboard": True}}})
    fingerprints = [[fp for _, fp, _ in runner_for(c, None).plan()] for c in (plain, tracked)]
    assert fingerprints[0] == fingerprints[1]
    assert runner_for(plain, None).trackers == []
    assert [type(t).__name__ for t in runner_for(tracked, None).trackers] == ["TensorBoardTracker"]


def test_mlflow_params_are_the_flattened_section():
    from pipeline.tracking import flat_params

    nested = {"loop": {"steps": 5, "lr": 0.1}, "name": "x", "sizes": [1, 2]}
    assert flat_params(nested) == {
        "loop.steps": "5",
        "loop.lr": "0.1",
        "name": "x",
        "sizes": "[1, 2]",
    }
