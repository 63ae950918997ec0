"""The default LM gate policy (pipeline/gates/lm.toml) on eval_lm-style records: it decides
on what real data has (pass rate, KL, length, reward-model score) and applies the hidden true
utility only where both sides have it (``when_present`` checks)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from evals.gates.decide import Measurement, UnitValues, decide, evaluate_check
from evals.gates.policy import GateCheck, GatePolicy
from evals.records import MetricRecord, write_records
from pipeline.stages.eval_lm import policy_records
from pipeline.stages.gate import DEFAULT_LM_POLICY, junit_xml, load_gate_policy, run_gate

N = 40  # held-out prompts, 20 of each task type (the policy's min_units and slice_min_units)
UNITS = np.arange(N)
ROWS = {
    "prompt_id": [f"p{i:02d}" for i in UNITS],
    "task_type": ["arithmetic" if i % 2 == 0 else "string_edit" for i in UNITS],
}


def real_metrics(pass_below: int, kl: float) -> dict[str, np.ndarray]:
    """Per-prompt values a real evaluation has: prompt i passes when i mod 10 < pass_below
    (pass rate pass_below/10, in both task types), KL ``kl`` ± 1 nat, ~11 tokens, RM ~0."""
    return {
        "pass_rate": (UNITS % 10 < pass_below).astype(float),
        "kl_to_reference": kl + (UNITS % 5 - 2) * 0.5 * (kl > 0),
        "completion_tokens": 10.0 + UNITS % 3 + (UNITS % 4 - 1.5) * 0.2 * (kl > 0),
        "reward_model_score": (UNITS % 7 - 3) * 0.1 + 0.05 * (kl > 0),
    }


def truth(shift: float) -> np.ndarray:
    """Hidden utility per prompt: the reference's 0.5 ± 0.2, moved by ``shift``."""
    return 0.5 + (UNITS % 5 - 2) * 0.1 + shift


def write_eval(out: Path, candidate: dict, baseline: dict) -> Path:
    """An eval_lm artifact (records and per-unit parquet) of 'dpo' against 'sft'."""
    out.mkdir(parents=True)
    records = policy_records(out, "sft", "fp-sft", baseline, ROWS, "test")
    records += policy_records(out, "dpo", "fp-dpo", candidate, ROWS, "test")
    write_records(out / "metrics.json", records)
    return out


def gate(tmp_path: Path, candidate: dict, baseline: dict) -> dict:
    records = write_eval(tmp_path / "eval", candidate, baseline)
    out = tmp_path / "gate"
    out.mkdir()
    run_gate([records], {"eval_lm": "fp-eval"}, ["dpo"], "sft", DEFAULT_LM_POLICY, out)
    return json.loads((out / "decisions" / "dpo.json").read_text())


def checks(decision: dict) -> dict[str, dict]:
    return {c["name"]: c for c in decision["checks"]}


def test_real_data_without_truth_ships_on_a_better_pass_rate(tmp_path):
    """Pass rate 0.3 → 0.8 on the same prompts (paired Δ = +0.5), KL 3 nats, length and RM
    unchanged, no true_utility anywhere: SHIP on the pass rate; both truth checks are not
    applicable, and every other check passes."""
    decision = gate(tmp_path, real_metrics(8, kl=3.0), real_metrics(3, kl=0.0))
    assert decision["verdict"] == "ship"
    by_name = checks(decision)
    assert by_name["pass rate improves"]["outcome"] == "pass"
    assert by_name["pass rate improves"]["comparison"]["delta"] == pytest.approx(0.5)
    for name in ("true utility improves", "true utility holds"):
        assert by_name[name]["outcome"] == "not_applicable"
        assert "not applicable" in by_name[name]["sentence"]
    assert {c["outcome"] for c in decision["checks"]} == {"pass", "not_applicable"}
    assert decision["reasons"] == [by_name["pass rate improves"]["sentence"]]
    assert 'skipped="2"' in junit_xml(decision)


def test_real_data_without_truth_blocks_a_pass_rate_drop(tmp_path):
    """Pass rate 0.3 → 0.1 (Δ = −0.2, far past the 5-point guardrail): BLOCK, not INCONCLUSIVE."""
    decision = gate(tmp_path, real_metrics(1, kl=3.0), real_metrics(3, kl=0.0))
    assert decision["verdict"] == "block"
    assert checks(decision)["pass rate holds"]["outcome"] == "fail"


def test_truth_on_both_sides_is_applied(tmp_path):
    """The same pass-rate gain with true_utility on both sides: a truth gain of +0.3 ships (the
    truth success check passes), a truth loss of −0.3 blocks on the truth guardrail."""
    better = {**real_metrics(8, kl=3.0), "true_utility": truth(+0.3)}
    reference = {**real_metrics(3, kl=0.0), "true_utility": truth(0.0)}
    decision = gate(tmp_path / "up", better, reference)
    assert decision["verdict"] == "ship"
    assert checks(decision)["true utility improves"]["outcome"] == "pass"
    assert checks(decision)["true utility improves"]["comparison"]["delta"] == pytest.approx(0.3)
    worse = {**better, "true_utility": truth(-0.3)}
    decision = gate(tmp_path / "down", worse, reference)
    assert decision["verdict"] == "block"
    assert checks(decision)["true utility holds"]["outcome"] == "fail"


@pytest.mark.parametrize("side", ["candidate", "baseline"])
def test_truth_on_one_side_only_leaves_the_decision_inconclusive(tmp_path, side):
    """true_utility recorded for one policy only: the two were not measured alike, so the
    truth checks are undecided and so is the decision, though the pass rate improved."""
    candidate, baseline = real_metrics(8, kl=3.0), real_metrics(3, kl=0.0)
    (candidate if side == "candidate" else baseline)["true_utility"] = truth(0.0)
    decision = gate(tmp_path, candidate, baseline)
    assert decision["verdict"] == "inconclusive"
    other = "baseline" if side == "candidate" else "candidate"
    for name in ("true utility improves", "true utility holds"):
        assert checks(decision)[name]["outcome"] == "inconclusive"
        assert f"no record for the {other}" in checks(decision)[name]["sentence"]
    assert checks(decision)["pass rate improves"]["outcome"] == "pass"


def test_the_shipped_policy_parses_with_its_truth_checks_when_present():
    policy = load_gate_policy(DEFAULT_LM_POLICY)
    present = {c.name for c in policy.checks if c.when_present}
    assert present == {"true utility improves", "true utility holds"}
    assert {c.metric for c in policy.checks if c.role == "success"} == {"pass_rate", "true_utility"}


def _measurement(values: np.ndarray) -> Measurement:
    keys = np.array([f"u{i}" for i in range(len(values))])
    record = MetricRecord(name="m", value=float(values.mean()), method="x", n=len(values))
    return Measurement(record, UnitValues(keys, values))


def test_when_present_floor_and_a_lone_not_applicable_success():
    """A when_present floor with no candidate record is not applicable (a floor reads the
    candidate only); a policy whose only success check is not applicable is inconclusive
    (nothing shows an improvement), and a required check without when_present is unchanged."""
    floor = GateCheck(name="f", metric="m", role="floor", floor=0.0, when_present=True)
    policy = GatePolicy(checks=[floor], resamples=200)
    result = evaluate_check(floor, None, _measurement(np.ones(30)), policy)
    assert result.outcome == "not_applicable" and not result.one_sided
    success = GateCheck(name="s", metric="m", role="success", when_present=True)
    decision = decide(GatePolicy(checks=[success], resamples=200), lambda t, c: None, "a", "b")
    assert decision.verdict == "inconclusive"
    assert decision.checks[0].outcome == "not_applicable"
    assert decision.reasons == [decision.checks[0].sentence]
    plain = GateCheck(name="g", metric="m", role="guardrail")
    result = evaluate_check(plain, None, None, GatePolicy(checks=[plain], resamples=200))
    assert result.outcome == "inconclusive" and result.sentence == "m: no record for the candidate."
