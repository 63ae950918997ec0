"""Minimal collection at ingest: keyed pseudonyms, scrubbed free text, dropped fields."""

from __future__ import annotations

import hashlib
import hmac
import os
import re
from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any

from pipeline.schemas import load_schema

ANON_PREFIX = "anon-"
ANON_HEX_CHARS = 24
KEY_ID_SALT = b"rlpipe-key-id"
KEY_ID_HEX_CHARS = 12
MEMO_ENTRIES = 8192
MEMO_TEXT_CHARS = 1024

SCRUB_FIELDS: dict[str, tuple[str, ...]] = {
    "interaction.step": ("observation.text", "action.text"),
    "interaction.outcome": (),
    "preference.pair": ("prompt", "chosen", "rejected"),
    "task.prompt": ("prompt", "answer"),
}


class PrivacyError(ValueError):
    """Ingest cannot honour the privacy settings (e.g. anonymisation without a key)."""


def anonymise(value: str, key: bytes) -> str:
    """``"anon-"`` + the first 24 hex digits of HMAC-SHA256(key, value): keyed, deterministic."""
    digest = hmac.new(key, value.encode("utf-8"), hashlib.sha256).hexdigest()
    return ANON_PREFIX + digest[:ANON_HEX_CHARS]


def anonymisation_key(env_var: str, enabled: bool) -> bytes | None:
    """The anonymisation key from ``os.environ[env_var]``, or None when anonymisation is off."""
    if not enabled:
        return None
    value = os.environ.get(env_var, "")
    if not value.strip():
        raise PrivacyError(
            f"ingest refuses to run without an anonymisation key: set the environment variable "
            f"{env_var} or set `anonymise = false` in [ingest] explicitly"
        )
    return value.encode("utf-8")


def key_fingerprint(key: bytes | None) -> str:
    """A short non-reversible id of the key (``"none"`` without one), for artifact fingerprints."""
    if key is None:
        return "none"
    return hashlib.sha256(KEY_ID_SALT + key).hexdigest()[:KEY_ID_HEX_CHARS]


class Scrubber:
    """Replaces every match of each named pattern by ``[NAME]``, in the order given.

    ``counts`` accumulates the matches replaced per pattern name over all calls. Results are
    memoised per text, since snippets and completions recur across records: texts of up to
    ``MEMO_TEXT_CHARS`` characters, ``MEMO_ENTRIES`` at a time.
    """

    def __init__(self, patterns: Mapping[str, str]) -> None:
        self.patterns = [
            (name, re.compile(pattern), f"[{name.upper()}]".replace("\\", r"\\"))
            for name, pattern in patterns.items()
        ]
        self.counts: Counter[str] = Counter()
        self._memo: dict[str, tuple[str, dict[str, int]]] = {}

    def scrub(self, text: str) -> str:
        """``text`` with every match replaced by its pattern's tag."""
        found = self._memo.get(text)
        if found is None:
            found = self._scrubbed(text)
            if len(text) <= MEMO_TEXT_CHARS:
                if len(self._memo) >= MEMO_ENTRIES:
                    self._memo.clear()
                self._memo[text] = found
        scrubbed, matches = found
        if matches:
            self.counts.update(matches)
        return scrubbed

    def _scrubbed(self, text: str) -> tuple[str, dict[str, int]]:
        """The scrubbed text and its matches per pattern; ``search`` is cheaper than a
        ``subn`` that finds nothing, and most text is clean."""
        matches = {}
        for name, regex, tag in self.patterns:
            if regex.search(text) is not None:
                text, matches[name] = regex.subn(tag, text)
        return text, matches


_DELETE = object()


def _holder(record: dict[str, Any], parts: Sequence[str]) -> dict[str, Any] | None:
    """The dict holding the leaf of a dotted path (split into ``parts``), or None if absent."""
    node: Any = record
    for key in parts[:-1]:
        node = node.get(key)
        if not isinstance(node, dict):
            return None
    return node if parts[-1] in node else None


def _replaced(record: dict[str, Any], parts: Sequence[str], value: Any) -> dict[str, Any]:
    """A copy of ``record`` with the dicts along ``parts`` copied and the leaf set to ``value``
    (deleted for ``_DELETE``); the leaf must exist."""
    out = dict(record)
    node = out
    for key in parts[:-1]:
        node[key] = dict(node[key])
        node = node[key]
    if value is _DELETE:
        del node[parts[-1]]
    else:
        node[parts[-1]] = value
    return out


def drop_fields(record: dict[str, Any], paths: Sequence[str]) -> dict[str, Any]:
    """A copy of ``record`` without the dotted ``paths``; absent paths are ignored."""
    out = dict(record)
    for path in paths:
        parts = path.split(".")
        if _holder(out, parts) is not None:
            out = _replaced(out, parts, _DELETE)
    return out


def _required_paths(schema: dict[str, Any], prefix: str = "") -> set[str]:
    """Dotted paths of the properties that their enclosing object requires, at any depth."""
    required = set()
    names = set(schema.get("required", ()))
    for name, child in schema.get("properties", {}).items():
        path = f"{prefix}{name}"
        if name in names:
            required.add(path)
        if isinstance(child, dict):
            required |= _required_paths(child, f"{path}.")
    return required


def validate_drop_fields(kind: str, paths: Sequence[str]) -> None:
    """Raise ValueError naming every path in ``paths`` that the kind's schema requires."""
    required = _required_paths(load_schema(kind))
    refused = [path for path in paths if path in required]
    if refused:
        raise ValueError(
            f"drop_fields: {', '.join(refused)} required by the {kind} schema "
            f"and cannot be dropped; only optional fields can"
        )


_SCRUB_PARTS = {kind: [path.split(".") for path in paths] for kind, paths in SCRUB_FIELDS.items()}


def scrub_record(kind: str, record: dict[str, Any], scrubber: Scrubber) -> dict[str, Any]:
    """``record`` with the kind's free-text fields scrubbed: a copy if any text changed
    (``record`` itself is never modified)."""
    out = record
    for parts in _SCRUB_PARTS[kind]:
        holder = _holder(out, parts)
        text = None if holder is None else holder[parts[-1]]
        if isinstance(text, str):
            scrubbed = scrubber.scrub(text)
            if scrubbed != text:
                out = _replaced(out, parts, scrubbed)
    return out
