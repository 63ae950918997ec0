"""Record validation: each reason code on a minimal record, agreement with jsonschema, the
action space of a dataset, and exact agreement with the faults the simulator injects."""

from __future__ import annotations

import copy
import json
import pickle
import random
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

from pipeline.config import FaultsConfig, RewardSpec, SimulateConfig
from pipeline.io import validate as validate_module
from pipeline.io.reasons import (
    ACTION_PROBS_INVALID,
    FLOAT32_OUT_OF_RANGE,
    INVALID_JSON,
    INVALID_UTF8,
    MISSING_ACTION,
    NON_FINITE_NUMBER,
    PROPENSITY_OUT_OF_RANGE,
    REJECTION_CODES,
    SCHEMA_VIOLATION,
    TIMESTAMP_OUT_OF_RANGE,
    UNKNOWN_TOPIC,
)
from pipeline.io.schema_structs import (
    RecordType,
    Untranslatable,
    conformance_check,
    schema_type,
)
from pipeline.io.validate import (
    RecordValidator,
    Rejection,
    compiled_validators,
    iso_to_ns,
    parse_payload,
    structural_check,
)
from pipeline.schemas import RECORD_KINDS, load_schema, validator
from pipeline.simulate.faults import JSON_VIOLATIONS, PARQUET_VIOLATIONS, with_nan
from pipeline.simulate.generate import simulate_logs

T0 = 1_767_571_200_000_000_000  # 2026-01-05T00:00:00Z
SECOND = 1_000_000_000
TS_MIN = iso_to_ns("2000-01-01T00:00:00Z")
TS_MAX = iso_to_ns("2100-01-01T00:00:00Z")

STEP: dict[str, Any] = {
    "event_id": "ev-1",
    "episode_id": "ep-1",
    "step": 0,
    "user_id": "u-7",
    "checkpoint": "ckpt-a",
    "timestamp_ns": T0,
    "observation": {"features": [0.5, 1.0, 0.0], "text": "def f(x):"},
    "action": {"id": 1, "text": "return x"},
    "propensity": 0.6,
    "action_probs": [0.4, 0.6],
    "latency_ms": {"queue": 3.0, "prefill": 41.5, "decode": 120.25, "network": 18.0, "render": 2},
    "slices": {"language": "python"},
    "terminal": False,
}
CONTINUOUS_STEP = {
    **{k: v for k, v in STEP.items() if k not in ("action", "propensity", "action_probs")},
    "action": {"vector": [0.1, -0.3]},
    "propensity": 2.0,
}
OUTCOME = {"event_id": "ev-1", "kind": "accepted", "value": 1.0, "timestamp_ns": T0 + SECOND}
PAIR = {
    "pair_id": "pair-1",
    "prompt": "What does `10 // 3` return?",
    "chosen": "3",
    "rejected": "3.33",
    "annotator_id": "ann-1",
    "margin": 1.5,
    "timestamp_ns": T0,
}
PROMPT = {"prompt_id": "p-1", "prompt": "2 + 2 =", "answer": "4", "task_type": "arithmetic"}
VALID = {
    "interaction.step": STEP,
    "interaction.outcome": OUTCOME,
    "preference.pair": PAIR,
    "task.prompt": PROMPT,
}


def check(kind: str, payload: bytes | dict) -> None:
    """What ingest does with one payload: parse, then validate."""
    RecordValidator(kind, timestamp_min_ns=TS_MIN, timestamp_max_ns=TS_MAX).validate(
        parse_payload(payload)
    )


def rejection(kind: str, payload: bytes | dict) -> Rejection:
    with pytest.raises(Rejection) as caught:
        check(kind, payload)
    return caught.value


def changed(record: dict, path: str, value: Any) -> dict:
    """A deep copy with the dotted ``path`` set to ``value`` (or deleted for ``DELETE``)."""
    out = copy.deepcopy(record)
    *parents, leaf = path.split(".")
    node = out
    for key in parents:
        node = node[key]
    if value is DELETE:
        del node[leaf]
    else:
        node[leaf] = value
    return out


DELETE = object()


def as_bytes(record: dict) -> bytes:
    return json.dumps(record, allow_nan=True).encode()


def test_iso_to_ns_is_exact_integer_nanoseconds():
    assert iso_to_ns("1970-01-01T00:00:00Z") == 0
    assert iso_to_ns("2026-01-05T00:00:00Z") == T0
    assert iso_to_ns("2026-01-05T01:00:00+01:00") == T0
    assert iso_to_ns("2000-01-01T00:00:00.000001Z") == 946_684_800_000_001_000
    assert iso_to_ns("2000-01-01T00:00:00") == 946_684_800 * SECOND


@pytest.mark.parametrize("kind", RECORD_KINDS)
def test_valid_record_of_each_kind_passes_and_jsonschema_agrees(kind):
    record = VALID[kind]
    assert validator(kind).is_valid(record)
    check(kind, as_bytes(record))
    check(kind, copy.deepcopy(record))


def test_continuous_action_with_density_above_one_passes():
    assert validator("interaction.step").is_valid(CONTINUOUS_STEP)
    check("interaction.step", as_bytes(CONTINUOUS_STEP))


def test_optional_fields_may_be_absent():
    minimal = {k: v for k, v in STEP.items() if k not in ("propensity", "action_probs")}
    check("interaction.step", changed(minimal, "observation", {"text": "only text"}))
    check("preference.pair", {k: v for k, v in PAIR.items() if k not in ("margin", "timestamp_ns")})
    check("task.prompt", PROMPT)


SCHEMA_CASES = [
    ("interaction.step", "checkpoint", DELETE, "checkpoint: required property missing"),
    ("interaction.step", "step", "4", "step: a string is not of type 'integer'"),
    ("interaction.step", "step", -1, "step: -1 is less than the minimum of 0"),
    ("interaction.step", "terminal", "yes", "terminal: a string is not of type 'boolean'"),
    ("interaction.step", "debug_trace", "t-0", "debug_trace: additional property not allowed"),
    ("interaction.step", "action.score", 1, "action.score: additional property not allowed"),
    ("interaction.step", "latency_ms.render", DELETE, "latency_ms.render: required property"),
    ("interaction.step", "latency_ms.queue", -2.0, "latency_ms.queue: -2.0 is less than"),
    ("interaction.step", "event_id", "", "event_id: 0 characters, expected at least 1"),
    ("interaction.step", "observation", {}, "observation: 0 properties, expected at least 1"),
    ("interaction.step", "observation.features", [], "observation.features: 0 items"),
    (
        "interaction.step",
        "observation.features",
        [0.5, "x", 1.0],
        "observation.features[1]: a string is not of type 'number'",
    ),
    (
        "interaction.step",
        "observation.features",
        [0.5, True],
        "observation.features[1]: a boolean is not of type 'number'",
    ),
    ("interaction.step", "action_probs", [0.4, None], "action_probs[1]: null is not of type"),
    (
        "interaction.step",
        "slices.language",
        3,
        "slices.language: an integer is not of type 'string'",
    ),
    ("interaction.outcome", "kind", "liked", "kind: a string is not one of ['accepted'"),
    ("preference.pair", "margin", -0.5, "margin: -0.5 is less than the minimum of 0"),
    ("task.prompt", "answer", 4, "answer: an integer is not of type 'string'"),
]


@pytest.mark.parametrize(("kind", "path", "value", "message"), SCHEMA_CASES)
def test_schema_violation_names_the_field(kind, path, value, message):
    record = changed(VALID[kind], path, value)
    assert not validator(kind).is_valid(record)
    for payload in (as_bytes(record), record):
        error = rejection(kind, payload)
        assert error.code == SCHEMA_VIOLATION
        assert error.message.startswith(message), error.message


NON_FINITE_JSON = [
    (b'"features": [0.5, NaN, 0.0]', "observation.features[1]: nan is not a finite number"),
    (b'"features": [0.5, Infinity, 0.0]', "observation.features[1]: inf is not a finite number"),
    (b'"features": [-Infinity, 1.0, 0.0]', "observation.features[0]: -inf is not a finite number"),
    (b'"features": [0.5, 1e400, 0.0]', "observation.features[1]: inf is not a finite number"),
]


@pytest.mark.parametrize(("literal", "message"), NON_FINITE_JSON)
def test_non_finite_json_literal_is_named(literal, message):
    payload = json.dumps(STEP).encode().replace(b'"features": [0.5, 1.0, 0.0]', literal)
    assert literal in payload
    error = rejection("interaction.step", payload)
    assert (error.code, error.message) == (NON_FINITE_NUMBER, message)


@pytest.mark.parametrize(
    ("kind", "path", "value", "where"),
    [
        (
            "interaction.step",
            "observation.features",
            [0.5, float("nan")],
            "observation.features[1]",
        ),
        ("interaction.step", "action_probs", [0.4, float("inf")], "action_probs[1]"),
        ("interaction.step", "propensity", float("nan"), "propensity"),
        ("interaction.step", "latency_ms.decode", float("-inf"), "latency_ms.decode"),
        ("interaction.step", "step", float("nan"), "step"),
        ("interaction.outcome", "value", float("nan"), "value"),
        ("preference.pair", "margin", float("inf"), "margin"),
    ],
)
def test_non_finite_in_dict_payload_is_caught_by_parse_and_by_validate_alone(
    kind, path, value, where
):
    record = changed(VALID[kind], path, value)
    error = rejection(kind, record)
    assert error.code == NON_FINITE_NUMBER
    assert error.message.startswith(f"{where}: ")
    validator_only = RecordValidator(kind, timestamp_min_ns=TS_MIN, timestamp_max_ns=TS_MAX)
    with pytest.raises(Rejection) as caught:
        validator_only.validate(record)
    assert (caught.value.code, caught.value.message) == (error.code, error.message)


def test_float_subclasses_from_typed_sources_pass():
    record = changed(STEP, "observation.features", [np.float64(0.5), np.float64(1.0)])
    check("interaction.step", record)


MUTATION_PATHS = [
    "step",
    "timestamp_ns",
    "observation.features",
    "action.id",
    "action.vector",
    "propensity",
    "action_probs",
    "latency_ms.queue",
    "slices.language",
    "terminal",
]
MUTATION_VALUES = [
    None,
    True,
    0,
    -1,
    1.5,
    2.0,
    "x",
    [],
    [0.5],
    [0.3, 0.7],
    [1, "a"],
    [True, 0.5],
    [1.5, -0.5],
    {},
    {"a": 1},
]


def test_every_record_jsonschema_rejects_is_rejected_and_schema_codes_agree():
    """Random single-field mutations: the fast structural path never accepts what the schema
    refuses, and every ``schema_violation`` is one that jsonschema also finds."""
    rng = random.Random(0)
    schema = validator("interaction.step")
    for _ in range(600):
        record = STEP
        for _ in range(rng.randint(1, 2)):
            path = rng.choice(MUTATION_PATHS)
            record = changed(record, path, copy.deepcopy(rng.choice(MUTATION_VALUES)))
        try:
            check("interaction.step", record)
        except Rejection as error:
            assert error.code != SCHEMA_VIOLATION or not schema.is_valid(record), record
        else:
            assert schema.is_valid(record), record


def schema_paths(schema: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted paths of every declared property, nested objects included."""
    paths = []
    for name, child in schema.get("properties", {}).items():
        paths.append(prefix + name)
        paths += schema_paths(child, f"{prefix}{name}.")
    return paths


VARIANT_VALUES = [
    *MUTATION_VALUES,
    DELETE,
    "",
    "é" * 128,
    "é" * 129,
    "😀" * 128,
    "😀" * 129,
    "x" * 300,
    1.0,
    2**70,
    -(2**70),
    float("nan"),
    float("inf"),
    [0.5, None],
    [float("nan")],
    "accepted",
    {"features": [0.5]},
    {"text": "t"},
    {"id": 1, "vector": [0.5]},
]


def record_variants(kind: str) -> list[dict]:
    """Valid records of ``kind``, every declared field set to each of ``VARIANT_VALUES`` (or
    deleted), an extra field in every object, and the simulator's faults for steps: all of
    them decoded JSON, NaN and infinities included (a lenient parser's output)."""
    base = VALID[kind]
    paths = schema_paths(load_schema(kind))
    variants = [base]
    map_keys = ["slices.language"] if kind == "interaction.step" else []
    for path in paths + map_keys:
        parent = path.rpartition(".")[0]
        if parent and not isinstance(_lookup(base, parent), dict):
            continue
        variants += [changed(base, path, copy.deepcopy(value)) for value in VARIANT_VALUES]
    objects = [""] + [p for p in paths if isinstance(_lookup(base, p), dict)]
    variants += [changed(base, f"{p}.extra" if p else "extra", 1) for p in objects]
    if kind == "interaction.step":
        variants += [CONTINUOUS_STEP]
        variants += [violation(base)[0] for violation in (*JSON_VIOLATIONS, *PARQUET_VIOLATIONS)]
        variants.append(with_nan(base, np.random.default_rng(0))[0])
    return variants


def _lookup(record: dict, path: str) -> Any:
    node: Any = record
    for key in path.split("."):
        node = node.get(key) if isinstance(node, dict) else None
    return node


def verdict(validator_: RecordValidator, record: dict) -> tuple[str, str] | None:
    try:
        validator_.validate(record, decoded_json=True)
    except Rejection as error:
        return error.code, error.message
    return None


@pytest.mark.parametrize("kind", RECORD_KINDS)
def test_msgspec_fast_path_gives_the_precise_paths_verdict_on_every_variant(kind, monkeypatch):
    """The fast path confirms valid records, never confirms one the structural schema
    refuses, and so every record gets the code and message of the precise path alone."""
    fast = RecordValidator(kind, timestamp_min_ns=TS_MIN, timestamp_max_ns=TS_MAX)
    monkeypatch.setattr(validate_module, "structural_check", lambda kind: lambda record: False)
    precise = RecordValidator(kind, timestamp_min_ns=TS_MIN, timestamp_max_ns=TS_MAX)
    conforms, explain = structural_check(kind), compiled_validators(kind)[1]
    assert conforms(VALID[kind])
    variants = record_variants(kind)
    assert len(variants) > 100
    for record in variants:
        if conforms(record):
            explain(record)
        assert verdict(fast, record) == verdict(precise, record), record


def test_an_untranslatable_schema_confirms_nothing():
    schema = {"type": "object", "properties": {"a": {"type": ["string", "null"]}}}
    with pytest.raises(Untranslatable):
        schema_type(schema)
    assert not conformance_check(schema)({"a": "x"})
    assert conformance_check({"type": "object", "minProperties": 1})({"a": 1})
    assert not conformance_check({"type": "object", "minProperties": 1})({})
    labels = {"type": "object", "additionalProperties": {"type": "string"}}
    assert conformance_check(labels)({"a": "x"})
    assert not conformance_check({**labels, "required": ["a"]})({"a": "x"})


def test_property_counts_are_checked_only_where_they_can_be_counted():
    """A Struct drops properties it does not declare, so it cannot count them: bounds on an
    object with declared properties translate only when no other property is allowed
    (counting a Struct's fields, maxProperties would let an undeclared property through).
    An object without declared properties is a map, whose keys are counted."""
    counted = {"type": "object", "properties": {"a": {"type": "integer"}}, "maxProperties": 1}
    with pytest.raises(Untranslatable):
        schema_type(counted)
    assert not conformance_check(counted)({"a": 1})  # not confirmed: the precise path decides
    closed = {**counted, "additionalProperties": False, "minProperties": 1}
    assert conformance_check(closed)({"a": 1})
    assert not conformance_check(closed)({})
    assert RecordType.of(closed).decode(b'{"a": 1}') is not None
    assert RecordType.of(closed).decode(b"{}") is None
    assert RecordType.of(closed).decode(b'{"a": 1, "b": 2}') is None
    free = {"type": "object", "maxProperties": 1}
    assert conformance_check(free)({"b": [1]})
    assert not conformance_check(free)({"a": 1, "b": 2})
    assert RecordType.of(free).decode(b'{"a": 1, "b": 2}') is None


def test_parse_problems_come_first():
    payload = json.dumps(STEP).encode()
    error = rejection("interaction.step", b"\xff" + payload[1:])
    assert error.code == INVALID_UTF8
    assert error.message == "payload is not UTF-8: byte 0xff at offset 0"
    inner = payload.replace(b"def f", b"d\xc3f")
    offset = inner.index(b"\xc3")
    error = rejection("interaction.step", inner)
    assert (error.code, error.message) == (
        INVALID_UTF8,
        f"payload is not UTF-8: byte 0xc3 at offset {offset}",
    )
    error = rejection("interaction.step", payload[:40])
    assert error.code == INVALID_JSON
    assert error.message.startswith("payload is not valid JSON: unexpected end of data")
    error = rejection("interaction.step", b"[1, 2]")
    assert (error.code, error.message) == (INVALID_JSON, "payload is a JSON array, not an object")
    assert rejection("interaction.step", b"").code == INVALID_JSON
    assert rejection("interaction.step", b'{"a": "\\ud800"}').code == INVALID_JSON


def test_non_finite_comes_before_schema_and_schema_before_semantics():
    broken = changed(changed(STEP, "checkpoint", DELETE), "observation.features", [float("nan")])
    assert rejection("interaction.step", broken).code == NON_FINITE_NUMBER
    assert rejection("interaction.step", as_bytes(broken)).code == NON_FINITE_NUMBER
    zero_and_missing = changed(changed(STEP, "propensity", 0.0), "latency_ms", DELETE)
    error = rejection("interaction.step", zero_and_missing)
    assert (error.code, error.message) == (
        SCHEMA_VIOLATION,
        "latency_ms: required property missing",
    )


SEMANTIC_CASES = [
    (changed(STEP, "action", {"text": "x"}), MISSING_ACTION, "action: has neither id"),
    (
        changed(STEP, "propensity", 0.0),
        PROPENSITY_OUT_OF_RANGE,
        "propensity: 0.0 is outside (0, 1]",
    ),
    (
        changed(changed(STEP, "propensity", 1.5), "action_probs", DELETE),
        PROPENSITY_OUT_OF_RANGE,
        "propensity: 1.5 is outside (0, 1]",
    ),
    (
        changed(CONTINUOUS_STEP, "propensity", -1.0),
        PROPENSITY_OUT_OF_RANGE,
        "propensity: -1.0 is not > 0",
    ),
    (
        changed(STEP, "action_probs", [1.5, -0.5]),
        ACTION_PROBS_INVALID,
        "action_probs[0]: 1.5 is outside [0, 1]",
    ),
    (
        changed(STEP, "action_probs", [0.5, 0.6]),
        ACTION_PROBS_INVALID,
        "action_probs: sum is 1.1, not within 1e-06 of 1",
    ),
    (
        changed(STEP, "propensity", 0.5),
        ACTION_PROBS_INVALID,
        "propensity: 0.5 differs from action_probs[1] = 0.6",
    ),
    (
        changed(STEP, "action.id", 2),
        ACTION_PROBS_INVALID,
        "action.id: 2 is out of range of action_probs (2 entries)",
    ),
    (changed(STEP, "timestamp_ns", 0), TIMESTAMP_OUT_OF_RANGE, "timestamp_ns: 0 is outside"),
    (
        changed(STEP, "observation.features", [0.5, 2.0**128 - 2.0**103]),
        FLOAT32_OUT_OF_RANGE,
        "observation.features[1]: 3.4028235677973366e+38 is beyond float32's range",
    ),
    (
        changed(CONTINUOUS_STEP, "action.vector", [-1e300]),
        FLOAT32_OUT_OF_RANGE,
        "action.vector[0]: -1e+300 is beyond float32's range",
    ),
    (
        changed(STEP, "timestamp_ns", iso_to_ns("2200-01-01T00:00:00Z")),
        TIMESTAMP_OUT_OF_RANGE,
        "timestamp_ns: 7258118400000000000 is outside",
    ),
]


@pytest.mark.parametrize(("record", "code", "message"), SEMANTIC_CASES)
def test_semantic_rule_has_its_own_code(record, code, message):
    error = rejection("interaction.step", as_bytes(record))
    assert error.code == code
    assert error.message.startswith(message), error.message


def test_propensity_matching_action_probs_within_tolerance_passes():
    check("interaction.step", changed(STEP, "propensity", 0.6 + 5e-10))
    check("interaction.step", changed(STEP, "action_probs", [0.4 + 5e-7, 0.6]))


def test_timestamp_rule_applies_to_every_kind_that_has_one():
    late = iso_to_ns("2200-01-01T00:00:00Z")
    for kind in ("interaction.outcome", "preference.pair"):
        assert rejection(kind, changed(VALID[kind], "timestamp_ns", late)).code == (
            TIMESTAMP_OUT_OF_RANGE
        )
    assert rejection("task.prompt", {**PROMPT, "timestamp_ns": 5}).code == TIMESTAMP_OUT_OF_RANGE
    boundary = RecordValidator("interaction.outcome", timestamp_min_ns=T0, timestamp_max_ns=T0)
    boundary.validate(changed(OUTCOME, "timestamp_ns", T0))


def test_rejection_carries_code_and_message_and_pickles():
    error = Rejection(MISSING_ACTION, "action: has neither id (discrete) nor vector")
    assert str(error) == "missing_action: action: has neither id (discrete) nor vector"
    again = pickle.loads(pickle.dumps(error))
    assert (again.code, again.message) == (error.code, error.message)
    assert UNKNOWN_TOPIC == "unknown_topic" and UNKNOWN_TOPIC in REJECTION_CODES
    assert len(set(REJECTION_CODES)) == len(REJECTION_CODES) == 15


def test_bad_timestamp_bounds_are_refused():
    with pytest.raises(ValueError, match="timestamp_min_ns <= timestamp_max_ns"):
        RecordValidator("task.prompt", timestamp_min_ns=TS_MAX, timestamp_max_ns=TS_MIN)


SIM = dict(sessions=50, users=10, files=1, prompts=5, pairs=10)
FAULTS = FaultsConfig(schema_violation=0.05, nan=0.05, invalid_json=0.05)
EXPECTED_CODES = {
    "schema_violation": {SCHEMA_VIOLATION, PROPENSITY_OUT_OF_RANGE},
    "nan": {NON_FINITE_NUMBER},
    "invalid_json": {INVALID_JSON, INVALID_UTF8},
}


def without_nulls(value: Any) -> Any:
    """A Parquet row as the record it was: absent optional fields are nulls in the columns."""
    if isinstance(value, dict):
        return {k: without_nulls(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [without_nulls(v) for v in value]
    return value


def read_payloads(log_dir: Path, manifest: dict) -> list[tuple[str, bytes | dict]]:
    """``(topic, payload)`` of every record in file order, as a reader hands them to ingest."""
    out: list[tuple[str, bytes | dict]] = []
    for info in manifest["files"]:
        path = log_dir / info["path"]
        if info["format"] == "mcap":
            with open(path, "rb") as fh:
                reader = make_reader(fh)
                out.extend((ch.topic, m.data) for _, ch, m in reader.iter_messages())
        else:
            topic = path.name.split(".", 1)[1].removesuffix(".parquet")
            rows = pq.read_table(path).to_pylist(maps_as_pydicts="strict")
            out.extend((topic, without_nulls(row)) for row in rows)
    return out


@pytest.mark.parametrize("fmt", ["mcap", "parquet"])
def test_rejected_records_are_exactly_the_injected_faults(tmp_path, fmt):
    """Replacing faults keep every record in place, so the clean run names each position."""
    clean_dir, faulty_dir = tmp_path / "clean", tmp_path / "faulty"
    clean = simulate_logs(clean_dir, SimulateConfig(**SIM, format=fmt), RewardSpec())
    faulty = simulate_logs(
        faulty_dir, SimulateConfig(**SIM, format=fmt, faults=FAULTS), RewardSpec()
    )
    clean_payloads = read_payloads(clean_dir, clean)
    faulty_payloads = read_payloads(faulty_dir, faulty)
    assert len(clean_payloads) == len(faulty_payloads) > 300
    validators = {
        kind: RecordValidator(kind, timestamp_min_ns=TS_MIN, timestamp_max_ns=TS_MAX)
        for kind in RECORD_KINDS
    }
    rejected: dict[tuple[str, str], str] = {}
    accepted_steps = []
    for (topic, original), (faulty_topic, payload) in zip(
        clean_payloads, faulty_payloads, strict=True
    ):
        assert topic == faulty_topic
        record = parse_payload(original)
        key = (topic, record.get("event_id") or record.get("pair_id") or record["prompt_id"])
        try:
            faulty_record = parse_payload(payload)
            validators[topic].validate(faulty_record)
        except Rejection as error:
            rejected[key] = error.code
        else:
            if topic == "interaction.step":
                accepted_steps.append(faulty_record)
    faults = {(e["topic"], e["event_id"]): e["fault"] for e in faulty["faults"]}
    kinds = {"schema_violation", "nan"} | ({"invalid_json"} if fmt != "parquet" else set())
    assert set(faults.values()) == kinds
    assert set(rejected) == set(faults)
    for key, code in rejected.items():
        assert code in EXPECTED_CODES[faults[key]], (key, code)
    assert accepted_steps


# ---- the scan's typed fast path against the precise path, end to end ----------------------


def _hostile_step_payloads() -> list[bytes]:
    """JSON texts that the two decoders could read differently: duplicate keys, integers past
    int64 and u64, integral floats, float32 midpoints, overflow, bad UTF-8 and surrogates."""
    base = as_bytes(STEP)
    swaps = [
        (b'"step": 0', b'"step": 5, "step": 0'),
        (b'"step": 0', b'"step": 0, "step": 5'),
        (b'"step": 0', b'"step": 3.0'),
        (b'"step": 0', b'"step": 3e0'),
        (b'"step": 0', b'"step": -0'),
        (b'"step": 0', b'"step": 9223372036854775807'),
        (b'"step": 0', b'"step": 9223372036854775808'),
        (b'"step": 0', b'"step": 18446744073709551616'),
        (b'"step": 0', b'"step": true'),
        (b'"features": [0.5, 1.0, 0.0]', b'"features": [9223372036854775808, 1]'),
        (b'"features": [0.5, 1.0, 0.0]', b'"features": [18446744073709551616, 1]'),
        (b'"features": [0.5, 1.0, 0.0]', b'"features": [-9223372036854775809, 1]'),
        (b'"features": [0.5, 1.0, 0.0]', b'"features": [1.0000000596046448, 1E2, -0.0]'),
        (b'"features": [0.5, 1.0, 0.0]', b'"features": [0.30000000000000004441, 5e-324]'),
        (b'"features": [0.5, 1.0, 0.0]', b'"features": [1e400]'),
        (b'"features": [0.5, 1.0, 0.0]', b'"features": [-1e400]'),
        (b'"features": [0.5, 1.0, 0.0]', b'"features": [NaN]'),
        (b'"features": [0.5, 1.0, 0.0]', b'"features": [Infinity]'),
        (b'"features": [0.5, 1.0, 0.0]', b'"features": [1.7976931348623157e308, 1]'),
        (b'"def f(x):"', b'"def f(\xff):"'),
        (b'"def f(x):"', b'"def f(\\ud800):"'),
        (b'"def f(x):"', b'"caf\\u00e9 \\ud83d\\ude00 \\u0000"'),
        (b'"def f(x):"', b'"key=sk-live-ABCDEFGHIJKLMNOPQRSTUVWX mail a@b.com"'),
        (b'"python"', b'"p\\u0079thon"'),
        (b'"python"', b'{"deep": ["python"]}'),
        (b'"terminal": false', b'"terminal": 0'),
        (b'"propensity": 0.6', b'"propensity": 0.6000000000000001'),
        (b'"propensity": 0.6', b'"propensity": 6e-1'),
        (b'"propensity": 0.6', b'"propensity": null'),
        (b'"def f(x):"', b'"' + b"x" * 1000 + b'"'),
        (b'"def f(x):"', b'"' + b"x" * 1100 + b'"'),
    ]
    out = [base.replace(old, new, 1) for old, new in swaps]
    assert all(payload != base for payload in out)
    return [*out, b"\xef\xbb\xbf" + base, b"  " + base + b"  ", b"[" + base + b"]", b'"x"']


FLOAT32_MAX = float(np.finfo(np.float32).max)


def _rule_edge_records(kind: str) -> list[dict]:
    """Records that the schema accepts, on either side of each semantic rule (which the scan
    checks on columns): the propensity's range, a missing action, the probabilities' sum,
    the action's index into them, the propensity against them, the timestamp's range."""
    if kind == "interaction.outcome":
        return [dict(OUTCOME, timestamp_ns=ts) for ts in (TS_MIN - 1, TS_MIN, TS_MAX, TS_MAX + 1)]
    bare = {k: v for k, v in STEP.items() if k not in ("propensity", "action_probs")}
    probs = [0.25, 0.5, 0.25]
    return [
        dict(bare, propensity=1.0),
        dict(bare, propensity=1.5),  # a discrete action's probability is at most 1
        dict(bare, propensity=0.0),  # the structural schema leaves the range to the rules
        dict(bare, propensity=-0.5),
        dict(bare, propensity=5e-324),
        dict(CONTINUOUS_STEP, propensity=1.5),  # a density may exceed 1
        dict(CONTINUOUS_STEP, propensity=0.0),
        dict(CONTINUOUS_STEP, propensity=-2.0),
        dict(CONTINUOUS_STEP, action_probs=[1.5, -0.5]),  # sums to 1, entries outside [0, 1]
        dict(CONTINUOUS_STEP, action_probs=[0.6, 0.6, -0.2]),
        dict(CONTINUOUS_STEP, action_probs=[1 + 5e-7]),  # a sum within tolerance, above 1
        dict(bare, action={"id": 1}, action_probs=[1.5, -0.5]),
        dict(bare, action={"id": 0}, action_probs=[1.0, 0.0, -0.0]),
        dict(bare, action={"text": "x"}),  # neither id nor vector
        dict(bare, action={"text": "x"}, propensity=0.5),
        dict(bare, action_probs=[0.25, 0.5, 0.2]),
        dict(bare, action_probs=[0.25, 0.5, 0.25 + 5e-7]),
        dict(bare, action_probs=[0.25, 0.5, 0.25 + 1.05e-6]),
        dict(bare, action_probs=[0.1] * 10),  # a sum that is not exactly 1 in floats
        dict(bare, action={"id": 3}, action_probs=probs),
        dict(bare, action={"id": 2}, action_probs=probs),
        dict(bare, action={"id": 2}, propensity=0.25, action_probs=probs),
        dict(bare, propensity=0.5, action_probs=probs),
        dict(bare, propensity=0.5 + 2e-9, action_probs=probs),
        dict(bare, propensity=0.5 + 5e-10, action_probs=probs),
        dict(bare, propensity=0.5, action_probs=[0.5, 0.5 + 2e-9, 0.0]),
        dict(CONTINUOUS_STEP, action_probs=probs),
        dict(CONTINUOUS_STEP, action_probs=[0.5, 0.6]),
        *[dict(STEP, timestamp_ns=ts) for ts in (TS_MIN - 1, TS_MIN, TS_MAX, TS_MAX + 1)],
        *[
            dict(bare, observation={"features": [0.5, x]})
            for x in (FLOAT32_MAX, 2.0**128 - 2.0**103 - 2.0**75, 2.0**128 - 2.0**103, -1e39)
        ],
        dict(CONTINUOUS_STEP, action={"vector": [0.1, 2.0**128]}),
        dict(CONTINUOUS_STEP, action={"vector": [0.1, -FLOAT32_MAX]}),
    ]


def _scan_payloads(kind: str) -> list[bytes]:
    """Every JSON-encodable validation variant of ``kind`` as JSON text, each step its own
    event, and for steps the hostile texts."""
    out = []
    for i, record in enumerate([*record_variants(kind), *_rule_edge_records(kind)]):
        if kind == "interaction.step" and record.get("event_id") == STEP["event_id"]:
            record = {**record, "event_id": f"ev-{i}", "episode_id": f"ep-{i}"}
        if kind == "interaction.outcome" and record.get("event_id") == OUTCOME["event_id"]:
            record = {**record, "event_id": f"ev-{i % 40}"}
        try:
            out.append(as_bytes(record))
        except TypeError:
            continue  # a typed source's value (numpy), not JSON
    if kind == "interaction.step":
        hostile = _hostile_step_payloads()
        out += [p.replace(b'"ev-1"', f'"ev-h{i}"'.encode(), 1) for i, p in enumerate(hostile)]
    return out


def _ingested(log_dir: Path, out: Path, **config: Any) -> tuple[dict, dict]:
    from datasets import load_from_disk

    from pipeline.config import IngestConfig
    from pipeline.io.ingest import IngestInputs, run_ingest

    inputs = IngestInputs.from_specs([str(log_dir)], root=log_dir)
    cfg = IngestConfig(workers=1, anonymise=False, max_quarantine_fraction=1.0, **config)
    manifest = run_ingest(inputs, cfg, RewardSpec(), out / "data", out / "work")
    rows = {}
    for name in ("transitions", "quarantine"):
        data = load_from_disk(str(out / "data" / name))
        splits = {"all": data} if name == "quarantine" else data
        rows[name] = {split: ds.to_list() for split, ds in splits.items()}
    return manifest, rows


@pytest.mark.parametrize("max_field_chars", [1_000_000, 1024])
def test_the_scans_typed_fast_path_writes_what_the_precise_path_writes(
    tmp_path, monkeypatch, max_field_chars
):
    """Ingest of ~1,000 valid and hostile steps and outcomes with the fast path (msgspec
    decodes JSON straight into typed records) and with every record sent down the precise
    path (orjson and the precise validator, then converted): the same manifest, rows, codes
    and messages. With max_field_chars = 1024 the longer payloads take the precise path in
    both runs."""
    from pipeline.io import scan

    log_dir = tmp_path / "logs"
    log_dir.mkdir()
    for kind in ("interaction.step", "interaction.outcome"):
        lines = [p.replace(b"\n", b" ") for p in _scan_payloads(kind)]
        (log_dir / f"{kind}.jsonl").write_bytes(b"\n".join(lines) + b"\n")
    decoded = scan._Scanner._decoded
    taken = []

    def counted(self, raw):
        record = decoded(self, raw)
        taken.append(record is not None)
        return record

    monkeypatch.setattr(scan._Scanner, "_decoded", counted)
    fast = _ingested(log_dir, tmp_path / "fast", max_field_chars=max_field_chars)
    assert sum(taken) > 100
    monkeypatch.setattr(scan._Scanner, "_decoded", lambda self, raw: None)
    precise = _ingested(log_dir, tmp_path / "precise", max_field_chars=max_field_chars)
    assert fast[0] == precise[0]
    assert fast[1] == precise[1]
    reasons = fast[0]["quarantine"]["by_reason"]
    assert reasons["interaction.step:schema_violation"] > 100
    assert reasons["interaction.step:invalid_utf8"] >= 1
    for reason in (
        "propensity_out_of_range",
        "missing_action",
        "action_probs_invalid",
        "timestamp_out_of_range",
        "float32_out_of_range",
    ):
        assert reasons[f"interaction.step:{reason}"] >= 1, reason
    assert reasons["interaction.outcome:timestamp_out_of_range"] >= 2
    assert fast[0]["totals"]["interaction.step"]["written"] > 100
