"""What an OPE record promises: ``reliable = false`` with the reason where the estimator's own
diagnostics break its interval, tuned DR's interval centred on its point, and the H-step value
when the horizon is the task."""

from __future__ import annotations

import numpy as np
import pytest

import evals.ope.evaluate as evaluate_module
from evals.ope.config import (
    FQEConfig,
    ModelBasedConfig,
    OPEConfig,
    StateRatioConfig,
    TrustConfig,
)
from evals.ope.diagnostics import (
    DM_INTERVAL_REASON,
    IS_INTERVAL_REASON,
    WEIGHTED_INTERVAL_REASON,
    reliability,
)
from evals.ope.evaluate import ends_at_cut_off, evaluate_target
from evals.ope.fqe import FQEResult
from evals.ope.intervals import (
    Interval,
    ReturnBoundError,
    truncated_is_lower_bound,
    tuned_dr_interval,
)
from models.offline.data import ActionSpace, Transitions
from models.offline.replay import ObsNormaliser
from pipeline.config import ConfigError
from pipeline.stages.ope import metric_records, stated_bounds_checked

N_ACTIONS = 3
GAMMA = 0.9


class Policy:
    """π(a|s) fixed: ``probs`` for every state."""

    normaliser = ObsNormaliser(np.zeros(1, np.float32), np.ones(1, np.float32))

    def __init__(self, probs) -> None:
        self.probs = np.asarray(probs, dtype=float)

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        return np.tile(self.probs, (len(obs), 1))


def chain(n_episodes: int, horizon: int, seed: int = 0, noise: float = 0.0) -> Transitions:
    """Every episode: obs = [t] for t = 0 … H−1, reward 1 (+ noise) whatever the action,
    uniform behaviour, cut off after step H−1 (truncated, with its next obs [H])."""
    rng = np.random.default_rng(seed)
    n = n_episodes * horizon
    t = np.tile(np.arange(horizon), n_episodes)
    last = t == horizon - 1
    return Transitions(
        obs=t[:, None].astype(np.float32),
        action=rng.integers(N_ACTIONS, size=n),
        reward=(1.0 + noise * rng.normal(size=n)).astype(np.float32),
        next_obs=(t + 1)[:, None].astype(np.float32),
        terminated=np.zeros(n, bool),
        truncated=last,
        has_next_obs=np.ones(n, bool),
        episode=np.repeat(np.arange(n_episodes), horizon),
        action_space=ActionSpace("discrete", n=N_ACTIONS),
        propensity=np.full(n, 1.0 / N_ACTIONS),
        action_probs=np.full((n, N_ACTIONS), 1.0 / N_ACTIONS),
        info={"episode_id": np.array([f"ep-{e:04d}" for e in range(n_episodes)]).repeat(horizon)},
    )


def exact_fqe(horizon: int, td_error: float = 0.0, target_var: float = 1.0):
    """Stands in for ``fit_fqe`` with the exact Q of the chain *as its fit data define it*: the
    H-step value Σ_{k<H−t} γ^k when no episode is cut off (the cut is terminal), the endless
    value 1/(1 − γ) when cut-off steps bootstrap. ``flags`` records what each fit saw."""
    flags = []

    def fit(policy, train, validation, config) -> FQEResult:
        flags.append((train.terminated.sum(), train.truncated.sum()))
        continuing = bool(train.truncated.any())
        result = FQEResult(None, policy.normaliser, True, td_error, target_var, 1, config.gamma)

        def q_values(obs: np.ndarray) -> np.ndarray:
            left = np.clip(horizon - obs[:, 0].astype(np.float64), 0, None)
            value = (
                np.full(len(obs), 1.0 / (1.0 - GAMMA))
                if continuing
                else (1.0 - GAMMA**left) / (1.0 - GAMMA)
            )
            return np.repeat(value[:, None], N_ACTIONS, axis=1)

        result.q_values = q_values
        return result

    return fit, flags


def unit_state_ratio(obs, checkpoint, episode, ratio, normaliser, config):
    return lambda obs, checkpoint, step: np.ones(len(obs))


CONFIG = OPEConfig(resamples=50, fqe=FQEConfig(gamma=GAMMA, steps=1, min_steps=0))


# ---- the horizon option --------------------------------------------------------------------


def test_horizon_as_the_task_gives_the_exact_h_step_value(monkeypatch):
    """With the exact Q, every estimator gives the 3-step value 1 + γ + γ² exactly once the cut
    is terminal; left as a time limit, the model-based ones give the endless value 1/(1 − γ)
    (completing each session with γ·V̂(s′)), which is right for a continuing task."""
    horizon, data = 3, chain(40, 3)
    h_step = 1 + GAMMA + GAMMA**2
    monkeypatch.setattr(evaluate_module, "fit_state_ratio", unit_state_ratio)
    fit, flags = exact_fqe(horizon)
    monkeypatch.setattr(evaluate_module, "fit_fqe", fit)
    task = CONFIG.model_copy(update={"time_limit_is_terminal": True})
    result = evaluate_target(Policy([1 / 3] * 3), data, np.ones(len(data), bool), task)
    for name in ("dm", "is", "wis", "pdis", "dr", "wdr", "dr_tuned", "mdr"):
        assert result.estimates[name]["value"] == pytest.approx(h_step, abs=1e-9), name
    assert all(truncated == 0 and terminated > 0 for terminated, truncated in flags)
    assert result.diagnostics["cut_off_fraction"] == 0.0
    fit, flags = exact_fqe(horizon)
    monkeypatch.setattr(evaluate_module, "fit_fqe", fit)
    limit = evaluate_target(Policy([1 / 3] * 3), data, np.ones(len(data), bool), CONFIG)
    for name in ("dm", "dr", "wdr", "mdr"):
        assert limit.estimates[name]["value"] == pytest.approx(1 / (1 - GAMMA), abs=1e-9), name
    assert limit.estimates["is"]["value"] == pytest.approx(h_step, abs=1e-9)
    assert limit.diagnostics["cut_off_fraction"] == 1.0


def test_single_step_logs_get_a_switch_dr_record_and_multi_step_logs_none(monkeypatch):
    """Bandit logs (one step per session) are also valued by Switch-DR, with its interval,
    reliability and chosen threshold; sessions of several steps are not."""
    monkeypatch.setattr(evaluate_module, "fit_state_ratio", unit_state_ratio)
    fit, _ = exact_fqe(1)
    monkeypatch.setattr(evaluate_module, "fit_fqe", fit)
    task = CONFIG.model_copy(update={"time_limit_is_terminal": True})
    data = chain(60, 1, noise=0.5)
    result = evaluate_target(Policy([0.6, 0.3, 0.1]), data, np.ones(len(data), bool), task)
    record = result.estimates["switch_dr"]
    assert record["ci_low"] <= record["value"] <= record["ci_high"]
    assert record["n"] == 60 and "reliable" in record
    assert "switch_dr_tau" in result.diagnostics
    assert len(result.per_episode["switch_dr"]) == 60
    several = evaluate_target(Policy([1 / 3] * 3), chain(20, 3), np.ones(60, bool), task)
    assert "switch_dr" not in several.estimates


def test_model_based_record_sits_beside_the_others_when_enabled(monkeypatch):
    """``[ope.model_based].enabled``: a 'model_based' record with its ensemble interval, its
    disagreement as the reliability diagnostic and one value per evaluation episode; on the
    chain (reward 1 at each of 3 steps) it finds the 3-step value 1 + γ + γ²."""
    monkeypatch.setattr(evaluate_module, "fit_state_ratio", unit_state_ratio)
    fit, _ = exact_fqe(3)
    monkeypatch.setattr(evaluate_module, "fit_fqe", fit)
    mb = {"enabled": True, "members": 2, "hidden_sizes": [32], "steps": 1500, "rollouts": 2}
    task = CONFIG.model_copy(
        update={"time_limit_is_terminal": True, "model_based": ModelBasedConfig(**mb)}
    )
    data = chain(40, 3)
    result = evaluate_target(Policy([1 / 3] * 3), data, np.ones(len(data), bool), task)
    record = result.estimates["model_based"]
    assert record["value"] == pytest.approx(1 + GAMMA + GAMMA**2, abs=0.15)
    assert record["ci_low"] <= record["value"] <= record["ci_high"]
    assert record["model_horizon"] == 3 and record["n"] == 40
    assert record["reliable"] == (record["model_disagreement"] <= 0.5)
    assert len(result.per_episode["model_based"]) == 40
    assert (
        "model_based"
        not in evaluate_target(
            Policy([1 / 3] * 3), data, np.ones(len(data), bool), CONFIG
        ).estimates
    )


def test_only_an_episodes_final_cut_becomes_terminal():
    data = chain(2, 3)
    gap = data.truncated.copy()
    gap[1] = True  # a truncation inside episode 0 (the step before a gap in the log)
    marked = ends_at_cut_off(
        Transitions(**{**data.__dict__, "truncated": gap, "has_next_obs": data.has_next_obs})
    )
    assert marked.terminated.tolist() == [False, False, True, False, False, True]
    assert marked.truncated.tolist() == [False, True, False, False, False, False]


# ---- reliable = false, and why -------------------------------------------------------------


HEALTHY = {
    "episodes": 1000,
    "ess": 900.0,
    "ess_fraction": 0.9,
    "max_weight_share": 0.01,
    "support_violation": 0.0,
    "cut_off_fraction": 0.0,
    "fqe_validation_td_error": 0.1,
    "fqe_validation_target_var": 1.0,
}


def test_each_estimator_answers_for_the_diagnostics_it_depends_on():
    for name in ("dr", "wdr", "dr_tuned", "mdr"):
        assert reliability(name, HEALTHY) == (True, None), name
    assert reliability("dm", HEALTHY) == (False, DM_INTERVAL_REASON)
    assert reliability("is", HEALTHY) == (False, IS_INTERVAL_REASON)
    for name in ("wis", "pdis", "wpdis"):
        assert reliability(name, HEALTHY) == (False, WEIGHTED_INTERVAL_REASON), name
    tiny = dict(HEALTHY, ess=50.0, ess_fraction=0.05)
    for name in ("dr", "wdr", "dr_tuned"):
        ok, why = reliability(name, tiny)
        assert not ok and why == "effective sample size 50.0 is below 10% of 1000 episodes"
    assert reliability("wis", tiny)[1] == (
        f"{WEIGHTED_INTERVAL_REASON}; effective sample size 50.0 is below 10% of 1000 episodes"
    )
    assert reliability("mdr", tiny) == (True, None), "MDR carries no path weights"
    cut = dict(HEALTHY, cut_off_fraction=0.3)
    assert reliability("wis", cut)[1].endswith("30.0% of episodes were cut off before they ended")
    assert reliability("dr", cut) == (True, None), "DR completes cut-off sessions"
    unsupported = dict(HEALTHY, support_violation=0.2)
    assert not reliability("mdr", unsupported)[0] and reliability("dm", unsupported)[1] == (
        DM_INTERVAL_REASON
    )
    bad_fit = dict(HEALTHY, fqe_validation_td_error=2.0)
    assert "FQE" not in reliability("wis", bad_fit)[1]
    assert "FQE's validation TD error (2)" in reliability("dr", bad_fit)[1]
    loose = TrustConfig(min_ess_fraction=0.01)
    assert reliability("dr", tiny, loose) == (True, None)


def test_a_near_greedy_target_with_tiny_ess_is_marked_unreliable_in_its_records(monkeypatch):
    """A deterministic target over 3 uniform actions and 6 steps: a session keeps weight
    3⁶ = 729 only if every logged action matches (1 in 729), so the trajectory ESS is a few of
    2,000 episodes. The IS family and DR say so in the records the gate reads; MDR does not."""
    data = chain(2000, 6, seed=3, noise=0.5)
    fit, _ = exact_fqe(6)
    monkeypatch.setattr(evaluate_module, "fit_fqe", fit)
    monkeypatch.setattr(evaluate_module, "fit_state_ratio", unit_state_ratio)
    config = CONFIG.model_copy(update={"time_limit_is_terminal": True})
    result = evaluate_target(Policy([1.0, 0.0, 0.0]), data, np.ones(len(data), bool), config)
    assert result.diagnostics["ess_fraction"] < 0.01
    records = {
        r.method.split("+")[0]: r.to_json() for r in metric_records("greedy", "fp", result, 0.95)
    }
    for name in ("wis", "pdis", "dr", "wdr"):
        assert records[name]["reliable"] is False
        assert "effective sample size" in records[name]["reason"], name
    assert records["is"]["reliable"] is False and "effective sample size" in records["is"]["reason"]
    assert records["mdr"]["reliable"] is True and records["mdr"]["reason"] is None
    assert records["dm"]["reliable"] is False and records["dm"]["reason"] == DM_INTERVAL_REASON
    assert any("effective sample size" in w for w in result.warnings)


# ---- tuned DR's interval is its own ----------------------------------------------------------


def test_tuned_dr_interval_is_its_own_widened_by_the_clipping_bias():
    """Issue 16's case: clipped at 1 the point equals DM, 2.131, with its own narrow interval
    [2.124, 2.138], while unclipped DR says 2.341: the estimated bias is 0.21, so the interval
    is 2.131 ± (0.007 + 0.21), centred on the point."""
    own = Interval(2.124, 2.138, 0.95, "bootstrap_normal")
    ci = tuned_dr_interval(2.131, own, dr_value=2.341)
    assert (ci.low, ci.high) == pytest.approx((2.124 - 0.21, 2.138 + 0.21))
    assert (ci.low + ci.high) / 2 == pytest.approx(2.131)
    assert tuned_dr_interval(2.131, own, dr_value=2.131) == own, "no clipping, no widening"


def test_clipped_at_one_tuned_dr_point_lies_at_the_centre_of_its_interval(monkeypatch):
    """A greedy target with noisy rewards and a value model that is exactly right: clipping at
    1 loses nothing, so tuned DR clips there; its record's interval is centred on its point."""
    data = chain(600, 6, seed=4, noise=2.0)
    fit, _ = exact_fqe(6)
    monkeypatch.setattr(evaluate_module, "fit_fqe", fit)
    monkeypatch.setattr(evaluate_module, "fit_state_ratio", unit_state_ratio)
    config = CONFIG.model_copy(update={"time_limit_is_terminal": True})
    result = evaluate_target(Policy([1.0, 0.0, 0.0]), data, np.ones(len(data), bool), config)
    assert result.diagnostics["dr_tuned_clip"] == 1.0
    tuned, dr = result.estimates["dr_tuned"], result.estimates["dr"]
    assert tuned["ci_low"] < tuned["value"] < tuned["ci_high"]
    assert (tuned["ci_low"] + tuned["ci_high"]) / 2 == pytest.approx(tuned["value"])
    half = 1.959963984540054 * tuned["bootstrap_se"] + abs(tuned["value"] - dr["value"])
    assert tuned["ci_high"] - tuned["value"] == pytest.approx(half)


# ---- targets in parallel ---------------------------------------------------------------------


def test_targets_evaluated_in_worker_processes_give_the_same_estimates():
    """[ope].workers only changes where each target runs: every number is the same."""
    from pipeline.stages.ope import evaluate_targets

    data = chain(120, 4, seed=5, noise=1.0)
    targets = {"uniform": (Policy([1 / 3] * 3), "a"), "greedy": (Policy([0.8, 0.1, 0.1]), "b")}
    tiny = OPEConfig(
        resamples=20,
        fqe=FQEConfig(gamma=GAMMA, hidden_sizes=[8], steps=30, min_steps=0, eval_every=10),
        state_ratio=StateRatioConfig(hidden_sizes=[8], steps=30, min_stage_steps=10),
    )
    rows = np.ones(len(data), bool)
    alone = list(evaluate_targets(targets, data, rows, tiny.model_copy(update={"workers": 1})))
    pooled = list(evaluate_targets(targets, data, rows, tiny.model_copy(update={"workers": 2})))
    for a, b in zip(alone, pooled, strict=True):
        assert a.estimates == b.estimates
        assert all(np.array_equal(a.per_episode[k], b.per_episode[k]) for k in a.per_episode)


# ---- DM's interval is not a confidence interval ----------------------------------------------


def test_dm_with_a_wrong_fixed_model_misses_the_truth_and_its_record_says_so(monkeypatch):
    """The chain's 3-step value is 1 + γ + γ² = 2.71; a value model that is 10% too high gives
    DM a tight bootstrap interval that misses it (the bootstrap holds the model fixed). The
    record carries ``reliable = false`` with the reason, and a gate check on DM cannot decide;
    DR, unbiased whatever the model, still covers the truth."""
    from evals.gates.decide import Measurement, UnitValues, decide
    from evals.gates.policy import GateCheck, GatePolicy

    horizon, data = 3, chain(400, 3, seed=6, noise=1.0)
    truth = 1 + GAMMA + GAMMA**2
    fit, _ = exact_fqe(horizon)

    def wrong(policy, train, validation, config):
        result = fit(policy, train, validation, config)
        exact = result.q_values
        result.q_values = lambda obs: 1.1 * exact(obs)
        return result

    monkeypatch.setattr(evaluate_module, "fit_fqe", wrong)
    monkeypatch.setattr(evaluate_module, "fit_state_ratio", unit_state_ratio)
    config = CONFIG.model_copy(update={"time_limit_is_terminal": True, "resamples": 400})
    result = evaluate_target(Policy([1 / 3] * 3), data, np.ones(len(data), bool), config)
    dm, dr = result.estimates["dm"], result.estimates["dr"]
    assert dm["value"] == pytest.approx(1.1 * truth)
    assert not dm["ci_low"] <= truth <= dm["ci_high"]
    assert dr["ci_low"] <= truth <= dr["ci_high"]
    records = {r.method.split("+")[0]: r for r in metric_records("t", "fp", result, 0.95)}
    assert records["dm"].reliable is False and records["dm"].reason == DM_INTERVAL_REASON
    assert records["dr"].reliable is True

    keys = np.array([f"ep-{e:04d}" for e in range(400)])
    table = {
        (name, "policy_value"): Measurement(
            records["dm"], UnitValues(keys, result.per_episode["dm"] + shift)
        )
        for name, shift in (("cand", 0.1), ("base", 0.0))
    }
    check = GateCheck(name="dm", metric="policy_value", estimator="dm", role="guardrail")
    decision = decide(
        GatePolicy(checks=[check], resamples=200),
        lambda t, c: table.get((t, c.metric)),
        "cand",
        "base",
    )
    assert decision.verdict == "inconclusive" and "not reliable" in decision.reasons[0]


# ---- a lower bound that holds at any ESS -----------------------------------------------------


def test_is_lower_bound_holds_at_tiny_ess_where_the_bootstrap_interval_does_not():
    """A deterministic target over 3 uniform actions and 5 steps keeps weight 3⁵ = 243 in 1 of
    243 sessions: about 1.2 of 300. Rewards are −1 or 0 (a cost), so J = −0.5·Σγ^t < 0, and a
    draw with no matching session has IS = 0 with a zero-width bootstrap interval above the
    truth (about e^−1.2 ≈ 30% of draws). The bound on w·(G − G_lo) with G_lo = −Σγ^t
    stays at or below J in at least 95% of draws."""
    horizon, n, draws = 5, 300, 400
    discounts = GAMMA ** np.arange(horizon)
    g_lo, truth = -discounts.sum(), -0.5 * discounts.sum()
    rng = np.random.default_rng(11)
    bound_misses = interval_misses = 0
    for _ in range(draws):
        matched = (rng.integers(N_ACTIONS, size=(n, horizon)) == 0).all(axis=1)
        weights = np.where(matched, float(N_ACTIONS**horizon), 0.0)
        returns = -(rng.random((n, horizon)) < 0.5).astype(float) @ discounts
        choose = rng.random(n) < 0.2
        bound = truncated_is_lower_bound(weights, returns, g_lo, 0.95, choose)
        assert g_lo <= bound
        bound_misses += bound > truth
        x = weights * returns
        interval_misses += x.mean() - 1.96 * x.std(ddof=1) / np.sqrt(n) > truth
    assert bound_misses / draws <= 0.05
    assert interval_misses / draws >= 0.2


def test_is_lower_bound_is_close_on_policy_and_refuses_a_false_stated_bound():
    """On-policy (every weight 1) over 2,000 sessions the bound sits a little below the mean
    return; a stated G_lo above some return is refused, and too few sessions on either side of
    the split give the trivial bound G_lo."""
    rng = np.random.default_rng(5)
    returns = rng.uniform(-1.0, 1.0, 2000)  # J = 0
    choose = rng.random(2000) < 0.2
    bound = truncated_is_lower_bound(np.ones(2000), returns, -1.0, 0.95, choose)
    assert -0.15 < bound < returns[~choose].mean()
    with pytest.raises(ReturnBoundError, match="below the stated lower bound -0.5"):
        truncated_is_lower_bound(np.ones(2000), returns, -0.5, 0.95, choose)
    one = np.zeros(2000, bool)
    one[0] = True
    assert truncated_is_lower_bound(np.ones(2000), returns, -1.0, 0.95, one) == -1.0


def test_the_is_record_carries_the_lower_bound_when_returns_are_bounded(monkeypatch):
    """The tiny-ESS target of the chain (rewards 1 per step, so G ≥ 0 is a true bound and
    J = Σ_{t<6} γ^t): the IS record is unreliable, yet carries a lower bound below J at 95%;
    without a stated bound the record has none, and a false one is a config error."""
    data = chain(2000, 6, seed=3)
    fit, _ = exact_fqe(6)
    monkeypatch.setattr(evaluate_module, "fit_fqe", fit)
    monkeypatch.setattr(evaluate_module, "fit_state_ratio", unit_state_ratio)
    config = CONFIG.model_copy(update={"time_limit_is_terminal": True, "return_lower_bound": 0.0})
    target, rows = Policy([1.0, 0.0, 0.0]), np.ones(len(data), bool)
    result = evaluate_target(target, data, rows, config)
    records = {
        r.method.split("+")[0]: r.to_json() for r in metric_records("greedy", "fp", result, 0.95)
    }
    truth = (1 - GAMMA**6) / (1 - GAMMA)
    assert records["is"]["reliable"] is False
    assert 0.0 <= records["is"]["lower_bound"] <= truth
    assert records["is"]["lower_bound_confidence"] == 0.95
    assert records["is"]["lower_bound_method"] == "is+truncated_empirical_bernstein"
    assert all("lower_bound" not in r for m, r in records.items() if m != "is")
    plain = evaluate_target(target, data, rows, CONFIG.model_copy(update={"workers": 1}))
    assert "lower_bound" not in plain.estimates["is"]
    too_high = config.model_copy(update={"return_lower_bound": 5.0})
    with pytest.raises(ConfigError, match=r"\[ope\].return_lower_bound = 5.0: an episode's"):
        list(stated_bounds_checked(iter_evaluations(target, data, rows, too_high), too_high))


def iter_evaluations(target, data, rows, config):
    yield evaluate_target(target, data, rows, config)
