"""Gymnasium benchmark datasets: controllers, behaviour levels, exact propensities, flags."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.offline.control_datasets import (
    CARTPOLE,
    CONTROLLERS,
    ENV_IDS,
    EPSILON,
    LEVELS,
    MAX_TORQUE,
    PENDULUM,
    PENDULUM_SIGMA,
    cartpole_medium,
    continuous_behaviour_density,
    evaluate_policy,
    expert_act,
    level_epsilon,
    make_control_dataset,
    medium_act,
    normalised_score,
    pendulum_expert,
    pre_squash_mean,
    reference_returns,
    sample_behaviour,
)
from models.offline.data import Transitions

N_STEPS = 10_000


@pytest.fixture(scope="module")
def datasets() -> dict[tuple[str, str], Transitions]:
    return {
        (env_id, level): make_control_dataset(env_id, level, N_STEPS, seed=0)
        for env_id in ENV_IDS
        for level in LEVELS
    }


def _episode_lengths(data: Transitions) -> np.ndarray:
    return np.bincount(data.episode)


def _last_rows(data: Transitions) -> np.ndarray:
    return np.cumsum(_episode_lengths(data)) - 1


def test_cartpole_expert_balances_every_episode_to_the_time_limit() -> None:
    returns = evaluate_policy(CARTPOLE, expert_act(CARTPOLE), episodes=30, seed=1)
    np.testing.assert_array_equal(returns, 500.0)


def test_pendulum_expert_swings_up_and_balances() -> None:
    returns = evaluate_policy(PENDULUM, expert_act(PENDULUM), episodes=100, seed=1)
    assert returns.mean() >= -200.0  # uniform random scores about -1200


def test_reference_returns_anchor_the_normalised_score() -> None:
    for env_id in ENV_IDS:
        random, expert = reference_returns(env_id)
        assert normalised_score(random, env_id) == pytest.approx(0.0, abs=1e-9)
        assert normalised_score(expert, env_id) == pytest.approx(100.0)
        unseen = evaluate_policy(env_id, expert_act(env_id), episodes=50, seed=7)
        assert normalised_score(unseen, env_id) == pytest.approx(100.0, abs=5.0)
    assert reference_returns(CARTPOLE) == pytest.approx((22.0, 500.0), abs=3.0)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_noise_free_medium_controller_is_clearly_worse_than_the_expert(env_id: str) -> None:
    """Behaviour cloning of ``medium`` recovers at best its noise-free controller; that must score
    well below the expert, or offline RL could not beat behaviour cloning on this benchmark."""
    returns = evaluate_policy(env_id, medium_act(env_id), episodes=50, seed=1)
    assert 25.0 <= normalised_score(returns, env_id) <= 70.0


def test_cartpole_medium_balances_the_pole_but_drives_the_cart_off_the_track(datasets) -> None:
    data = datasets[CARTPOLE, "medium"]
    fallen = data.next_obs[data.terminated]
    assert (np.abs(fallen[:, 0]) > 2.4).mean() > 0.9
    assert 150.0 <= np.median(_episode_lengths(data)) <= 300.0


def test_levels_are_ordered_and_medium_is_clearly_suboptimal(datasets) -> None:
    for env_id in ENV_IDS:
        score = {
            level: normalised_score(datasets[env_id, level].info["behaviour_mean_return"], env_id)
            for level in LEVELS
        }
        assert abs(score["random"]) < 10.0
        assert 25.0 <= score["medium"] <= 70.0
        assert score["expert"] >= 95.0
        assert score["random"] < score["mixed"] < score["medium"] < score["expert"]


def test_discrete_propensities_are_the_behaviour_probabilities_of_the_logged_actions(
    datasets,
) -> None:
    data = datasets[CARTPOLE, "medium"]
    epsilon = EPSILON[CARTPOLE]["medium"]
    rows = np.arange(len(data))
    np.testing.assert_allclose(data.action_probs.sum(axis=1), 1.0)
    np.testing.assert_array_equal(data.propensity, data.action_probs[rows, data.action])
    np.testing.assert_allclose(data.action_probs.max(axis=1), 1.0 - epsilon / 2)
    np.testing.assert_array_equal(data.action_probs.argmax(axis=1), cartpole_medium(data.obs))
    # P(a = 1) summed over rows is the expected count of action 1; the count is a sum of
    # independent Bernoullis, so it lies within 4 standard deviations.
    p1 = data.action_probs[:, 1]
    assert abs((data.action == 1).sum() - p1.sum()) < 4.0 * np.sqrt((p1 * (1 - p1)).sum())
    agree = (data.action == data.action_probs.argmax(axis=1)).mean()
    p_agree = 1.0 - epsilon / 2
    assert abs(agree - p_agree) < 4.0 * np.sqrt(p_agree * (1 - p_agree) / len(data))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_importance_weights_to_uniform_average_one(datasets, env_id: str) -> None:
    """E_{a~μ(.|s)}[u(a)/μ(a|s)] = 1 for the uniform u exactly when μ is the logged action's true
    probability or density, so the mean weight over a dataset is 1 up to sampling error."""
    data = datasets[env_id, "medium"]
    uniform = 0.5 if env_id == CARTPOLE else 1.0 / (2 * MAX_TORQUE)
    weights = uniform / data.propensity
    assert abs(weights.mean() - 1.0) < 4.0 * weights.std() / np.sqrt(len(weights))


def _pendulum_behaviour_cdf(action: np.ndarray, mu: np.ndarray, epsilon: float) -> np.ndarray:
    """F(a|s) = ε (a + 2)/4 + (1 - ε) Φ((atanh(a/2) - μ(s)) / σ) of the mixture behaviour."""
    z = (np.arctanh(action / MAX_TORQUE) - mu) / PENDULUM_SIGMA
    normal_cdf = 0.5 * (1.0 + np.vectorize(math.erf)(z / math.sqrt(2.0)))
    return epsilon * (action + MAX_TORQUE) / (2 * MAX_TORQUE) + (1.0 - epsilon) * normal_cdf


@pytest.mark.parametrize("level", ["medium", "expert"])
def test_pendulum_propensities_are_the_density_of_the_logged_actions(datasets, level: str) -> None:
    """The logged torques follow F: their values F(a|s) are uniform (Kolmogorov-Smirnov at the 1%
    level, critical value 1.63/√n), and each stored propensity is F'(a|s) at the logged torque."""
    data, epsilon = datasets[PENDULUM, level], EPSILON[PENDULUM][level]
    action = data.action[:, 0].astype(np.float64)
    mu = pre_squash_mean(CONTROLLERS[PENDULUM][level](data.obs))
    u = np.sort(_pendulum_behaviour_cdf(action, mu, epsilon))
    n = u.size
    ks = max(np.max(np.arange(1, n + 1) / n - u), np.max(u - np.arange(n) / n))
    assert ks < 1.63 / math.sqrt(n)
    h = 1e-3 * (MAX_TORQUE - np.abs(action))
    upper = _pendulum_behaviour_cdf(action + h, mu, epsilon)
    slope = (upper - _pendulum_behaviour_cdf(action - h, mu, epsilon)) / (2 * h)
    np.testing.assert_allclose(data.propensity, slope, rtol=1e-4)


@pytest.mark.parametrize("epsilon", [0.0, 0.6])
@pytest.mark.parametrize("mu", [-2.65, -0.5, 0.0, 1.2, 2.65])
def test_continuous_density_integrates_to_one(epsilon: float, mu: float) -> None:
    a = np.linspace(-MAX_TORQUE, MAX_TORQUE, 400_001)
    density = continuous_behaviour_density(a, np.full_like(a, mu), epsilon, PENDULUM_SIGMA)
    assert np.trapezoid(density, a) == pytest.approx(1.0, abs=1e-4)


@pytest.mark.parametrize("obs", [[-1.0, 0.0, 0.5], [0.98, -0.2, 0.3]])
def test_continuous_samples_follow_the_stated_density(obs: list[float]) -> None:
    """Bin counts of 100k torques sampled at one state against n·∫_bin density; the first state
    (hanging, swinging) has a saturated expert torque, the second (near upright) a moderate one."""
    n, epsilon, edges = 100_000, 0.3, np.linspace(-MAX_TORQUE, MAX_TORQUE, 41)
    state = np.asarray([obs], dtype=np.float32)
    batch = np.repeat(state, n, axis=0)
    rng = np.random.default_rng(0)
    action, _ = sample_behaviour(PENDULUM, pendulum_expert, epsilon, batch, rng)
    counts, _ = np.histogram(action[:, 0], bins=edges)
    grid = edges[:-1, None] + (edges[1] - edges[0]) * np.linspace(0.0, 1.0, 2001)
    mu = pre_squash_mean(pendulum_expert(state))
    expected = n * np.trapezoid(
        continuous_behaviour_density(grid, mu, epsilon, PENDULUM_SIGMA), grid, axis=1
    )
    assert expected.sum() == pytest.approx(n, rel=1e-4)
    np.testing.assert_array_less(np.abs(counts - expected), 5.0 * np.sqrt(expected) + 5.0)


def test_time_limit_ends_are_truncated_and_falls_terminated(datasets) -> None:
    for data in datasets.values():
        last = np.zeros(len(data), dtype=bool)
        last[_last_rows(data)] = True
        np.testing.assert_array_equal(data.terminated | data.truncated, last)
        assert not (data.terminated & data.truncated).any()
        assert data.has_next_obs.all()
        within = data.episode[1:] == data.episode[:-1]
        np.testing.assert_array_equal(data.next_obs[:-1][within], data.obs[1:][within])
    expert, random = datasets[CARTPOLE, "expert"], datasets[CARTPOLE, "random"]
    np.testing.assert_array_equal(_episode_lengths(expert), 500)
    assert expert.truncated[_last_rows(expert)].all()
    assert random.terminated[_last_rows(random)].all() and not random.truncated.any()
    fallen = random.next_obs[random.terminated]
    assert np.all((np.abs(fallen[:, 0]) > 2.4) | (np.abs(fallen[:, 2]) > 12 * np.pi / 180))
    for level in LEVELS:
        pendulum = datasets[PENDULUM, level]
        np.testing.assert_array_equal(_episode_lengths(pendulum), 200)
        assert not pendulum.terminated.any()


def test_pendulum_next_obs_is_the_true_successor_including_the_final_one(datasets) -> None:
    """Gymnasium's update: θ̇' = clip(θ̇ + (15 sin θ + 3u)·0.05, ±8), θ' = θ + 0.05·θ̇'."""
    data = datasets[PENDULUM, "mixed"]
    theta = np.arctan2(data.obs[:, 1], data.obs[:, 0]).astype(np.float64)
    omega = np.clip(data.obs[:, 2] + (15 * np.sin(theta) + 3 * data.action[:, 0]) * 0.05, -8, 8)
    np.testing.assert_allclose(data.next_obs[:, 2], omega, atol=1e-4)
    np.testing.assert_allclose(data.next_obs[:, 0], np.cos(theta + 0.05 * omega), atol=1e-4)
    np.testing.assert_allclose(data.next_obs[:, 1], np.sin(theta + 0.05 * omega), atol=1e-4)


def test_transitions_invariants_hold(datasets) -> None:
    for (env_id, level), data in datasets.items():
        lengths = _episode_lengths(data)
        assert len(data) >= N_STEPS > len(data) - lengths[-1]
        assert data.episode[0] == 0 and set(np.diff(data.episode)) <= {0, 1}
        assert (lengths > 0).all() and data.n_episodes == lengths.size
        assert data.obs.dtype == data.next_obs.dtype == data.reward.dtype == np.float32
        assert np.isfinite(data.propensity).all() and (data.propensity > 0).all()
        if env_id == CARTPOLE:
            assert data.action.dtype == np.int64 and data.action_probs.shape == (len(data), 2)
            np.testing.assert_array_equal(data.reward, 1.0)
        else:
            assert data.action.dtype == np.float32 and data.action.shape == (len(data), 1)
            assert data.action_probs is None and (np.abs(data.action) < MAX_TORQUE).all()
        assert data.info == {
            "env_id": env_id,
            "level": level,
            "gamma": 0.99,
            "behaviour_mean_return": pytest.approx(data.episode_returns().mean()),
        }


def test_mixed_moves_from_random_to_medium(datasets) -> None:
    medium = EPSILON[CARTPOLE]["medium"]
    assert level_epsilon(CARTPOLE, "mixed", 0.0) == 1.0
    assert level_epsilon(CARTPOLE, "mixed", 1.0) == pytest.approx(medium)
    greedy_prob = datasets[CARTPOLE, "mixed"].action_probs.max(axis=1)
    assert greedy_prob[0] == 0.5 and greedy_prob[-1] > 0.5
    assert (np.diff(greedy_prob) >= 0).all()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_equal_seeds_give_equal_datasets(env_id: str) -> None:
    first, again = (make_control_dataset(env_id, "mixed", 1_000, seed=3) for _ in range(2))
    other = make_control_dataset(env_id, "mixed", 1_000, seed=4)
    for name in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "propensity"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    assert not np.array_equal(first.obs[: len(other)], other.obs[: len(first)])


def test_evaluate_policy_calls_act_once_per_step_on_the_active_batch() -> None:
    batches: list[tuple[int, ...]] = []

    def act(obs: np.ndarray) -> np.ndarray:
        batches.append(obs.shape)
        return expert_act(PENDULUM)(obs)

    returns = evaluate_policy(PENDULUM, act, episodes=5, seed=0)
    assert batches == [(5, 3)] * 200 and returns.shape == (5,)
    np.testing.assert_array_equal(returns, evaluate_policy(PENDULUM, act, episodes=5, seed=0))

    sizes: list[int] = []
    rng = np.random.default_rng(0)

    def random_act(obs: np.ndarray) -> np.ndarray:
        sizes.append(len(obs))
        return rng.integers(0, 2, len(obs))

    returns = evaluate_policy(CARTPOLE, random_act, episodes=8, seed=0)
    assert sizes[0] == 8 and (np.diff(sizes) <= 0).all()
    assert sum(sizes) == returns.sum() and len(sizes) == returns.max()


@pytest.mark.parametrize(
    ("env_id", "level", "message"),
    [("Acrobot-v1", "medium", "env_id"), (CARTPOLE, "medium-replay", "level")],
)
def test_unknown_environments_and_levels_are_refused(env_id: str, level: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        make_control_dataset(env_id, level, 100, seed=0)
