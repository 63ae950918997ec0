"""Gate statistics: adjusted p-values by hand, bootstrap-t bounds against closed forms and a
simulated non-inferiority boundary, and the errors a caller sees."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import false_discovery_control, norm

from evals.gates.stats import (
    DeltaEstimate,
    align_units,
    benjamini_hochberg,
    holm,
    paired_delta,
    units_to_decide,
    unpaired_delta,
)


def test_holm_matches_the_hand_worked_step_down():
    # sorted 0.005, 0.01, 0.03, 0.04 × (4, 3, 2, 1) = 0.02, 0.03, 0.06, 0.04; running max makes
    # the last 0.06; back in input order.
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])


def test_holm_caps_at_one_and_keeps_ties_in_order():
    assert holm([0.5, 0.6]) == pytest.approx([1.0, 1.0])
    assert holm([0.02, 0.02, 0.9]) == pytest.approx([0.06, 0.06, 0.9])
    assert holm([]).shape == (0,)


def test_benjamini_hochberg_matches_the_hand_worked_step_up():
    # sorted 0.005, 0.01, 0.03, 0.04 × 4/(1, 2, 3, 4) = 0.02, 0.02, 0.04, 0.04.
    assert benjamini_hochberg([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.02, 0.04, 0.04, 0.02])
    # × 3/(1, 2, 3) = 0.06, 0.045, 0.04: the running minimum from the top gives 0.04 to all.
    assert benjamini_hochberg([0.02, 0.03, 0.04]) == pytest.approx([0.04, 0.04, 0.04])


def test_benjamini_hochberg_agrees_with_scipy():
    p = np.random.default_rng(3).uniform(0, 0.2, size=37) ** 2
    assert benjamini_hochberg(p) == pytest.approx(false_discovery_control(p, method="bh"))


def test_adjusted_p_values_reject_out_of_range_inputs():
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        holm([0.1, 1.2])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        benjamini_hochberg([float("nan")])


def correlated_pair(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """b = x with sd 1 across units, c = x + 0.1 + noise of sd 0.05: the unit explains nearly
    all the variance, so pairing removes it."""
    rng = np.random.default_rng(seed)
    x = rng.normal(0.0, 1.0, n)
    return x + 0.1 + rng.normal(0.0, 0.05, n), x


def test_pairing_removes_the_unit_variance():
    c, b = correlated_pair(100, seed=1)
    paired = paired_delta(c, b, resamples=500)
    unpaired = unpaired_delta(c, b, resamples=500)
    assert paired.delta == pytest.approx(unpaired.delta)
    assert paired.delta == pytest.approx(0.1, abs=0.02)
    assert paired.se < unpaired.se / 10
    eps = 0.05
    assert paired.lower_bound(0.05) > -eps
    assert paired.p_above(-eps) < 0.05
    assert unpaired.lower_bound(0.05) < -eps
    assert unpaired.p_above(-eps) > 0.05


def test_noninferiority_false_pass_rate_at_the_boundary_is_at_most_alpha():
    # True Δ is exactly −ε: passing (lower bound above −ε) is a false pass, rate ≤ α.
    alpha, eps, n, reps = 0.05, 0.1, 200, 400
    rng = np.random.default_rng(7)
    passes = 0
    for r in range(reps):
        b = rng.normal(0.0, 1.0, n)
        c = b + rng.normal(-eps, 1.0, n)
        est = paired_delta(c, b, resamples=500, seed=r)
        passed = est.lower_bound(alpha) > -eps
        assert passed == (est.p_above(-eps) < alpha)
        passes += passed
    mc_se = math.sqrt(alpha * (1 - alpha) / reps)
    assert passes / reps <= alpha + 3 * mc_se


def test_noninferiority_passes_a_clearly_better_candidate():
    # True Δ = +0.5 sd of the differences: the bound clears −ε nearly always.
    alpha, eps, n, reps = 0.05, 0.1, 200, 100
    rng = np.random.default_rng(8)
    passes = 0
    for r in range(reps):
        b = rng.normal(0.0, 1.0, n)
        c = b + rng.normal(0.5, 1.0, n)
        passes += paired_delta(c, b, resamples=500, seed=r).lower_bound(alpha) > -eps
    assert passes / reps >= 0.95


def test_unpaired_false_pass_rate_at_the_boundary_is_at_most_alpha():
    alpha, eps, reps = 0.05, 0.2, 200
    rng = np.random.default_rng(9)
    passes = 0
    for r in range(reps):
        c = rng.normal(-eps, 1.0, 150)
        b = rng.normal(0.0, 2.0, 250)
        passes += unpaired_delta(c, b, resamples=500, seed=r).lower_bound(alpha) > -eps
    assert passes / reps <= alpha + 3 * math.sqrt(alpha * (1 - alpha) / reps)


@pytest.mark.parametrize("paired", [True, False])
def test_bound_and_p_value_agree_over_a_grid_of_margins(paired):
    c, b = correlated_pair(60, seed=2)
    b = b + np.random.default_rng(4).normal(0.0, 0.3, 60)
    est = (paired_delta if paired else unpaired_delta)(c, b, resamples=499, seed=5)
    for alpha in (0.002, 0.01, 0.05, 0.1, 0.2, 0.5):
        for eps in np.linspace(0.0, 0.5, 401):
            assert (est.p_above(-eps) < alpha) == (est.lower_bound(alpha) > -eps)
    assert est.lower_bound(0.05) < est.delta < est.upper_bound(0.05)


def test_too_few_resamples_for_alpha_give_an_infinite_bound():
    c, b = correlated_pair(30, seed=3)
    est = paired_delta(c, b, resamples=99)
    # p ≥ 1/(1 + B) = 0.01, so no test at α = 0.01 can reject.
    assert est.lower_bound(0.01) == -math.inf
    assert est.upper_bound(0.01) == math.inf
    assert est.p_above(-10.0) == pytest.approx(0.01)


@pytest.mark.parametrize("paired", [True, False])
def test_large_normal_sample_bound_is_the_normal_one(paired):
    # n = 20 000, sd 2 per side: ŝe = sd/√n and the bootstrap-t quantile ≈ z_0.95 = 1.645.
    rng = np.random.default_rng(11)
    n = 20_000
    b = rng.normal(0.0, 2.0, n)
    c = rng.normal(0.3, 2.0, n)
    est = (paired_delta if paired else unpaired_delta)(c, b, resamples=2000, seed=1)
    sd = math.sqrt(8.0)  # of c − b, or √(var_c + var_b)
    assert est.sd == pytest.approx(sd, rel=0.02)
    assert est.se == pytest.approx(est.sd / math.sqrt(n))
    assert (est.delta - est.lower_bound(0.05)) / est.se == pytest.approx(norm.ppf(0.95), rel=0.06)
    assert (est.upper_bound(0.05) - est.delta) / est.se == pytest.approx(norm.ppf(0.95), rel=0.06)


def test_unpaired_se_and_sd_on_unequal_sides():
    rng = np.random.default_rng(12)
    c, b = rng.normal(0, 1, 300), rng.normal(0, 3, 500)
    est = unpaired_delta(c, b, resamples=200)
    se = math.sqrt(c.var(ddof=1) / 300 + b.var(ddof=1) / 500)
    assert est.se == pytest.approx(se)
    assert est.sd == pytest.approx(se * math.sqrt(300))
    assert (est.n_candidate, est.n_baseline, est.paired) == (300, 500, False)
    assert est.method == "unpaired_bootstrap_t"


def test_the_bootstrap_is_reproducible_from_its_seed():
    c, b = correlated_pair(100, seed=6)
    first = paired_delta(c, b, resamples=300, seed=3)
    assert np.array_equal(first.t_star, paired_delta(c, b, resamples=300, seed=3).t_star)
    assert not np.array_equal(first.t_star, paired_delta(c, b, resamples=300, seed=4).t_star)


def test_equal_differences_give_a_degenerate_interval():
    # Every unit gains exactly 0.5: ŝe = 0, the bounds are Δ̂, and the test is decided by the
    # sign of Δ̂ + ε alone (p = 1/(1 + B) or 1).
    b = np.arange(10.0)
    est = paired_delta(b + 0.5, b, resamples=199)
    assert (est.delta, est.se, est.sd) == (0.5, 0.0, 0.0)
    assert est.lower_bound(0.05) == est.upper_bound(0.05) == 0.5
    assert est.p_above(0.0) == pytest.approx(1 / 200)
    worse = paired_delta(b - 0.5, b, resamples=199)
    assert worse.p_above(-0.1) == 1.0
    assert worse.p_above(-0.5) == 1.0  # Δ = −ε is in H0
    assert worse.p_above(-0.6) == pytest.approx(1 / 200)
    for eps in (0.1, 0.5, 0.6):
        assert (worse.p_above(-eps) < 0.05) == (worse.lower_bound(0.05) > -eps)


def test_constant_sides_unpaired_are_degenerate_too():
    est = unpaired_delta([1.0, 1.0, 1.0], [0.0, 0.0], resamples=99)
    assert (est.delta, est.se) == (1.0, 0.0)
    assert est.lower_bound(0.1) == 1.0


def estimate(delta: float, sd: float) -> DeltaEstimate:
    return DeltaEstimate(delta, sd / 10, sd, 100, 100, True, "paired_bootstrap_t", np.zeros(0))


def test_units_to_decide_closed_form():
    # z_0.95 = 1.6449, sd = 1, Δ̂ + ε = 0.1: (16.449)² = 270.6, so 271 units
    # (1.6449/√271 = 0.09992 < 0.1 < 1.6449/√270 = 0.10011).
    assert units_to_decide(estimate(0.05, 1.0), threshold=-0.05, alpha=0.05) == 271
    # Δ̂ + ε = −0.2 decides the other way: (8.2243)² = 67.6, so 68.
    assert units_to_decide(estimate(-0.3, 1.0), threshold=-0.1, alpha=0.05) == 68
    assert units_to_decide(estimate(-0.25, 1.0), threshold=-0.25, alpha=0.05) is None
    assert units_to_decide(estimate(0.5, 0.0), threshold=0.0, alpha=0.05) == 2


def test_robust_units_to_decide_closed_form():
    """L = ln 20 = 2.9957, sd = 1, gap 0.1: n = ⌊2L·(1 + 100)⌋ + 1 = ⌊605.1⌋ + 1 = 606, where
    Catoni's width √(2L/(n − 2L)) first drops below 0.1 (0.09995 at 606, 0.10003 at 605)."""
    from evals.gates.stats import catoni_width, robust_units_to_decide

    n = robust_units_to_decide(estimate(0.05, 1.0), threshold=-0.05, alpha=0.05)
    assert n == 606
    assert catoni_width(n, 0.05, 1.0) < 0.1 < catoni_width(n - 1, 0.05, 1.0)
    assert robust_units_to_decide(estimate(-0.25, 1.0), threshold=-0.25, alpha=0.05) is None


def test_values_are_checked_per_side():
    good = np.ones(5)
    with pytest.raises(ValueError, match="candidate has 1 non-finite values .*index 2"):
        paired_delta([1.0, 2.0, float("nan"), 4.0, 5.0], good)
    with pytest.raises(ValueError, match="baseline is empty"):
        unpaired_delta(good, [])
    with pytest.raises(ValueError, match="baseline has 1 value"):
        unpaired_delta(good, [1.0])
    with pytest.raises(ValueError, match="candidate has 5 values, baseline has 4"):
        paired_delta(good, np.ones(4))
    with pytest.raises(ValueError, match="alpha"):
        paired_delta(good, good + 1).lower_bound(1.5)
    with pytest.raises(ValueError, match="threshold must be finite"):
        paired_delta(good, good + 1).p_above(float("inf"))


def test_align_units_pairs_shuffled_keys():
    c_keys = ["u3", "u1", "u2"]
    b_keys = ["u1", "u2", "u3"]
    aligned = align_units(c_keys, [30.0, 10.0, 20.0], b_keys, [1.0, 2.0, 3.0])
    assert aligned is not None
    c, b = aligned
    assert c.tolist() == [30.0, 10.0, 20.0]
    assert b.tolist() == [3.0, 1.0, 2.0]


def test_align_units_gives_none_when_the_keys_differ():
    assert align_units(["a", "b"], [1.0, 2.0], ["a", "c"], [1.0, 2.0]) is None
    assert align_units(["a", "b"], [1.0, 2.0], ["a"], [1.0]) is None


def test_align_units_rejects_duplicate_keys():
    with pytest.raises(ValueError, match="baseline has key 'u1' twice"):
        align_units(["u1", "u2"], [1.0, 2.0], ["u1", "u1"], [1.0, 2.0])
    with pytest.raises(ValueError, match="candidate has 2 keys but 3 values"):
        align_units(["u1", "u2"], [1.0, 2.0, 3.0], ["u1", "u2"], [1.0, 2.0])


@pytest.mark.parametrize("paired", [True, False])
def test_p_below_is_the_mirror_of_the_upper_bound(paired):
    """H0: Δ ≥ θ is rejected at α exactly when the one-sided upper bound is below θ."""
    c, b = correlated_pair(60, seed=2)
    est = (paired_delta if paired else unpaired_delta)(c, b, resamples=499, seed=5)
    for alpha in (0.01, 0.05, 0.2):
        for theta in np.linspace(est.delta - 1.0, est.delta + 1.0, 201):
            assert (est.p_below(theta) < alpha) == (est.upper_bound(alpha) < theta)


def test_largest_share_and_tail_ratio_by_hand():
    """[0, 0, 0, 0, 10]: deviations −2 ×4 and +8, Σ = 80, the largest share 64/80 = 0.8;
    max z² = 0.8·(5 − 1) = 3.2 against 2 ln 5 = 3.219: ratio 0.994."""
    from evals.gates.stats import largest_share, tail_ratio

    share = largest_share(np.array([0.0, 0, 0, 0, 10]))
    assert share == pytest.approx(0.8)
    assert tail_ratio(share, 5) == pytest.approx(3.2 / (2 * math.log(5)))
    assert largest_share(np.ones(4)) == 0.0


def test_the_tail_ratio_is_about_one_for_normal_samples_of_any_size():
    from evals.gates.stats import largest_share, tail_ratio

    rng = np.random.default_rng(11)
    for n in (30, 300, 3000):
        ratios = [tail_ratio(largest_share(rng.normal(size=n)), n) for _ in range(100)]
        assert 0.5 < np.median(ratios) < 1.2 and max(ratios) < 2.5, n
    heavy = rng.standard_cauchy(3000)
    assert tail_ratio(largest_share(heavy), 3000) > 20


def test_catoni_width_and_estimate_by_hand():
    """Width √(2v·L/(n − 2L)): n = 3, L = ln(1/δ) = 1, v = 1 gives √2; infinite when n ≤ 2L.
    A sample symmetric about c has the Catoni estimate c (ψ is odd); as v → ∞ the scale s → 0
    and ψ(s·x) ≈ s·x, so the estimate tends to the sample mean."""
    from evals.gates.stats import catoni_mean, catoni_width

    assert catoni_width(3, math.exp(-1.0), 1.0) == pytest.approx(math.sqrt(2.0))
    assert catoni_width(2, math.exp(-1.0), 1.0) == math.inf
    symmetric = np.array([2.0, 3.0, 4.0, 3.5, 2.5, 3.2, 2.8])
    assert catoni_mean(symmetric, 0.05, 1.0) == pytest.approx(3.0)
    skewed = np.array([0.0, 0.0, 1.0, 2.0, 10.0, 0.5, 0.2, 0.1])  # n = 8 > 2·ln 20
    assert catoni_mean(skewed, 0.05, 1e12) == pytest.approx(skewed.mean(), rel=1e-6)


def test_catoni_estimate_solves_its_equation_and_one_unit_cannot_carry_it():
    """Σ ψ(s·(x_i − θ̂)) = 0 at the estimate; pushing one of 100 units from 10 to 10⁶ moves
    the sample mean by about 10⁴ and the Catoni estimate (variance held fixed) by less than
    1.5 (about ln(s·10⁶)/(n·s)), since that unit's pull grows like ln |x|."""
    from evals.gates.stats import catoni_mean, catoni_psi

    rng = np.random.default_rng(3)
    x = rng.normal(0.0, 1.0, 100)
    x[0] = 10.0
    delta, v = 0.05, 1.0
    theta = catoni_mean(x, delta, v)
    log_term = math.log(1 / delta)
    s = math.sqrt(2 * log_term / (100 * v * (1 + 2 * log_term / (100 - 2 * log_term))))
    assert abs(catoni_psi(s * (x - theta)).sum()) < 1e-8
    far = x.copy()
    far[0] = 1e6
    assert far.mean() - x.mean() > 9_000
    assert 0.0 < catoni_mean(far, delta, v) - theta < 1.5


def test_catoni_bounds_cover_a_heavy_tailed_mean_where_the_normal_bound_does_not():
    """−Pareto(2.5) values (finite variance, infinite third moment, a long left tail; mean
    −1/1.5), n = 400, 1000 draws: the normal 95% lower bound x̄ − 1.645·ŝe lies above the mean in
    about 11% of draws; the lower of the bootstrap-t and Catoni lower bounds (what a heavy-tailed
    gate check must clear to pass) in at most 5% + 2 MCSE."""
    reps, n, alpha, mu = 1000, 400, 0.05, -1.0 / 1.5
    normal_cover = hull_cover = 0
    for r in range(reps):
        x = -np.random.default_rng(r).pareto(2.5, n)
        normal_cover += x.mean() - norm.ppf(1 - alpha) * x.std(ddof=1) / math.sqrt(n) <= mu
        est = paired_delta(x, np.zeros(n), resamples=200, seed=r)
        hull_cover += min(est.lower_bound(alpha), est.robust_lower_bound(alpha)) <= mu
    mcse = math.sqrt(alpha * (1 - alpha) / reps)
    assert normal_cover / reps < 1 - alpha - 3 * mcse
    assert hull_cover / reps >= 1 - alpha - 2 * mcse


@pytest.mark.parametrize("paired", [True, False])
def test_robust_p_value_and_bound_agree(paired):
    """robust_p_above(θ) < α exactly when robust_lower_bound(α) > θ (and the mirror), over a
    grid of θ; unpaired, the bound is the candidate's lower bound minus the baseline's upper
    bound, each at α/2."""
    from evals.gates.stats import catoni_lower_bound, catoni_upper_bound

    rng = np.random.default_rng(5)
    c, b = rng.lognormal(0.0, 1.0, 300), rng.lognormal(0.0, 1.0, 300) - 0.2
    est = (paired_delta if paired else unpaired_delta)(c, b, resamples=200, seed=0)
    alpha = 0.05
    low, high = est.robust_lower_bound(alpha), est.robust_upper_bound(alpha)
    if not paired:
        assert low == pytest.approx(
            catoni_lower_bound(c, alpha / 2) - catoni_upper_bound(b, alpha / 2)
        )
    assert low < est.delta < high
    for theta in np.linspace(low - 0.3, high + 0.3, 13):
        assert (est.robust_p_above(theta) < alpha) == (low > theta), theta
        assert (est.robust_p_below(theta) < alpha) == (high < theta), theta
