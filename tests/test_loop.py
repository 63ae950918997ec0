"""The production loop (``rlpipe loop``): which SHIP deploys, what serves the next round, and
a loop that resumes on its own artifacts."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from evals.gates.deploy import choose_deployment, surest_gain
from evals.report.loop import render_loop_report
from pipeline.cli import EXIT_CONFIG, main
from pipeline.cli.loop import print_round
from pipeline.config import SimulateConfig
from pipeline.loop import LOOP_DIR, ROUNDS_FILE, Deployment, agreement, next_deployment
from pipeline.simulate.deployment import ExploringPolicy
from pipeline.simulate.world import N_ACTIONS, CodingAssistantWorld
from pipeline.transitions import load_transitions

TINY = (
    "[simulate]\nsessions = 300\nprompts = 3\npairs = 6\nexploration = 0.3\n"
    '[align]\nenabled = false\n[offline]\nalgos = ["iql"]\n'
    "[offline.loop]\nsteps = 30\nlog_every = 10\ncheckpoint_every = 30\n"
    "[offline.iql]\nhidden_sizes = [16]\n"
    "[ope]\nresamples = 100\nclone_steps = 50\n"
    "[ope.fqe]\nhidden_sizes = [16]\nsteps = 200\nmin_steps = 0\neval_every = 50\n"
    "[ope.state_ratio]\nhidden_sizes = [16]\nsteps = 200\n"
)
# A candidate ships when its value is above the baseline's less 100 (always, here), and is
# blocked when it must beat the baseline by 100 (never): decisions known in advance.
SHIP_ALL = (
    'version = 1\nname = "ship-all"\n[[checks]]\nname = "value holds"\nmetric = "policy_value"\n'
    'estimator = "mdr"\nrole = "guardrail"\nmargin = 100.0\n'
)
BLOCK_ALL = (
    'version = 1\nname = "block-all"\n[[checks]]\nname = "value soars"\nmetric = "policy_value"\n'
    'estimator = "mdr"\nrole = "success"\nmargin = 100.0\n'
)


def _decision(verdict: str, low: float | None) -> dict:
    checks = [{"role": "guardrail", "metric": "policy_value", "comparison": {"ci_low": 9.0}}]
    if low is not None:
        checks.append({"role": "success", "metric": "policy_value", "comparison": {"ci_low": low}})
    return {"verdict": verdict, "checks": checks}


def test_the_ship_with_the_largest_lower_bound_deploys():
    """Of cql (Δ ≥ 0.10) and iql (Δ ≥ 0.20) shipped, iql; a block with Δ ≥ 0.9 never deploys;
    the guardrail's bound is not the gain."""
    decisions = {
        "cql": _decision("ship", 0.10),
        "iql": _decision("ship", 0.20),
        "bcq": _decision("block", 0.90),
    }
    assert surest_gain(decisions["cql"]) == 0.10
    assert surest_gain(_decision("ship", None)) == -np.inf
    assert choose_deployment(decisions) == "iql"
    assert choose_deployment({"b": _decision("ship", 0.1), "a": _decision("ship", 0.1)}) == "a"
    assert choose_deployment({"x": _decision("inconclusive", 0.5)}) is None


def test_a_ship_changes_the_next_rounds_deployment_and_a_block_does_not():
    deployed = Deployment("assist-v3", None, 0)
    blocked = {"round": 0, "shipped": None, "shipped_path": None}
    assert next_deployment(blocked, deployed) is deployed
    shipped = {"round": 2, "shipped": "iql", "shipped_path": "/s/train_iql/ab"}
    assert next_deployment(shipped, deployed) == Deployment("iql-round2", "/s/train_iql/ab", 3)


def test_decisions_read_against_the_truth():
    assert agreement("ship", -0.06, 0.05) == "false ship"
    assert agreement("ship", -0.04, 0.05) == "agrees"
    assert agreement("block", 0.06, 0.05) == "missed gain"
    assert agreement("block", -0.5, 0.05) == "agrees"
    assert agreement("inconclusive", 0.3, 0.05) == "undecided"


class _Fixed:
    def action_probs(self, obs):
        return np.tile([0.0, 1.0, 0.0], (len(obs), 1))


def test_exploration_mixes_in_uniform_actions():
    """(1 − ε)·π + ε/|A| with ε = 0.3 over 3 actions: 0.1, 0.8, 0.1."""
    probs = ExploringPolicy("x", _Fixed(), 0.3).action_probs(np.zeros((2, 5)))
    np.testing.assert_allclose(probs, [[0.1, 0.8, 0.1]] * 2)


def _loop(root: Path, policy: str, rounds: int) -> tuple[dict, Path]:
    (root / f"{policy}.toml").write_text(SHIP_ALL if policy == "ship" else BLOCK_ALL)
    config = root / f"loop-{policy}.toml"
    config.write_text(
        f'[run]\nroot = "{root / "store"}"\n[gate]\npolicy = "{root / f"{policy}.toml"}"\n' + TINY
    )
    assert main(["loop", "--config", str(config), "--rounds", str(rounds)]) == 0
    found = []
    for directory in (root / "store" / LOOP_DIR).iterdir():
        record = json.loads((directory / ROUNDS_FILE).read_text())
        if record["config"]["gate"]["policy"].endswith(f"{policy}.toml"):
            found.append((record, directory))
    assert len(found) == 1  # one loop directory per config, whatever the rounds
    return found[0]


@pytest.fixture(scope="module")
def loops(tmp_path_factory):
    root = tmp_path_factory.mktemp("loop")
    blocked, _ = _loop(root, "block", 1)
    first, _ = _loop(root, "ship", 1)  # the same round 0 but for its gate
    resumed, directory = _loop(root, "ship", 2)
    return root, blocked, first, resumed, directory


def test_a_blocking_gate_keeps_the_latest_checkpoint_serving(loops):
    _, blocked, *_ = loops
    (r0,) = blocked["rounds"]
    assert r0["candidates"]["iql"]["verdict"] == "block" and r0["shipped"] is None
    assert set(r0["logs"]["steps_by_checkpoint"]) == {"assist-v1", "assist-v2", "assist-v3"}
    assert r0["logs"]["staleness"] > 0.0  # round 0 is the history of every checkpoint
    assert next_deployment(r0, Deployment("assist-v3", None, 0)).path is None
    later = CodingAssistantWorld(SimulateConfig(round=1))  # what serves round 1 then
    assert later.checkpoint_names == ["assist-v3"]


def test_a_ship_serves_the_next_round_with_exploration(loops):
    root, _, _, resumed, _ = loops
    r0, r1 = resumed["rounds"]
    assert r0["candidates"]["iql"]["verdict"] == "ship" and r0["shipped"] == "iql"
    assert r1["deployed"]["name"] == "iql-round0"
    assert r1["deployed"]["path"] == r0["shipped_path"]
    # it learns from the window: round 0's history and its own logs
    steps = r1["logs"]["steps_by_checkpoint"]
    assert r1["logs"]["rounds"] == [0, 1]
    assert steps.keys() == {"assist-v1", "assist-v2", "assist-v3", "iql-round0"}
    assert steps == {**r0["logs"]["steps_by_checkpoint"], "iql-round0": steps["iql-round0"]}
    assert r1["logs"]["staleness"] == pytest.approx(1 - steps["iql-round0"] / sum(steps.values()))
    assert r0["stages"]["simulate"]["fingerprint"] != r1["stages"]["simulate"]["fingerprint"]
    written = json.loads((Path(r1["logs"]["log_dir"]) / "simulation.json").read_text())
    text = {k: written["counts"]["by_topic_written"][k] for k in ("task.prompt", "preference.pair")}
    assert text == {"task.prompt": 0, "preference.pair": 0}  # round 0's, never a second copy
    # what served round 1 has the exact value the loop predicted for it when it shipped
    judged = r0["candidates"]["iql"]
    assert judged["true_gain"] == pytest.approx(
        judged["true_value"] - r0["deployed"]["true_value_served"]
    )
    served = r0["candidates"]["iql"]["true_value_served"]
    assert r1["deployed"]["true_value_served"] == pytest.approx(served, rel=1e-9)
    ingest = root / "store" / "ingest" / r1["stages"]["ingest"]["fingerprint"]
    space = json.loads((ingest / "manifest.json").read_text())["action_space"]
    data = load_transitions(ingest / "transitions", ["train", "validation", "test"], space)
    served_rows = data.info["checkpoint"] == "iql-round0"
    assert served_rows.sum() == steps["iql-round0"]  # both rounds' logs were ingested
    assert data.propensity[served_rows].min() >= 0.3 / N_ACTIONS - 1e-9  # all keep ε/|A|


def test_a_loop_run_again_resumes_on_its_artifacts(loops):
    """A loop stopped after round 0 (here: run for 1 round) and started again for 2 redoes
    nothing of round 0 (every stage up to date, the same fingerprints) and goes on."""
    _, _, first, resumed, directory = loops
    before, after = first["rounds"][0], resumed["rounds"][0]
    fingerprints = {k: v["fingerprint"] for k, v in before["stages"].items()}
    assert {k: v["fingerprint"] for k, v in after["stages"].items()} == fingerprints
    assert {v["status"] for v in after["stages"].values()} == {"skipped"}
    assert after["candidates"] == before["candidates"]
    page = (directory / "report.html").read_text()
    assert "data:image/png;base64," in page and "iql-round0" in page


def test_a_round_prints_both_truths_of_each_candidate():
    """The gate judges the policy as trained; the next round serves it with exploration."""
    candidate = {
        "verdict": "inconclusive", "reasons": ["tool errors: undecided"], "true_value": 0.93,
        "true_value_served": 0.76, "true_gain": 0.34, "true_gain_served": 0.17,
        "truth": "undecided",
    }  # fmt: skip
    record = {
        "round": 2, "shipped": None, "candidates": {"cql": candidate}, "runtime_s": 150.0,
        "deployed": {"name": "assist-v3", "since_round": 0, "true_value_served": 0.59},
        "logs": {"rounds": [0, 1, 2], "sessions": 6000, "staleness": 0.22, "exploration": None},
    }  # fmt: skip
    out = io.StringIO()
    print_round(record, out)
    text = out.getvalue()
    assert "learns from rounds 0–2: 6000 sessions, 22% of steps by other checkpoints" in text
    assert "true Δ +0.3400 as judged, +0.1700 as served (value +0.7600): undecided" in text
    assert "tool errors: undecided" in text and "keep assist-v3" in text


def test_the_loop_report_escapes_names_from_data():
    """A deployed checkpoint's name comes from config or logs: markup in it stays text."""
    hostile = "<script>alert(1)</script>$x$"
    candidate = {
        "verdict": "block", "reasons": ["<b>r</b>"], "true_value_served": 0.5,
        "true_gain_served": -0.1, "truth": "agrees",
    }  # fmt: skip
    record = {
        "round": 0, "optimal": 1.6, "shipped": None, "candidates": {hostile: candidate},
        "deployed": {"name": hostile, "since_round": 0, "true_value_served": 0.6},
        "logs": {"sessions": 10, "staleness": 0.0},
    }  # fmt: skip
    page = render_loop_report([record], 0.05)
    assert "<script>" not in page and "<b>r</b>" not in page
    assert "&lt;script&gt;alert(1)&lt;/script&gt;$x$" in page


def test_rounds_below_one_or_real_sources_are_usage_errors(tmp_path, capsys):
    assert main(["loop", "--rounds", "0", "--root", str(tmp_path)]) == EXIT_CONFIG
    config = tmp_path / "real.toml"
    config.write_text(f'[ingest]\nsources = ["{tmp_path}"]\n')
    assert main(["loop", "--config", str(config), "--root", str(tmp_path)]) == EXIT_CONFIG
    assert "[ingest].sources must be empty" in capsys.readouterr().err
