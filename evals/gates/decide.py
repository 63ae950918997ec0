"""Ship, block or inconclusive: a gate policy's checks applied to a candidate's and a baseline's
metric records (DESIGN.md "Estimates are records"), decided on intervals, never on points.

Every check compares the sign-adjusted Δ = s·(M(candidate) − M(baseline)), s = +1 when higher
is better and −1 otherwise, with a threshold θ: −ε for a guardrail (non-inferiority), +δ for a
success metric, and, for a floor, the candidate's own metric against the floor. Δ's interval is
a bootstrap-t over the records' per-unit values (``evals.gates.stats``), paired when both sides
were measured on the same units. A check passes when the one-sided (1 − α) lower bound is above
θ, fails when the upper bound is below θ, and is inconclusive in between, with the number of
units that would decide it at the observed variance. Success checks are Holm-corrected
together and at least one must pass; slices of a check are corrected by Holm or BH.

Nothing here reads files: callers give :class:`Measurement` objects (a record and its units).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

from evals.gates.drift import (
    DriftThresholds,
    drift_outcome,
    jensen_shannon_divergence,
    ks_statistic,
    population_stability_index,
    psi_continuous,
)
from evals.gates.policy import GateCheck, GatePolicy
from evals.gates.stats import (
    DeltaEstimate,
    align_units,
    benjamini_hochberg,
    holm,
    paired_delta,
    robust_units_to_decide,
    units_to_decide,
    unpaired_delta,
)
from evals.records import MetricRecord

Outcome = Literal["pass", "fail", "inconclusive", "skipped", "not_applicable"]
Verdict = Literal["ship", "block", "inconclusive"]
EXIT_CODES: dict[str, int] = {"ship": 0, "block": 1, "inconclusive": 2}
DECISION_VERSION = 1


@dataclass(frozen=True)
class UnitValues:
    """Per-unit values of one metric: unit keys (episode or prompt ids), values, and the slice
    value of every unit per slice key."""

    keys: np.ndarray
    values: np.ndarray
    slices: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if len(self.keys) != len(self.values):
            raise ValueError(f"{len(self.keys)} unit keys but {len(self.values)} values")
        for key, column in self.slices.items():
            if len(column) != len(self.values):
                raise ValueError(f"slice {key!r} has {len(column)} values for {len(self.keys)}")

    def where(self, mask: np.ndarray) -> UnitValues:
        """The units where ``mask`` holds."""
        return UnitValues(
            self.keys[mask], self.values[mask], {k: v[mask] for k, v in self.slices.items()}
        )


@dataclass(frozen=True)
class Measurement:
    """A metric record, its per-unit values when the record points at them, and the same
    metric's per-slice records (slice key → slice value → record) where there are some."""

    record: MetricRecord
    units: UnitValues | None = None
    sliced: Mapping[str, Mapping[str, MetricRecord]] = field(default_factory=dict)


@dataclass
class Comparison:
    """Δ of one check on one set of units, with its one-sided bounds and tests."""

    outcome: Outcome
    delta: float  # M(candidate) − M(baseline) in the metric's own direction (floor: M − floor)
    ci_low: float  # the (1 − 2α) two-sided interval of that Δ: both one-sided (1 − α) bounds
    ci_high: float
    threshold: float  # θ in the same direction as delta
    p_pass: float  # p of H0 "the check should not pass" (Δ on the wrong side of θ)
    p_fail: float  # p of H0 "the check should not fail"
    n_candidate: int
    n_baseline: int
    paired: bool
    method: str
    units_needed: int | None
    largest_unit_share: float = 0.0
    tail_ratio: float = 0.0
    heavy_tailed: bool = False  # one unit carries too much of Δ's variance for bootstrap-t alone
    robust_bound: bool = False  # so its lower end is the lower of bootstrap-t and Catoni bounds


@dataclass
class SliceResult:
    key: str
    value: str
    outcome: Outcome
    sentence: str
    comparison: Comparison | None = None
    p_adjusted: float | None = None


@dataclass
class CheckResult:
    """The outcome of one check, its numbers, and one plain sentence saying why."""

    name: str
    role: str
    area: str
    metric: str
    estimator: str | None
    severity: str
    outcome: Outcome
    sentence: str
    alpha: float
    margin: float | None = None  # ε or δ resolved to the metric's units
    higher_is_better: bool | None = None
    candidate_value: float | None = None
    baseline_value: float | None = None
    comparison: Comparison | None = None
    p_adjusted: float | None = None
    slices: list[SliceResult] = field(default_factory=list)
    records: dict[str, Any] = field(default_factory=dict)  # {"candidate": rec, "baseline": rec}
    warnings: list[str] = field(default_factory=list)
    one_sided: bool = False  # a when_present metric recorded for one side only: undecidable

    @property
    def blocks(self) -> bool:
        return self.outcome == "fail" and self.severity == "fail"


@dataclass
class Decision:
    """The gate's verdict, every check, and the sentences that explain the verdict."""

    verdict: Verdict
    reasons: list[str]
    checks: list[CheckResult]
    warnings: list[str]
    policy_name: str
    policy_digest: str
    candidate: str
    baseline: str

    @property
    def exit_code(self) -> int:
        return EXIT_CODES[self.verdict]

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["version"] = DECISION_VERSION
        out["exit_code"] = self.exit_code
        return _finite(out)


Lookup = Callable[[str, GateCheck], Measurement | None]


# ---- one comparison -------------------------------------------------------------------------
def estimate_delta(
    candidate: UnitValues, baseline: UnitValues, resamples: int, seed: int
) -> DeltaEstimate:
    """Δ = mean(candidate) − mean(baseline), paired by unit key when both sides hold the same
    units, unpaired otherwise."""
    aligned = align_units(candidate.keys, candidate.values, baseline.keys, baseline.values)
    if aligned is not None:
        return paired_delta(*aligned, resamples=resamples, seed=seed)
    return unpaired_delta(candidate.values, baseline.values, resamples=resamples, seed=seed)


def compare(
    estimate: DeltaEstimate,
    sign: float,
    threshold: float,
    alpha: float,
    max_tail_ratio: float = math.inf,
    max_unit_share: float = 1.0,
    heavy_tail_bound: str = "catoni",
) -> Comparison:
    """Three-way test of the sign-adjusted ``estimate`` against ``threshold`` (both in the
    higher-is-better direction): pass iff the (1 − α) lower bound is above θ, fail iff the upper
    bound is below θ.

    When the per-unit values are too heavy-tailed for the bootstrap-t interval alone to be
    trusted (one unit carries more than ``max_unit_share`` of ŝe² AND its tail ratio exceeds
    ``max_tail_ratio``; the share alone would flag small normal samples, the ratio alone large
    samples of a rare binary event), a pass needs Catoni's robust lower bound above θ as well
    as the bootstrap-t one (``heavy_tail_bound = "catoni"``; the lower end of the interval is
    the lower of the two), so one extreme unit can no longer carry a pass. With ``"none"`` (or
    too few units for Catoni's bound) such a pass is held back as inconclusive instead, the old
    veto. Either way a fail on the bootstrap-t upper bound stays a fail: the robust bound guards
    shipping, and widening the upper end too cost a third of the blocks of a hidden one-slice
    regression (bench/gate_calibration.py, dr_exact). The returned numbers are turned back into
    the metric's own direction."""
    low, high = estimate.lower_bound(alpha), estimate.upper_bound(alpha)
    p_pass, p_fail = estimate.p_above(threshold), estimate.p_below(threshold)
    heavy = estimate.tail_ratio > max_tail_ratio and estimate.largest_unit_share > max_unit_share
    method = estimate.method
    robust = heavy and heavy_tail_bound == "catoni" and bool(estimate.units)
    if robust:
        robust_low = estimate.robust_lower_bound(alpha)
        robust = math.isfinite(robust_low)
    if robust:
        low = min(low, robust_low)
        p_pass = max(p_pass, estimate.robust_p_above(threshold))
        method = f"{method}+catoni"
    outcome = _three_way(p_pass, p_fail, alpha)
    vetoed = heavy and not robust and outcome == "pass"
    if vetoed:
        outcome = "inconclusive"
    needed = None
    if outcome == "inconclusive" and robust:
        needed = robust_units_to_decide(estimate, threshold, alpha)
        if needed is not None and needed <= min(estimate.n_candidate, estimate.n_baseline):
            needed = None
    if outcome == "inconclusive" and not heavy:
        needed = units_to_decide(estimate, threshold, alpha)
        if needed is not None and needed <= min(estimate.n_candidate, estimate.n_baseline):
            needed = None  # the normal projection would have decided already: the skewed
            # bootstrap-t interval is what keeps it open, and no sample size follows from sd
    ci = sorted((sign * low, sign * high))
    return Comparison(
        outcome=outcome,
        delta=sign * estimate.delta,
        ci_low=ci[0],
        ci_high=ci[1],
        threshold=sign * threshold,
        p_pass=p_pass,
        p_fail=p_fail,
        n_candidate=estimate.n_candidate,
        n_baseline=estimate.n_baseline,
        paired=estimate.paired,
        method=method,
        units_needed=needed,
        largest_unit_share=estimate.largest_unit_share,
        tail_ratio=estimate.tail_ratio,
        heavy_tailed=heavy,
        robust_bound=robust,
    )


def _three_way(p_pass: float, p_fail: float, alpha: float) -> Outcome:
    if p_pass < alpha:
        return "pass"
    return "fail" if p_fail < alpha else "inconclusive"


def resolved_margin(check: GateCheck, baseline_value: float | None) -> float:
    """ε (or δ) in the metric's units: absolute, or a fraction of |M(baseline)|."""
    if check.margin_kind == "absolute":
        return check.margin
    if baseline_value is None:
        raise ValueError(f"check {check.name!r}: a relative margin needs a baseline value")
    return check.margin * abs(baseline_value)


def threshold_for(check: GateCheck, margin: float) -> float:
    """θ in the higher-is-better direction: −ε (guardrail), +δ (success), 0 (floor: M − floor)."""
    if check.role == "guardrail":
        return -margin
    if check.role == "success":
        return margin
    return 0.0


def _compare_units(
    check: GateCheck,
    candidate: UnitValues,
    baseline: UnitValues | None,
    sign: float,
    margin: float,
    policy: GatePolicy,
) -> Comparison:
    if check.role == "floor":
        floor = np.full_like(candidate.values, float(check.floor), dtype=np.float64)
        estimate = paired_delta(
            sign * candidate.values, sign * floor, resamples=policy.resamples, seed=policy.seed
        )
    else:
        assert baseline is not None
        signed_c = UnitValues(candidate.keys, sign * candidate.values)
        signed_b = UnitValues(baseline.keys, sign * baseline.values)
        estimate = estimate_delta(signed_c, signed_b, policy.resamples, policy.seed)
    return compare(
        estimate,
        sign,
        threshold_for(check, margin),
        check.alpha,
        policy.max_tail_ratio,
        policy.max_unit_share,
        policy.heavy_tail_bound,
    )


# ---- sentences --------------------------------------------------------------------------------
def _num(x: float) -> str:
    return f"{x:+.4g}"


def _label(check: GateCheck, where: str = "") -> str:
    est = f" ({check.estimator})" if check.estimator else ""
    return f"{check.metric}{est}{where}"


def comparison_sentence(check: GateCheck, c: Comparison, where: str = "") -> str:
    """One plain sentence: what moved, by how much, against which margin, and the outcome."""
    level = 1 - 2 * check.alpha
    what = _label(check, where)
    if check.role == "floor":
        body = (
            f"{what} is {_num(c.delta)} [{_num(c.ci_low)}, {_num(c.ci_high)}] "
            f"({level:.0%} interval) from the floor {check.floor:g}"
        )
    else:
        body = (
            f"{what} changed by {_num(c.delta)} [{_num(c.ci_low)}, {_num(c.ci_high)}] "
            f"({level:.0%} interval, {'paired' if c.paired else 'unpaired'}, "
            f"n = {c.n_candidate})"
        )
    limit = _limit(check, c.threshold)
    tail = (
        f"; one unit carries {c.largest_unit_share:.0%} of Δ's variance (tail ratio "
        f"{c.tail_ratio:.1f}), so a pass also needs Catoni's heavy-tail-robust lower bound "
        "(the interval's lower end)"
        if c.robust_bound
        else ""
    )
    if c.outcome == "pass":
        return f"{body}{tail}: {limit[0]}."
    if c.outcome == "fail":
        return f"{body}: {limit[1]}."
    if c.heavy_tailed and not c.robust_bound:
        return (
            f"{body}: one unit carries {c.largest_unit_share:.0%} of Δ's variance (tail "
            f"ratio {c.tail_ratio:.1f}), too heavy a tail for the interval to be a confidence "
            "interval, and no robust bound applies; undecided."
        )
    if c.robust_bound:
        more = (
            f"; about {c.units_needed} units per side would decide it at the observed variance"
            if c.units_needed is not None
            else ""
        )
        return f"{body}{tail}: it straddles {limit[2]}, undecided{more}."
    more = (
        f"; about {c.units_needed} units per side would decide it at the observed variance"
        if c.units_needed is not None
        else ""
    )
    return f"{body}: the interval straddles {limit[2]}, undecided{more}."


def _limit(check: GateCheck, threshold: float) -> tuple[str, str, str]:
    """(pass, fail, straddle) phrases for the check's role."""
    if check.role == "guardrail":
        return (
            f"within the {_num(threshold)} margin (non-inferior)",
            f"beyond the {_num(threshold)} margin (a regression)",
            f"the {_num(threshold)} margin",
        )
    if check.role == "success" and threshold == 0:
        return ("a significant improvement", "significantly worse (no improvement)", "0")
    if check.role == "success":
        return (
            f"a significant improvement past {_num(threshold)}",
            f"significantly short of {_num(threshold)} (no improvement)",
            f"{_num(threshold)}",
        )
    return ("above the floor", "below the floor", "the floor")


# ---- one check ----------------------------------------------------------------------------------
def evaluate_check(
    check: GateCheck,
    candidate: Measurement | None,
    baseline: Measurement | None,
    policy: GatePolicy,
) -> CheckResult:
    """Apply one check to the candidate's and the baseline's measurements (the baseline is not
    used by floor checks). Holm over success checks is applied later, by :func:`decide`."""
    result = CheckResult(
        name=check.name,
        role=check.role,
        area=check.area,
        metric=check.metric,
        estimator=check.estimator,
        severity=check.severity,
        outcome="inconclusive",
        sentence="",
        alpha=check.alpha,
    )
    missing = _missing(check, candidate, baseline)
    floor = check.role == "floor"  # reads the candidate only
    if check.when_present and candidate is None and (floor or baseline is None):
        result.outcome = "not_applicable"
        sides = "the candidate" if floor else "the candidate or the baseline"
        result.sentence = (
            f"{_label(check)}: not applicable: no record for {sides} "
            "(the check applies only where the data has the metric)."
        )
        return result
    if missing:
        result.outcome = "inconclusive" if check.required else "skipped"
        result.sentence = f"{_label(check)}: {missing}."
        if check.when_present:
            result.one_sided = True
            result.sentence += " The other side has one: the two were not measured alike."
        return result
    assert candidate is not None
    result.records = {"candidate": candidate.record.to_json()}
    result.candidate_value = candidate.record.value
    if baseline is not None and check.role != "floor":
        result.records["baseline"] = baseline.record.to_json()
        result.baseline_value = baseline.record.value
    hib = check.higher_is_better
    if hib is None:
        hib = bool(candidate.record.higher_is_better)
    result.higher_is_better = hib
    if check.role == "drift":
        return _evaluate_drift(check, candidate, baseline, result)
    unreliable = _unreliable(check, candidate, baseline)
    if unreliable:
        result.sentence = f"{_label(check)}: cannot be decided: {unreliable}."
        return result
    cu, bu = candidate.units, baseline.units if baseline is not None else None
    if cu is None or (check.role != "floor" and bu is None):
        result.sentence = (
            f"{_label(check)}: a record has no per-unit samples, so Δ has no interval."
        )
        return result
    few = min(len(cu.values), len(bu.values) if bu is not None else math.inf)
    if few < check.min_units:
        result.sentence = (
            f"{_label(check)}: {few} units, fewer than the {check.min_units} the check needs."
        )
        return result
    sign = 1.0 if hib else -1.0
    margin = resolved_margin(check, result.baseline_value)
    result.margin = margin
    comparison = _compare_units(check, cu, bu, sign, margin, policy)
    result.comparison = comparison
    result.outcome = comparison.outcome
    result.sentence = comparison_sentence(check, comparison)
    if check.slices:
        result.slices = _evaluate_slices(check, cu, bu, sign, margin, policy)
        failed = [s for s in result.slices if s.outcome == "fail"]
        if failed and result.outcome != "fail":
            result.outcome = "fail"
            result.sentence += " " + " ".join(s.sentence for s in failed)
    return result


def _missing(
    check: GateCheck, candidate: Measurement | None, baseline: Measurement | None
) -> str | None:
    if candidate is None:
        return "no record for the candidate"
    if check.role not in ("floor",) and baseline is None:
        return "no record for the baseline"
    return None


def _unreliable(
    check: GateCheck, candidate: Measurement, baseline: Measurement | None
) -> str | None:
    if not check.require_reliable:
        return None
    sides = [("candidate", candidate)]
    if baseline is not None and check.role != "floor":
        sides.append(("baseline", baseline))
    for side, m in sides:
        if m.record.reliable is False:
            reason = m.record.reason or "its diagnostics break its interval"
            return f"the {side}'s {m.record.method} is not reliable ({reason})"
    return None


def _evaluate_slices(
    check: GateCheck,
    candidate: UnitValues,
    baseline: UnitValues | None,
    sign: float,
    margin: float,
    policy: GatePolicy,
) -> list[SliceResult]:
    """The check on every value of every slice key with enough units on both sides; the slice
    p-values (to pass and to fail) are corrected together by the policy's Holm or BH."""
    results: list[SliceResult] = []
    tested: list[SliceResult] = []
    for key in check.slices:
        if key not in candidate.slices or (baseline is not None and key not in baseline.slices):
            results.append(
                SliceResult(key, "", "skipped", f"no slice column {key!r} in the per-unit samples")
            )
            continue
        for value in sorted({str(v) for v in candidate.slices[key]}):
            cu = candidate.where(candidate.slices[key].astype(str) == value)
            bu = None
            if baseline is not None:
                bu = baseline.where(baseline.slices[key].astype(str) == value)
            few = min(len(cu.values), len(bu.values) if bu is not None else math.inf)
            where = f" [{key}={value}]"
            if few < check.slice_min_units:
                results.append(
                    SliceResult(
                        key,
                        value,
                        "skipped",
                        f"{_label(check, where)}: {few} units, fewer than "
                        f"{check.slice_min_units}; not checked.",
                    )
                )
                continue
            comparison = _compare_units(check, cu, bu, sign, margin, policy)
            item = SliceResult(key, value, comparison.outcome, "", comparison)
            results.append(item)
            tested.append(item)
    if tested:
        correct = holm if policy.slice_correction == "holm" else benjamini_hochberg
        p_pass = correct([t.comparison.p_pass for t in tested])
        p_fail = correct([t.comparison.p_fail for t in tested])
        for item, pp, pf in zip(tested, p_pass, p_fail, strict=True):
            c = item.comparison
            c.outcome = _three_way(pp, pf, check.alpha)
            item.outcome = c.outcome
            item.p_adjusted = float(pp if c.outcome != "fail" else pf)
            where = f" [{item.key}={item.value}]"
            item.sentence = comparison_sentence(check, c, where) + (
                f" ({policy.slice_correction}-adjusted p = {item.p_adjusted:.3g})"
            )
    return results


def drift_between(candidate: Measurement, baseline: Measurement) -> tuple[float, str] | None:
    """(PSI, what moved) between two measurements: of the records' ``distribution`` shares
    (with Jensen–Shannon beside it), else of the per-unit values over the baseline's deciles
    (with the two-sample KS statistic); None when neither is there to compare."""
    cd, bd = candidate.record.extras.get("distribution"), baseline.record.extras.get("distribution")
    if cd is not None and bd is not None:
        if len(cd) != len(bd):
            raise ValueError(f"the distributions have {len(cd)} and {len(bd)} categories")
        psi = population_stability_index(bd, cd)
        js = jensen_shannon_divergence(bd, cd)
        names = candidate.record.extras.get("categories") or [str(i) for i in range(len(cd))]
        moved = max(range(len(cd)), key=lambda i: abs(float(cd[i]) - float(bd[i])))
        return psi, (
            f"PSI {psi:.3f}, JS {js:.3f} bits; most moved: {names[moved]} "
            f"{float(bd[moved]):.1%} → {float(cd[moved]):.1%}"
        )
    if candidate.units is not None and baseline.units is not None:
        psi = psi_continuous(baseline.units.values, candidate.units.values)
        ks, p = ks_statistic(baseline.units.values, candidate.units.values)
        return psi, (
            f"PSI {psi:.3f} over the baseline's deciles of the per-unit values, "
            f"KS {ks:.3f} (p = {p:.2g})"
        )
    return None


def _evaluate_drift(
    check: GateCheck,
    candidate: Measurement,
    baseline: Measurement | None,
    result: CheckResult,
) -> CheckResult:
    """Drift of the candidate's behaviour from the baseline's (:func:`drift_between`), overall
    and, for every slice value both sides have a record of, per slice: fail at or above
    ``fail_at``, warn at or above ``warn_at``."""
    assert baseline is not None
    thresholds = DriftThresholds(warn=check.warn_at, fail=check.fail_at)
    try:
        found = drift_between(candidate, baseline)
    except ValueError as exc:
        result.sentence = f"{_label(check)}: {exc}."
        return result
    if found is None:
        result.sentence = f"{_label(check)}: neither distributions nor per-unit samples to compare."
        return result
    psi, what = found
    result.candidate_value, result.baseline_value = psi, 0.0
    result.margin = check.fail_at
    level = drift_outcome(psi, thresholds)
    result.outcome = "fail" if level == "fail" else "pass"
    result.sentence = _drift_sentence(check, level, what)
    if level == "warn":
        result.warnings.append(result.sentence)
    for key in check.slices:
        for value, record in sorted(candidate.sliced.get(key, {}).items()):
            other = baseline.sliced.get(key, {}).get(value)
            where = f" [{key}={value}]"
            if other is None:
                result.slices.append(
                    SliceResult(key, value, "skipped", f"{_label(check, where)}: no baseline.")
                )
                continue
            psi_s, what_s = drift_between(Measurement(record), Measurement(other)) or (0.0, "")
            level_s = drift_outcome(psi_s, thresholds)
            sentence = _drift_sentence(check, level_s, what_s, where)
            outcome: Outcome = "fail" if level_s == "fail" else "pass"
            result.slices.append(SliceResult(key, value, outcome, sentence))
            if level_s == "warn":
                result.warnings.append(sentence)
    failed = [s for s in result.slices if s.outcome == "fail"]
    if failed:
        if result.outcome != "fail":
            result.sentence += " " + " ".join(s.sentence for s in failed)
        result.outcome = "fail"
    return result


def _drift_sentence(check: GateCheck, level: str, what: str, where: str = "") -> str:
    label = _label(check, where)
    if level == "fail":
        return f"{label} drifted: {what} (fail at {check.fail_at:g})."
    if level == "warn":
        return f"{label} drifted: {what} (warn at {check.warn_at:g})."
    return f"{label}: {what}: no drift past {check.warn_at:g}."


# ---- the decision ----------------------------------------------------------------------------
def decide(
    policy: GatePolicy,
    lookup: Lookup,
    candidate: str,
    baseline: str,
    *,
    warnings: Sequence[str] = (),
) -> Decision:
    """Evaluate every check of ``policy`` for ``candidate`` against ``baseline`` (measurements
    found by ``lookup(target, check)``) and combine them.

    Block when a fail-severity guardrail, floor or drift check fails, or when the success group
    fails (no success check passes after Holm and every applicable one is significantly short
    of its threshold). Otherwise inconclusive when a required fail-severity check could not be
    decided, a ``when_present`` metric is recorded for one side only (success checks too), or
    the success group is undecided; otherwise ship. A ``not_applicable`` check takes no part.
    """
    results = [
        evaluate_check(check, lookup(candidate, check), lookup(baseline, check), policy)
        for check in policy.checks
    ]
    success = _holm_success(policy, results)
    reasons: list[str] = []
    notes = list(warnings)
    for r in results:
        notes += r.warnings
        if r.severity == "warn" and r.outcome in ("fail", "inconclusive"):
            notes.append(r.sentence)
    blocking = [r for r in results if r.role != "success" and r.blocks]
    undecided = [
        r
        for r in results
        if (r.role != "success" or r.one_sided)
        and r.severity == "fail"
        and r.outcome == "inconclusive"
    ]
    every_success = [r for r in results if r.role == "success"]
    applicable = [r for r in every_success if r.outcome != "not_applicable"] or every_success
    reasons += [r.sentence for r in blocking]
    if success == "fail":
        reasons += [r.sentence for r in applicable]
    if blocking or success == "fail":
        verdict: Verdict = "block"
    elif undecided or success == "inconclusive":
        verdict = "inconclusive"
        reasons += [r.sentence for r in undecided]
        if success == "inconclusive":
            reasons += [r.sentence for r in applicable]
    else:
        verdict = "ship"
        reasons += [r.sentence for r in results if r.role == "success" and r.outcome == "pass"]
    return Decision(
        verdict,
        list(dict.fromkeys(reasons)),
        results,
        list(dict.fromkeys(notes)),
        policy.name,
        policy.digest(),
        candidate,
        baseline,
    )


def _holm_success(policy: GatePolicy, results: list[CheckResult]) -> Outcome:
    """Holm over the success checks that could be tested: "pass" when at least one passes,
    "fail" when every applicable one is significantly short of its threshold, else
    "inconclusive" (also when none applies: nothing shows an improvement)."""
    success = [r for r in results if r.role == "success"]
    if not success:
        return "pass"
    success = [r for r in success if r.outcome != "not_applicable"]
    tested = [r for r in success if r.comparison is not None]
    if tested:
        adjusted = holm([r.comparison.p_pass for r in tested])
        for r, p in zip(tested, adjusted, strict=True):
            r.p_adjusted = float(p)
            if r.outcome == "pass" and p >= r.alpha:
                r.outcome = "inconclusive"
                r.sentence += f" (not significant after Holm over the success checks: p = {p:.3g})"
    if any(r.outcome == "pass" for r in success):
        return "pass"
    if success and all(r.outcome == "fail" for r in success):
        return "fail"
    return "inconclusive"


def consistency_warning(off_policy: MetricRecord, on_policy: MetricRecord) -> str | None:
    """A warning when the baseline's off-policy estimate and its own logged sessions' return
    disagree beyond both intervals: a biased baseline biases every Δ against it."""
    bounds = (off_policy.ci_low, off_policy.ci_high, on_policy.ci_low, on_policy.ci_high)
    if any(bound is None for bound in bounds) or None in (off_policy.value, on_policy.value):
        return None
    a_low, a_high, b_low, b_high = bounds
    if a_high >= b_low and b_high >= a_low:
        return None
    cut = on_policy.extras.get("cut_off_fraction")
    note = (
        f"; {cut:.0%} of its sessions were cut off, and the on-policy return counts only their "
        "logged steps while the off-policy estimators complete them"
        if isinstance(cut, float) and cut > 0
        else ""
    )
    return (
        f"the baseline's {off_policy.name} by {off_policy.method} is "
        f"{off_policy.value:+.4g} [{a_low:+.4g}, {a_high:+.4g}] but its own sessions "
        f"returned {on_policy.value:+.4g} [{b_low:+.4g}, {b_high:+.4g}]: the intervals "
        f"do not overlap, so every Δ against this baseline may be biased{note}"
    )


def _finite(value: Any) -> Any:
    """JSON-safe copy: non-finite floats become None, arrays lists."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, np.ndarray):
        return _finite(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
