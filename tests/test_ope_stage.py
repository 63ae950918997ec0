"""The ope stage and `rlpipe ope` on a small ingested simulator log."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from evals.records import SHARED_KEYS
from pipeline.cli import EXIT_CONFIG, main
from pipeline.simulate.world import N_ACTIONS
from pipeline.stages.ope import current_checkpoint
from pipeline.transitions import load_transitions

SMALL = (
    "[simulate]\nsessions = 300\nprompts = 3\npairs = 6\n[align]\nenabled = false\n"
    '[offline]\nalgos = ["bc", "iql"]\n'
    "[offline.loop]\nsteps = 40\nlog_every = 10\ncheckpoint_every = 20\n"
    + "".join(f"[offline.{a}]\nhidden_sizes = [16]\n" for a in ("bc", "cql", "iql"))
    + "[ope]\nresamples = 200\nclone_steps = 100\n"
    "[ope.fqe]\nhidden_sizes = [16]\nsteps = 200\nmin_steps = 0\neval_every = 50\n"
    "[ope.state_ratio]\nhidden_sizes = [16]\nsteps = 200\n"
)
ESTIMATORS = {"dm", "is", "wis", "pdis", "wpdis", "dr", "wdr", "dr_tuned", "mdr"}


@pytest.fixture(scope="module")
def ope_artifact(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ope-store")
    config = root / "pipeline.toml"
    config.write_text(f'[run]\nroot = "{root / "store"}"\n' + SMALL)
    assert main(["run", "--config", str(config), "ope"]) == 0
    return next((root / "store" / "ope").iterdir())


COMPONENTS = {
    "shown",
    "accepted",
    "persisted",
    "reverted",
    "dissatisfied_followup",
    "tool_error",
    "latency_s",
}
COMPONENT_ESTIMATORS = {"wpdis", "dr", "wdr", "mdr"}


def test_metric_records_cover_every_target_and_estimator(ope_artifact):
    records = json.loads((ope_artifact / "metrics.json").read_text())
    targets = {r["target"] for r in records}
    assert {"bc", "iql"} <= targets and any(t.startswith("current:") for t in targets)
    value = [r for r in records if r["name"] == "policy_value"]
    for target in targets:
        methods = {
            r["method"].split("+")[0]
            for r in value
            if r["target"] == target and not r["method"].startswith("on_policy")
        }
        assert methods == ESTIMATORS
        for component in COMPONENTS:
            found = {
                r["method"].split("+")[0]
                for r in records
                if r["target"] == target and r["name"] == f"components/{component}"
            }
            assert found == COMPONENT_ESTIMATORS, (target, component)
    for r in records:  # one shape for every record, action distributions included
        assert list(r)[: len(SHARED_KEYS)] == list(SHARED_KEYS), r["name"]
    assert any(r["name"] == "action_distribution" for r in records)
    sampled = [r for r in records if r["samples"]]
    for r in sampled:
        assert r["level"] == 0.95 and r["ci_low"] <= r["ci_high"]
        samples = pq.read_table(ope_artifact / r["samples"]).to_pandas()
        assert len(samples) == r["n"] and samples["episode_id"].is_unique
        assert samples["value"].mean() == pytest.approx(r["value"], rel=1e-9, abs=1e-12)
        assert {"language", "task_type", "workflow"} <= set(samples.columns)
    direction = {r["name"]: r["higher_is_better"] for r in sampled}
    assert direction["components/accepted"] and not direction["components/reverted"]
    assert not direction["components/latency_s"] and direction["policy_value"]


def test_the_current_checkpoint_has_an_on_policy_value_from_its_own_sessions(ope_artifact):
    """The mean discounted return of the held-out sessions the current checkpoint logged."""
    store = ope_artifact.parents[1]
    ingest = next((store / "ingest").iterdir())
    manifest = json.loads((ingest / "manifest.json").read_text())
    held_out = load_transitions(
        ingest / "transitions", ["validation", "test"], manifest["action_space"]
    )
    own = held_out.subset(np.flatnonzero(held_out.info["checkpoint"] == "assist-v3"))
    records = json.loads((ope_artifact / "metrics.json").read_text())
    (on_policy,) = [r for r in records if r["method"].startswith("on_policy_return")]
    assert on_policy["target"] == "current:assist-v3"
    assert on_policy["value"] == pytest.approx(own.episode_returns(0.95).mean())
    assert on_policy["n"] == own.n_episodes


def test_every_target_has_its_action_distribution_on_the_held_out_states(ope_artifact):
    records = json.loads((ope_artifact / "metrics.json").read_text())
    dists = [r for r in records if r["name"] == "action_distribution"]
    overall = {r["target"]: r for r in dists if not r["slice"]}
    assert {"bc", "iql"} <= set(overall) and any(t.startswith("current:") for t in overall)
    for r in dists:
        assert sum(r["distribution"]) == pytest.approx(1.0)
        assert r["categories"][0] == "silent"
        assert r["value"] == pytest.approx(1.0 - r["distribution"][0])
    for target, r in overall.items():
        by_language = [d for d in dists if d["target"] == target and "language" in d["slice"]]
        assert sum(d["n"] for d in by_language) == r["n"]
        mixed = sum(np.array(d["distribution"]) * d["n"] for d in by_language) / r["n"]
        np.testing.assert_allclose(mixed, r["distribution"], atol=1e-9)


def test_the_current_checkpoint_is_the_one_that_logged_last(ope_artifact):
    store = ope_artifact.parents[1]
    ingest = next((store / "ingest").iterdir())
    manifest = json.loads((ingest / "manifest.json").read_text())
    train = load_transitions(ingest / "transitions", "train", manifest["action_space"])
    latest = train.info["checkpoint"][train.info["timestamp_ns"].argmax()]
    assert current_checkpoint(train) == latest == "assist-v3"  # checkpoints deploy in order
    report = json.loads((ope_artifact / "ope_report.json").read_text())["targets"]
    assert "current:assist-v3" in report


def test_report_has_diagnostics_and_a_readable_table(ope_artifact):
    report = json.loads((ope_artifact / "ope_report.json").read_text())["targets"]
    for r in report.values():
        diag = r["diagnostics"]
        assert diag["behaviour_source"] == "logged"
        assert 0 < diag["ess"] <= diag["episodes"]
        assert diag["support_violation"] == 0.0  # softmax logging policies cover every action
        assert np.isfinite(diag["fqe_validation_td_error"])
    text = (ope_artifact / "report.md").read_text()
    assert "| target |" in text and "ESS" in text
    assert all(f"## {t}" in text for t in report)


def test_ope_command_on_explicit_checkpoints(ope_artifact, tmp_path, capsys):
    store = ope_artifact.parents[1]
    ingest = next((store / "ingest").iterdir())
    iql = next((store / "train_iql").iterdir())
    config = tmp_path / "c.toml"
    config.write_text(SMALL)
    out = tmp_path / "ope-out"
    argv = [
        "ope",
        "--config",
        str(config),
        "--data",
        str(ingest),
        "--policy",
        f"mine={iql}",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    assert "| mine |" in capsys.readouterr().out
    records = json.loads((out / "metrics.json").read_text())
    assert {r["target"] for r in records} >= {"mine"}
    manifest = json.loads((out / "manifest.json").read_text())  # the gate reads its fingerprint
    assert manifest["stage"] == "ope" and manifest["fingerprint"]
    assert manifest["inputs"] == {"data": ingest.name, "policy/mine": iql.name}
    bad = ["ope", "--data", str(ingest), "--policy", str(tmp_path), "--out", str(tmp_path / "x")]
    assert main(bad) == EXIT_CONFIG
    assert "not a policy checkpoint" in capsys.readouterr().err


def test_per_unit_files_are_named_by_the_target_slug(ope_artifact):
    """A plain target keeps its name; ``current:assist-v3`` (a ``:`` no Windows path may hold)
    becomes its slug and hash; every record's samples path names a file the stage wrote."""
    records = json.loads((ope_artifact / "metrics.json").read_text())
    samples = {r["samples"] for r in records if r["samples"]}
    assert "per_unit/iql__dr.parquet" in samples
    assert "per_unit/iql__accepted__wdr.parquet" in samples
    assert "per_unit/current_assist-v3--833754178772__on_policy.parquet" in samples
    assert samples == {
        p.relative_to(ope_artifact).as_posix() for p in ope_artifact.glob("per_unit/*")
    }


def test_estimates_cover_exactly_the_held_out_episodes(ope_artifact):
    store = ope_artifact.parents[1]
    ingest = next((store / "ingest").iterdir())
    manifest = json.loads((ingest / "manifest.json").read_text())
    space = manifest["action_space"]
    held_out = load_transitions(ingest / "transitions", ("validation", "test"), space)
    train = load_transitions(ingest / "transitions", "train", space)
    ids = set(held_out.info["episode_id"])
    samples = pq.read_table(ope_artifact / "per_unit" / "iql__dr.parquet").to_pandas()
    assert set(samples["episode_id"]) == ids
    assert not ids & set(train.info["episode_id"])
    report = json.loads((ope_artifact / "ope_report.json").read_text())
    assert all(r["diagnostics"]["folds"] == 2 for r in report["targets"].values())
    for plot in report["plots"]:
        assert (ope_artifact / plot).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({plot})" in (ope_artifact / "report.md").read_text()
    assert "behaviour_calibration" not in report  # propensities were logged


def test_without_logged_propensities_bc_estimates_the_behaviour(tmp_path):
    config = tmp_path / "pipeline.toml"
    config.write_text(
        f'[run]\nroot = "{tmp_path / "store"}"\n'
        + SMALL.replace(
            "[simulate]\n", "[simulate]\nlog_propensity = false\nlog_action_probs = false\n"
        )
    )
    assert main(["run", "--config", str(config), "ope"]) == 0
    artifact = next((tmp_path / "store" / "ope").iterdir())
    report = json.loads((artifact / "ope_report.json").read_text())
    assert {r["diagnostics"]["behaviour_source"] for r in report["targets"].values()} == {
        "bc_estimate"
    }
    calibration = report["behaviour_calibration"]
    counts = np.array(calibration["bins"]["count"])
    assert counts.sum() == calibration["steps"] * N_ACTIONS  # every (step, action) pair
    assert 0.0 <= calibration["classwise_calibration_error"] <= 1.0
    assert calibration["nll"] > 0
    text = (artifact / "report.md").read_text()
    assert "No propensities were logged" in text and "behaviour_calibration.png" in text
    assert (artifact / "plots" / "behaviour_calibration.png").exists()
    assert all(
        any("behaviour cloning" in w for w in r["warnings"]) for r in report["targets"].values()
    )


def test_tuned_dr_interval_is_widened_by_its_clipping_bias(ope_artifact):
    """Tuned DR's bootstrap cannot see the bias its clipping buys, so each of its reported
    intervals reaches |DR_c − DR| further on both sides; the normal one stays centred."""
    report = json.loads((ope_artifact / "ope_report.json").read_text())["targets"]
    for r in report.values():
        dr, tuned = r["estimates"]["dr"], r["estimates"]["dr_tuned"]
        bias = abs(tuned["value"] - dr["value"])
        half = tuned["normal_high"] - tuned["value"]
        assert tuned["value"] - tuned["normal_low"] == pytest.approx(half)
        assert half == pytest.approx(1.959963984540054 * tuned["bootstrap_se"] + bias)
        for kind in ("percentile", "bca"):
            assert tuned[f"{kind}_high"] - tuned[f"{kind}_low"] >= 2 * bias
        assert tuned["ci_low"] <= tuned["value"] <= tuned["ci_high"]


def test_the_gate_stage_decides_every_trained_policy_against_the_current_checkpoint(
    ope_artifact, capsys
):
    """The pipeline's last stage reads the ope records: one decision per trained policy but BC,
    against current:assist-v3, with the default policy's checks, and the exit code of
    ``rlpipe gate`` is the combined verdict."""
    config = ope_artifact.parents[2] / "pipeline.toml"
    code = main(["gate", "--config", str(config)])
    store = ope_artifact.parents[1]
    gate_dir = next((store / "gate").iterdir())
    summary = json.loads((gate_dir / "decision.json").read_text())
    assert summary["baseline"] == "current:assist-v3"
    assert set(summary["candidates"]) == {"iql"}  # the fixture trains bc and iql
    verdict = summary["candidates"]["iql"]["verdict"]
    assert code == {"ship": 0, "block": 1, "inconclusive": 2}[verdict]
    decision = json.loads((gate_dir / "decisions" / "iql.json").read_text())
    assert decision["candidate"] == "iql" and len(decision["checks"]) == 9
    assert decision["inputs"][0]["name"] == "ope"
    assert decision["inputs"][0]["fingerprint"] == ope_artifact.name
    assert (gate_dir / "scorecards" / "iql.html").is_file()
    assert f"iql              {verdict.upper()}" in capsys.readouterr().out


def test_a_component_constant_in_the_logs_is_not_measured():
    """A deployment that never logs tool errors records 0 at every step: that component gets
    no record (its estimate would be 0 with a zero-width interval, marked reliable); one that
    varies, however rarely, is measured."""
    from pipeline.stages.ope import measured_components

    rare = np.zeros(1000)
    rare[17] = 1.0
    components = {"tool_error": np.zeros(1000), "reverted": rare, "latency_s": np.full(1000, 0.4)}
    measured, unmeasured = measured_components(components)
    assert set(measured) == {"reverted"} and measured["reverted"] is rare
    assert unmeasured == ["latency_s", "tool_error"]


def test_guardrail_directions_come_from_what_a_component_counts_not_its_weight():
    """With latency's weight set to 0 (latency left out of the reward) latency is still a cost:
    more of it is worse, as are reverts and tool errors whatever their weights; the default
    gate policy states each component guardrail's direction itself, and treats a component
    the logs do not measure as not applicable."""
    from pipeline.reward import HIGHER_IS_BETTER
    from pipeline.stages.gate import DEFAULT_POLICY, load_gate_policy
    from pipeline.stages.ope import component_directions

    weights = {"accepted": 1.0, "reverted": 0.0, "latency_s": 0.0, "tool_error": 0.0}
    directions = component_directions({"weights": weights})
    assert directions["accepted"] and directions["persisted"]
    assert not any(directions[c] for c in ("reverted", "latency_s", "tool_error", "shown"))
    assert component_directions({"weights": {"custom_signal": 0.0}})["custom_signal"]
    policy = load_gate_policy(DEFAULT_POLICY)
    checks = [c for c in policy.checks if c.metric.startswith("components/")]
    assert len(checks) == 6
    for check in checks:
        assert check.higher_is_better is HIGHER_IS_BETTER[check.metric.split("/", 1)[1]]
        assert check.when_present


def test_logs_without_tool_errors_give_no_tool_error_record_and_the_gate_skips_its_check(
    ope_artifact, tmp_path, monkeypatch
):
    """The same logs with tool_error 0 at every step (a deployment that does not log it): the
    ope command writes no components/tool_error record and names it unmeasured; the default
    gate's tool-error guardrail is then not applicable, and the other guardrails still decide."""
    import pipeline.stages.ope as ope_stage
    from evals.gates.decide import decide
    from pipeline.stages.gate import DEFAULT_POLICY, RecordIndex, load_gate_policy
    from pipeline.transitions import COMPONENT_PREFIX

    real = ope_stage.load_transitions
    markdown_text = ope_stage.markdown_text

    def without_tool_errors(*args, **kwargs):
        data = real(*args, **kwargs)
        data.info[f"{COMPONENT_PREFIX}tool_error"] = np.zeros(len(data))
        return data

    monkeypatch.setattr(ope_stage, "load_transitions", without_tool_errors)
    store = ope_artifact.parents[1]
    ingest, iql = next((store / "ingest").iterdir()), next((store / "train_iql").iterdir())
    config = tmp_path / "c.toml"
    config.write_text(SMALL)
    out = tmp_path / "ope-out"
    argv = ["ope", "--config", str(config), "--data", str(ingest), "--policy", f"mine={iql}"]
    assert main([*argv, "--out", str(out)]) == 0
    names = {r["name"] for r in json.loads((out / "metrics.json").read_text())}
    assert "components/tool_error" not in names and "components/reverted" in names
    report = json.loads((out / "ope_report.json").read_text())
    assert report["unmeasured_components"] == ["tool_error"]
    assert f"Not measured: {markdown_text('tool_error')} " in (out / "report.md").read_text()
    index = RecordIndex([out])
    baseline = next(t for t in index.targets if t.startswith("current:"))
    decision = decide(load_gate_policy(DEFAULT_POLICY), index.lookup, "mine", baseline)
    outcome = {r.name: r.outcome for r in decision.checks}
    assert outcome["tool errors do not rise"] == "not_applicable"
    assert outcome["reverts do not rise"] != "not_applicable"


def test_a_constant_negative_control_is_evaluated_and_blocked(ope_artifact, tmp_path, capsys):
    """[ope].constant_actions = [2] adds the target 'always:2' (a block completion in every
    state; the simulator's exact value is far below the current checkpoint's): its records sit
    beside the trained policy's and the default gate blocks it, as the truth says it should."""
    from models.offline.data import ActionSpace
    from models.offline.policy import constant_policy
    from models.offline.replay import ObsNormaliser
    from pipeline.simulate.generate import world_from_manifest

    store = ope_artifact.parents[1]
    ingest, iql = next((store / "ingest").iterdir()), next((store / "train_iql").iterdir())
    config = tmp_path / "c.toml"
    config.write_text(SMALL.replace("[ope]\n", "[ope]\nconstant_actions = [2]\n"))
    out = tmp_path / "ope-out"
    argv = ["ope", "--config", str(config), "--data", str(ingest), "--policy", f"mine={iql}"]
    assert main([*argv, "--out", str(out)]) == 0
    targets = {r["target"] for r in json.loads((out / "metrics.json").read_text())}
    assert {"mine", "always:2"} <= targets
    gate = ["gate", "--records", str(out), "--candidate", "always:2", "--out", str(tmp_path / "g")]
    assert main(gate) == 1
    summary = json.loads((tmp_path / "g" / "decision.json").read_text())
    assert summary["candidates"]["always:2"]["verdict"] == "block"
    logs = next((store / "simulate").iterdir()) / "logs"
    sim = json.loads((logs / "simulation.json").read_text())
    world = world_from_manifest(sim)
    space = ActionSpace.from_dict({"kind": "discrete", "n": N_ACTIONS})
    identity = ObsNormaliser(np.zeros(25, np.float32), np.ones(25, np.float32))
    control = constant_policy(2, space, identity)
    obs = np.random.default_rng(0).normal(size=(50, 25)) * 10
    assert (control.action_probs(obs) == np.eye(4)[[2] * 50]).all()
    assert (control.act(obs) == 2).all()
    with pytest.raises(ValueError, match="not one of the 4 actions"):
        constant_policy(4, space, identity)
    truth = world.true_value(control)
    assert truth < sim["truth"]["checkpoints"]["assist-v3"] - 0.5
    bad = config.read_text().replace("constant_actions = [2]", "constant_actions = [7]")
    config.write_text(bad)
    assert main([*argv, "--out", str(tmp_path / "bad")]) == EXIT_CONFIG
    assert "not among the data's 4 actions" in capsys.readouterr().err
