"""The state-ratio regression behind marginalised DR, against exact tabular state ratios."""

from __future__ import annotations

import numpy as np
import pytest

from evals.ope.config import StateRatioConfig
from evals.ope.marginal import fit_state_ratio, step_positions
from models.offline.replay import ObsNormaliser

HORIZON = 4


def test_step_positions_count_from_each_episode_start():
    assert step_positions(np.array([0, 0, 0, 1, 1, 2])).tolist() == [0, 1, 2, 0, 1, 0]


def two_checkpoint_logs(n: int, seed: int):
    """A 3-state, 2-action MDP logged by two behaviours (a session keeps its checkpoint), and
    the exact state ratios d^π_t(s)/d^{μ_c}_t(s) [checkpoint, t, s]."""
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.ones(3), size=(3, 2))
    pi = np.array([[0.9, 0.1], [0.2, 0.8], [0.7, 0.3]])
    mus = np.array([[[0.5, 0.5]] * 3, [[0.3, 0.7], [0.6, 0.4], [0.5, 0.5]]])
    start = np.array([0.5, 0.3, 0.2])
    exact = np.zeros((2, HORIZON, 3))
    for c, mu in enumerate(mus):
        d_pi = d_mu = start
        for t in range(HORIZON):
            exact[c, t] = d_pi / d_mu
            d_pi, d_mu = d_pi @ (pi[:, :, None] * p).sum(1), d_mu @ (mu[:, :, None] * p).sum(1)
    checkpoint = rng.integers(2, size=n)
    s = rng.choice(3, size=n, p=start)
    states, ratios = np.zeros((n, HORIZON), int), np.zeros((n, HORIZON))
    for t in range(HORIZON):
        mu = mus[checkpoint, s]
        a = (rng.random(n) > mu[:, 0]).astype(int)
        states[:, t], ratios[:, t] = s, pi[s, a] / mu[np.arange(n), a]
        s = (rng.random(n)[:, None] > p[s, a].cumsum(1)).sum(1)
    return states, ratios, checkpoint, exact


def observation(states: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """One-hot state and the progress t/(H − 1), as the simulator's observations carry it."""
    return np.concatenate([np.eye(3)[states], steps[:, None] / (HORIZON - 1)], 1).astype(np.float32)


def test_the_regression_recovers_the_exact_state_ratio_per_checkpoint():
    """With the default config, the stage-wise regression on (s_t, checkpoint) gives
    d^π_t(s)/d^{μ_c}_t(s) within 10% at every (checkpoint, t, s) (the cells' sample means of the
    logged w_{t−1} are themselves up to 8% off), where a model without the checkpoint could not
    fit both."""
    n = 20_000
    states, ratios, checkpoint, exact = two_checkpoint_logs(n, seed=0)
    episode = np.repeat(np.arange(n), HORIZON)
    steps = np.tile(np.arange(HORIZON), n)
    names = np.array(["ckpt-a", "ckpt-b"], dtype=object)[np.repeat(checkpoint, HORIZON)]
    obs = observation(states.ravel(), steps)
    normaliser = ObsNormaliser(np.zeros(4, np.float32), np.ones(4, np.float32))
    model = fit_state_ratio(obs, names, episode, ratios.ravel(), normaliser, StateRatioConfig())
    assert model.checkpoints == ("ckpt-a", "ckpt-b")
    grid_s, grid_t = np.meshgrid(np.arange(3), np.arange(HORIZON))
    for c, name in enumerate(("ckpt-a", "ckpt-b")):
        fitted = model(
            observation(grid_s.ravel(), grid_t.ravel()),
            np.full(grid_s.size, name, dtype=object),
            grid_t.ravel(),
        ).reshape(HORIZON, 3)
        assert fitted == pytest.approx(exact[c], rel=0.1)
    assert np.abs(exact[0] - exact[1]).max() > 0.2  # the checkpoints' ratios do differ


def test_a_sample_mean_ratio_off_one_does_not_compound_over_the_stages():
    """One state, actions that do not move it: d^π_t = d^μ_t, every state ratio is 1. The
    behaviour is uniform and π = (0.9, 0.1), but the sample took a1 70% of the time, so its mean
    ρ is 0.7·1.8 + 0.3·0.2 = 1.32 instead of E_μ[ρ] = 1. Regressing ŵ_{t−1}·ρ_{t−1} as it is
    would give 1.32^t; the stages remove that drift and stay at 1."""
    n = 4000
    rng = np.random.default_rng(0)
    took_a1 = rng.random((n, HORIZON)) < 0.7
    ratios = np.where(took_a1, 0.9 / 0.5, 0.1 / 0.5).ravel()
    assert ratios.mean() == pytest.approx(1.32, abs=0.01)
    steps = np.tile(np.arange(HORIZON), n)
    obs = observation(np.zeros(n * HORIZON, int), steps)
    normaliser = ObsNormaliser(np.zeros(4, np.float32), np.ones(4, np.float32))
    config = StateRatioConfig(hidden_sizes=[16], min_stage_steps=200)
    model = fit_state_ratio(obs, None, np.repeat(np.arange(n), HORIZON), ratios, normaliser, config)
    fitted = model(observation(np.zeros(HORIZON, int), np.arange(HORIZON)), None, np.arange(4))
    assert fitted == pytest.approx(np.ones(HORIZON), abs=0.03)


def test_a_target_that_never_takes_the_logged_actions_gets_zero_ratios_not_nan():
    """π puts no mass on any logged action at step 0: every path weight is 0 from then on, and
    so is every state ratio (no 0/0 from the drift correction)."""
    n = 200
    ratios = np.tile([0.0, 1.0, 1.0, 1.0], n)
    steps = np.tile(np.arange(HORIZON), n)
    obs = observation(np.zeros(n * HORIZON, int), steps)
    normaliser = ObsNormaliser(np.zeros(4, np.float32), np.ones(4, np.float32))
    config = StateRatioConfig(hidden_sizes=[8], min_stage_steps=50)
    model = fit_state_ratio(obs, None, np.repeat(np.arange(n), HORIZON), ratios, normaliser, config)
    fitted = model(obs[:HORIZON], None, np.arange(HORIZON))
    assert fitted[0] == 1.0 and np.isfinite(fitted).all()
    assert fitted[1:] == pytest.approx(0.0, abs=0.02)


def test_one_step_data_has_no_stages_and_unit_ratios():
    """Contextual-bandit logs (every episode one step): nothing to fit, ŵ_0 = 1, so marginalised
    DR is DR."""
    n = 50
    obs = observation(np.zeros(n, int), np.zeros(n))
    normaliser = ObsNormaliser(np.zeros(4, np.float32), np.ones(4, np.float32))
    model = fit_state_ratio(
        obs, None, np.arange(n), np.full(n, 3.0), normaliser, StateRatioConfig()
    )
    assert model.networks == [] and (model(obs, None, np.zeros(n, int)) == 1.0).all()
