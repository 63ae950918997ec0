"""Drift measures on hand-computed shares, against scipy, and the pass/warn/fail rule."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.distance import jensenshannon

from evals.gates.drift import (
    DriftThresholds,
    action_drift,
    drift_outcome,
    histogram_shares,
    jensen_shannon_divergence,
    ks_statistic,
    mean_action_distribution,
    population_stability_index,
    psi_continuous,
    quantile_bins,
)


def test_psi_by_hand():
    # (0.9 − 0.5)·ln(1.8) + (0.1 − 0.5)·ln(0.2) = 0.4·ln 9.
    assert population_stability_index([0.5, 0.5], [0.9, 0.1]) == pytest.approx(0.4 * math.log(9))
    assert population_stability_index([50, 50], [90, 10]) == pytest.approx(0.4 * math.log(9))


def test_psi_is_zero_for_identical_and_symmetric():
    e, a = [0.2, 0.3, 0.5], [0.25, 0.25, 0.5]
    assert population_stability_index(e, e) == 0.0
    assert population_stability_index(e, a) == pytest.approx(population_stability_index(a, e))


def test_psi_floors_an_empty_bin():
    eps = 1e-6
    e = np.array([1.0, eps]) / (1 + eps)  # [1, 0] floored at eps, renormalised
    a = np.array([0.5, 0.5])
    expected = float(((a - e) * np.log(a / e)).sum())
    assert population_stability_index([1, 0], [1, 1], eps=eps) == pytest.approx(expected)
    assert expected > 6


def test_js_by_hand():
    assert jensen_shannon_divergence([1, 0], [0, 1]) == pytest.approx(1.0)
    # m = (0.75, 0.25): ½[0.5·log2(2/3) + 0.5·log2 2] + ½·log2(4/3) = 1.5 − 0.75·log2 3.
    assert jensen_shannon_divergence([0.5, 0.5], [1, 0]) == pytest.approx(1.5 - 0.75 * math.log2(3))
    assert jensen_shannon_divergence([1, 0], [0, 1], base=math.e) == pytest.approx(math.log(2))
    assert jensen_shannon_divergence([0.3, 0.7], [0.3, 0.7]) == 0.0


def test_js_is_scipy_distance_squared():
    rng = np.random.default_rng(0)
    for _ in range(5):
        p, q = rng.dirichlet(np.ones(6)), rng.dirichlet(np.ones(6))
        expected = jensenshannon(p, q, base=2) ** 2
        assert jensen_shannon_divergence(p, q) == pytest.approx(expected)


def test_ks_by_hand():
    # Disjoint samples: the ECDFs differ by 1 between 3 and 4; exact p = 2/C(6, 3) = 0.1.
    assert ks_statistic([1, 2, 3], [4, 5, 6]) == pytest.approx((1.0, 0.1))
    # At 2 (and 3): F_x = 0.5 (0.75), F_y = 0 (0.25).
    d, _ = ks_statistic([1, 2, 3, 4], [3, 4, 5, 6])
    assert d == pytest.approx(0.5)


def test_quantile_bins_split_the_reference_evenly_and_cover_everything():
    reference = np.arange(100.0)
    edges = quantile_bins(reference, bins=4)
    assert edges.tolist() == [-math.inf, 24.75, 49.5, 74.25, math.inf]
    assert histogram_shares(reference, edges).tolist() == [0.25] * 4
    shares = histogram_shares([-1e9, 30.0, 60.0, 1e9], edges)
    assert shares.tolist() == [0.25, 0.25, 0.25, 0.25]
    assert histogram_shares(np.random.default_rng(1).normal(50, 100, 999), edges).sum() == 1.0


def test_quantile_bins_merge_ties():
    edges = quantile_bins([3.0] * 10, bins=5)
    assert edges.tolist() == [-math.inf, 3.0, math.inf]
    assert histogram_shares([2.0, 3.0, 4.0], edges).tolist() == pytest.approx([1 / 3, 2 / 3])


def test_psi_continuous():
    rng = np.random.default_rng(2)
    base = rng.normal(0, 1, 5000)
    assert psi_continuous(base, base) == 0.0
    assert psi_continuous(base, rng.normal(0, 1, 5000)) < 0.02
    assert psi_continuous(base, rng.normal(1, 1, 5000)) > 0.25


def test_action_drift_of_identical_policies_is_zero():
    probs = np.random.default_rng(3).dirichlet(np.ones(4), size=20)
    assert action_drift(probs, probs) == {"psi": 0.0, "js": 0.0, "mean_context_js": 0.0}


def test_action_drift_sees_swapped_actions_that_the_means_hide():
    baseline = np.array([[1.0, 0.0], [0.0, 1.0]])
    candidate = baseline[::-1]
    assert mean_action_distribution(candidate).tolist() == [0.5, 0.5]
    drift = action_drift(baseline, candidate)
    assert drift["psi"] == pytest.approx(0.0)
    assert drift["js"] == pytest.approx(0.0)
    assert drift["mean_context_js"] == pytest.approx(1.0)


def test_action_drift_by_hand():
    baseline = np.array([[0.5, 0.5], [0.5, 0.5]])
    candidate = np.array([[0.9, 0.1], [1.0, 0.0]])
    drift = action_drift(baseline, candidate)
    assert mean_action_distribution(candidate) == pytest.approx([0.95, 0.05])
    assert drift["psi"] == pytest.approx(0.45 * math.log(0.95 / 0.5) + 0.45 * math.log(0.5 / 0.05))
    assert drift["js"] == pytest.approx(jensenshannon([0.5, 0.5], [0.95, 0.05], base=2) ** 2)
    per_context = [
        jensenshannon([0.5, 0.5], [0.9, 0.1], base=2) ** 2,
        1.5 - 0.75 * math.log2(3),
    ]
    assert drift["mean_context_js"] == pytest.approx(np.mean(per_context))


def test_action_drift_checks_its_inputs():
    with pytest.raises(ValueError, match="row 1 sums to 0.5"):
        mean_action_distribution([[0.5, 0.5], [0.25, 0.25]])
    with pytest.raises(ValueError, match="same contexts"):
        action_drift(np.full((2, 2), 0.5), np.full((3, 2), 0.5))


@pytest.mark.parametrize(
    ("value", "outcome"),
    [(0.0, "pass"), (0.0999, "pass"), (0.1, "warn"), (0.2499, "warn"), (0.25, "fail"), (3, "fail")],
)
def test_drift_outcome_at_and_around_the_default_thresholds(value, outcome):
    assert drift_outcome(value, DriftThresholds()) == outcome


def test_drift_outcome_with_own_thresholds_and_bad_values():
    assert drift_outcome(0.05, DriftThresholds(warn=0.01, fail=0.05)) == "fail"
    with pytest.raises(ValueError, match="warn ≤ fail"):
        DriftThresholds(warn=0.3, fail=0.2)
    with pytest.raises(ValueError, match="NaN"):
        drift_outcome(float("nan"), DriftThresholds())
