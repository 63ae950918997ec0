"""Policy selection by OPE: training keeps snapshots, the stage scores them by FQE on the
validation split and publishes the best, and ``selection = "last"`` is the unselected run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from evals.ope.config import FQEConfig
from evals.ope.fqe import fit_fqe
from evals.ope.selection import best_step, direct_method_value, initial_rows, select_by_fqe
from models.offline.config import CQLConfig, IQLConfig, LoopConfig
from models.offline.data import ActionSpace, Transitions
from models.offline.policy import OfflinePolicy
from models.offline.replay import ObsNormaliser
from models.offline.train import fit
from pipeline.cli import main
from pipeline.stages.offline import SELECTION_FILE, train_offline

TINY = [16]
IQL = IQLConfig(hidden_sizes=TINY, gamma=0.95)


def test_best_step_is_the_argmax_of_the_curve_and_the_earliest_on_a_tie():
    assert best_step({250: 1.0, 500: 1.4, 750: 1.2, 1000: 0.9}) == 500
    assert best_step({1000: 2.0, 250: 2.0, 500: 1.0}) == 250
    with pytest.raises(ValueError, match="no candidates"):
        best_step({})


def test_initial_rows_are_the_first_row_of_each_episode():
    episode = np.array([0, 0, 0, 1, 2, 2])
    data = bandit(np.zeros(6, np.int64), np.zeros(6, np.int64), np.zeros(6), episode)
    assert initial_rows(data).tolist() == [0, 3, 4]


class FixedPolicy:
    """π(a|s) from a table over one-hot states."""

    def __init__(self, probs: np.ndarray) -> None:
        self.probs = probs
        self.normaliser = ObsNormaliser(np.zeros(2, np.float32), np.ones(2, np.float32))

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        return self.probs[obs.argmax(1)]


def bandit(state, action, reward, episode=None) -> Transitions:
    """One-step episodes over two one-hot states and two actions."""
    n = len(state)
    obs = np.eye(2, dtype=np.float32)[state]
    return Transitions(
        obs=obs,
        action=action,
        reward=np.asarray(reward, np.float32),
        next_obs=obs,
        terminated=np.ones(n, bool),
        truncated=np.zeros(n, bool),
        has_next_obs=np.zeros(n, bool),
        episode=np.arange(n) if episode is None else episode,
        action_space=ActionSpace("discrete", n=2),
    )


@pytest.fixture(scope="module")
def two_armed():
    """r(s, a) = 1 if a == s else 0, every (s, a) logged: Q^π = r for any π, so the value of a
    policy from uniformly drawn start states is the mean over s of π(a = s | s)."""
    rng = np.random.default_rng(0)
    state, action = rng.integers(0, 2, 400), rng.integers(0, 2, 400)
    return bandit(state, action, (state == action).astype(float))


FQE = FQEConfig(
    gamma=0.9, hidden_sizes=[], learning_rate=0.05, steps=400, min_steps=400, eval_every=400
)


def test_the_direct_method_value_is_the_policy_weighted_q_of_the_initial_states(two_armed):
    right = FixedPolicy(np.array([[0.8, 0.2], [0.1, 0.9]]))
    fqe = fit_fqe(right, two_armed, None, FQE)
    assert fqe.q_values(np.eye(2, dtype=np.float32)) == pytest.approx(np.eye(2), abs=0.05)
    value = direct_method_value(fqe, right, two_armed, samples=1, seed=0)
    share = np.bincount(np.asarray(two_armed.obs.argmax(1)), minlength=2) / len(two_armed)
    assert value == pytest.approx(share @ np.array([0.8, 0.9]), abs=0.05)


def test_select_by_fqe_picks_the_better_policy_and_records_every_candidate(two_armed):
    candidates = {
        100: FixedPolicy(np.array([[0.5, 0.5], [0.5, 0.5]])),  # value 0.5
        200: FixedPolicy(np.array([[1.0, 0.0], [0.0, 1.0]])),  # value 1.0, the optimum
        300: FixedPolicy(np.array([[0.0, 1.0], [1.0, 0.0]])),  # value 0.0
    }
    selection = select_by_fqe(candidates, two_armed, two_armed, FQE)
    assert selection.selected == 200 and selection.n_episodes == len(two_armed)
    assert selection.curve == pytest.approx({100: 0.5, 200: 1.0, 300: 0.0}, abs=0.06)


def test_selection_shows_its_progress_over_the_snapshots(two_armed, capsys):
    """Scoring is one FQE fit per snapshot; a person watching sees how many are done."""
    candidates = {s: FixedPolicy(np.array([[1.0, 0.0], [0.0, 1.0]])) for s in (1, 2)}
    quiet = select_by_fqe(candidates, two_armed, two_armed, FQE)
    assert "scoring snapshots" not in capsys.readouterr().err
    shown = select_by_fqe(candidates, two_armed, two_armed, FQE, progress=True)
    err = capsys.readouterr().err
    assert "scoring snapshots (FQE)" in err and "2/2" in err
    assert shown == quiet  # the bar changes nothing of the result


# ---- training keeps snapshots ------------------------------------------------------------------
def chain(n: int = 256, seed: int = 0) -> Transitions:
    """Random two-step episodes over a 3-dimensional observation."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    first = np.arange(n) % 2 == 0
    return Transitions(
        obs=obs,
        action=rng.integers(0, 2, n),
        reward=rng.normal(size=n).astype(np.float32),
        next_obs=np.roll(obs, -1, axis=0),
        terminated=~first,
        truncated=np.zeros(n, bool),
        has_next_obs=first,
        episode=np.arange(n) // 2,
        action_space=ActionSpace("discrete", n=2),
    )


def test_training_keeps_a_snapshot_every_eval_every_steps_and_at_the_last():
    loop = LoopConfig(steps=50, log_every=10, checkpoint_every=10, eval_every=20)
    result = fit("cql", chain(), CQLConfig(hidden_sizes=TINY), loop)
    assert sorted(result.snapshots) == [20, 40, 50]
    final = result.policy.network.state_dict()
    assert all(torch.equal(final[k], v) for k, v in result.snapshots[50].items())
    assert not torch.equal(
        result.snapshots[20]["net.members.0.0.weight"], final["net.members.0.0.weight"]
    )
    obs = chain().obs
    assert np.array_equal(result.policy_at(50).act(obs), result.policy.act(obs))


def test_a_resumed_run_has_the_snapshots_of_an_unbroken_one(tmp_path):
    """A run stopped after its checkpoint at step 20 (here: one whose last step is 30) and
    resumed to 40 ends with the same candidates as one that ran 40 steps straight."""
    config, data = IQLConfig(hidden_sizes=TINY), chain()
    loop = LoopConfig(steps=40, log_every=10, checkpoint_every=20, eval_every=10)
    unbroken = fit("iql", data, config, loop)
    fit("iql", data, config, loop.model_copy(update={"steps": 30}), resume_dir=tmp_path / "r")
    resumed = fit("iql", data, config, loop, resume_dir=tmp_path / "r")
    assert resumed.resumed_from == 20
    assert sorted(resumed.snapshots) == sorted(unbroken.snapshots) == [10, 20, 30, 40]
    for step, weights in unbroken.snapshots.items():
        assert all(torch.equal(resumed.snapshots[step][k], v) for k, v in weights.items())


# ---- the train stage publishes the selected snapshot -------------------------------------------
@pytest.fixture(scope="module")
def ingest(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("selection-store")
    config = root / "pipeline.toml"
    config.write_text(
        f'[run]\nroot = "{root / "store"}"\n[simulate]\nsessions = 120\nprompts = 3\npairs = 6\n'
    )
    assert main(["run", "--config", str(config), "simulate", "ingest"]) == 0
    artifact = next((root / "store" / "ingest").iterdir())
    return artifact / "transitions", json.loads((artifact / "manifest.json").read_text())


LOOP = LoopConfig(
    steps=40, log_every=10, checkpoint_every=20, eval_every=10, selection_fqe_steps=50
)


def train(algo: str, ingest, out: Path, loop: LoopConfig, config=None) -> dict:
    dataset, manifest = ingest
    config = config or CQLConfig(hidden_sizes=TINY, gamma=0.95)
    return train_offline(algo, dataset, manifest["action_space"], config, loop, out, None, False)


def test_the_stage_publishes_the_snapshot_with_the_highest_estimate(ingest, tmp_path):
    from pipeline.transitions import load_transitions

    summary = train("cql", ingest, tmp_path / "cql", LOOP)
    record = json.loads((tmp_path / "cql" / SELECTION_FILE).read_text())
    curve = {r["step"]: r["value"] for r in record["curve"]}
    assert sorted(curve) == [10, 20, 30, 40]
    assert record["selected_step"] == summary["selected_step"] == max(curve, key=curve.get)
    assert [r["step"] for r in record["curve"] if r["selected"]] == [record["selected_step"]]
    assert {r["name"] for r in record["curve"]} == {"snapshot_value"}
    assert all(r["split"] == "validation" and r["higher_is_better"] for r in record["curve"])

    dataset, manifest = ingest
    data = load_transitions(dataset, "train", manifest["action_space"])
    again = fit("cql", data, CQLConfig(hidden_sizes=TINY, gamma=0.95), LOOP)
    published = load_file(str(tmp_path / "cql" / "model.safetensors"))
    chosen = again.snapshots[record["selected_step"]]
    assert published.keys() == chosen.keys()
    assert all(torch.equal(published[k], chosen[k]) for k in chosen)

    records = json.loads((tmp_path / "cql" / "metrics.json").read_text())
    chosen_record = [r for r in records if r["name"] == "snapshot_value"]
    assert [r["step"] for r in chosen_record] == [record["selected_step"]]
    policy = OfflinePolicy.from_pretrained(tmp_path / "cql")
    assert policy.config["training"]["selection"] == "ope"


def test_selection_last_publishes_the_final_weights_as_before(ingest, tmp_path):
    """``selection = "last"`` is the run without selection: the final step's weights, the same
    training log as the selecting run, no selection file and the same test-split records."""
    dataset, manifest = ingest
    last = LOOP.model_copy(update={"selection": "last"})
    train("iql", ingest, tmp_path / "ope", LOOP, IQLConfig(hidden_sizes=TINY, gamma=0.95))
    summary = train(
        "iql", ingest, tmp_path / "last", last, IQLConfig(hidden_sizes=TINY, gamma=0.95)
    )
    assert summary["selection"] == "last" and summary["selected_step"] == 40
    assert not (tmp_path / "last" / SELECTION_FILE).exists()

    from pipeline.transitions import load_transitions

    data = load_transitions(dataset, "train", manifest["action_space"])
    final = fit("iql", data, IQL, last).policy
    published = load_file(str(tmp_path / "last" / "model.safetensors"))
    expected = final.network.state_dict()
    assert all(torch.equal(published[k], expected[k]) for k in expected)
    log = (tmp_path / "last" / "metrics.jsonl").read_text()
    assert log == (tmp_path / "ope" / "metrics.jsonl").read_text()
    records = json.loads((tmp_path / "last" / "metrics.json").read_text())
    assert [r["name"] for r in records] == ["logged_action_agreement"]


def test_bc_always_publishes_its_last_step(ingest, tmp_path):
    from models.offline.config import BCConfig

    summary = train("bc", ingest, tmp_path / "bc", LOOP, BCConfig(hidden_sizes=TINY, gamma=0.95))
    assert summary["selection"] == "last" and summary["selected_step"] == 40
    assert not (tmp_path / "bc" / SELECTION_FILE).exists()
