"""Which shipped candidate a production loop deploys: one rule, from the gate's decisions only."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any


def surest_gain(decision: Mapping[str, Any]) -> float:
    """The lower end of the interval of Δ on the decision's first whole-population success check
    of ``policy_value`` (−inf when it has none): how much better the candidate is at least."""
    for check in decision.get("checks", []):
        comparison = check.get("comparison") or {}
        if check.get("role") == "success" and check.get("metric") == "policy_value":
            low = comparison.get("ci_low")
            if isinstance(low, int | float) and math.isfinite(low):
                return float(low)
    return -math.inf


def choose_deployment(decisions: Mapping[str, Mapping[str, Any]]) -> str | None:
    """The candidate to deploy among those whose verdict is ``ship`` (None when none is): the
    one with the largest :func:`surest_gain`, ties to the first name in sorted order, so the
    choice rests on what the gate showed and never on a point estimate alone."""
    shipped = sorted(name for name, d in decisions.items() if d.get("verdict") == "ship")
    if not shipped:
        return None
    return max(shipped, key=lambda name: surest_gain(decisions[name]))  # first of ties
