"""OPE diagnostics: effective sample size, support violations and the warnings they raise."""

from __future__ import annotations

import numpy as np
import pytest

from evals.ope.diagnostics import (
    effective_sample_size,
    support_violation,
    warnings_for,
    weight_diagnostics,
)
from evals.ope.episodes import Episodes


def test_effective_sample_size_is_n_for_equal_weights_and_1_for_one_heavy_weight():
    assert effective_sample_size(np.full(50, 3.0)) == pytest.approx(50.0)
    assert effective_sample_size(np.r_[1.0, np.zeros(49)]) == pytest.approx(1.0)
    assert effective_sample_size(np.array([1.0, 3.0])) == pytest.approx(16.0 / 10.0)


def test_support_violation_counts_states_with_unlogged_target_actions():
    target = np.array([[0.5, 0.5], [1.0, 0.0], [0.0, 1.0]])
    behaviour = np.array([[1.0, 0.0], [0.7, 0.3], [0.5, 0.5]])
    assert support_violation(target, behaviour) == pytest.approx(1 / 3)


def test_one_dominant_episode_and_estimated_propensities_are_warned_about():
    ratio = np.ones((300, 2))
    ratio[0] = 50.0  # w = 2500 against 299 episodes of weight 1: ESS ≈ 1.2, under 1% of 300
    ep = Episodes(np.zeros((300, 2)), ratio, np.ones((300, 2), bool))
    diag = weight_diagnostics(ep)
    assert diag["weight_max"] == 2500.0 and diag["horizon_max"] == 2
    diag.update(
        behaviour_source="bc_estimate",
        support_violation=0.05,
        fqe_validation_td_error=2.0,
        fqe_validation_target_var=1.0,
        cut_off_fraction=0.08,
    )
    text = " ".join(warnings_for(diag))
    assert "8.0% of episodes were cut off" in text
    assert "effective sample size" in text and "carries" in text
    assert "never-logged actions" in text and "behaviour cloning" in text
    assert "no better than a constant" in text
    healthy = weight_diagnostics(
        Episodes(np.zeros((100, 2)), np.ones((100, 2)), np.ones((100, 2), bool))
    )
    healthy.update(
        behaviour_source="logged",
        support_violation=0.0,
        fqe_validation_td_error=0.1,
        fqe_validation_target_var=1.0,
        cut_off_fraction=0.005,
    )
    assert warnings_for(healthy) == []
