"""The offline-RL stages and `rlpipe train offline` on ingested simulator logs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from datasets import load_from_disk

from models.offline.policy import OfflinePolicy
from pipeline.cli import EXIT_CONFIG, main
from pipeline.transitions import load_transitions

SMALL = (
    "[simulate]\nsessions = 120\nprompts = 3\npairs = 6\n"
    "[offline.loop]\nsteps = 40\nlog_every = 10\ncheckpoint_every = 20\n"
    + "".join(f"[offline.{a}]\nhidden_sizes = [16]\n" for a in ("bc", "cql", "iql", "bcq"))
)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("offline-store")
    config = root / "pipeline.toml"
    config.write_text(f'[run]\nroot = "{root / "store"}"\n' + SMALL)
    assert main(["run", "--config", str(config), "simulate", "ingest"]) == 0
    return root


def ingest_artifact(store: Path) -> Path:
    return next((store / "store" / "ingest").iterdir())


def test_load_transitions_matches_the_dataset_rows(store):
    artifact = ingest_artifact(store)
    manifest = json.loads((artifact / "manifest.json").read_text())
    data = load_transitions(artifact / "transitions", "train", manifest["action_space"])
    rows = load_from_disk(str(artifact / "transitions"))["train"].to_pandas()
    rows = rows.sort_values(["episode_id", "step"]).reset_index(drop=True)
    assert len(data) == len(rows)
    assert np.array_equal(data.obs, np.stack(rows["obs"]).astype(np.float32))
    assert np.array_equal(data.action, rows["action"].to_numpy())
    assert np.array_equal(data.terminated, rows["terminated"].to_numpy())
    assert np.array_equal(data.has_next_obs, rows["has_next_obs"].to_numpy())
    assert data.propensity == pytest.approx(rows["propensity"].to_numpy())
    within = (data.episode[1:] == data.episode[:-1]) & data.has_next_obs[:-1]
    assert np.array_equal(data.next_obs[:-1][within], data.obs[1:][within])
    assert data.action_probs is not None and data.action_probs.sum(1) == pytest.approx(1.0)


def test_pipeline_stage_writes_a_loadable_policy_and_is_skipped_when_rerun(store, capsys):
    config = store / "pipeline.toml"
    assert main(["train", "offline", "--algo", "cql", "--config", str(config)]) == 0
    out = capsys.readouterr().out
    assert "cql policy:" in out and "logged_action_agreement" in out
    artifact = next((store / "store" / "train_cql").iterdir())
    policy = OfflinePolicy.from_pretrained(artifact)
    assert policy.mode == "greedy" and policy.config["algorithm"] == "cql"
    lines = (artifact / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in lines] == [10, 20, 30, 40]
    assert {"losses/td", "losses/cql_penalty", "q/mean"} <= set(json.loads(lines[-1]))
    assert not list((store / "store" / ".staging").glob("*.resume"))
    assert main(["run", "--config", str(config), "train_cql", "--dry-run"]) == 0
    plan = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()}
    assert plan["train_cql"].endswith("up to date")


def test_train_offline_on_an_ingest_artifact_into_a_directory(store, tmp_path, capsys):
    config = tmp_path / "c.toml"
    config.write_text(SMALL)
    out = tmp_path / "bc-policy"
    argv = ["train", "offline", "--algo", "bc", "--config", str(config)]
    argv += ["--data", str(ingest_artifact(store)), "--out", str(out), "--steps", "30"]
    assert main(argv) == 0
    policy = OfflinePolicy.from_pretrained(out)
    assert policy.mode == "stochastic" and policy.temperature > 0
    records = {(r["name"], r["method"]): r for r in json.loads((out / "metrics.json").read_text())}
    assert ("behaviour_nll", "bc") in records and ("behaviour_ece", "bc") in records
    assert records[("behaviour_nll", "logged_propensity")]["value"] > 0
    assert json.loads((out / "config.json").read_text())["training"]["steps"] == 30
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["stage"] == "train_bc" and manifest["config"]["offline.loop"]["steps"] == 30
    assert manifest["inputs"] == {"data": ingest_artifact(store).name}
    capsys.readouterr()
    assert main(argv) == EXIT_CONFIG
    assert "exists and is not empty (pass --force to replace it)" in capsys.readouterr().err


def test_train_offline_rejects_a_directory_that_is_not_an_ingest_artifact(tmp_path, capsys):
    argv = ["train", "offline", "--algo", "iql", "--data", str(tmp_path), "--out", "x"]
    assert main(argv) == EXIT_CONFIG
    assert "not an ingest artifact" in capsys.readouterr().err


def test_bcq_stage_publishes_a_greedy_batch_constrained_policy(store, capsys):
    config = store / "pipeline.toml"
    assert main(["train", "offline", "--algo", "bcq", "--config", str(config)]) == 0
    assert "bcq policy:" in capsys.readouterr().out
    artifact = next((store / "store" / "train_bcq").iterdir())
    policy = OfflinePolicy.from_pretrained(artifact)
    assert policy.mode == "greedy" and policy.network_kind == "bcq"
    last = json.loads((artifact / "metrics.jsonl").read_text().splitlines()[-1])
    assert {"losses/td", "losses/behaviour", "bcq/allowed_actions"} <= set(last)
    n_actions = policy.action_space.n
    assert 1 <= last["bcq/allowed_actions"] <= n_actions
    obs = load_transitions(ingest_artifact(store) / "transitions", "test", policy.action_space).obs
    probs = policy.action_probs(obs)
    assert probs.sum(1) == pytest.approx(1.0) and set(np.unique(probs)) <= {0.0, 1.0}


def test_td3bc_on_discrete_logs_fails_with_one_clear_line(store, capsys):
    config = store / "pipeline.toml"
    code = main(["train", "offline", "--algo", "td3bc", "--config", str(config)])
    err = capsys.readouterr().err
    assert code != 0 and "Traceback" not in err
    assert "td3bc is for continuous actions" in err


def test_constrained_cql_on_the_simulator_records_its_constraint_over_training(
    store, tmp_path, capsys
):
    """A tool-error limit of 'logged': the cost critic and multiplier appear in every metric
    record, in the component's own units (the limit = the logs' mean per session), and the
    published policy is the last step's, its network the Lagrangian one."""
    config = tmp_path / "c.toml"
    config.write_text(SMALL + '[offline.cql.constraints]\ntool_error = "logged"\n')
    out = tmp_path / "constrained"
    argv = ["train", "offline", "--algo", "cql", "--config", str(config)]
    assert main([*argv, "--data", str(ingest_artifact(store)), "--out", str(out)]) == 0
    log = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [10, 20, 30, 40]
    limits = {r["constraint/tool_error/limit"] for r in log}
    assert len(limits) == 1 and limits.pop() > 0
    assert all(r["constraint/tool_error/multiplier"] >= 0 for r in log)
    assert OfflinePolicy.from_pretrained(out).network_kind == "lagrangian_q"
    assert json.loads((out / "manifest.json").read_text())["selected_step"] == 40
    assert not (out / "selection.json").exists()
    config.write_text(SMALL + "[offline.cql.constraints]\nno_such_thing = 0.1\n")
    capsys.readouterr()
    argv += ["--data", str(ingest_artifact(store)), "--out", str(tmp_path / "bad")]
    assert main(argv) == EXIT_CONFIG
    err = capsys.readouterr().err
    assert "no reward component 'no_such_thing'" in err and "tool_error" in err
    assert "Traceback" not in err
