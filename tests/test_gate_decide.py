"""The gate's decision on metric records: ship, block or inconclusive, and why."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from evals.gates.decide import (
    CheckResult,
    Comparison,
    Measurement,
    UnitValues,
    _holm_success,
    decide,
)
from evals.gates.policy import GateCheck, GatePolicy
from evals.records import MetricRecord

N = 400


def units(values, keys=None, **slices) -> UnitValues:
    values = np.asarray(values, dtype=np.float64)
    keys = np.array([f"u{i}" for i in range(len(values))] if keys is None else keys)
    return UnitValues(keys, values, {k: np.asarray(v) for k, v in slices.items()})


def measurement(name, values, *, higher=True, keys=None, reliable=True, **slices) -> Measurement:
    u = units(values, keys, **slices)
    record = MetricRecord(
        name=name,
        value=float(u.values.mean()),
        method="mdr+bootstrap_normal",
        n=len(u.values),
        higher_is_better=higher,
        reliable=reliable,
        reason=None if reliable else "effective sample size 3.0 is below 10% of 400",
    )
    return Measurement(record, u)


def shares_record(shares: list[float]) -> MetricRecord:
    """An action-distribution record: silent/show shares."""
    return MetricRecord(
        name="action_distribution",
        value=0.0,
        method="mean_action_probs",
        n=100,
        distribution=shares,
        categories=["silent", "show"],
    )


def lookup_from(table: dict[tuple[str, str], Measurement]):
    return lambda target, check: table.get((target, check.metric))


def policy(*checks: GateCheck, **kw) -> GatePolicy:
    return GatePolicy(checks=list(checks), resamples=999, **kw)


REWARD = GateCheck(name="reward", metric="reward", role="success", area="Reward")
LATENCY = GateCheck(
    name="latency",
    metric="latency_p95_ms",
    role="guardrail",
    area="Systems",
    higher_is_better=False,
    margin=0.10,
    margin_kind="relative",
)
CLARIFY = GateCheck(
    name="clarification",
    metric="clarification_rate",
    role="guardrail",
    area="Behaviour",
    higher_is_better=False,
    margin=0.02,
)


def seed_case(latency_factor: float, clarify_candidate: float) -> dict:
    """Baseline and candidate measured on the same 400 sessions: the candidate's reward is 2%
    higher on every session, its p95 latency ``latency_factor`` times, its clarification rate
    ``clarify_candidate`` (baseline 5%)."""
    rng = np.random.default_rng(0)
    reward = rng.normal(1.0, 0.3, N)
    latency = rng.lognormal(np.log(800.0), 0.2, N)
    asks = rng.random(N)  # a session asks for clarification when asks < its rate
    clar_b = (asks < 0.05).astype(float)
    clar_c = (asks < clarify_candidate).astype(float)
    noise = rng.normal(0.0, 0.002, N)
    return {
        ("cand", "reward"): measurement("reward", reward * 1.02 + noise),
        ("base", "reward"): measurement("reward", reward),
        ("cand", "latency_p95_ms"): measurement(
            "latency_p95_ms", latency * latency_factor, higher=False
        ),
        ("base", "latency_p95_ms"): measurement("latency_p95_ms", latency, higher=False),
        ("cand", "clarification_rate"): measurement("clarification_rate", clar_c, higher=False),
        ("base", "clarification_rate"): measurement("clarification_rate", clar_b, higher=False),
    }


def test_the_seed_case_is_blocked_for_latency_and_clarifications_despite_more_reward():
    """Monograph §18.5: reward +2%, p95 latency +30%, clarification rate ×3 → block, and the
    record names both regressions."""
    decision = decide(
        policy(REWARD, LATENCY, CLARIFY), lookup_from(seed_case(1.3, 0.15)), "cand", "base"
    )
    assert decision.verdict == "block" and decision.exit_code == 1
    by_name = {c.name: c for c in decision.checks}
    assert by_name["reward"].outcome == "pass"
    assert by_name["latency"].outcome == "fail" and by_name["clarification"].outcome == "fail"
    assert by_name["latency"].comparison.delta == pytest.approx(0.3 * 800 * 1.02, rel=0.1)
    assert by_name["latency"].margin == pytest.approx(0.1 * by_name["latency"].baseline_value)
    joined = " ".join(decision.reasons)
    assert "latency_p95_ms" in joined and "clarification_rate" in joined
    assert "regression" in by_name["latency"].sentence
    assert by_name["latency"].comparison.paired


def test_the_same_gain_without_the_regressions_ships():
    decision = decide(
        policy(REWARD, LATENCY, CLARIFY), lookup_from(seed_case(1.0, 0.05)), "cand", "base"
    )
    assert decision.verdict == "ship" and decision.exit_code == 0, decision.reasons
    assert all(c.outcome == "pass" for c in decision.checks)


def test_a_missing_required_metric_is_inconclusive_and_an_optional_one_is_skipped():
    table = seed_case(1.0, 0.05)
    del table[("cand", "clarification_rate")]
    decision = decide(policy(REWARD, LATENCY, CLARIFY), lookup_from(table), "cand", "base")
    assert decision.verdict == "inconclusive" and decision.exit_code == 2
    assert any("clarification_rate: no record for the candidate" in r for r in decision.reasons)
    optional = CLARIFY.model_copy(update={"required": False})
    decision = decide(policy(REWARD, LATENCY, optional), lookup_from(table), "cand", "base")
    assert decision.verdict == "ship"
    assert {c.name: c.outcome for c in decision.checks}["clarification"] == "skipped"


def test_an_unreliable_record_or_too_few_units_cannot_decide():
    table = seed_case(1.0, 0.05)
    base = table[("base", "reward")]
    unreliable = base.record.model_copy(update={"reliable": False})
    table[("base", "reward")] = Measurement(unreliable, base.units)
    decision = decide(policy(REWARD), lookup_from(table), "cand", "base")
    assert decision.verdict == "inconclusive"
    assert "not reliable" in decision.checks[0].sentence

    few = GateCheck(name="reward", metric="reward", role="success", min_units=N + 1)
    decision = decide(policy(few), lookup_from(seed_case(1.0, 0.05)), "cand", "base")
    assert decision.verdict == "inconclusive"
    assert f"{N} units, fewer than the {N + 1}" in decision.checks[0].sentence


def test_an_undecided_guardrail_is_inconclusive_and_says_how_many_units_would_decide():
    """Δ̂ sits just past the margin with a wide interval: neither non-inferior nor shown worse."""
    rng = np.random.default_rng(1)
    base = rng.normal(0.0, 1.0, 60)
    cand = base + rng.normal(-0.12, 1.0, 60)
    check = GateCheck(name="g", metric="m", role="guardrail", margin=0.1)
    table = {("c", "m"): measurement("m", cand), ("b", "m"): measurement("m", base)}
    decision = decide(policy(check), lookup_from(table), "c", "b")
    result = decision.checks[0]
    assert decision.verdict == "inconclusive" and result.outcome == "inconclusive"
    c = result.comparison
    assert c.ci_low < -0.1 < c.ci_high
    sd = np.std(cand - base, ddof=1)
    z = 1.6448536269514722
    assert c.units_needed == int((z * sd / (c.delta + 0.1)) ** 2) + 1
    assert f"about {c.units_needed} units per side" in result.sentence


def test_paired_when_both_sides_hold_the_same_units_in_any_order_unpaired_otherwise():
    rng = np.random.default_rng(2)
    base = rng.normal(0.0, 1.0, 200)
    cand = base + 0.05 + rng.normal(0.0, 0.05, 200)
    keys = [f"ep{i}" for i in range(200)]
    check = GateCheck(name="g", metric="m", role="guardrail", margin=0.05)
    order = rng.permutation(200)
    same = {
        ("c", "m"): measurement("m", cand, keys=keys),
        ("b", "m"): measurement("m", base[order], keys=np.array(keys)[order]),
    }
    paired = decide(policy(check), lookup_from(same), "c", "b").checks[0].comparison
    assert paired.paired and paired.delta == pytest.approx(cand.mean() - base.mean())
    other = {
        ("c", "m"): measurement("m", cand, keys=keys),
        ("b", "m"): measurement("m", base, keys=[f"other{i}" for i in range(200)]),
    }
    unpaired = decide(policy(check), lookup_from(other), "c", "b").checks[0]
    assert not unpaired.comparison.paired
    assert paired.ci_high - paired.ci_low < 0.2 * (
        unpaired.comparison.ci_high - unpaired.comparison.ci_low
    )
    assert paired.outcome == "pass" and unpaired.outcome == "inconclusive"


def test_a_regression_hidden_in_one_slice_blocks_when_slices_are_checked():
    """Overall the candidate is non-inferior; on the 'rust' sessions it is 0.5 worse."""
    rng = np.random.default_rng(3)
    lang = np.array(["python"] * 300 + ["rust"] * 100)
    base = rng.normal(1.0, 0.2, 400)
    cand = base + rng.normal(0.02, 0.05, 400) - 0.5 * (lang == "rust") + 0.2 * (lang == "python")
    table = {
        ("c", "m"): measurement("m", cand, language=lang),
        ("b", "m"): measurement("m", base, language=lang),
    }
    plain = GateCheck(name="g", metric="m", role="guardrail", margin=0.1)
    assert decide(policy(plain), lookup_from(table), "c", "b").verdict == "ship"
    sliced = plain.model_copy(update={"slices": ["language"], "area": "Slices"})
    decision = decide(policy(sliced), lookup_from(table), "c", "b")
    assert decision.verdict == "block"
    outcomes = {(s.key, s.value): s.outcome for s in decision.checks[0].slices}
    assert outcomes == {("language", "python"): "pass", ("language", "rust"): "fail"}
    assert "[language=rust]" in decision.reasons[0] and "holm-adjusted" in decision.reasons[0]


def test_small_slices_are_skipped_not_decided():
    lang = np.array(["python"] * 390 + ["cobol"] * 10)
    rng = np.random.default_rng(4)
    base = rng.normal(1.0, 0.2, 400)
    table = {
        ("c", "m"): measurement("m", base + 0.01, language=lang),
        ("b", "m"): measurement("m", base, language=lang),
    }
    check = GateCheck(name="g", metric="m", role="guardrail", margin=0.1, slices=["language"])
    decision = decide(policy(check), lookup_from(table), "c", "b")
    cobol = next(s for s in decision.checks[0].slices if s.value == "cobol")
    assert cobol.outcome == "skipped" and "10 units, fewer than 30" in cobol.sentence
    assert decision.verdict == "ship"


def _tested(name: str, p: float) -> CheckResult:
    comparison = Comparison("pass", 0.1, 0.0, 0.2, 0.0, p, 0.9, 100, 100, True, "t", None)
    return CheckResult(
        name, "success", "Reward", "m", None, "fail", "pass", "s", 0.05, comparison=comparison
    )


def test_success_checks_are_holm_corrected_together():
    """Raw p 0.03 and 0.04 both pass alone at α = 0.05; Holm makes them 0.06 and 0.06."""
    results = [_tested("a", 0.03), _tested("b", 0.04)]
    assert _holm_success(policy(REWARD), results) == "inconclusive"
    assert [r.p_adjusted for r in results] == pytest.approx([0.06, 0.06])
    assert all(r.outcome == "inconclusive" for r in results)
    results = [_tested("a", 0.01), _tested("b", 0.04)]
    assert _holm_success(policy(REWARD), results) == "pass"
    assert [r.outcome for r in results] == ["pass", "pass"]  # 0.02 and 0.04


def test_no_improvement_at_all_blocks():
    rng = np.random.default_rng(5)
    base = rng.normal(1.0, 0.2, 300)
    table = {("c", "m"): measurement("m", base - 0.2), ("b", "m"): measurement("m", base)}
    check = GateCheck(name="s", metric="m", role="success")
    decision = decide(policy(check), lookup_from(table), "c", "b")
    assert decision.verdict == "block" and "no improvement" in decision.reasons[0]


def test_a_floor_judges_the_candidate_alone():
    rng = np.random.default_rng(6)
    table = {("c", "pass_rate"): measurement("pass_rate", (rng.random(400) < 0.8).astype(float))}
    above = GateCheck(name="f", metric="pass_rate", role="floor", floor=0.7, area="Quality")
    below = above.model_copy(update={"floor": 0.9})
    assert decide(policy(above), lookup_from(table), "c", "b").verdict == "ship"
    decision = decide(policy(below), lookup_from(table), "c", "b")
    assert decision.verdict == "block" and "below the floor" in decision.reasons[0]


def test_drift_of_an_action_distribution_by_psi():
    """Baseline shows a suggestion 50% of the time, the candidate 90%: PSI = 0.4·ln 9 ≈ 0.879."""
    table = {
        ("c", "action_distribution"): Measurement(shares_record([0.1, 0.9])),
        ("b", "action_distribution"): Measurement(shares_record([0.5, 0.5])),
    }
    check = GateCheck(name="d", metric="action_distribution", role="drift", area="Behaviour")
    decision = decide(policy(check), lookup_from(table), "c", "b")
    assert decision.verdict == "block"
    assert decision.checks[0].candidate_value == pytest.approx(0.4 * np.log(9), rel=1e-4)
    assert "most moved: silent 50.0% → 10.0%" in decision.reasons[0]
    warn = check.model_copy(update={"fail_at": 1.0})
    decision = decide(policy(warn), lookup_from(table), "c", "b")
    assert decision.verdict == "ship" and "drifted" in decision.warnings[0]


def test_drift_hidden_in_one_slice_fails_the_drift_check_with_slices():
    """Overall the shares hardly move; on rust sessions the candidate shows 90% instead of 50%."""

    def side(overall, rust, go):
        return Measurement(
            shares_record(overall),
            sliced={"language": {"rust": shares_record(rust), "go": shares_record(go)}},
        )

    base = side([0.5, 0.5], [0.5, 0.5], [0.4, 0.6])
    cand = side([0.46, 0.54], [0.1, 0.9], [0.4, 0.6])
    table = {("c", "action_distribution"): cand, ("b", "action_distribution"): base}
    check = GateCheck(name="d", metric="action_distribution", role="drift", area="Behaviour")
    assert decide(policy(check), lookup_from(table), "c", "b").verdict == "ship"
    sliced = check.model_copy(update={"slices": ["language"]})
    decision = decide(policy(sliced), lookup_from(table), "c", "b")
    assert decision.verdict == "block"
    outcomes = {(s.key, s.value): s.outcome for s in decision.checks[0].slices}
    assert outcomes == {("language", "go"): "pass", ("language", "rust"): "fail"}
    assert "[language=rust] drifted" in decision.reasons[0]


def one_outlier(gain: float):
    """A guardrail (margin 0.1) and 400 paired sessions: the candidate better by ``gain`` (sd
    0.05 around it), plus one session 60 better still. Returns (check, table, base, cand)."""
    rng = np.random.default_rng(7)
    base = rng.normal(1.0, 0.2, N)
    cand = base + rng.normal(gain, 0.05, N)
    cand[0] += 60.0
    check = GateCheck(name="g", metric="m", role="guardrail", margin=0.1)
    table = {("c", "m"): measurement("m", cand), ("b", "m"): measurement("m", base)}
    return check, table, base, cand


def test_a_pass_resting_on_one_unit_is_inconclusive_and_a_fail_stays_a_fail():
    """400 sessions where the candidate is a little better (+0.05), plus one session whose
    difference is +60: without the guard Δ's lower bound clears the −0.1 margin, but that
    session carries nearly all of the variance. Catoni's bound, whose width rests on that
    variance (about 3²/400 per unit) and not on the central limit theorem, does not clear it:
    inconclusive, and the sentence says which bounds decided. With the veto instead
    (heavy_tail_bound = "none") it is held back too. A clear regression with an outlier blocks."""
    check, table, base, _ = one_outlier(0.05)
    rng = np.random.default_rng(8)
    loose = policy(check, max_tail_ratio=1e9)
    assert decide(loose, lookup_from(table), "c", "b").verdict == "ship"
    decision = decide(policy(check), lookup_from(table), "c", "b")
    result = decision.checks[0]
    assert decision.verdict == "inconclusive" and result.comparison.heavy_tailed
    assert result.comparison.robust_bound and result.comparison.method.endswith("+catoni")
    assert result.comparison.largest_unit_share > 0.95
    assert "one unit carries" in result.sentence and "Catoni" in result.sentence
    veto = decide(policy(check, heavy_tail_bound="none"), lookup_from(table), "c", "b")
    assert veto.verdict == "inconclusive" and not veto.checks[0].comparison.robust_bound
    assert "no robust bound applies" in veto.checks[0].sentence
    worse = base - 1.0 + rng.normal(0.0, 0.05, N)
    worse[0] += 10.0
    table[("c", "m")] = measurement("m", worse)
    bad = decide(policy(check), lookup_from(table), "c", "b")
    assert bad.verdict == "block" and bad.checks[0].comparison.heavy_tailed
    assert "Catoni" not in bad.checks[0].sentence  # a fail is the bootstrap-t upper bound's


def test_a_clear_improvement_with_one_extreme_unit_ships_on_the_robust_bound():
    """The same outlier on a candidate that is better by 0.6: Catoni's lower bound, about
    θ̂ − √(2·s²·ln 20/(n − 2 ln 20)) ≈ 0.6 − 0.37, clears the −0.1 margin, so the check passes
    where the old veto held every heavy-tailed pass back."""
    check, table, base, cand = one_outlier(0.6)
    decision = decide(policy(check), lookup_from(table), "c", "b")
    comparison = decision.checks[0].comparison
    assert decision.verdict == "ship" and comparison.heavy_tailed and comparison.robust_bound
    d = cand - base
    from evals.gates.stats import catoni_lower_bound

    assert comparison.ci_low <= catoni_lower_bound(d, 0.05) + 1e-12
    assert comparison.ci_low > -0.1
    veto = decide(policy(check, heavy_tail_bound="none"), lookup_from(table), "c", "b")
    assert veto.verdict == "inconclusive"


def test_the_guard_spares_small_normal_samples_and_large_samples_of_rare_events():
    rng = np.random.default_rng(8)
    check = GateCheck(name="g", metric="m", role="guardrail", margin=0.1, min_units=10)
    base = rng.normal(1.0, 0.3, 30)
    small = {("c", "m"): measurement("m", base + 0.2), ("b", "m"): measurement("m", base)}
    small[("c", "m")].units.values[:] += rng.normal(0.0, 0.05, 30)
    result = decide(policy(check), lookup_from(small), "c", "b").checks[0]
    assert result.outcome == "pass" and not result.comparison.heavy_tailed
    n = 20_000
    rare = GateCheck(name="r", metric="e", role="guardrail", margin=0.005, higher_is_better=False)
    table = {  # about 200 tool errors in each arm, on different sessions (unpaired)
        (side, "e"): measurement(
            "e",
            (rng.random(n) < 0.01).astype(float),
            higher=False,
            keys=[f"{side}{i}" for i in range(n)],
        )
        for side in ("c", "b")
    }
    result = decide(policy(rare), lookup_from(table), "c", "b").checks[0]
    assert result.comparison.largest_unit_share < 0.01 and result.outcome == "pass"
    assert not result.comparison.heavy_tailed


def test_the_policy_refuses_incoherent_checks_and_hashes_what_it_decided_under():
    with pytest.raises(ValidationError, match="two checks are named 'reward'"):
        policy(REWARD, REWARD)
    with pytest.raises(ValidationError, match="needs a floor value"):
        GateCheck(name="f", metric="m", role="floor")
    with pytest.raises(ValidationError, match="extra"):
        GateCheck(name="f", metric="m", role="guardrail", margn=0.1)
    assert policy(REWARD).digest() == policy(REWARD).digest() != policy(LATENCY).digest()


def test_the_decision_record_is_json_with_every_check():
    import json

    decision = decide(
        policy(REWARD, LATENCY, CLARIFY), lookup_from(seed_case(1.3, 0.15)), "cand", "base"
    )
    record = json.loads(json.dumps(decision.to_dict(), allow_nan=False))
    assert record["verdict"] == "block" and record["exit_code"] == 1
    assert [c["name"] for c in record["checks"]] == ["reward", "latency", "clarification"]
    assert record["policy_digest"] == policy(REWARD, LATENCY, CLARIFY).digest()


def test_no_sample_size_is_projected_when_the_normal_test_would_already_decide():
    """Δ̂ = 5 with ŝe = 1 on 34 pairs: the normal one-sided test would decide at n = 4, but the
    bootstrap-t statistics are skewed (T* up to 12), so the lower bound 5 − 11.4 is below 0 and
    the check stays inconclusive. Saying "about 4 units would decide it" with 34 in hand would
    be wrong, so no count is given."""
    from evals.gates.decide import compare
    from evals.gates.stats import DeltaEstimate, units_to_decide

    t_star = np.sort(np.linspace(-0.5, 12.0, 2000))
    estimate = DeltaEstimate(5.0, 1.0, np.sqrt(34.0), 34, 34, True, "bootstrap-t", t_star)
    assert units_to_decide(estimate, 0.0, 0.05) == 4
    comparison = compare(estimate, 1.0, 0.0, 0.05)
    assert comparison.outcome == "inconclusive"
    assert comparison.units_needed is None
