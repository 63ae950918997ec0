"""Minimal collection at ingest: keyed pseudonyms, scrubbed free text, dropped fields."""

from __future__ import annotations

import hashlib
import hmac
import json
import os
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.compute as pc
import re2

from pipeline.errors import ExpectedError
from pipeline.io.validate import DEFAULT_MAX_DEPTH, nesting_depth
from pipeline.schemas import load_schema

ANON_PREFIX = "anon-"
ANON_HEX_CHARS = 24
KEY_ID_SALT = b"rlpipe-key-id"
KEY_ID_HEX_CHARS = 12
MEMO_ENTRIES = 8192
MEMO_TEXT_CHARS = 1024

_RE2_OPTIONS = re2.Options()
_RE2_OPTIONS.log_errors = False

SCRUB_FIELDS: dict[str, tuple[str, ...]] = {
    "interaction.step": ("observation.text", "action.text"),
    "interaction.outcome": (),
    "preference.pair": ("prompt", "chosen", "rejected"),
    "task.prompt": ("prompt", "answer"),
}


class PrivacyError(ExpectedError, ValueError):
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


def compile_linear(pattern: str) -> re2._Regexp:
    """``pattern`` compiled by RE2, whose matching time is linear in the text's length.

    Log text is untrusted: a backtracking engine spends time quadratic (or worse) in a long
    unbroken token on patterns like ``[a-z]+@...``. RE2 has no backreferences or lookaround;
    a pattern using them is refused (ValueError naming why).
    """
    try:
        return re2.compile(pattern, options=_RE2_OPTIONS)
    except re2.error as exc:
        why = exc.args[0].decode() if exc.args and isinstance(exc.args[0], bytes) else str(exc)
        raise ValueError(
            f"invalid regular expression for RE2, the linear-time engine scrubbing uses "
            f"(no backreferences or lookaround): {why}"
        ) from None


class Scrubber:
    """Replaces every match of each named pattern by ``[NAME]``, in the order given.

    Patterns run on RE2 (:func:`compile_linear`), so scrubbing is linear in the text length.
    One search for all patterns at once screens out clean text. ``counts`` accumulates the
    matches replaced per pattern name over all calls. Results are memoised per text, since
    snippets and completions recur across records: texts of up to ``MEMO_TEXT_CHARS``
    characters, ``MEMO_ENTRIES`` at a time.
    """

    def __init__(self, patterns: Mapping[str, str]) -> None:
        self.patterns = [
            (name, compile_linear(pattern), f"[{name.upper()}]".replace("\\", r"\\"))
            for name, pattern in patterns.items()
        ]
        self._any_pattern = "|".join(f"(?:{pattern})" for pattern in patterns.values())
        self._any = compile_linear(self._any_pattern)
        self.counts: Counter[str] = Counter()
        self._memo: dict[str, tuple[str, dict[str, int]]] = {}
        self._arrow_screen = bool(self.patterns) and _arrow_compiles(self._any_pattern)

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

    def scrub_array(self, texts: pa.Array) -> tuple[pa.Array, Counter[str]]:
        """A string column with every match replaced, and the matches per pattern (not
        added to ``counts``: the caller does, once the rows are kept).

        One pass of Arrow's RE2 over the column (the same engine and combined pattern as
        :meth:`scrub`'s screen) finds the texts with a match; only those are scrubbed one by
        one. Where Arrow cannot compile a pattern, each text is screened here instead."""
        found: Counter[str] = Counter()
        if not self.patterns or len(texts) == 0 or texts.null_count == len(texts):
            return texts, found
        if self._arrow_screen:
            hits = pc.match_substring_regex(texts, self._any_pattern).fill_null(False)
        else:
            found_any = self._any.search
            hits = pa.array([t is not None and found_any(t) is not None for t in texts.to_pylist()])
        rows = np.flatnonzero(hits.to_numpy(zero_copy_only=False))
        if not len(rows):
            return texts, found
        scrubbed = []
        for text in texts.take(rows).to_pylist():
            clean, matches = self._scrubbed(text)
            found.update(matches)
            scrubbed.append(clean)
        return pc.replace_with_mask(texts, hits, pa.array(scrubbed, pa.string())), found

    def _scrubbed(self, text: str) -> tuple[str, dict[str, int]]:
        """The scrubbed text and its matches per pattern."""
        matches: dict[str, int] = {}
        if not self.patterns or self._any.search(text) is None:
            return text, matches
        for name, regex, tag in self.patterns:
            text, n = regex.subn(tag, text)
            if n:
                matches[name] = n
        return text, matches


def _arrow_compiles(pattern: str) -> bool:
    """Whether Arrow's RE2 takes ``pattern`` (its RE2 may be older than the re2 module's)."""
    try:
        pc.match_substring_regex(pa.array([""], pa.string()), pattern)
    except pa.ArrowException:
        return False
    return True


_DELETE = object()


def without_surrogates(value: Any) -> Any:
    """A decoded JSON value with every lone surrogate in its strings (keys included) written
    as its escape (``\\ud800``). Only a lenient parser makes them (strict JSON decoders
    refuse the record first), and no UTF-8 consumer (RE2, HMAC, Arrow) can take one."""
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            return value.encode("utf-8", "backslashreplace").decode("utf-8")
        return value
    if isinstance(value, list):
        return [without_surrogates(item) for item in value]
    if isinstance(value, dict):
        return {without_surrogates(k): without_surrogates(v) for k, v in value.items()}
    return value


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


ID_FIELDS = ("user_id", "annotator_id")
QUARANTINE_PREFIX_CHARS = 256
QUARANTINE_MAX_RAW_BYTES = 1 << 20  # larger payloads keep a summary: the quarantine is no dump
QUARANTINE_ID_CHARS = 256
BINARY_FRACTION = 0.1
_ID_IN_TEXT = compile_linear(
    r"""(["']?(?:user_id|annotator_id)["']?\s*[:=]\s*)"""
    r"""(?:"((?:[^"\\]|\\.)*)(?:"|\z)|'([^'\n]*)(?:'|\z)|(-?[0-9][0-9.eE+-]*))"""
)


@dataclass(frozen=True)
class SafePayload:
    """A rejected payload as the quarantine may keep it.

    ``kept`` says what ``raw`` holds: ``"exact"`` (the bytes as logged, only with
    ``[ingest].quarantine_raw``), ``"sanitised"`` (the record re-encoded as JSON with its id
    fields anonymised and every string scrubbed), ``"summary"`` (nothing: the payload does not
    parse or is over ``QUARANTINE_MAX_RAW_BYTES``; ``prefix`` is its start with ids and
    secrets replaced, None for binary data) or
    ``"none"`` (no payload). ``size`` and ``sha256`` describe the bytes as logged.
    """

    raw: bytes | None
    kept: str
    prefix: str | None
    size: int | None
    sha256: str | None
    ids: tuple[str, ...] = ()


class QuarantineSanitiser:
    """Applies the datasets' privacy rules to quarantine rows, which would otherwise keep raw
    ids and secrets: id fields anonymised wherever readable, all text scrubbed, unparseable
    payloads reduced to length, hash and a scrubbed prefix (unless ``keep_raw``).

    ``key`` None (anonymisation off) keeps ids; ``scrubber`` None (scrubbing off) keeps text.
    """

    def __init__(
        self,
        key: bytes | None,
        scrubber: Scrubber | None,
        *,
        keep_raw: bool = False,
        max_depth: int = DEFAULT_MAX_DEPTH,
    ) -> None:
        self.key = key
        self.scrubber = scrubber
        self.keep_raw = keep_raw
        self.max_depth = max_depth

    def payload(self, raw: bytes | None) -> SafePayload:
        """What the quarantine keeps of ``raw``."""
        if raw is None:
            return SafePayload(None, "none", None, None, None)
        size, digest = len(raw), hashlib.sha256(raw).hexdigest()
        if self.keep_raw:
            return SafePayload(raw, "exact", None, size, digest)
        record = self._parsed(raw) if size <= QUARANTINE_MAX_RAW_BYTES else None
        if record is not None:
            ids: list[str] = []
            clean = self._clean(record, ids)
            data = json.dumps(clean, ensure_ascii=False, separators=(",", ":"), allow_nan=True)
            return SafePayload(data.encode("utf-8"), "sanitised", None, size, digest, tuple(ids))
        text = raw[:QUARANTINE_MAX_RAW_BYTES].decode("utf-8", errors="replace")
        if text.count("\ufffd") > BINARY_FRACTION * max(len(text), 1):
            return SafePayload(None, "summary", None, size, digest)
        ids = []
        text = self.text(self._ids_in_text(text, ids))
        return SafePayload(
            None, "summary", text[:QUARANTINE_PREFIX_CHARS], size, digest, tuple(ids)
        )

    def record_id(self, value: str | None) -> str | None:
        """A rejected record's id as the quarantine keeps it: scrubbed, at most
        ``QUARANTINE_ID_CHARS`` characters (an id can be as hostile as any field)."""
        return None if value is None else self.text(value[:QUARANTINE_ID_CHARS])

    def text(self, value: str, ids: Sequence[str] = ()) -> str:
        """``value`` scrubbed, with every raw id in ``ids`` replaced by its pseudonym."""
        if self.key is not None:
            for raw_id in sorted(set(ids), key=len, reverse=True):
                if raw_id:
                    value = value.replace(raw_id, anonymise(raw_id, self.key))
        return value if self.scrubber is None else self.scrubber.scrub(value)

    def _parsed(self, raw: bytes) -> Any:
        """The decoded JSON of ``raw`` (NaN literals allowed) within the depth limit, or None."""
        try:
            value = orjson.loads(raw)
        except orjson.JSONDecodeError:
            try:
                value = json.loads(raw.decode("utf-8"))
            except (ValueError, UnicodeDecodeError, RecursionError):
                return None
            if nesting_depth(value, self.max_depth) > self.max_depth:
                return None
            return without_surrogates(value)
        return value if nesting_depth(value, self.max_depth) <= self.max_depth else None

    def _pseudonym(self, value: Any, ids: list[str]) -> Any:
        if self.key is None or value is None:
            return value
        raw_id = value if isinstance(value, str) else json.dumps(value, allow_nan=True)
        ids.append(raw_id)
        return anonymise(raw_id, self.key)

    def _clean(self, value: Any, ids: list[str]) -> Any:
        """A copy of a decoded value (of bounded depth) with id fields anonymised at any depth
        and every string, keys included, scrubbed."""
        if isinstance(value, str):
            return self.text(value)
        if isinstance(value, list):
            return [self._clean(item, ids) for item in value]
        if isinstance(value, dict):
            out = {}
            for key, item in value.items():
                name = self.text(str(key))
                out[name] = (
                    self._pseudonym(item, ids) if key in ID_FIELDS else self._clean(item, ids)
                )
            return out
        return value

    def _ids_in_text(self, text: str, ids: list[str]) -> str:
        """``text`` with the values of id fields that appear in it (JSON or similar, possibly
        cut off) replaced by pseudonyms."""
        if self.key is None:
            return text

        def replace(match: Any) -> str:
            double, single, number = match.group(2), match.group(3), match.group(4)
            if double is not None:
                try:
                    value = json.loads(f'"{double}"')
                except ValueError:
                    value = double
                ids.extend({value, double})
                return f'{match.group(1)}"{anonymise(value, self.key)}"'
            value = single if single is not None else number
            ids.append(value)
            return f"{match.group(1)}'{anonymise(value, self.key)}'"

        return _ID_IN_TEXT.sub(replace, text)
