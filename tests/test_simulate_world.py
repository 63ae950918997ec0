"""The coding-assistant world: closed-form values, exact evaluation against Monte Carlo,
the optimum, the sequential effect, and the Gymnasium environment."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from pipeline.config import RewardSpec, RewardWeights, SimulateConfig
from pipeline.simulate.env import ENV_ID, CodingAssistantEnv
from pipeline.simulate.world import (
    FEATURE_NAMES,
    N_ACTIONS,
    OBS_DIM,
    CodingAssistantWorld,
    WorldParams,
    sample_actions,
)


class Constant:
    """Always take one action."""

    def __init__(self, action: int) -> None:
        self.action = action

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        probs = np.zeros((len(obs), N_ACTIONS))
        probs[:, self.action] = 1.0
        return probs


class Uniform:
    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        return np.full((len(obs), N_ACTIONS), 1.0 / N_ACTIONS)


def _tiny_world(max_steps: int = 2) -> CodingAssistantWorld:
    """One user, one context, every effect zero: P(accept | fatigue f) = σ(−0.45·f)."""
    zeros = WorldParams()
    params = WorldParams(
        base=np.zeros(3),
        user_coef=np.zeros((4, 3)),
        language=np.zeros((5, 3)),
        workflow=np.zeros((3, 3)),
        task=np.zeros((4, 3)),
        kind=np.zeros((6, 3)),
        confidence_probs=np.array([0.0, 1.0, 0.0]),  # confidence 0.5: no confidence term
        kind_probs=np.tile(np.eye(6)[0], (4, 1)),
        fatigue_coef=0.45,
        leave_base=0.1,
        leave_per_fatigue=0.2,
        latency_median_ms=zeros.latency_median_ms,
    )
    weights = RewardWeights(
        accepted=1.0,
        persisted=0.0,
        reverted=0.0,
        dissatisfied_followup=0.0,
        tool_error=0.0,
        latency_s=0.0,
    )
    reward = RewardSpec(tau=0.3, weights=weights)
    cfg = SimulateConfig(users=1, hidden_effect_scale=0.0, max_steps=max_steps, gamma=0.9)
    return CodingAssistantWorld(cfg, reward, params)


def test_tiny_world_closed_form_value():
    # Step 0 (f=0): p = σ(0) = 0.5, r = p − τ = 0.2. Accepted → f stays 0, rejected → f = 1;
    # the user stays with prob 1 − ℓ(f'), ℓ(0) = 0.1, ℓ(1) = 0.3. Step 1: r(1) = σ(−0.45) − 0.3.
    world = _tiny_world()
    r0, r1 = 0.5 - 0.3, 1 / (1 + np.exp(0.45)) - 0.3
    expected = r0 + 0.9 * (0.5 * 0.9 * r0 + 0.5 * 0.7 * r1)
    assert expected == pytest.approx(0.309149, abs=1e-6)
    assert world.true_value(Constant(1)) == pytest.approx(expected, abs=1e-12)
    assert world.true_value(Constant(0)) == 0.0
    # Silence first keeps f = 0, then showing earns 0.9 · 0.9 · 0.2 = 0.162 < 0.309: the
    # optimum shows at both steps.
    assert world.optimal_value() == pytest.approx(expected, abs=1e-12)
    mean, se = world.monte_carlo_value(Constant(1), 200_000, seed=1)
    assert abs(mean - expected) < 4 * se


def test_tiny_world_closed_form_component_values():
    """Always showing, two steps: shown = 1 + 0.9·(0.5·0.9 + 0.5·0.7) = 1.72 (the user stays
    with 0.9 after an accept, 0.7 after a reject); accepted = 0.5 + 0.9·(0.5·0.9·0.5 +
    0.5·0.7·σ(−0.45)); silent always: every component 0."""
    world = _tiny_world()
    shows, silent = world.true_component_values([Constant(1), Constant(0)])
    accept_tired = 1 / (1 + np.exp(0.45))
    assert shows["shown"] == pytest.approx(1.72, abs=1e-12)
    accepted = 0.5 + 0.9 * (0.5 * 0.9 * 0.5 + 0.5 * 0.7 * accept_tired)
    assert shows["accepted"] == pytest.approx(accepted, abs=1e-12)
    assert all(v == 0.0 for v in silent.values())


def test_component_values_weigh_up_to_the_value(world):
    """The reward is linear in its components, R = Σ_k λ_k·c_k − τ·shown, so the exact values
    must be too: J(π) = Σ_k λ_k·J_k(π) − τ·J_shown(π) for every policy."""
    policies = [world.checkpoints[0], world.checkpoints[-1], Uniform()]
    spec = world.reward_spec
    for policy, parts in zip(policies, world.true_component_values(policies), strict=True):
        weighed = -spec.tau * parts["shown"] + sum(
            getattr(spec.weights, k) * v for k, v in parts.items() if k != "shown"
        )
        assert weighed == pytest.approx(world.true_value(policy), abs=1e-9)


def test_tiny_world_one_step_is_the_monograph_threshold_rule():
    # One decision: showing is worth p − τ (monograph §18.2), here 0.5 − 0.3.
    world = _tiny_world(max_steps=1)
    assert world.true_value(Constant(2)) == pytest.approx(0.2, abs=1e-12)
    assert world.optimal_value() == pytest.approx(0.2, abs=1e-12)


@pytest.fixture(scope="module")
def world() -> CodingAssistantWorld:
    return CodingAssistantWorld(SimulateConfig(users=60, seed=3))


@pytest.mark.parametrize("which", ["v1", "v3", "uniform", "optimal"])
def test_exact_value_matches_long_monte_carlo(world, which):
    policy = {
        "v1": world.checkpoints[0],
        "v3": world.checkpoints[-1],
        "uniform": Uniform(),
        "optimal": world.optimal_policy(),
    }[which]
    exact = world.true_value(policy)
    mean, se = world.monte_carlo_value(policy, 150_000, seed=11)
    assert se < 0.01
    assert abs(mean - exact) < 4 * se, (exact, mean, se)


def test_optimum_dominates_and_checkpoints_improve(world):
    values = [world.true_value(c) for c in world.checkpoints]
    optimum = world.optimal_value()
    assert values == sorted(values), "later checkpoints are better"
    assert max(values) < optimum
    assert world.true_value(world.optimal_policy()) == pytest.approx(optimum, abs=1e-9)
    assert world.true_value(Uniform()) < optimum


class MyopicOracle:
    """Knows the hidden acceptance model exactly but ignores the future: argmax_a r̄(s, a)."""

    def __init__(self, world: CodingAssistantWorld) -> None:
        self.world = world

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        users, tasks, _, fatigue, contexts = self.world.decode_observation(obs)
        r = self.world.expected_reward(users, tasks, fatigue, contexts)
        probs = np.zeros((len(obs), N_ACTIONS))
        probs[np.arange(len(obs)), r.argmax(1)] = 1.0
        return probs


def test_problem_is_sequential_myopic_rule_is_visibly_suboptimal(world):
    # Rejections raise fatigue, which lowers later acceptance and makes users leave:
    # even a myopic rule that knows the true acceptance probabilities loses value.
    myopic = world.true_value(MyopicOracle(world))
    optimum = world.optimal_value()
    assert myopic < optimum - 0.05 * abs(optimum)


def test_fatigue_lowers_acceptance_and_raises_leaving(world):
    users = np.zeros(4, dtype=np.int64)
    tasks = np.zeros(4, dtype=np.int64)
    contexts = np.zeros(4, dtype=np.int64)
    fatigue = np.arange(4)
    acc = world.accept_probs(users, tasks, fatigue, contexts)
    assert np.all(np.diff(acc, axis=0) < 0)
    assert np.all(np.diff(world.leave_prob(fatigue)) > 0)


def test_observation_layout_and_decoding(world):
    rng = np.random.default_rng(0)
    users, tasks = world.sample_initial(500, rng)
    contexts = world.sample_contexts(tasks, rng)
    steps = rng.integers(0, world.horizon, 500)
    fatigue = rng.integers(0, world.params.fatigue_levels, 500)
    obs = world.observe(users, tasks, steps, fatigue, contexts)
    assert obs.shape == (500, OBS_DIM) and len(FEATURE_NAMES) == OBS_DIM
    decoded = world.decode_observation(obs)
    for got, want in zip(decoded, (users, tasks, steps, fatigue, contexts), strict=True):
        np.testing.assert_array_equal(got, want)


def test_logging_propensities_are_distributions(world):
    rng = np.random.default_rng(1)
    users, tasks = world.sample_initial(2000, rng)
    obs = world.observe(
        users, tasks, np.zeros(2000), np.zeros(2000, int), world.sample_contexts(tasks, rng)
    )
    for policy in world.checkpoints:
        probs = policy.action_probs(obs)
        np.testing.assert_allclose(probs.sum(1), 1.0, atol=1e-12)
        assert probs.min() > 0, "softmax logging policies explore every action"


def test_sample_actions_matches_probabilities():
    rng = np.random.default_rng(2)
    probs = np.tile([0.1, 0.2, 0.3, 0.4], (200_000, 1))
    freq = np.bincount(sample_actions(probs, rng), minlength=4) / len(probs)
    se = np.sqrt(probs[0] * (1 - probs[0]) / len(probs))
    assert np.all(np.abs(freq - probs[0]) < 4 * se)


def test_gymnasium_env_passes_checker_and_matches_true_value(world):
    env = CodingAssistantEnv(world)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # unbounded Box: features are unbounded
        check_env(env, skip_render_check=True)
    made = gym.make(ENV_ID, world=world)
    policy = world.checkpoints[1]
    rng = np.random.default_rng(5)
    returns = []
    for episode in range(4000):
        obs, _ = made.reset(seed=episode)
        total, discount, done = 0.0, 1.0, False
        while not done:
            action = int(sample_actions(policy.action_probs(obs[None, :]), rng)[0])
            obs, reward, terminated, truncated, _ = made.step(action)
            total += discount * reward
            discount *= world.config.gamma
            done = terminated or truncated
        returns.append(total)
    returns = np.array(returns)
    se = returns.std(ddof=1) / np.sqrt(len(returns))
    assert abs(returns.mean() - world.true_value(policy)) < 4 * se


def test_hidden_blind_optimum_is_between_checkpoints_and_optimum(world):
    blind = world.true_value(world.hidden_blind_optimal_policy())
    assert max(world.true_value(c) for c in world.checkpoints) < blind <= world.optimal_value()
    no_hidden = CodingAssistantWorld(world.config.model_copy(update={"hidden_effect_scale": 0.0}))
    assert no_hidden.true_value(no_hidden.hidden_blind_optimal_policy()) == pytest.approx(
        no_hidden.optimal_value(), abs=1e-9
    )
