"""Cross-fitting: the value model that corrects an episode was never fitted on it."""

from __future__ import annotations

import numpy as np
import pytest

import evals.ope.evaluate as evaluate_module
from evals.ope.config import FQEConfig, OPEConfig, StateRatioConfig
from evals.ope.evaluate import cross_fit_folds, evaluate_target, unit_hash
from evals.ope.fqe import FQEResult
from models.offline.control_datasets import MAX_TORQUE, PENDULUM, make_control_dataset
from models.offline.data import ActionSpace, Transitions
from models.offline.replay import ObsNormaliser

N_ACTIONS = 3


class Uniform:
    normaliser = ObsNormaliser(np.zeros(2, np.float32), np.ones(2, np.float32))

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        return np.full((len(obs), N_ACTIONS), 1.0 / N_ACTIONS)


def logged(n_episodes: int, seed: int = 0) -> Transitions:
    """Episodes of 1–5 steps under uniform behaviour; obs[:, 0] carries the episode index so a
    model's inputs reveal which episodes it saw."""
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, 6, size=n_episodes)
    episode = np.repeat(np.arange(n_episodes), lengths)
    n = len(episode)
    obs = np.stack([episode, rng.normal(size=n)], axis=1).astype(np.float32)
    last = np.r_[episode[1:] != episode[:-1], True]
    return Transitions(
        obs=obs,
        action=rng.integers(N_ACTIONS, size=n),
        reward=rng.normal(size=n).astype(np.float32),
        next_obs=np.roll(obs, -1, axis=0),
        terminated=last,
        truncated=np.zeros(n, bool),
        has_next_obs=~last,
        episode=episode,
        action_space=ActionSpace("discrete", n=N_ACTIONS),
        propensity=np.full(n, 1.0 / N_ACTIONS),
        action_probs=np.full((n, N_ACTIONS), 1.0 / N_ACTIONS),
        info={"episode_id": np.array([f"ep-{e:05d}" for e in episode], dtype=object)},
    )


class RecordingFQE:
    """Stands in for ``fit_fqe``: remembers which episodes each fit saw, and answers Q̂ = the
    index of the fit, so the rows it corrected can be told apart afterwards."""

    def __init__(self) -> None:
        self.seen: list[set[int]] = []

    def __call__(self, policy, train, validation, config) -> FQEResult:
        seen = set(train.obs[:, 0].astype(int))
        if validation is not None:
            seen |= set(validation.obs[:, 0].astype(int))
        self.seen.append(seen)
        index = float(len(self.seen))
        result = FQEResult(None, policy.normaliser, True, 0.0, 1.0, 1, config.gamma)
        result.q_values = lambda obs: np.full((len(obs), N_ACTIONS), index)
        return result


class RecordingStateRatio:
    """Stands in for ``fit_state_ratio``: remembers the episodes of each fit, answers ŵ = the
    index of the fit."""

    def __init__(self) -> None:
        self.seen: list[set[int]] = []

    def __call__(self, obs, checkpoint, episode, ratio, normaliser, config):
        self.seen.append(set(obs[:, 0].astype(int)))
        index = float(len(self.seen))
        return lambda obs, checkpoint, step: np.full(len(obs), index)


def test_folds_are_stable_whole_episodes_and_roughly_equal():
    data = logged(2000)
    fold = cross_fit_folds(data, np.ones(len(data), bool), 4)
    for e in np.unique(data.episode):
        assert len(set(fold[data.episode == e])) == 1
    sizes = np.bincount(fold[np.r_[True, data.episode[1:] != data.episode[:-1]]])
    assert sizes.min() > 0.2 * 2000 and sizes.max() < 0.3 * 2000
    # a key's fold depends on the key alone: not on order or on which other episodes exist
    keys = data.info["episode_id"]
    assert (unit_hash(keys[::-1], "ope-fold") == unit_hash(keys, "ope-fold")[::-1]).all()
    assert unit_hash(keys[:10], "ope-fold") == pytest.approx(unit_hash(keys, "ope-fold")[:10])


def test_each_fold_is_corrected_by_a_model_fitted_without_it(monkeypatch):
    data = logged(600)
    fit_only = data.episode < 200  # e.g. the split the targets were trained on
    recorder, ratio_recorder = RecordingFQE(), RecordingStateRatio()
    monkeypatch.setattr(evaluate_module, "fit_fqe", recorder)
    monkeypatch.setattr(evaluate_module, "fit_state_ratio", ratio_recorder)
    config = OPEConfig(folds=3, resamples=50, fqe=FQEConfig(steps=1, min_steps=0))
    result = evaluate_target(Uniform(), data, ~fit_only, config)
    assert len(recorder.seen) == 3 and result.diagnostics["folds"] == 3
    evaluated = data.subset(~fit_only)
    fold = cross_fit_folds(data, ~fit_only, 3)[~fit_only]
    all_episodes = set(np.unique(data.episode))
    for k in range(3):
        own = set(np.unique(evaluated.episode[fold == k]))
        for seen in (recorder.seen[k], ratio_recorder.seen[k]):
            assert not own & seen  # never fitted on the episodes it corrects
            assert seen == all_episodes - own  # ... and fitted on everything else
    # DM is the mean of V̂(s_0); each episode's V̂ is the index of the fit that corrected it
    first = np.r_[True, evaluated.episode[1:] != evaluated.episode[:-1]]
    assert result.estimates["dm"]["value"] == pytest.approx((fold[first] + 1).mean())
    assert result.estimates["dm"]["n"] == 400
    assert result.diagnostics["state_ratio_max"] == 3.0  # every row got its own fold's ŵ
    assert result.diagnostics["state_ratio_mean"] == pytest.approx((fold + 1).mean())


class UniformTorque:
    """π(a|s) = 1/4 on [−2, 2]: Pendulum's random behaviour, as a continuous target."""

    def __init__(self, obs: np.ndarray) -> None:
        self.normaliser = ObsNormaliser.fit(obs)

    def log_prob(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        return np.full(len(obs), np.log(1.0 / (2 * MAX_TORQUE)))

    def sample(self, obs: np.ndarray, seed: int | None = None) -> np.ndarray:
        rng = np.random.default_rng(seed)
        return rng.uniform(-MAX_TORQUE, MAX_TORQUE, (len(obs), 1)).astype(np.float32)


def test_continuous_actions_with_time_limit_cut_offs():
    """Pendulum's random data evaluated for the behaviour itself: every density ratio is 1, so
    IS, WIS and PDIS are the mean logged return exactly; every episode ends at the time limit
    (truncated, with its final obs), which the diagnostics report and DR completes with V̂(s′)."""
    data = make_control_dataset(PENDULUM, "random", 4000, seed=0)
    target = UniformTorque(data.obs)
    config = OPEConfig(
        folds=2,
        resamples=50,
        fqe=FQEConfig(gamma=0.9, hidden_sizes=[16], steps=20, min_steps=0, next_action_samples=2),
        state_ratio=StateRatioConfig(hidden_sizes=[16], learning_rate=1e-2, min_stage_steps=20),
    )
    result = evaluate_target(target, data, np.ones(len(data), bool), config)
    mean_return = data.episode_returns(0.9).mean()
    for name in ("is", "wis", "pdis"):
        assert result.estimates[name]["value"] == pytest.approx(mean_return, rel=1e-9)
    assert result.diagnostics["cut_off_fraction"] == 1.0 and result.diagnostics["folds"] == 2
    assert result.diagnostics["ess"] == pytest.approx(data.n_episodes)
    assert any("cut off" in w for w in result.warnings)
    assert np.isfinite(result.estimates["dr"]["value"])
    # target = behaviour: every w_{t−1} is 1, and so, near enough, is the regressed state ratio
    assert result.diagnostics["state_ratio_mean"] == pytest.approx(1.0, abs=0.1)
    dr = result.estimates["dr"]["value"]
    assert result.estimates["mdr"]["value"] == pytest.approx(dr, abs=0.1 * abs(dr))


def test_clipping_caps_path_weights_but_leaves_marginalised_dr_alone(monkeypatch):
    """[ope].max_weight caps the cumulative weights of the IS family and DR, and states the
    bias it may add; MDR has no path weights, so its per-step ratios stay as logged."""
    monkeypatch.setattr(evaluate_module, "fit_fqe", RecordingFQE())
    monkeypatch.setattr(evaluate_module, "fit_state_ratio", RecordingStateRatio())
    data = logged(300, seed=1)
    evaluate = data.episode >= 100
    base = OPEConfig(resamples=20, fqe=FQEConfig(steps=1, min_steps=0))
    free = evaluate_target(Uniform(), data, evaluate, base)
    monkeypatch.setattr(evaluate_module, "fit_fqe", RecordingFQE())
    monkeypatch.setattr(evaluate_module, "fit_state_ratio", RecordingStateRatio())
    clipped = evaluate_target(
        Uniform(), data, evaluate, base.model_copy(update={"max_weight": 0.5})
    )
    assert clipped.estimates["mdr"]["value"] == free.estimates["mdr"]["value"]
    assert clipped.estimates["is"]["value"] == pytest.approx(0.5 * free.estimates["is"]["value"])
    assert clipped.diagnostics["clipping_bias_bound"] > 0
