"""Diagnostics that say whether an OPE estimate can be trusted, and warnings when it cannot."""

from __future__ import annotations

from typing import Any

import numpy as np

from evals.ope.config import TrustConfig
from evals.ope.episodes import Episodes

SUPPORT_EPS = 1e-6
IMPORTANCE_ESTIMATORS = frozenset({"is", "wis", "pdis", "wpdis"})
PATH_WEIGHT_ESTIMATORS = IMPORTANCE_ESTIMATORS | {"dr", "wdr", "dr_tuned", "switch_dr"}
RATIO_ESTIMATORS = PATH_WEIGHT_ESTIMATORS | {"mdr"}
MODEL_ESTIMATORS = frozenset({"dm", "dr", "wdr", "dr_tuned", "mdr", "switch_dr"})
DM_INTERVAL_REASON = (
    "DM's interval bootstraps episodes around one fitted FQE model and ignores that model's "
    "error: it is far too narrow to be a confidence interval"
)
IS_INTERVAL_REASON = (
    "trajectory IS's bootstrap interval misses its skewed sampling distribution and "
    "under-covers at any effective sample size"
)
WEIGHTED_INTERVAL_REASON = (
    "an importance-sampling estimate without a value model has a skewed sampling distribution "
    "its bootstrap interval misses: end to end, 83–88% of such 95% intervals covered the truth "
    "even at an effective sample size of 10% or more"
)
NO_INTERVAL = {
    "dm": DM_INTERVAL_REASON,
    "is": IS_INTERVAL_REASON,
    "wis": WEIGHTED_INTERVAL_REASON,
    "pdis": WEIGHTED_INTERVAL_REASON,
    "wpdis": WEIGHTED_INTERVAL_REASON,
}


def effective_sample_size(weights: np.ndarray) -> float:
    """Kish's ESS = (Σ w)² / Σ w² of the episode weights: n for equal weights, 1 when one
    episode carries all the weight."""
    total = weights.sum()
    squares = (weights**2).sum()
    return float(total**2 / squares) if squares > 0 else 0.0


def support_violation(target_probs: np.ndarray, behaviour_probs: np.ndarray) -> float:
    """Fraction of logged states where the target puts mass (> ε) on an action the behaviour
    never takes (probability ≤ ε): there no importance weight can be right."""
    unsupported = (target_probs > SUPPORT_EPS) & (behaviour_probs <= SUPPORT_EPS)
    return float(unsupported.any(1).mean())


def weight_diagnostics(ep: Episodes) -> dict[str, float]:
    """Trajectory weights w_{T_i}: ESS, its fraction of n, max, percentiles, largest share."""
    w = ep.cumulative_weights()[:, -1]
    ess = effective_sample_size(w)
    return {
        "episodes": ep.n,
        "horizon_max": int(ep.mask.sum(1).max(initial=0)),
        "horizon_mean": float(ep.mask.sum(1).mean()) if ep.n else 0.0,
        "ess": ess,
        "ess_fraction": ess / ep.n if ep.n else 0.0,
        "weight_max": float(w.max(initial=0.0)),
        "weight_p50": float(np.percentile(w, 50)) if ep.n else 0.0,
        "weight_p90": float(np.percentile(w, 90)) if ep.n else 0.0,
        "weight_p99": float(np.percentile(w, 99)) if ep.n else 0.0,
        "max_weight_share": float(w.max() / w.sum()) if w.sum() > 0 else 1.0,
    }


def _ess_problem(diag: dict[str, Any], trust: TrustConfig) -> str | None:
    found = []
    if diag.get("ess_fraction", 1.0) < trust.min_ess_fraction:
        found.append(
            f"effective sample size {diag['ess']:.1f} is below {trust.min_ess_fraction:.0%} of "
            f"{diag['episodes']} episodes"
        )
    if diag.get("max_weight_share", 0.0) > trust.max_weight_share:
        found.append(f"one episode carries {diag['max_weight_share']:.0%} of the total weight")
    return ", and ".join(found) or None


def _support_problem(diag: dict[str, Any], trust: TrustConfig) -> str | None:
    if diag.get("support_violation", 0.0) > trust.max_support_violation:
        return (
            f"the target puts mass on never-logged actions in {diag['support_violation']:.1%} "
            "of states"
        )
    return None


def _cut_off_problem(diag: dict[str, Any], trust: TrustConfig) -> str | None:
    if diag.get("cut_off_fraction", 0.0) > trust.max_cut_off_fraction:
        return f"{diag['cut_off_fraction']:.1%} of episodes were cut off before they ended"
    return None


def _fqe_problem(diag: dict[str, Any]) -> str | None:
    td, spread = diag.get("fqe_validation_td_error"), diag.get("fqe_validation_target_var")
    if td is not None and spread and td > spread:
        return f"FQE's validation TD error ({td:.3g}) exceeds the variance of its targets"
    return None


def reliability(
    estimator: str, diag: dict[str, Any], trust: TrustConfig | None = None
) -> tuple[bool, str | None]:
    """Whether ``estimator``'s interval can be trusted given the diagnostics of its target, and
    if not, why (the problems joined by '; ').

    Each estimator answers for the diagnostics it depends on: path weights (ESS, one episode's
    weight share) for IS/WIS/PDIS/WPDIS/DR/WDR/DR_TUNED/SWITCH_DR; support of the importance
    ratios for those and MDR; cut-off episodes for the IS family, which cannot complete them;
    FQE's fit for DM/DR/WDR/DR_TUNED/MDR/SWITCH_DR. The estimators of :data:`NO_INTERVAL` are
    never reliable, by the end-to-end calibration of ``bench/ope_accuracy.py --refit`` (every
    model refitted on each of 50 fresh simulator logs, 200 records per estimator): DM, whose
    bootstrap holds the fitted FQE model fixed (74% of its 95% intervals covered the truth; 0 of
    9 targets on a finite MDP, issue 16), trajectory IS (50%), and WIS, PDIS and WPDIS (84%,
    88%, 83% of the 82 records with ESS ≥ 10%; 72–83% on the 18 draws that tested a 20% rule
    chosen on the first 32). The estimators with a value model, DR, WDR, tuned DR and MDR,
    covered 94%, 90%, 98% and 92% of their reliable records.
    """
    trust = trust or TrustConfig()
    problems = [NO_INTERVAL.get(estimator)]
    if estimator in PATH_WEIGHT_ESTIMATORS:
        problems.append(_ess_problem(diag, trust))
    if estimator in RATIO_ESTIMATORS:
        problems.append(_support_problem(diag, trust))
    if estimator in IMPORTANCE_ESTIMATORS:
        problems.append(_cut_off_problem(diag, trust))
    if estimator in MODEL_ESTIMATORS:
        problems.append(_fqe_problem(diag))
    found = [p for p in problems if p is not None]
    return not found, "; ".join(found) or None


def warnings_for(diag: dict[str, Any], trust: TrustConfig | None = None) -> list[str]:
    """Human-readable reasons not to trust an estimate, with the estimators each concerns."""
    trust = trust or TrustConfig()
    out = []
    ess = _ess_problem(diag, trust)
    if ess is not None:
        out.append(f"{ess}: IS/WIS/PDIS and DR/WDR rest on a handful of episodes")
    support = _support_problem(diag, trust)
    if support is not None:
        out.append(
            f"{support}: importance weights cannot account for them; trust DM/DR only as far "
            "as the value model extrapolates"
        )
    fqe = _fqe_problem(diag)
    if fqe is not None:
        out.append(f"{fqe}: the value model fits no better than a constant; DM is unreliable")
    cut = _cut_off_problem(diag, trust)
    if cut is not None:
        out.append(
            f"{cut} (truncated: the log window closed or a time limit hit): IS/WIS/PDIS/WPDIS "
            "count only their logged rewards and lean towards 0; DM/DR/WDR/MDR complete them "
            "with the value model"
        )
    if diag.get("behaviour_source") == "bc_estimate":
        out.append(
            "behaviour propensities are estimated by behaviour cloning (none were logged): "
            "weights inherit its calibration error"
        )
    return out
