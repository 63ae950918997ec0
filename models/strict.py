"""The base of every typed config (pipeline sections, algorithm, OPE and gate configs).

It lives at the bottom of the import graph (pydantic only) so that ``models``, ``evals`` and
``pipeline`` configs all derive from it without an upward import.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class StrictConfig(BaseModel):
    """Unknown keys rejected, no type coercion, defaults validated too, immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, strict=True)
