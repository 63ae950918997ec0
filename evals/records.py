"""The metric record: the one shape in which every stage writes an estimate and the gate reads it.

shared/DESIGN.md "Estimates are records". Every record carries the same keys (null where they do
not apply), so a consumer never has to ask which writer made it; metric-specific fields (an
action distribution's shares, a snapshot's step) ride along as extra keys after them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator


class MetricRecord(BaseModel):
    """One estimate: its value, interval, what it was measured on, and how.

    ``samples`` is a path relative to the record's artifact to per-unit values (one row per
    held-out unit) that let a consumer pair two records and compute its own interval.
    Non-finite numbers are stored as null: JSON has no NaN.
    """

    model_config = ConfigDict(extra="allow", frozen=True)

    name: str
    value: float | None
    ci_low: float | None = None
    ci_high: float | None = None
    level: float | None = Field(None, gt=0, lt=1)
    method: str
    n: int = Field(ge=0)
    slice: dict[str, str] = Field(default_factory=dict)
    higher_is_better: bool | None = None
    policy: str | None = None
    target: str | None = None
    samples: str | None = None
    reliable: bool | None = None
    reason: str | None = None
    split: str | None = None

    @field_validator("value", "ci_low", "ci_high", mode="after")
    @classmethod
    def _finite_or_none(cls, number: float | None) -> float | None:
        return None if number is None or not math.isfinite(number) else number

    @property
    def extras(self) -> dict[str, Any]:
        """The metric-specific fields beyond the shared keys."""
        return dict(self.model_extra or {})

    def value_text(self, spec: str = ".4f") -> str:
        """The value formatted by ``spec`` for people; ``n/a`` where there is none."""
        return "n/a" if self.value is None else format(self.value, spec)

    def to_json(self) -> dict[str, Any]:
        """The record as a JSON object: every shared key, then the extra ones."""
        return self.model_dump(mode="json")


SHARED_KEYS: tuple[str, ...] = tuple(MetricRecord.model_fields)


class RecordError(ValueError):
    """A metrics file that does not hold metric records; the message names the file."""


def write_records(path: Path, records: Iterable[MetricRecord]) -> None:
    """Write ``records`` to ``path`` as a JSON list (``metrics.json``)."""
    rows = [record.to_json() for record in records]
    path.write_text(json.dumps(rows, indent=2, allow_nan=False) + "\n")


def read_records(path: Path) -> list[MetricRecord]:
    """The records of a ``metrics.json``; :class:`RecordError` naming the file and the first
    malformed record when it is not a list of metric records."""
    try:
        rows = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise RecordError(f"{path}: not a readable JSON file of metric records ({error})") from None
    if not isinstance(rows, list):
        raise RecordError(f"{path}: expected a JSON list of metric records")
    records = []
    for i, row in enumerate(rows):
        try:
            records.append(parse_record(row))
        except (ValidationError, TypeError) as error:
            raise RecordError(
                f"{path}: record {i} is not a metric record: {_first(error)}"
            ) from None
    return records


def parse_record(row: Mapping[str, Any]) -> MetricRecord:
    """One record from its JSON object (validated)."""
    if not isinstance(row, Mapping):
        raise TypeError(f"expected an object, got {type(row).__name__}")
    return MetricRecord.model_validate(dict(row))


def _first(error: Exception) -> str:
    if isinstance(error, ValidationError):
        detail = error.errors()[0]
        where = ".".join(str(part) for part in detail["loc"]) or "record"
        return f"{where}: {detail['msg']}"
    return str(error)
