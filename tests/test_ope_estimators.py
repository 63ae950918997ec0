"""OPE estimators and intervals against enumerated data, closed forms and exact truth."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from evals.ope.episodes import Episodes, continuation_values, pad_episodes
from evals.ope.estimators import (
    clip_ratios,
    dm_estimate,
    dr_estimate,
    is_estimate,
    marginal_dr_estimate,
    pdis_estimate,
    switch_dr_estimate,
    tuned_dr_estimate,
    tuned_switch_dr_estimate,
    wdr_estimate,
    wis_estimate,
    wpdis_estimate,
)
from evals.ope.intervals import (
    bca_interval,
    bootstrap_values,
    empirical_bernstein_lower_bound,
    hoeffding_lower_bound,
    normal_interval,
    percentile_interval,
    truncated_lower_bound,
)

PI = np.array([0.9, 0.1])  # the monograph's target policy (§ importance sampling example)
MU = np.array([0.5, 0.5])  # uniform behaviour


def chained_copies(horizon: int) -> Episodes:
    """Every action sequence of H chained one-state copies, once each (each has μ-probability
    0.5^H, so a plain mean over rows is the expectation under μ). The return is the product of
    per-step rewards r(a1) = 1, r(a2) = 0: only the all-a1 path pays, at its last step."""
    paths = np.array(list(itertools.product([0, 1], repeat=horizon)))
    ratio = PI[paths] / MU[paths]
    reward = np.zeros(paths.shape)
    reward[:, -1] = (paths == 0).all(1)
    return Episodes(reward, ratio, np.ones(paths.shape, bool))


def test_one_step_is_takes_values_1_8_or_0_with_mean_0_9():
    ep = chained_copies(1)
    est = is_estimate(ep, gamma=1.0)
    assert sorted(est.per_episode().tolist()) == pytest.approx([0.0, 1.8])
    assert est.value == pytest.approx(0.9)


@pytest.mark.parametrize("horizon", [1, 2, 5, 10])
def test_chained_copies_ratio_mean_and_variance_are_exact(horizon):
    ep = chained_copies(horizon)
    values = is_estimate(ep, 1.0).per_episode()
    paying = ep.reward[:, -1] == 1
    assert ep.cumulative_weights()[paying, -1] == pytest.approx([1.8**horizon])
    assert values.mean() == pytest.approx(0.9**horizon)  # unbiased
    second_moment = (values**2).mean()
    assert second_moment == pytest.approx((1.8**2 * 0.5) ** horizon)  # 1.62^H
    sd = values.std()
    assert sd == pytest.approx(math.sqrt(1.62**horizon - 0.81**horizon))
    assert sd / values.mean() == pytest.approx(math.sqrt(2.0**horizon - 1.0))


def test_pdis_equals_is_when_rewards_are_only_terminal():
    ep = chained_copies(6)
    assert pdis_estimate(ep, 0.9).value == pytest.approx(is_estimate(ep, 0.9).value)
    assert np.allclose(pdis_estimate(ep, 0.9).per_episode(), is_estimate(ep, 0.9).per_episode())


def test_uniform_behaviour_deterministic_target_has_ratio_four():
    """Behaviour uniform over 4 actions, target always a=2: ratio 4 on a=2 and 0 elsewhere.
    Rewards by action (1, 2, 3, 5), each action logged 25 times: OIS = mean(4·1[a=2]·r) = 3."""
    action = np.repeat(np.arange(4), 25)
    reward = np.array([1.0, 2.0, 3.0, 5.0])[action]
    ratio = np.where(action == 2, 1.0 / 0.25, 0.0)
    ep = Episodes(reward[:, None], ratio[:, None], np.ones((100, 1), bool))
    values = is_estimate(ep, 1.0).per_episode()
    assert set(np.unique(ratio)) == {0.0, 4.0}
    assert values.mean() == pytest.approx(3.0)  # the target's true value r(2) = 3
    # X = 12 w.p. 1/4, else 0: Var = 144/4 − 9 = 27
    assert values.var() == pytest.approx(27.0)
    assert wis_estimate(ep, 1.0).value == pytest.approx(3.0)


def test_weighted_estimators_stay_within_the_returns_range():
    rng = np.random.default_rng(0)
    n, h = 200, 6
    reward = rng.uniform(0.0, 1.0, (n, h))
    ratio = rng.lognormal(0.0, 1.5, (n, h))  # heavy weights: plain IS escapes the range
    q = rng.normal(0.0, 3.0, (n, h))
    ep = Episodes(reward, ratio, np.ones((n, h), bool), q_hat=q, v_hat=q + rng.normal(0, 1, (n, h)))
    g = 0.9
    returns = reward @ (g ** np.arange(h))
    assert returns.min() <= wis_estimate(ep, g).value <= returns.max()
    assert 0.0 <= wpdis_estimate(ep, g).value <= (g ** np.arange(h)).sum()


# ---- a tabular MDP with exact truth ------------------------------------------------------------
def tabular_problem(
    seed: int = 0, n_states: int = 3, n_actions: int = 2, gamma: float = 0.9, deterministic=False
):
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.ones(n_states), size=(n_states, n_actions))
    if deterministic:
        p = np.eye(n_states)[p.argmax(-1)]
    r = rng.uniform(0.0, 1.0, size=(n_states, n_actions))
    pi = rng.dirichlet(np.ones(n_actions) * 2, size=n_states)
    mu = rng.dirichlet(np.ones(n_actions) * 2, size=n_states)
    horizon = 4
    # finite-horizon exact Q^π_t by backward induction
    q = np.zeros((horizon + 1, n_states, n_actions))
    for t in range(horizon - 1, -1, -1):
        v_next = (pi * q[t + 1]).sum(1)
        q[t] = r + gamma * p @ v_next
    start = np.full(n_states, 1.0 / n_states)
    truth = float(start @ (pi * q[0]).sum(1))
    return p, r, pi, mu, q, start, gamma, horizon, truth


def simulate(problem, n: int, rng: np.random.Generator, exact_q: bool = True) -> Episodes:
    p, r, pi, mu, q, start, gamma, horizon, _ = problem
    n_states, n_actions = r.shape
    s = rng.choice(n_states, size=n, p=start)
    reward, ratio, q_hat, v_hat, state_ratio = (np.zeros((n, horizon)) for _ in range(5))
    d_pi, d_mu = start, start  # exact state distributions at step t under π and μ
    for t in range(horizon):
        a = (rng.random(n)[:, None] > mu[s].cumsum(1)).sum(1)
        reward[:, t] = r[s, a]
        ratio[:, t] = pi[s, a] / mu[s, a]
        state_ratio[:, t] = d_pi[s] / d_mu[s]
        d_pi, d_mu = d_pi @ (pi[:, :, None] * p).sum(1), d_mu @ (mu[:, :, None] * p).sum(1)
        model = q[t] if exact_q else q[t] + 0.7  # a deliberately wrong model
        q_hat[:, t] = model[s, a]
        v_hat[:, t] = (pi[s] * model[s]).sum(1)
        s = (rng.random(n)[:, None] > p[s, a].cumsum(1)).sum(1)
    mask = np.ones((n, horizon), bool)
    return Episodes(reward, ratio, mask, q_hat, v_hat, state_ratio=state_ratio)


def test_dr_with_the_exact_q_is_exact_on_every_dataset():
    """With deterministic dynamics every TD residual r + γV(s′) − Q(s, a) of the exact Q is 0,
    so each episode's DR value is V^π(s_0) whatever actions the behaviour took."""
    problem = tabular_problem(deterministic=True)
    truth = problem[-1]
    rng = np.random.default_rng(1)
    for _ in range(5):
        ep = simulate(problem, 50, rng)
        per_episode = dr_estimate(ep, problem[6]).per_episode()
        # each episode's DR value equals V^π(s_0) exactly: zero variance given the start state
        v0 = ep.v_hat[:, 0]
        assert per_episode == pytest.approx(v0, abs=1e-12)
        assert dm_estimate(ep).value == pytest.approx(v0.mean())
    big = simulate(problem, 20_000, rng)
    assert dr_estimate(big, problem[6]).value == pytest.approx(truth, abs=0.01)


def cut_off(ep: Episodes, lengths: np.ndarray, gamma: float) -> Episodes:
    """The same episodes with only their first ``lengths`` steps logged (the log window closed,
    no next obs), rebuilt through the flat-row path the pipeline uses."""
    rows = np.arange(ep.horizon)[None, :] < lengths[:, None]
    episode = np.repeat(np.arange(ep.n), lengths)
    reward, q_hat = ep.reward[rows], ep.q_hat[rows]
    last = np.r_[episode[1:] != episode[:-1], True]
    truncated = last & (lengths < ep.horizon)[episode]
    continuation = continuation_values(
        truncated, np.zeros(len(episode), bool), reward, q_hat, np.zeros(len(episode)), gamma
    )
    return pad_episodes(episode, reward, ep.ratio[rows], q_hat, ep.v_hat[rows], continuation)


def test_dr_completes_cut_off_episodes_with_the_value_model():
    """Cut at a random step, a session loses its unlogged rewards: IS and PDIS fall, while DR
    hands the rest to the model (Q̂(s_T, a_T) − r_T = γ·E V̂(s_{T+1})) and, with the exact Q on
    deterministic dynamics, still gives every episode exactly V^π(s_0)."""
    problem = tabular_problem(deterministic=True)
    gamma = problem[6]
    rng = np.random.default_rng(4)
    full = simulate(problem, 400, rng)
    lengths = rng.integers(1, full.horizon + 1, size=full.n)
    cut = cut_off(full, lengths, gamma)
    assert (cut.mask.sum(1) == lengths).all()
    assert dr_estimate(cut, gamma).per_episode() == pytest.approx(full.v_hat[:, 0], abs=1e-12)
    # WDR's residual and V̂ columns of one step share a normaliser, so they telescope too
    assert wdr_estimate(cut, gamma).value == pytest.approx(full.v_hat[:, 0].mean(), abs=1e-12)
    assert pdis_estimate(cut, gamma).value < pdis_estimate(full, gamma).value - 0.05
    no_cut = cut_off(full, np.full(full.n, full.horizon), gamma)
    assert not no_cut.continuation.any()


def test_is_pdis_dr_are_unbiased_over_many_datasets():
    problem = tabular_problem(seed=3)
    gamma, truth = problem[6], problem[-1]
    rng = np.random.default_rng(2)
    means = {"is": [], "pdis": [], "dr": []}
    for _ in range(400):
        ep = simulate(problem, 40, rng, exact_q=False)
        means["is"].append(is_estimate(ep, gamma).value)
        means["pdis"].append(pdis_estimate(ep, gamma).value)
        means["dr"].append(dr_estimate(ep, gamma).value)
    for name, values in means.items():
        values = np.array(values)
        se = values.std(ddof=1) / math.sqrt(len(values))
        assert abs(values.mean() - truth) < 4 * se, name
    wrong = simulate(problem, 4000, rng, exact_q=False)
    assert abs(dm_estimate(wrong).value - truth) > 0.5  # the wrong model alone is biased
    assert abs(wdr_estimate(wrong, gamma).value - truth) < 0.1


def with_state_ratio(ep: Episodes, state_ratio: np.ndarray) -> Episodes:
    return dataclasses.replace(ep, state_ratio=state_ratio)


def previous_cumulative(ep: Episodes) -> np.ndarray:
    return np.concatenate([np.ones((ep.n, 1)), ep.cumulative_weights()[:, :-1]], axis=1)


def test_marginal_dr_with_the_cumulative_weights_is_dr():
    """ŵ_t = w_{t−1} (the single path's weight) turns marginalised DR back into per-decision DR,
    episode by episode, cut-off episodes included."""
    problem = tabular_problem(seed=2)
    gamma = problem[6]
    rng = np.random.default_rng(3)
    full = simulate(problem, 300, rng, exact_q=False)
    cut = cut_off(full, rng.integers(1, full.horizon + 1, size=full.n), gamma)
    for ep in (full, cut):
        ep = with_state_ratio(ep, previous_cumulative(ep))
        assert marginal_dr_estimate(ep, gamma).per_episode() == pytest.approx(
            dr_estimate(ep, gamma).per_episode(), abs=1e-12
        )


def test_marginal_dr_with_the_exact_q_is_exact_whatever_the_state_ratio():
    """Every TD residual of the exact Q is 0 on deterministic dynamics: any ŵ gives V^π(s_0)."""
    problem = tabular_problem(deterministic=True)
    ep = simulate(problem, 200, np.random.default_rng(5))
    wrong = with_state_ratio(ep, np.random.default_rng(6).uniform(0.0, 5.0, ep.reward.shape))
    assert marginal_dr_estimate(wrong, problem[6]).per_episode() == pytest.approx(
        ep.v_hat[:, 0], abs=1e-12
    )


def test_marginal_dr_is_unbiased_with_the_exact_state_ratio_and_a_wrong_q():
    """With the exact d^π_t/d^μ_t and Q̂ = Q + 0.7, marginalised DR averages to the truth over
    many datasets, where DM is 0.5 off; and it varies less than DR, whose cumulative weights
    multiply the per-step ratios' noise."""
    problem = tabular_problem(seed=3)
    gamma, truth = problem[6], problem[-1]
    rng = np.random.default_rng(2)
    mdr, dr = [], []
    for _ in range(400):
        ep = simulate(problem, 40, rng, exact_q=False)
        mdr.append(marginal_dr_estimate(ep, gamma).value)
        dr.append(dr_estimate(ep, gamma).value)
    mdr, dr = np.array(mdr), np.array(dr)
    assert abs(mdr.mean() - truth) < 4 * mdr.std(ddof=1) / math.sqrt(len(mdr))
    assert mdr.std() < 0.8 * dr.std()
    assert abs(dm_estimate(ep).value - truth) > 0.5


def test_tuned_dr_keeps_dr_when_weights_are_light():
    """Weights never above 1: nothing to clip, tuned DR is DR itself."""
    problem = tabular_problem(seed=5)
    p, r, pi, mu, q, start, gamma, horizon, truth = problem
    same = (p, r, mu, mu, q, start, gamma, horizon, truth)  # target = behaviour: every ratio 1
    ep = simulate(same, 300, np.random.default_rng(6))
    est, clip = tuned_dr_estimate(ep, gamma)
    assert np.isinf(clip) and est.value == dr_estimate(ep, gamma).value


def test_tuned_dr_trades_a_little_bias_for_much_less_error_under_heavy_weights():
    """A near-deterministic target against a behaviour that rarely takes its actions, with a
    wrong value model (Q + 0.7): over many datasets the MSE-tuned clipping has a much lower RMSE
    than DR, and its bias stays a fraction of DR's RMSE."""
    problem = tabular_problem(seed=7)
    p, r, pi, mu, q, start, gamma, horizon, truth = problem
    greedy = np.eye(pi.shape[1])[pi.argmax(1)] * 0.98 + 0.01
    rare = np.eye(mu.shape[1])[pi.argmax(1)] * 0.15 + (1 - 0.15) / (mu.shape[1] - 1) * (
        1 - np.eye(mu.shape[1])[pi.argmax(1)]
    )
    q_greedy = np.zeros_like(q)
    for t in range(horizon - 1, -1, -1):
        q_greedy[t] = r + gamma * p @ (greedy * q_greedy[t + 1]).sum(1)
    truth = float(start @ (greedy * q_greedy[0]).sum(1))
    heavy = (p, r, greedy, rare, q_greedy, start, gamma, horizon, truth)
    rng = np.random.default_rng(8)
    dr_err, tuned_err = [], []
    for _ in range(300):
        ep = simulate(heavy, 100, rng, exact_q=False)
        dr_err.append(dr_estimate(ep, gamma).value - truth)
        tuned_err.append(tuned_dr_estimate(ep, gamma)[0].value - truth)
    rmse = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    assert rmse(tuned_err) < 0.7 * rmse(dr_err)
    assert abs(np.mean(tuned_err)) < 0.5 * rmse(dr_err)


def test_pad_episodes_handles_variable_lengths():
    episode = np.array([0, 0, 0, 1, 2, 2])
    ep = pad_episodes(episode, np.arange(6.0), np.full(6, 2.0))
    assert ep.reward.tolist() == [[0, 1, 2], [3, 0, 0], [4, 5, 0]]
    assert ep.mask.sum(1).tolist() == [3, 1, 2]
    assert ep.cumulative_weights()[1].tolist() == [2.0, 2.0, 2.0]  # padding keeps the weight


def test_clipping_caps_cumulative_weights():
    ep = chained_copies(4)
    clipped = clip_ratios(ep, 3.0)
    assert clipped.cumulative_weights().max() == pytest.approx(3.0)
    w = ep.cumulative_weights()
    assert np.allclose(clipped.cumulative_weights(), np.minimum(w, 3.0))


# ---- intervals ---------------------------------------------------------------------------------
def mean_estimate(values: np.ndarray):
    return is_estimate(
        Episodes(values[:, None], np.ones((len(values), 1)), np.ones((len(values), 1), bool)), 1.0
    )


def test_bootstrap_interval_matches_the_normal_theory_width():
    """For the mean of n normal values the 95% percentile interval is ≈ x̄ ± 1.96 σ/√n: it uses
    the 97.5% quantile, and halves when n quadruples."""
    rng = np.random.default_rng(0)
    widths = []
    for n in (1000, 4000):
        x = rng.normal(2.0, 1.5, n)
        boot = bootstrap_values(mean_estimate(x), 2000, seed=1)
        interval = percentile_interval(boot, 0.95)
        widths.append(interval.high - interval.low)
        assert widths[-1] == pytest.approx(2 * 1.959964 * x.std() / math.sqrt(n), rel=0.08)
        bca = bca_interval(mean_estimate(x), boot, 0.95)
        assert bca.low < x.mean() < bca.high
        normal = normal_interval(mean_estimate(x), boot, 0.95)
        assert (normal.low + normal.high) / 2 == pytest.approx(x.mean(), abs=1e-12)
        assert normal.high - normal.low == pytest.approx(2 * 1.959964 * boot.std(ddof=1))
        assert normal.high - normal.low == pytest.approx(widths[-1], rel=0.08)
    assert widths[0] / widths[1] == pytest.approx(2.0, rel=0.1)


@pytest.mark.parametrize("interval", [bca_interval, normal_interval])
def test_bootstrap_covers_the_mean_about_95_percent_of_the_time(interval):
    rng = np.random.default_rng(5)
    hits = 0
    for trial in range(200):
        x = rng.exponential(1.0, 200)
        boot = bootstrap_values(mean_estimate(x), 400, seed=trial)
        ci = interval(mean_estimate(x), boot, 0.95)
        hits += ci.low <= 1.0 <= ci.high
    assert 0.89 <= hits / 200 <= 0.99


def test_lower_bound_constants():
    x = np.full(100, 0.5)
    # Hoeffding: 0.5 − 1·√(ln(20)/200)
    assert hoeffding_lower_bound(x, 0.05, 0.0, 1.0) == pytest.approx(
        0.5 - math.sqrt(math.log(20) / 200)
    )
    # empirical Bernstein with zero variance leaves only the range term 7·ln(40)/(3·99)
    eb = empirical_bernstein_lower_bound(x, 0.05, 0.0, 1.0)
    assert eb == pytest.approx(0.5 - 7 * math.log(40) / (3 * 99))
    assert truncated_lower_bound(x, 0.05, threshold=1.0) == pytest.approx(eb)
    with pytest.raises(ValueError, match="outside the stated bound"):
        hoeffding_lower_bound(np.array([2.0]), 0.05, 0.0, 1.0)


def test_lower_bounds_hold_at_least_95_percent_of_the_time():
    rng = np.random.default_rng(7)
    misses = {"hoeffding": 0, "bernstein": 0, "truncated": 0}
    mean = 0.2 * 5.0  # X = 5 w.p. 0.2 else 0 (an importance-weighted reward)
    for _ in range(300):
        x = np.where(rng.random(300) < 0.2, 5.0, 0.0)
        misses["hoeffding"] += hoeffding_lower_bound(x, 0.05, 0.0, 5.0) > mean
        misses["bernstein"] += empirical_bernstein_lower_bound(x, 0.05, 0.0, 5.0) > mean
        misses["truncated"] += truncated_lower_bound(x, 0.05, 5.0) > mean
    assert all(m / 300 <= 0.05 for m in misses.values()), misses


def test_double_robustness_either_model_may_be_wrong():
    """Wrong Q with right propensities, or right Q with wrong propensities: DR stays near the
    truth, while DM fails in the first case and IS in the second."""
    problem = tabular_problem(seed=4)
    gamma, truth = problem[6], problem[-1]
    rng = np.random.default_rng(9)
    wrong_q = simulate(problem, 20_000, rng, exact_q=False)
    assert abs(dm_estimate(wrong_q).value - truth) > 0.5
    assert abs(dr_estimate(wrong_q, gamma).value - truth) < 0.08
    right_q = simulate(problem, 20_000, rng, exact_q=True)
    skewed = Episodes(
        right_q.reward,
        right_q.ratio * np.where(right_q.reward > 0.5, 1.6, 0.7),
        right_q.mask,
        right_q.q_hat,
        right_q.v_hat,
    )
    assert abs(is_estimate(skewed, gamma).value - truth) > 0.3
    assert abs(dr_estimate(skewed, gamma).value - truth) < 0.08


def bandit_arrays(n: int, actions: int, seed: int):
    """Logged bandit feedback as Open Bandit Pipeline takes it: contexts' target distributions
    [n, A], the logged action and its propensity, the reward, and a reward model q̂ [n, A]."""
    rng = np.random.default_rng(seed)
    pi = rng.dirichlet(np.full(actions, 0.3), size=n)
    mu = rng.dirichlet(np.full(actions, 2.0), size=n)
    action = np.array([rng.choice(actions, p=m) for m in mu])
    q_true = rng.uniform(0, 1, size=(n, actions))
    reward = rng.binomial(1, q_true[np.arange(n), action]).astype(float)
    q_hat = np.clip(q_true + rng.normal(0, 0.2, size=q_true.shape), 0, 1)
    return pi, action, mu[np.arange(n), action], reward, q_hat, q_true


def obp_switch_dr(pi, action, pscore, reward, q_hat, lambda_):
    """Open Bandit Pipeline's SwitchDoublyRobust round rewards, on its arrays (position 0)."""
    n = len(action)
    iw = pi[np.arange(n), action] / pscore
    switch = np.array(iw <= lambda_, dtype=int)
    rewards = np.average(q_hat, weights=pi, axis=1)
    rewards += switch * iw * (reward - q_hat[np.arange(n), action])
    return rewards.mean()


def bandit_episodes(pi, action, pscore, reward, q_hat) -> Episodes:
    n = len(action)
    return Episodes(
        reward[:, None],
        (pi[np.arange(n), action] / pscore)[:, None],
        np.ones((n, 1), bool),
        q_hat[np.arange(n), action][:, None],
        (pi * q_hat).sum(1)[:, None],
    )


@pytest.mark.parametrize("tau", [0.0, 0.5, 1.0, 2.0, 5.0, np.inf])
def test_switch_dr_matches_open_bandit_pipelines_definition(tau):
    arrays = bandit_arrays(500, 4, seed=11)
    ep = bandit_episodes(*arrays[:5])
    assert switch_dr_estimate(ep, tau).value == pytest.approx(obp_switch_dr(*arrays[:5], tau))


def test_switch_dr_is_dr_at_infinity_and_dm_below_every_weight():
    ep = bandit_episodes(*bandit_arrays(300, 3, seed=12)[:5])
    gamma = 0.9  # one step: the discount never applies
    assert switch_dr_estimate(ep, np.inf).value == pytest.approx(dr_estimate(ep, gamma).value)
    below = float(ep.ratio.min()) / 2
    assert switch_dr_estimate(ep, below).value == pytest.approx(dm_estimate(ep).value)
    assert np.allclose(switch_dr_estimate(ep, below).per_episode(), ep.v_hat[:, 0])


def test_switch_dr_refuses_multi_step_episodes():
    ep = chained_copies(2)
    ep = dataclasses.replace(ep, q_hat=np.zeros((4, 2)), v_hat=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="single-step"):
        switch_dr_estimate(ep, 1.0)


@pytest.mark.parametrize("model_bias", [0.0, 0.15])
def test_tuned_switch_dr_beats_or_holds_dr_with_good_or_biased_models(model_bias):
    """A target that favours actions the behaviour rarely takes, a noisy reward model, unbiased
    or off by +0.15: over many logs the switch chosen by estimated MSE has a lower RMSE than DR
    with the good model (DM would be better still) and stays within 15% of DR's with the
    biased one (DM's is more than twice DR's)."""
    dr_err, switch_err, dm_err = [], [], []
    for seed in range(150):
        pi, action, pscore, reward, q_hat, q_true = bandit_arrays(200, 5, seed=100 + seed)
        truth = float((pi * q_true).sum(1).mean())
        ep = bandit_episodes(pi, action, pscore, reward, q_hat + model_bias)
        dr_err.append(dr_estimate(ep, 1.0).value - truth)
        dm_err.append(dm_estimate(ep).value - truth)
        switch_err.append(tuned_switch_dr_estimate(ep)[0].value - truth)
    rmse = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    if model_bias == 0.0:
        assert rmse(switch_err) < 0.85 * rmse(dr_err)
    else:
        assert rmse(dm_err) > 2 * rmse(dr_err)
        assert rmse(switch_err) < 1.15 * rmse(dr_err)


def test_tuned_switch_dr_is_dr_when_target_is_behaviour():
    pi, action, _, reward, q_hat, _ = bandit_arrays(200, 5, seed=1)
    same = bandit_episodes(pi, action, pi[np.arange(len(action)), action], reward, q_hat)
    est, tau = tuned_switch_dr_estimate(same)
    assert est.value == pytest.approx(dr_estimate(same, 1.0).value)
