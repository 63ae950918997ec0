"""Record kinds and their JSON Schemas (``datasets/schemas`` is the single source of truth)."""

from __future__ import annotations

import json
import os
from functools import cache
from pathlib import Path
from typing import Any

from jsonschema import Draft202012Validator

RECORD_KINDS: tuple[str, ...] = (
    "interaction.step",
    "interaction.outcome",
    "preference.pair",
    "task.prompt",
)


def schemas_dir() -> Path:
    """Directory holding ``<kind>.schema.json``; ``RLPIPE_SCHEMAS`` overrides the repo default."""
    override = os.environ.get("RLPIPE_SCHEMAS")
    if override:
        return Path(override)
    return Path(__file__).resolve().parent.parent / "datasets" / "schemas"


@cache
def load_schema(kind: str) -> dict[str, Any]:
    """The JSON Schema of a record kind, e.g. ``load_schema("interaction.step")``."""
    if kind not in RECORD_KINDS:
        raise KeyError(f"unknown record kind {kind!r}; known kinds: {', '.join(RECORD_KINDS)}")
    path = schemas_dir() / f"{kind}.schema.json"
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


@cache
def validator(kind: str) -> Draft202012Validator:
    """A compiled validator for one record kind."""
    schema = load_schema(kind)
    Draft202012Validator.check_schema(schema)
    return Draft202012Validator(schema)


def schema_version(kind: str) -> int:
    """The version number a schema declares in ``x-version``."""
    return int(load_schema(kind)["x-version"])
