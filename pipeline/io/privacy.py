"""Minimal collection at ingest: keyed pseudonyms, scrubbed free text, dropped fields."""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import re
import unicodedata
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

    def scrub_array(
        self, texts: pa.Array, hits: np.ndarray | None = None
    ) -> tuple[pa.Array, Counter[str]]:
        """A string column with every match replaced, and the matches per pattern (not
        added to ``counts``: the caller does, once the rows are kept).

        :meth:`matching` finds the texts with a match (``hits``, where the caller has
        screened them already); only those are scrubbed one by one."""
        found: Counter[str] = Counter()
        if hits is None:
            hits = self.matching(texts)
        rows = np.flatnonzero(hits)
        if not len(rows):
            return texts, found
        scrubbed = []
        for text in texts.take(pa.array(rows, pa.int64())).to_pylist():
            clean, matches = self._scrubbed(text)
            found.update(matches)
            scrubbed.append(clean)
        return pc.replace_with_mask(texts, pa.array(hits), pa.array(scrubbed, pa.string())), found

    def matching(self, texts: pa.Array) -> np.ndarray:
        """Which texts of a string column (null: none) hold a match of any pattern.

        One pass of Arrow's RE2 over the column (the same engine and combined pattern as
        :meth:`scrub`'s screen); where Arrow cannot compile a pattern, each text is screened
        here instead."""
        if not self.patterns or len(texts) == 0 or texts.null_count == len(texts):
            return np.zeros(len(texts), dtype=bool)
        if self._arrow_screen:
            hits = pc.match_substring_regex(texts, self._any_pattern).fill_null(False)
            return hits.to_numpy(zero_copy_only=False)
        return np.fromiter(
            (t is not None and self._any.search(t) is not None for t in texts.to_pylist()),
            dtype=bool,
            count=len(texts),
        )

    def found(self, text: str) -> bool:
        """Whether ``text`` holds a match of any pattern, decided as :meth:`matching` decides
        for a column: one identifier is judged alike wherever it appears."""
        return bool(self.matching(pa.array([text], pa.string()))[0])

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


def scrub_record(
    kind: str,
    record: dict[str, Any],
    scrubber: Scrubber,
    changed: Counter[str] | None = None,
) -> dict[str, Any]:
    """``record`` with the kind's free-text fields scrubbed: a copy if any text changed
    (``record`` itself is never modified). ``changed`` counts the fields scrubbed, by path."""
    out = record
    for path, parts in zip(SCRUB_FIELDS[kind], _SCRUB_PARTS[kind], strict=True):
        holder = _holder(out, parts)
        text = None if holder is None else holder[parts[-1]]
        if isinstance(text, str):
            scrubbed = scrubber.scrub(text)
            if scrubbed != text:
                out = _replaced(out, parts, scrubbed)
                if changed is not None:
                    changed[path] += 1
    return out


# The string fields that join or group records (``slices``: its keys and values). One that
# matches a scrub pattern is replaced whole by its keyed hash, so that it still joins and
# groups: scrubbing would merge distinct ids into one ``[NAME]``.
IDENTIFIER_FIELDS: dict[str, tuple[str, ...]] = {
    "interaction.step": ("event_id", "episode_id", "checkpoint", "slices"),
    "interaction.outcome": ("event_id",),
    "preference.pair": ("pair_id", "prompt_id"),
    "task.prompt": ("prompt_id", "task_type"),
}

ID_FIELDS = ("user_id", "annotator_id")
QUARANTINE_PREFIX_CHARS = 256
QUARANTINE_MAX_RAW_BYTES = 1 << 20  # larger payloads keep a summary: the quarantine is no dump
QUARANTINE_ID_CHARS = 256
# an id field's name in any case, with or without a separator: user_id, userId, "User ID"
_ID_NAME = compile_linear(r"(?i)(?:user|annotator)[\s_.\-]*id")
_ID_KEYS = frozenset(name.replace("_", "") for name in ID_FIELDS)


def _id_key(key: str) -> tuple[bool, bool]:
    """Whether a (decoded) key names an id field: exactly (``user_id``, ``userId``, ``User ID``)
    and at all (``raw_user_id`` too), in any case, separators and Unicode compatibility form."""
    name = unicodedata.normalize("NFKC", key)
    exact = "".join(ch for ch in name if ch.isalnum()).casefold() in _ID_KEYS
    return exact, exact or _ID_NAME.search(name) is not None


@dataclass(frozen=True)
class SafePayload:
    """A rejected payload as the quarantine may keep it.

    ``kept`` says what ``raw`` holds: ``"exact"`` (the bytes as logged, only with
    ``[ingest].quarantine_raw``), ``"sanitised"`` (the record re-encoded as JSON with its id
    values replaced by keyed hashes and every string scrubbed), ``"summary"`` (nothing:
    the payload does not parse, or its sanitised JSON is over ``QUARANTINE_MAX_RAW_BYTES``,
    when ``prefix`` holds its first ``QUARANTINE_PREFIX_CHARS`` characters) or ``"none"``
    (no payload). ``size`` and ``sha256`` (keyed: :meth:`QuarantineSanitiser.digest`) describe
    the bytes as logged; ``ids`` are the raw ids found, to be replaced wherever else they
    might appear.
    """

    raw: bytes | None
    kept: str
    prefix: str | None
    size: int | None
    sha256: str | None
    ids: tuple[str, ...] = ()


class QuarantineSanitiser:
    """Applies the datasets' privacy rules to quarantine rows, which would otherwise keep raw
    ids and secrets. Only what is proven clean is kept: of a JSON object, a copy with every
    value under a key naming an id field (any case and separator, at any depth, any type)
    replaced by its keyed hash and every other string scrubbed; of any other payload (cut,
    not UTF-8, plain text, not an object), only its length and keyed digest. ``keep_raw``
    keeps the exact bytes instead.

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
        size, digest = len(raw), self.digest(raw)
        if self.keep_raw:
            return SafePayload(raw, "exact", None, size, digest)
        record = self._parsed(raw)
        if record is None:
            return SafePayload(None, "summary", None, size, digest)
        ids: list[str] = []
        clean = self._clean(record, ids)
        data = json.dumps(clean, ensure_ascii=False, separators=(",", ":"), allow_nan=True)
        encoded = data.encode("utf-8")
        if len(encoded) <= QUARANTINE_MAX_RAW_BYTES:
            return SafePayload(encoded, "sanitised", None, size, digest, tuple(ids))
        prefix = self.text(data[:QUARANTINE_PREFIX_CHARS])  # a cut can make a new match
        return SafePayload(None, "summary", prefix, size, digest, tuple(ids))

    def digest(self, raw: bytes) -> str:
        """Hex HMAC-SHA256 of ``raw`` under the key (SHA-256 without one): a digest of a
        short payload such as ``user_id=alice`` must not be open to a dictionary attack."""
        if self.key is None:
            return hashlib.sha256(raw).hexdigest()
        return hmac.new(self.key, raw, hashlib.sha256).hexdigest()

    def record_id(self, value: str | None) -> str | None:
        """A rejected record's id as the quarantine keeps it: its keyed hash where it matches
        a scrub pattern (as the datasets keep it, :data:`IDENTIFIER_FIELDS`), else at most
        ``QUARANTINE_ID_CHARS`` characters, scrubbed (without a key)."""
        if value is None:
            return None
        if self.key is not None and self.scrubber is not None and self.scrubber.found(value):
            return anonymise(value, self.key)
        return self.text(value[:QUARANTINE_ID_CHARS])

    def text(self, value: str, ids: Sequence[str] = ()) -> str:
        """``value`` scrubbed, with every raw id in ``ids`` replaced by its pseudonym (in one
        pass, longest first: a short id is never replaced inside a pseudonym)."""
        present = sorted({i for i in ids if i and i in value}, key=len, reverse=True)
        if self.key is not None and present:
            found = re.compile("|".join(map(re.escape, present)))
            value = found.sub(lambda match: anonymise(match.group(), self.key), value)
        return value if self.scrubber is None else self.scrubber.scrub(value)

    def _parsed(self, raw: bytes) -> dict[str, Any] | None:
        """The JSON object in ``raw`` (NaN literals allowed) within the depth limit, or None:
        a payload of another JSON type is no record, whose fields could be told apart."""
        try:
            value = orjson.loads(raw)
        except orjson.JSONDecodeError:
            try:
                value = without_surrogates(json.loads(raw.decode("utf-8")))
            except (ValueError, UnicodeDecodeError, RecursionError):
                return None
        if not isinstance(value, dict) or nesting_depth(value, self.max_depth) > self.max_depth:
            return None
        return value

    def _pseudonym(self, value: Any, ids: list[str]) -> Any:
        """An id field's value (any type) as its keyed hash; scrubbed without a key."""
        if self.key is None:
            return self._clean(value, ids)
        if value is None:
            return value
        raw_id = value if isinstance(value, str) else json.dumps(value, allow_nan=True)
        ids.append(raw_id)
        return anonymise(raw_id, self.key)

    def _clean(self, value: Any, ids: list[str]) -> Any:
        """A copy of a decoded value (of bounded depth) with the values of id fields
        anonymised at any depth and every string scrubbed. A key is scrubbed too; one that
        names an id field among other text (``raw_user_id``) is itself hashed."""
        if isinstance(value, str):
            return self.text(value)
        if isinstance(value, list):
            return [self._clean(item, ids) for item in value]
        if isinstance(value, dict):
            out = {}
            for key, item in value.items():
                name = str(key)
                exact, id_named = _id_key(name)
                safe_name = (
                    self._pseudonym(name, ids) if id_named and not exact else self.text(name)
                )
                out[safe_name] = self._pseudonym(item, ids) if id_named else self._clean(item, ids)
            return out
        return value
