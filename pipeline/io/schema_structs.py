"""JSON Schemas translated to msgspec types: a record's structure checked in one C call.

:func:`conformance_check` is the fast path of validation. It is never more lenient than the
schema it was translated from: every keyword it does not translate exactly or more strictly
makes the translation fail, and then the check answers False for every record. Stricter
where it helps: an integral float is not an ``integer`` here, and a ``number`` must be finite,
so a record it confirms holds no NaN or infinity (which a lenient JSON parser lets through),
and an integer must fit int64 (the Arrow columns). A ``number`` is decoded as a float (an
integer literal as the nearest float, as ``float(int)`` rounds it): every number a record
holds becomes a float64 or float32 column, so nothing downstream needs its JSON type.
False only means "not confirmed": the caller runs the precise validator, which alone decides
and explains a rejection.

:class:`RecordType` decodes JSON bytes straight into those types (the scan's fast path).
"""

from __future__ import annotations

import keyword
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from operator import attrgetter
from typing import Annotated, Any, Literal

import msgspec
import msgspec.inspect
import msgspec.structs

_ANNOTATIONS = frozenset({"$schema", "$id", "title", "description", "x-version"})
_BOUNDS = {"minimum": "ge", "maximum": "le", "exclusiveMinimum": "gt", "exclusiveMaximum": "lt"}
_LENGTHS = {"minLength": "min_length", "maxLength": "max_length"}
_ITEMS = {"minItems": "min_length", "maxItems": "max_length"}
_PROPERTIES = ("minProperties", "maxProperties")
# msgspec bounds an integer only within int64
_INT_MIN, _INT_MAX = -(2**63), 2**63 - 1

# (object path, min properties, max properties): bounds msgspec cannot express on a Struct.
PropertyBounds = list[tuple[tuple[str, ...], int, float]]


class Untranslatable(ValueError):
    """The schema uses a keyword (or a form of one) that has no exact msgspec translation."""


def _meta(schema: Mapping[str, Any], names: Mapping[str, str], base: Any) -> Any:
    constraints = {names[key]: schema[key] for key in names if key in schema}
    return Annotated[base, msgspec.Meta(**constraints)] if constraints else base


def _finite_float(schema: Mapping[str, Any]) -> Any:
    """``float`` within the schema's bounds, and finite: NaN fails every bound, and the
    largest finite floats bound a side that the schema leaves open."""
    bounds = dict(schema)
    if "minimum" not in bounds and "exclusiveMinimum" not in bounds:
        bounds["minimum"] = -sys.float_info.max
    if "maximum" not in bounds and "exclusiveMaximum" not in bounds:
        bounds["maximum"] = sys.float_info.max
    return _meta(bounds, _BOUNDS, float)


def _bounded_int(schema: Mapping[str, Any]) -> Any:
    """``int`` within the schema's bounds and within int64."""
    bounds = dict(schema)
    if "minimum" not in bounds and "exclusiveMinimum" not in bounds:
        bounds["minimum"] = _INT_MIN
    if "maximum" not in bounds and "exclusiveMaximum" not in bounds:
        bounds["maximum"] = _INT_MAX
    return _meta(bounds, _BOUNDS, int)


def _allow(schema: Mapping[str, Any], *keywords: str) -> None:
    unknown = set(schema) - _ANNOTATIONS - {"type", *keywords}
    if unknown:
        raise Untranslatable(f"keywords {sorted(unknown)} at {schema!r}")


def _object_type(schema: Mapping[str, Any], path: tuple[str, ...], bounds: PropertyBounds) -> Any:
    _allow(schema, "properties", "required", "additionalProperties", *_PROPERTIES)
    properties = schema.get("properties", {})
    extra = schema.get("additionalProperties", True)
    if any(key in schema for key in _PROPERTIES):
        if "*" in path:
            raise Untranslatable(f"property-count bounds inside an array or map at {path}")
        if properties and extra is not False:
            # a Struct drops the properties it does not declare, so it cannot count them
            raise Untranslatable(f"property-count bounds with additionalProperties at {path}")
        bounds.append(
            (path, schema.get("minProperties", 0), schema.get("maxProperties", float("inf")))
        )
    if not properties and extra is not False and not schema.get("required"):
        return dict[str, Any if extra is True else schema_type(extra, (*path, "*"), bounds)]
    if not isinstance(extra, bool):
        raise Untranslatable(f"additionalProperties with properties at {path}")
    required = set(schema.get("required", ()))
    if not required <= set(properties):
        raise Untranslatable(f"required names an undeclared property at {path}")
    fields = []
    for name, child in properties.items():
        if not name.isidentifier() or keyword.iskeyword(name) or name.startswith("_"):
            raise Untranslatable(f"property name {name!r} at {path}")
        kind = schema_type(child, (*path, name), bounds)
        # an absent optional property reads None, which no translated type admits: a JSON
        # null in the record is still refused
        fields.append((name, kind) if name in required else (name, kind, None))
    return msgspec.defstruct(
        "_".join(("Record", *path)),
        fields,
        kw_only=True,
        forbid_unknown_fields=not extra,
        gc=False,  # decoded JSON holds no reference cycles
    )


def schema_type(
    schema: Mapping[str, Any], path: tuple[str, ...] = (), bounds: PropertyBounds | None = None
) -> Any:
    """The msgspec type of ``schema``; object property-count bounds are added to ``bounds``.

    Raises :class:`Untranslatable` for anything outside the translated subset.
    """
    bounds = [] if bounds is None else bounds
    kind = schema.get("type")
    if kind == "object":
        return _object_type(schema, path, bounds)
    if kind == "string" and "enum" in schema:
        _allow(schema, "enum")
        if not all(isinstance(value, str) for value in schema["enum"]):
            raise Untranslatable(f"non-string enum at {path}")
        return Literal[tuple(schema["enum"])]
    if kind == "string":
        _allow(schema, *_LENGTHS)
        return _meta(schema, _LENGTHS, str)
    if kind == "integer":
        _allow(schema, *_BOUNDS)
        return _bounded_int(schema)
    if kind == "number":
        _allow(schema, *_BOUNDS)
        return _finite_float(schema)
    if kind == "boolean":
        _allow(schema)
        return bool
    if kind == "array":
        _allow(schema, "items", *_ITEMS)
        items = schema_type(schema["items"], (*path, "*"), bounds) if "items" in schema else Any
        return _meta(schema, _ITEMS, list[items])
    raise Untranslatable(f"type {kind!r} at {path}")


def _properties(node: Any) -> int:
    """Properties of a decoded object: a map's keys, or a Struct's fields that are set."""
    if isinstance(node, dict):
        return len(node)
    values = msgspec.structs.astuple(node)
    return len(values) - values.count(None)


def _empty_struct(record_type: Any, path: tuple[str, ...]) -> Any:
    """The Struct at ``path`` with no field set, or None where it is not a Struct whose
    fields are all optional (then the bound is checked by counting)."""
    kind = record_type
    for name in path:
        fields = {f.name: f for f in msgspec.inspect.type_info(kind).fields}
        kind = fields[name].type
        kind = getattr(kind, "cls", None)
        if kind is None:
            return None
    info = msgspec.inspect.type_info(kind)
    if not isinstance(info, msgspec.inspect.StructType) or any(f.required for f in info.fields):
        return None
    return kind()


@dataclass(frozen=True)
class RecordType:
    """A schema's msgspec type, a JSON decoder into it, and its property-count bounds."""

    type: Any
    bounds: PropertyBounds
    decoder: msgspec.json.Decoder = field(repr=False)
    # (getter of the bounded object, low, high, its empty Struct when the bound only asks
    # for one property) per bound; a getter raises AttributeError where a parent is absent
    _checks: list[tuple[Callable[[Any], Any], int, float, Any]] = field(repr=False)

    @staticmethod
    def of(schema: Mapping[str, Any]) -> RecordType:
        """Raises :class:`Untranslatable` for a schema outside the translated subset."""
        bounds: PropertyBounds = []
        record_type = schema_type(schema, (), bounds)
        checks = [
            (
                (lambda record: record) if not path else attrgetter(".".join(path)),
                low,
                high,
                _empty_struct(record_type, path) if (low, high) == (1, float("inf")) else None,
            )
            for path, low, high in bounds
        ]
        return RecordType(record_type, bounds, msgspec.json.Decoder(record_type), checks)

    def decode(self, payload: bytes) -> Any | None:
        """The record in ``payload`` when it conforms (structure, bounds, finite numbers),
        else None: then only the precise validator may say why."""
        try:
            record = self.decoder.decode(payload)
        except (msgspec.ValidationError, msgspec.DecodeError):
            return None
        return record if self._counted(record) else None

    def accepts(self, record: Any) -> bool:
        """Whether an already decoded record conforms (see :func:`conformance_check`)."""
        try:
            converted = msgspec.convert(record, self.type)
        except msgspec.ValidationError:
            return False
        return self._counted(converted)

    def _counted(self, record: Any) -> bool:
        """The property-count bounds, on a record of these types."""
        for node_of, low, high, empty in self._checks:
            try:
                node = node_of(record)
            except AttributeError:  # under an absent object
                continue
            if node is None:
                continue
            if empty is not None:  # "at least one property" of a Struct: one C comparison
                if node == empty:
                    return False
            elif not low <= _properties(node) <= high:
                return False
        return True

    def convert(self, record: Mapping[str, Any]) -> Any:
        """A record the precise validator accepted, as these types (an integral float in an
        integer field becomes an int); raises ``msgspec.ValidationError`` where they are
        stricter than the schema (an integer past int64 where it sets no maximum)."""
        return msgspec.convert(record, self.type, strict=False)


def conformance_check(schema: Mapping[str, Any]) -> Callable[[Any], bool]:
    """``check(record)``: True only when ``record`` conforms to ``schema``.

    ``record`` must be decoded JSON (dicts, lists, strings, numbers, bools, None): msgspec
    takes any object with ``__getitem__`` (a numpy scalar, say) for a mapping.
    """
    try:
        return RecordType.of(schema).accepts
    except (Untranslatable, TypeError):
        return lambda record: False
