"""Record validation for ingest: parse a payload, check it against its kind's schema and rules.

A rejected record raises :class:`Rejection` with a stable reason code. Checks run in a fixed
order so that a record with several problems always gets the same code: parsing
(``invalid_utf8``, ``invalid_json``; ``too_deep`` for JSON nested past what a parser takes), then
``too_deep`` (objects and arrays nested past ``max_depth``), then ``field_too_long`` (a string
longer than ``max_field_chars``), then ``non_finite_number``, then ``schema_violation``,
then the semantic rules of the kind (``float32_out_of_range``, ``missing_action``,
``propensity_out_of_range``, ``action_probs_invalid``, ``timestamp_out_of_range``).

The structural schema is the kind's JSON Schema less the range rules that a more specific
code owns (``propensity > 0`` and ``action_probs`` entries in [0, 1]), which the semantic
rules enforce instead. A record is first checked against it by msgspec in one C call
(:mod:`pipeline.io.schema_structs`); only a record that check does not confirm goes to the
precise path: fastjsonschema (number arrays checked for type and finiteness in one C-level
pass rather than item by item), which decides and explains every structural failure.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Callable, Iterable, Sequence
from datetime import UTC, datetime
from functools import cache
from numbers import Integral, Real
from typing import Any

import fastjsonschema
import numpy as np
import orjson
import pyarrow as pa

from pipeline.io.reasons import (
    ACTION_PROBS_INVALID,
    FIELD_TOO_LONG,
    FLOAT32_OUT_OF_RANGE,
    INVALID_JSON,
    INVALID_UTF8,
    MISSING_ACTION,
    NON_FINITE_NUMBER,
    PROPENSITY_OUT_OF_RANGE,
    SCHEMA_VIOLATION,
    TIMESTAMP_OUT_OF_RANGE,
    TOO_DEEP,
)
from pipeline.io.schema_structs import RecordType, conformance_check
from pipeline.schemas import load_schema

DEFAULT_MAX_DEPTH = 32
DEFAULT_MAX_FIELD_CHARS = 1_000_000

PROBS_SUM_TOLERANCE = 1e-6
PROPENSITY_TOLERANCE = 1e-9
# The least magnitude that float32 rounds to infinity: its largest finite value plus half a
# unit in the last place (a tie rounds to even, which is up).
FLOAT32_OVERFLOW = 2.0**128 - 2.0**103

STEP = "interaction.step"
OUTCOME = "interaction.outcome"
PAIR = "preference.pair"
PROMPT = "task.prompt"

_OWNED_RULES: dict[str, tuple[tuple[str, ...], ...]] = {
    STEP: (
        ("properties", "propensity", "exclusiveMinimum"),
        ("properties", "action_probs", "items", "minimum"),
        ("properties", "action_probs", "items", "maximum"),
    ),
}
_NUMBER_ARRAYS: dict[str, tuple[tuple[str, ...], ...]] = {
    STEP: (
        ("properties", "observation", "properties", "features", "items"),
        ("properties", "action", "properties", "vector", "items"),
        ("properties", "action_probs", "items"),
    ),
}
_NUMBER_ITEMS = {"type": "number"}
_NUMBER_TYPES = frozenset((int, float))
_BRIEF_CHARS = 80


class Rejection(Exception):
    """Why a record was refused: a stable ``code`` and a ``message`` naming the field."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(code, message)
        self.code = code
        self.message = message

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"


def iso_to_ns(text: str) -> int:
    """Nanoseconds since the Unix epoch of an ISO-8601 time; a time without zone is UTC."""
    moment = datetime.fromisoformat(text.replace("Z", "+00:00"))
    if moment.tzinfo is None:
        moment = moment.replace(tzinfo=UTC)
    delta = moment - datetime(1970, 1, 1, tzinfo=UTC)
    return (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1_000


def parse_payload(
    payload: bytes | dict[str, Any], max_depth: int = DEFAULT_MAX_DEPTH
) -> dict[str, Any]:
    """The record in a payload: JSON bytes (strict, UTF-8, an object) or a decoded mapping.

    A decoded mapping deeper than ``max_depth`` is ``too_deep``; JSON bytes are checked for
    depth by the validator, once their structure is in doubt.
    """
    if isinstance(payload, dict):
        check_depth(payload, max_depth)
        _reject_non_finite(payload)
        return payload
    try:
        record = orjson.loads(payload)
    except orjson.JSONDecodeError as exc:
        raise _parse_failure(bytes(payload), exc, max_depth) from None
    if type(record) is not dict:
        raise Rejection(INVALID_JSON, f"payload is a JSON {_json_type(record)}, not an object")
    return record


def _parse_failure(payload: bytes, exc: orjson.JSONDecodeError, max_depth: int) -> Rejection:
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as bad:
        byte = payload[bad.start]
        return Rejection(
            INVALID_UTF8, f"payload is not UTF-8: byte 0x{byte:02x} at offset {bad.start}"
        )
    if str(exc).startswith("depth limit exceeded"):
        return Rejection(TOO_DEEP, f"payload nests more than {max_depth} levels deep ({exc})")
    try:
        lenient = json.loads(text)
    except RecursionError:
        return Rejection(TOO_DEEP, f"payload nests more than {max_depth} levels deep")
    except ValueError:
        return Rejection(INVALID_JSON, f"payload is not valid JSON: {exc}")
    try:
        check_depth(lenient, max_depth)
    except Rejection as rej:
        return rej
    found = non_finite_path(lenient)
    if found is not None:
        path, value = found
        return Rejection(NON_FINITE_NUMBER, _non_finite_message(path, value))
    return Rejection(INVALID_JSON, f"payload is not valid JSON: {exc}")


def nesting_depth(value: Any, limit: int) -> int:
    """Levels of objects and arrays in a decoded value (a scalar is 0), counted level by level
    without recursion and only up to ``limit + 1``: enough to say that ``value`` is too deep."""
    depth = 0
    level = [value]
    while depth <= limit:
        containers = [item for item in level if isinstance(item, (dict, list, tuple))]
        if not containers:
            break
        depth += 1
        level = [child for c in containers for child in (c.values() if isinstance(c, dict) else c)]
    return depth


def check_depth(value: Any, max_depth: int) -> None:
    """Raise ``too_deep`` when ``value`` nests objects and arrays more than ``max_depth`` deep."""
    if nesting_depth(value, max_depth) > max_depth:
        raise Rejection(TOO_DEEP, f"record nests more than {max_depth} levels of objects/arrays")


def long_string_path(value: Any, max_chars: int) -> tuple[str, int] | None:
    """``(dotted path, length)`` of the first string (key or value) longer than ``max_chars``
    in a decoded value of bounded depth, else None."""
    stack: list[tuple[str, Any]] = [("", value)]
    while stack:
        path, item = stack.pop()
        if isinstance(item, str):
            if len(item) > max_chars:
                return path or "record", len(item)
        elif isinstance(item, dict):
            for key, child in item.items():
                if isinstance(key, str) and len(key) > max_chars:
                    return (path or "record") + " (a key)", len(key)
                stack.append((f"{path}.{key}" if path else str(key), child))
        elif isinstance(item, (list, tuple)):
            stack.extend((f"{path}[{i}]", child) for i, child in enumerate(item))
    return None


def _json_type(value: Any) -> str:
    if isinstance(value, list):
        return "array"
    if isinstance(value, str):
        return "string"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    return "number"


def non_finite_path(value: Any, path: str = "") -> tuple[str, float] | None:
    """``(dotted path, value)`` of the first NaN or infinity in a decoded value, else None."""
    if isinstance(value, float):
        return None if math.isfinite(value) else (path, value)
    if isinstance(value, dict):
        for key, item in value.items():
            found = non_finite_path(item, f"{path}.{key}" if path else str(key))
            if found is not None:
                return found
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            found = non_finite_path(item, f"{path}[{i}]")
            if found is not None:
                return found
    return None


def _non_finite_message(path: str, value: float) -> str:
    if not path:
        return "payload contains NaN/Infinity"
    return f"{path}: {value!r} is not a finite number"


def _reject_non_finite(record: Any) -> None:
    found = non_finite_path(record)
    if found is not None:
        raise Rejection(NON_FINITE_NUMBER, _non_finite_message(*found))


def _step_numbers(record: dict[str, Any]) -> list:
    """The values of a step's number fields and number arrays."""
    numbers = list(record["latency_ms"].values())
    for values in (
        record["observation"].get("features"),
        record["action"].get("vector"),
        record.get("action_probs"),
    ):
        if values is not None:
            numbers += values
    if "propensity" in record:
        numbers.append(record["propensity"])
    return numbers


def _all_finite_numbers(values: list) -> bool:
    """True when every value is an int or float and finite: one C-level pass for the lot."""
    if not set(map(type, values)) <= _NUMBER_TYPES:
        return False
    try:
        return math.isfinite(sum(values))
    except OverflowError:
        return False


def _without(schema: dict[str, Any], paths: Iterable[tuple[str, ...]]) -> dict[str, Any]:
    """A deep copy of ``schema`` with the keyword at each path (where present) removed."""
    out = copy.deepcopy(schema)
    for path in paths:
        node: Any = out
        for key in path[:-1]:
            node = node.get(key) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(path[-1], None)
    return out


def _plain_number_items(
    schema: dict[str, Any], paths: Iterable[tuple[str, ...]]
) -> list[tuple[str, ...]]:
    """The item-schema paths that say exactly ``{"type": "number"}`` (safe to check in bulk)."""
    plain = []
    for path in paths:
        node: Any = schema
        for key in path:
            node = node.get(key) if isinstance(node, dict) else None
        if node == _NUMBER_ITEMS:
            plain.append(path)
    return plain


def structural_schema(kind: str) -> dict[str, Any]:
    """The kind's JSON Schema less the range rules that a semantic reason code owns."""
    return _without(load_schema(kind), _OWNED_RULES.get(kind, ()))


@cache
def compiled_validators(kind: str) -> tuple[Callable[[Any], Any], Callable[[Any], Any]]:
    """``(fast, explain)`` fastjsonschema validators of a kind's structural schema.

    ``explain`` checks the structural schema; ``fast`` leaves out the item rules of number
    arrays, which :class:`RecordValidator` checks in bulk.
    """
    structural = structural_schema(kind)
    fast = _without(structural, _plain_number_items(structural, _NUMBER_ARRAYS.get(kind, ())))
    return (
        fastjsonschema.compile(fast, detailed_exceptions=False),
        fastjsonschema.compile(structural),
    )


@cache
def structural_check(kind: str) -> Callable[[Any], bool]:
    """msgspec's one-call check of the kind's structural schema: True only for decoded JSON
    that schema accepts (see :func:`pipeline.io.schema_structs.conformance_check`)."""
    return conformance_check(structural_schema(kind))


@cache
def record_type(kind: str) -> RecordType:
    """The kind's structural schema as msgspec types: the scan decodes JSON straight into
    them (:meth:`RecordType.decode`) and converts records the precise path accepted."""
    return RecordType.of(structural_schema(kind))


def _brief_path(path: str) -> str:
    return path if len(path) <= _BRIEF_CHARS else path[: _BRIEF_CHARS - 3] + "..."


def _brief(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= _BRIEF_CHARS else text[: _BRIEF_CHARS - 3] + "..."


def _type_name(value: Any) -> str:
    """The JSON type of a value (``"an object"``, ``"a string"``, ...): what a message says of
    a value that may be an id or a secret, never the value itself."""
    if isinstance(value, bool) or value is None:
        return "a boolean" if value is not None else "null"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (list, tuple)):
        return "an array"
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, Integral):
        return "an integer"
    if isinstance(value, Real):
        return "a number"
    return "a value of another type"


def _number_or_type(value: Any) -> str:
    """A number as written (a bound's message needs it), anything else by its type."""
    if isinstance(value, Real) and not isinstance(value, bool):
        return _brief(value)
    return _type_name(value)


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def describe_schema_error(exc: fastjsonschema.JsonSchemaValueException) -> str:
    """``"<field path>: <what is wrong>"`` for a fastjsonschema error."""
    name = exc.name or "data"
    path = name[len("data") :].lstrip(".") if name.startswith("data") else name
    where = path or "record"
    rule, value = exc.rule, exc.value
    definition = exc.definition if isinstance(exc.definition, dict) else {}
    if rule == "required" and isinstance(value, dict):
        missing = [key for key in definition.get("required", ()) if key not in value]
        if missing:
            return f"{_join(path, missing[0])}: required property missing"
    if rule == "additionalProperties" and isinstance(value, dict):
        known = definition.get("properties", {})
        extra = [key for key in value if key not in known]
        if extra:
            return f"{_join(path, str(extra[0]))}: additional property not allowed"
    limit = definition.get(rule)
    if rule == "type":
        return f"{where}: {_type_name(value)} is not of type {definition.get('type')!r}"
    if rule == "minimum":
        return f"{where}: {_number_or_type(value)} is less than the minimum of {limit}"
    if rule == "maximum":
        return f"{where}: {_number_or_type(value)} is greater than the maximum of {limit}"
    if rule == "exclusiveMinimum":
        return f"{where}: {_number_or_type(value)} is less than or equal to the minimum of {limit}"
    if rule == "exclusiveMaximum":
        return (
            f"{where}: {_number_or_type(value)} is greater than or equal to the maximum of {limit}"
        )
    if rule == "enum":
        return f"{where}: {_type_name(value)} is not one of {definition.get('enum')}"
    if rule in ("minLength", "maxLength") and isinstance(value, str):
        bound = "at least" if rule == "minLength" else "at most"
        return f"{where}: {len(value)} characters, expected {bound} {limit}"
    if rule in ("minItems", "maxItems") and isinstance(value, list):
        bound = "at least" if rule == "minItems" else "at most"
        return f"{where}: {len(value)} items, expected {bound} {limit}"
    if rule in ("minProperties", "maxProperties") and isinstance(value, dict):
        bound = "at least" if rule == "minProperties" else "at most"
        return f"{where}: {len(value)} properties, expected {bound} {limit}"
    message = exc.message
    if message.startswith(name):
        message = message[len(name) :].strip()
    return f"{where}: {message}"


class RecordValidator:
    """Checks decoded records of one kind: depth, string lengths, schema, finiteness and the
    kind's semantic rules.

    Timestamps must lie in ``[timestamp_min_ns, timestamp_max_ns]`` (inclusive); objects and
    arrays may nest ``max_depth`` levels, strings hold at most ``max_field_chars`` characters.
    """

    def __init__(
        self,
        kind: str,
        *,
        timestamp_min_ns: int,
        timestamp_max_ns: int,
        max_depth: int = DEFAULT_MAX_DEPTH,
        max_field_chars: int = DEFAULT_MAX_FIELD_CHARS,
    ) -> None:
        if not 0 <= timestamp_min_ns <= timestamp_max_ns:
            raise ValueError(
                f"timestamp bounds: need 0 <= timestamp_min_ns <= timestamp_max_ns, got "
                f"{timestamp_min_ns} and {timestamp_max_ns}"
            )
        self.kind = kind
        self.max_depth = max_depth
        self.max_field_chars = max_field_chars
        self.timestamp_min_ns = timestamp_min_ns
        self.timestamp_max_ns = timestamp_max_ns
        self._conforms = structural_check(kind)
        self._fast, self._explain = compiled_validators(kind)
        self._semantic = {
            STEP: self._check_step,
            OUTCOME: self._check_outcome,
            PAIR: self._check_pair,
            PROMPT: self._check_prompt,
        }[kind]

    def validate(
        self, record: dict[str, Any], *, decoded_json: bool = False, size_bytes: int | None = None
    ) -> None:
        """Raise :class:`Rejection` unless ``record`` is a valid record of this kind.

        ``decoded_json`` says that ``record`` is JSON as orjson decodes it (dicts, lists,
        strings, ints, floats, bools, None): then msgspec may confirm its structure (and so a
        depth the schema bounds). msgspec reads other objects (numpy scalars, for one) too
        leniently to be trusted with them. ``size_bytes``, the payload's length as logged,
        spares the string-length walk when no string can be that long.
        """
        conforms = decoded_json and self._conforms(record)
        if not conforms:
            check_depth(record, self.max_depth)
        if size_bytes is None or size_bytes > self.max_field_chars:
            self._check_lengths(record)
        if not conforms:
            self._check_structure(record)
        self._semantic(record)

    def _check_lengths(self, record: dict[str, Any]) -> None:
        found = long_string_path(record, self.max_field_chars)
        if found is not None:
            path, length = found
            raise Rejection(
                FIELD_TOO_LONG,
                f"{_brief_path(path)}: {length} characters, more than max_field_chars = "
                f"{self.max_field_chars}",
            )

    def _check_structure(self, record: dict[str, Any]) -> None:
        """The precise structural check, for records the msgspec check did not confirm
        (which also confirms that every number is finite)."""
        try:
            self._fast(record)
        except fastjsonschema.JsonSchemaValueException:
            self._reject_structure(record)
        if self.kind == STEP and not _all_finite_numbers(_step_numbers(record)):
            self._reject_structure(record)

    def _reject_structure(self, record: Any) -> None:
        """Raise ``non_finite_number`` or ``schema_violation``; return if neither applies.

        Called when a fast check fails; it returns only where that check was stricter than
        the schema (a float subclass, a sum overflowing for finite numbers).
        """
        _reject_non_finite(record)
        try:
            self._explain(record)
        except fastjsonschema.JsonSchemaValueException as exc:
            raise Rejection(SCHEMA_VIOLATION, describe_schema_error(exc)) from None

    def check_timestamp(self, timestamp_ns: int | None) -> None:
        """``timestamp_out_of_range`` unless ``timestamp_ns`` (None: not logged) is in range."""
        ts = timestamp_ns
        if ts is not None and not self.timestamp_min_ns <= ts <= self.timestamp_max_ns:
            raise Rejection(
                TIMESTAMP_OUT_OF_RANGE,
                f"timestamp_ns: {ts} is outside [{self.timestamp_min_ns}, "
                f"{self.timestamp_max_ns}] ({_utc_text(ts)})",
            )

    def check_step(
        self,
        action_id: int | None,
        vector: Sequence[float] | None,
        features: Sequence[float] | None,
        propensity: float | None,
        probs: Sequence[float] | None,
        timestamp_ns: int,
    ) -> None:
        """The semantic rules of an interaction.step whose structure is valid (None: absent)."""
        _check_float32("observation.features", features)
        _check_float32("action.vector", vector)
        if action_id is None and vector is None:
            raise Rejection(MISSING_ACTION, "action: has neither id (discrete) nor vector")
        if propensity is not None:
            _check_propensity(propensity, discrete=action_id is not None)
        if probs is not None:
            _check_action_probs(probs, action_id, propensity)
        self.check_timestamp(timestamp_ns)

    def check_outcome(self, value: float, timestamp_ns: int) -> None:
        """The semantic rules of an interaction.outcome whose structure is valid."""
        _check_finite("value", value)
        self.check_timestamp(timestamp_ns)

    def timestamp_suspects(self, timestamp_ns: pa.Array) -> np.ndarray:
        """Rows of a batch that :meth:`check_timestamp` refuses (a null is not logged)."""
        ts = timestamp_ns.fill_null(self.timestamp_min_ns).to_numpy()
        return (ts < self.timestamp_min_ns) | (ts > self.timestamp_max_ns)

    def step_suspects(
        self,
        action_id: pa.Array,
        action_vector: pa.ListArray,
        obs: pa.ListArray,
        propensity: pa.Array,
        probs: pa.ListArray,
        timestamp_ns: pa.Array,
    ) -> np.ndarray:
        """The rows of a batch of schema-conformant steps (columns as ``STEP_SCHEMA``) that
        :meth:`check_step` might refuse: every row it refuses, and perhaps a few it accepts
        (a sum taken in another order: rows within 1e-12 of a tolerance). The caller checks
        each suspect with :meth:`check_step`, which alone refuses and says why. The ranges
        that the structural schema leaves to these rules (a positive propensity, at most 1
        for a discrete action; probabilities in [0, 1]) are checked here."""
        discrete = action_id.is_valid().to_numpy(zero_copy_only=False)
        suspect = ~discrete & action_vector.is_null().to_numpy(zero_copy_only=False)
        suspect |= _rows_not_finite(obs) | _rows_not_finite(action_vector)
        aid = action_id.fill_null(0).to_numpy()
        has_p = propensity.is_valid().to_numpy(zero_copy_only=False)
        p = propensity.fill_null(1.0).to_numpy()
        in_range = np.where(discrete, (p > 0) & (p <= 1), p > 0)
        suspect |= has_p & ~in_range
        suspect |= self.timestamp_suspects(timestamp_ns)
        has_probs = probs.is_valid().to_numpy(zero_copy_only=False)
        if not has_probs.any():
            return suspect
        n = len(probs)
        offsets = probs.offsets.to_numpy()
        values = probs.values.to_numpy()
        length = np.diff(offsets)
        rows = np.repeat(np.arange(n), length)
        outside = np.bincount(rows, weights=(values < 0) | (values > 1), minlength=n) > 0
        total = np.bincount(rows, weights=values, minlength=n)
        off_sum = np.abs(total - 1.0) > PROBS_SUM_TOLERANCE - 1e-12
        beyond = discrete & (aid >= length)
        picked = discrete & ~beyond & has_p
        at = np.where(picked, offsets[:-1] + aid, 0)
        expected = values[at]
        differs = picked & (np.abs(p - expected) > PROPENSITY_TOLERANCE - 1e-12)
        return suspect | (has_probs & (outside | off_sum | beyond | differs))

    def outcome_suspects(self, value: pa.Array, timestamp_ns: pa.Array) -> np.ndarray:
        """The rows of a batch of conformant outcomes that :meth:`check_outcome` refuses."""
        return ~np.isfinite(value.to_numpy()) | self.timestamp_suspects(timestamp_ns)

    def _check_step(self, record: dict[str, Any]) -> None:
        action = record["action"]
        self.check_step(
            action.get("id"),
            action.get("vector"),
            record["observation"].get("features"),
            record.get("propensity"),
            record.get("action_probs"),
            record["timestamp_ns"],
        )

    def _check_outcome(self, record: dict[str, Any]) -> None:
        self.check_outcome(record["value"], record["timestamp_ns"])

    def _check_pair(self, record: dict[str, Any]) -> None:
        if "margin" in record:
            _check_finite("margin", record["margin"])
        self.check_timestamp(record.get("timestamp_ns"))

    def _check_prompt(self, record: dict[str, Any]) -> None:
        self.check_timestamp(record.get("timestamp_ns"))


def _rows_not_finite(lists: pa.ListArray) -> np.ndarray:
    """Rows of a list column holding an infinity (a float32 column: a number it overflowed)."""
    offsets = lists.offsets.to_numpy()
    bad = ~np.isfinite(lists.values.to_numpy(zero_copy_only=False))
    rows = np.repeat(np.arange(len(lists)), np.diff(offsets))
    return np.bincount(rows, weights=bad, minlength=len(lists)) > 0


def _check_float32(path: str, values: Sequence[float] | None) -> None:
    """``float32_out_of_range`` for a number that float32 (the datasets' type for features
    and action vectors) rounds to infinity."""
    if not values or max(map(abs, values)) < FLOAT32_OVERFLOW:
        return
    i, x = next((i, x) for i, x in enumerate(values) if abs(x) >= FLOAT32_OVERFLOW)
    raise Rejection(
        FLOAT32_OUT_OF_RANGE,
        f"{path}[{i}]: {_brief(x)} is beyond float32's range (the datasets store it as float32)",
    )


def _check_finite(path: str, value: float) -> None:
    if not math.isfinite(value):
        raise Rejection(NON_FINITE_NUMBER, _non_finite_message(path, value))


def _utc_text(ts: float) -> str:
    try:
        moment = datetime.fromtimestamp(ts / 1e9, tz=UTC)
    except (OverflowError, OSError, ValueError):
        return "not a representable date"
    return moment.strftime("%Y-%m-%dT%H:%M:%SZ")


def _check_propensity(propensity: float, discrete: bool) -> None:
    if discrete and not 0 < propensity <= 1:
        raise Rejection(
            PROPENSITY_OUT_OF_RANGE,
            f"propensity: {propensity!r} is outside (0, 1] (a discrete action's probability)",
        )
    if not discrete and not propensity > 0:
        raise Rejection(
            PROPENSITY_OUT_OF_RANGE,
            f"propensity: {propensity!r} is not > 0 (a continuous action's density)",
        )


def _check_action_probs(
    probs: Sequence[float], action_id: int | None, propensity: float | None
) -> None:
    if not (min(probs) >= 0 and max(probs) <= 1):
        i, p = next((i, p) for i, p in enumerate(probs) if not 0 <= p <= 1)
        raise Rejection(ACTION_PROBS_INVALID, f"action_probs[{i}]: {p!r} is outside [0, 1]")
    total = sum(probs)
    if abs(total - 1.0) > PROBS_SUM_TOLERANCE:
        raise Rejection(
            ACTION_PROBS_INVALID,
            f"action_probs: sum is {total!r}, not within {PROBS_SUM_TOLERANCE:g} of 1",
        )
    if action_id is None:
        return
    if action_id >= len(probs):
        raise Rejection(
            ACTION_PROBS_INVALID,
            f"action.id: {action_id} is out of range of action_probs ({len(probs)} entries)",
        )
    if propensity is not None:
        expected = probs[int(action_id)]
        if abs(propensity - expected) > PROPENSITY_TOLERANCE:
            raise Rejection(
                ACTION_PROBS_INVALID,
                f"propensity: {propensity!r} differs from action_probs[{action_id}] = "
                f"{expected!r} by more than {PROPENSITY_TOLERANCE:g}",
            )
