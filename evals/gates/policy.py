"""The gate policy: which metrics a candidate must improve, hold or stay above, and how sure the
gate must be (monograph §18.5: deploy iff M_j(θ_new) − M_j(θ_old) ≥ −ε_j for every guardrail j).

A policy is a list of checks, loaded from TOML (``[[checks]]`` tables) and validated strictly:
unknown keys, wrong types and out-of-range values are refused with the key path.
"""

from __future__ import annotations

import hashlib
import json
from typing import Literal

from pydantic import Field, model_validator

from models.strict import StrictConfig

Role = Literal["success", "guardrail", "floor", "drift"]
Area = Literal["Reward", "Quality", "Product", "Friction", "Systems", "Behaviour", "Slices"]
AREAS: tuple[str, ...] = Area.__args__  # type: ignore[attr-defined]
Severity = Literal["fail", "warn"]
Correction = Literal["holm", "bh"]
MarginKind = Literal["absolute", "relative"]

GATE_POLICY_VERSION = 1
# A bootstrap costs resamples × units per Δ; at 100,000 resamples the Monte Carlo error of a 5%
# tail is 0.07 percentage points, far below what moves a decision.
MAX_RESAMPLES = 100_000
MAX_UNITS = 10_000_000  # [simulate].sessions' bound: a threshold above it can never be met


class GateCheck(StrictConfig):
    """One check of the gate.

    ``success``: Δ = M(candidate) − M(baseline), sign-adjusted so that higher is better, must be
    significantly above ``margin`` (the least improvement worth shipping; 0 = any improvement);
    success checks are Holm-corrected together and at least one must pass.
    ``guardrail``: non-inferiority, the one-sided (1 − α) lower bound of Δ must be above
    −ε (ε = ``margin``, absolute or relative to |M(baseline)|); no multiplicity correction
    (a guardrail set passes only when every guardrail passes: intersection–union).
    ``floor``: the candidate alone, the lower bound of its metric above ``floor`` (below it for
    lower-is-better metrics).
    ``drift``: a drift statistic between candidate and baseline behaviour (PSI, JS) against the
    ``warn_at``/``fail_at`` thresholds.
    """

    name: str = Field(min_length=1, description="Identifier of the check, unique in the policy.")
    metric: str = Field(min_length=1, description="Metric record name, e.g. 'policy_value'.")
    estimator: str | None = Field(
        None,
        description="The record's method before '+' (e.g. 'mdr'); unset matches any one method.",
    )
    role: Role
    area: Area = Field("Reward", description="Scorecard area the check is shown under.")
    higher_is_better: bool | None = Field(
        None, description="Direction; unset takes the record's higher_is_better."
    )
    margin: float = Field(0.0, ge=0.0, description="ε of a guardrail, least gain of a success.")
    margin_kind: MarginKind = Field(
        "absolute", description="'relative': the margin is a fraction of |M(baseline)|."
    )
    floor: float | None = Field(None, description="The bound a floor check compares with.")
    alpha: float = Field(0.05, gt=0.0, le=0.5, description="One-sided error rate of the check.")
    severity: Severity = Field("fail", description="'warn': reported, never blocks.")
    required: bool = Field(
        True, description="A missing metric makes the decision inconclusive (else: skipped)."
    )
    when_present: bool = Field(
        False,
        description="Applies only where the data has the metric (the simulator's hidden truth): "
        "no record on any side it compares is 'not_applicable'; a record on one side only "
        "still leaves the check undecided, and the decision with it.",
    )
    require_reliable: bool = Field(
        True, description="A record marked reliable = false cannot decide (inconclusive)."
    )
    min_units: int = Field(
        30, ge=2, le=MAX_UNITS, description="Fewest units (episodes, prompts) to decide on."
    )
    slices: list[str] = Field(
        [], description="Slice keys checked value by value (columns of the per-unit samples)."
    )
    slice_min_units: int = Field(
        30, ge=2, le=MAX_UNITS, description="Fewest units of a slice value to check."
    )
    warn_at: float = Field(0.1, ge=0.0, description="Drift: warn at or above this value.")
    fail_at: float = Field(0.25, ge=0.0, description="Drift: fail at or above this value.")

    @model_validator(mode="after")
    def _role_fields(self) -> GateCheck:
        if self.role == "floor" and self.floor is None:
            raise ValueError(f"check {self.name!r}: role 'floor' needs a floor value")
        if self.role != "floor" and self.floor is not None:
            raise ValueError(f"check {self.name!r}: 'floor' is only for role 'floor'")
        if self.role == "drift" and self.fail_at < self.warn_at:
            raise ValueError(f"check {self.name!r}: fail_at must be >= warn_at")
        return self


class GatePolicy(StrictConfig):
    """A named, versioned list of checks and how they are combined."""

    version: int = Field(GATE_POLICY_VERSION, description="Gate policy format version.")
    name: str = Field("default", min_length=1, description="Name of this gate policy.")
    slice_correction: Correction = Field(
        "holm", description="Multiplicity correction over a check's slices: 'holm' or 'bh'."
    )
    resamples: int = Field(
        2000, ge=100, le=MAX_RESAMPLES, description="Bootstrap resamples of each Δ."
    )
    max_unit_share: float = Field(
        0.05,
        gt=0.0,
        le=1.0,
        description="With max_tail_ratio: a check whose one unit carries more than this share "
        "of Δ's variance (fewer than about 1/share units decide it) ...",
    )
    max_tail_ratio: float = Field(
        4.0,
        gt=0.0,
        description="... and its z² exceeds this many times 2·ln(n), what the largest of n "
        "normal draws reaches, is decided as heavy_tail_bound says: so heavy a tail that the "
        "bootstrap-t interval alone is not a confidence interval (evals.gates.stats.tail_ratio).",
    )
    heavy_tail_bound: Literal["catoni", "none"] = Field(
        "catoni",
        description="How a check whose per-unit values are that heavy-tailed may pass: "
        "'catoni', when Catoni's robust lower bound clears the threshold as well as the "
        "bootstrap-t one; 'none', never (inconclusive). A fail stays a fail either way.",
    )
    seed: int = Field(0, ge=0, description="Seed of the bootstrap.")
    checks: list[GateCheck] = Field(min_length=1, description="The checks, [[checks]] tables.")

    @model_validator(mode="after")
    def _unique_names(self) -> GatePolicy:
        if self.version != GATE_POLICY_VERSION:
            raise ValueError(f"version {self.version} is not supported ({GATE_POLICY_VERSION})")
        seen: set[str] = set()
        for check in self.checks:
            if check.name in seen:
                raise ValueError(f"two checks are named {check.name!r}")
            seen.add(check.name)
        return self

    def digest(self) -> str:
        """SHA-256 of the canonical JSON form: the policy a decision was made under."""
        text = json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()
