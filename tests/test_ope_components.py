"""Guardrails off-policy: the expected discounted sum of each reward component under the target,
with the value's weights and a closed-form (LSTD-Q) control variate per component."""

from __future__ import annotations

import numpy as np
import pytest

import evals.ope.evaluate as evaluate_module
from evals.ope.components import fit_linear_q
from evals.ope.config import FQEConfig, OPEConfig
from evals.ope.evaluate import evaluate_target
from evals.ope.fqe import FQEResult
from models.offline.data import ActionSpace, Transitions
from models.offline.replay import ObsNormaliser

GAMMA = 0.9


class StatePolicy:
    """π(a|s) from a table over one-hot states."""

    def __init__(self, table) -> None:
        self.table = np.asarray(table, dtype=float)
        dim = self.table.shape[0]
        self.normaliser = ObsNormaliser(np.zeros(dim, np.float32), np.ones(dim, np.float32))

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        return self.table[obs.argmax(1)]


def two_step_world(n_episodes: int, seed: int = 0) -> tuple[Transitions, np.ndarray]:
    """s0 → s1 → end, two actions, uniform behaviour. Components per step (c_0, c_1):
    at s0, c = [a == 1, 1]; at s1, c = [0, 2·(a == 0)]."""
    rng = np.random.default_rng(seed)
    n = 2 * n_episodes
    state = np.tile([0, 1], n_episodes)
    action = rng.integers(0, 2, n)
    c = np.where(
        (state == 0)[:, None],
        np.stack([(action == 1).astype(float), np.ones(n)], 1),
        np.stack([np.zeros(n), 2.0 * (action == 0)], 1),
    )
    eye = np.eye(2, dtype=np.float32)
    data = Transitions(
        obs=eye[state],
        action=action,
        reward=c.sum(1).astype(np.float32),
        next_obs=eye[np.minimum(state + 1, 1)],
        terminated=state == 1,
        truncated=np.zeros(n, bool),
        has_next_obs=state == 0,
        episode=np.repeat(np.arange(n_episodes), 2),
        action_space=ActionSpace("discrete", n=2),
        propensity=np.full(n, 0.5),
        action_probs=np.full((n, 2), 0.5),
        info={"episode_id": np.array([f"ep{e}" for e in range(n_episodes)]).repeat(2)},
    )
    return data, c


TARGET = StatePolicy([[0.5, 0.5], [0.25, 0.75]])
# Q(s1, ·) = [[0, 2], [0, 0]] per component; V(s1) = [0, 0.5];
# Q(s0, a) = [a == 1, 1] + γ·V(s1) → a=0: [0, 1.45], a=1: [1, 1.45]; V(s0) = [0.5, 1.45].
EXACT_Q = {(0, 0): [0.0, 1.45], (0, 1): [1.0, 1.45], (1, 0): [0.0, 2.0], (1, 1): [0.0, 0.0]}
TRUTH = np.array([0.5, 1.45])


def test_lstd_on_one_hot_states_recovers_every_components_exact_q():
    data, c = two_step_world(200)
    model = fit_linear_q(TARGET, data, c, GAMMA, samples=1, seed=0)
    eye = np.eye(2, dtype=np.float32)
    for (s, a), q in EXACT_Q.items():
        got = model.q(eye[[s]], np.array([a]))[0]
        assert got == pytest.approx(q, abs=0.01), (s, a)
    v = model.v(TARGET, eye, None, 1, 0)
    np.testing.assert_allclose(v, [[0.5, 1.45], [0.0, 0.5]], atol=0.01)


def _stub_models(monkeypatch):
    """The value's nuisance models do not matter here: FQE returns 0, state ratios 1."""

    def fit(policy, train, validation, config) -> FQEResult:
        result = FQEResult(None, policy.normaliser, True, 0.0, 1.0, 1, config.gamma)
        result.q_values = lambda obs: np.zeros((len(obs), 2))
        return result

    monkeypatch.setattr(evaluate_module, "fit_fqe", fit)
    monkeypatch.setattr(
        evaluate_module,
        "fit_state_ratio",
        lambda *a, **k: lambda obs, checkpoint, step: np.ones(len(obs)),
    )


CONFIG = OPEConfig(resamples=200, fqe=FQEConfig(gamma=GAMMA, steps=1, min_steps=0))


def test_component_estimates_find_the_exact_guardrail_values(monkeypatch):
    """Every component estimator lands within 4 bootstrap standard errors of the exact
    E_π[Σ_t γ^t c_k,t], and with an exact control variate DR's error is far below WPDIS's."""
    _stub_models(monkeypatch)
    data, c = two_step_world(1500, seed=1)
    components = {"accepted": c[:, 0], "reverted": c[:, 1]}
    result = evaluate_target(TARGET, data, np.ones(len(data), bool), CONFIG, None, components)
    assert set(result.components) == {"accepted", "reverted"}
    for k, name in enumerate(components):
        for method in ("wpdis", "dr", "wdr", "mdr"):
            est = result.components[name][method]
            assert abs(est["value"] - TRUTH[k]) < 4 * est["bootstrap_se"], (name, method, est)
            per_episode = result.component_per_episode[name][method]
            assert per_episode.shape == (1500,)
            assert per_episode.mean() == pytest.approx(est["value"])
            assert est["ci_low"] < est["value"] < est["ci_high"]
        dr, wpdis = result.components[name]["dr"], result.components[name]["wpdis"]
        assert dr["bootstrap_se"] < 0.5 * wpdis["bootstrap_se"]


def test_a_component_equal_to_the_reward_gets_the_values_weighted_estimate(monkeypatch):
    """The weights are the value's: WPDIS of a 'component' that is the whole reward is the
    value's WPDIS to rounding, and its records carry the same reliability."""
    _stub_models(monkeypatch)
    data, _ = two_step_world(300, seed=2)
    result = evaluate_target(
        TARGET, data, np.ones(len(data), bool), CONFIG, None, {"all": data.reward}
    )
    assert result.components["all"]["wpdis"]["value"] == pytest.approx(
        result.estimates["wpdis"]["value"], abs=1e-9
    )
    for method in ("wpdis", "dr", "wdr", "mdr"):
        assert result.components["all"][method]["reliable"] == result.estimates[method]["reliable"]


def test_fqe_fit_does_not_mark_the_component_estimates_unreliable(monkeypatch):
    """A failed FQE fit (TD error above its targets' variance) makes the value's DR/MDR
    unreliable; the components' control variates are LSTD-Q fits, which FQE does not judge."""
    _stub_models(monkeypatch)
    fit = evaluate_module.fit_fqe

    def bad_fit(policy, train, validation, config):
        result = fit(policy, train, validation, config)
        result.validation_td_error, result.validation_target_var = 2.0, 1.0
        return result

    monkeypatch.setattr(evaluate_module, "fit_fqe", bad_fit)
    data, c = two_step_world(300, seed=3)
    result = evaluate_target(
        TARGET, data, np.ones(len(data), bool), CONFIG, None, {"accepted": c[:, 0]}
    )
    assert not result.estimates["mdr"]["reliable"] and "FQE" in result.estimates["mdr"]["reason"]
    assert result.components["accepted"]["mdr"]["reliable"]
