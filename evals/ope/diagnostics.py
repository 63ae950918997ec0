"""Diagnostics that say whether an OPE estimate can be trusted, and warnings when it cannot."""

from __future__ import annotations

from typing import Any

import numpy as np

from evals.ope.episodes import Episodes

SUPPORT_EPS = 1e-6
MIN_ESS_FRACTION = 0.01
MAX_SUPPORT_VIOLATION = 0.01
MAX_WEIGHT_SHARE = 0.2
MAX_CUT_OFF_FRACTION = 0.01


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


def warnings_for(diag: dict[str, Any]) -> list[str]:
    """Human-readable reasons not to trust an importance-weighted estimate."""
    out = []
    if diag.get("ess_fraction", 1.0) < MIN_ESS_FRACTION:
        out.append(
            f"effective sample size {diag['ess']:.1f} is below {MIN_ESS_FRACTION:.0%} of "
            f"{diag['episodes']} episodes: IS/WIS/PDIS rest on a handful of episodes"
        )
    if diag.get("max_weight_share", 0.0) > MAX_WEIGHT_SHARE:
        out.append(
            f"one episode carries {diag['max_weight_share']:.0%} of the total weight: "
            "importance-weighted estimates are dominated by it"
        )
    if diag.get("support_violation", 0.0) > MAX_SUPPORT_VIOLATION:
        out.append(
            f"the target puts mass on never-logged actions in {diag['support_violation']:.1%} "
            "of states: importance weights cannot account for them; trust DM/DR only as far "
            "as the value model extrapolates"
        )
    td, spread = diag.get("fqe_validation_td_error"), diag.get("fqe_validation_target_var")
    if td is not None and spread and td > spread:
        out.append(
            f"FQE's validation TD error ({td:.3g}) exceeds the variance of its targets "
            f"({spread:.3g}): the value model fits no better than a constant; DM is unreliable"
        )
    if diag.get("cut_off_fraction", 0.0) > MAX_CUT_OFF_FRACTION:
        out.append(
            f"{diag['cut_off_fraction']:.1%} of episodes were cut off before they ended "
            "(truncated: the log window closed or a time limit hit): IS/WIS/PDIS/WPDIS count "
            "only their logged rewards and lean towards 0; DM/DR/WDR/MDR complete them with the "
            "value model"
        )
    if diag.get("behaviour_source") == "bc_estimate":
        out.append(
            "behaviour propensities are estimated by behaviour cloning (none were logged): "
            "weights inherit its calibration error"
        )
    return out
