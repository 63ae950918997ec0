"""Scheduler use: one CLI call per stage with the DAG's edges, and the Airflow DAG built from
them (checked against stand-in Airflow classes here, and parsed by Airflow where installed)."""

from __future__ import annotations

import importlib.util
import runpy
import shlex
import sys
import types
from pathlib import Path

import pytest

from pipeline.cli import build_parser
from pipeline.config import load_config
from pipeline.schedule import stage_commands, stage_edges
from pipeline.stages import build_stages

DAG_FILE = Path(__file__).resolve().parents[1] / "pipeline" / "schedule" / "airflow_dag.py"


@pytest.fixture
def config(tmp_path) -> Path:
    path = tmp_path / "my pipeline.toml"
    path.write_text(f'[run]\nroot = "{tmp_path / "store"}"\n[offline]\nalgos = ["bc", "iql"]\n')
    return path


def test_every_stage_is_one_cli_call_on_the_published_artifacts(config):
    commands = stage_commands(config)
    stages = build_stages(load_config(config))
    assert list(commands) == [s.name for s in stages]
    assert "train_cql" not in commands and "train_iql" in commands
    parser = build_parser()
    for name, command in commands.items():
        argv = shlex.split(command)
        assert argv[0] == "rlpipe"
        args = parser.parse_args(argv[1:])
        assert args.config == str(config)  # the quoted path with its space survives the shell
        if name == "gate":
            assert args.command == "gate" and not args.records  # exit code = the decision
        else:
            assert args.command == "run" and args.only == name and not args.stages
    assert set(stage_edges(config)) == {(i, s.name) for s in stages for i in s.inputs}
    assert ("ope", "gate") in stage_edges(config) and ("train_iql", "ope") in stage_edges(config)


class Task:
    def __init__(self, task_id: str, bash_command: str) -> None:
        self.task_id, self.bash_command = task_id, bash_command
        DAG.current.tasks[task_id] = self

    def __rshift__(self, other: Task) -> Task:
        DAG.current.edges.append((self.task_id, other.task_id))
        return other


class DAG:
    current: DAG

    def __init__(self, dag_id: str, **kwargs) -> None:
        self.dag_id, self.kwargs, self.tasks, self.edges = dag_id, kwargs, {}, []

    def __enter__(self) -> DAG:
        DAG.current = self
        return self

    def __exit__(self, *exc) -> None:
        return None


def test_the_airflow_dag_has_a_task_per_stage_and_the_pipeline_edges(config, monkeypatch):
    modules = {
        "airflow": types.ModuleType("airflow"),
        "airflow.sdk": types.SimpleNamespace(DAG=DAG),
        "airflow.providers": types.ModuleType("airflow.providers"),
        "airflow.providers.standard": types.ModuleType("airflow.providers.standard"),
        "airflow.providers.standard.operators": types.ModuleType("ops"),
        "airflow.providers.standard.operators.bash": types.SimpleNamespace(BashOperator=Task),
    }
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    monkeypatch.setenv("RLPIPE_CONFIG", str(config))
    dag = runpy.run_path(str(DAG_FILE))["dag"]
    assert dag.dag_id == "rlpipe" and dag.kwargs["catchup"] is False
    assert {k: t.bash_command for k, t in dag.tasks.items()} == stage_commands(config)
    assert sorted(dag.edges) == sorted(stage_edges(config))


def test_airflow_parses_the_dag_file(config, monkeypatch, tmp_path):
    if importlib.util.find_spec("airflow") is None:
        pytest.skip("Airflow is not installed (pip install apache-airflow to run this check)")
    from airflow.models.dagbag import DagBag

    monkeypatch.setenv("RLPIPE_CONFIG", str(config))
    monkeypatch.setenv("AIRFLOW_HOME", str(tmp_path / "airflow"))
    bag = DagBag(dag_folder=str(DAG_FILE), include_examples=False)
    assert bag.import_errors == {}
    assert set(bag.dags["rlpipe"].task_ids) == set(stage_commands(config))
