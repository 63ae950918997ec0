"""Every reason code ingest gives a rejected record or a damaged file, with its meaning.

The codes are written into the quarantine's ``reason`` column, the manifest's
``quarantine.by_reason`` and the file ``issues``: their strings are a contract and never
change. ``datasets/README.md`` lists them as :func:`markdown_table` writes them (a test
checks it).
"""

from __future__ import annotations

# a record refused on its own: scan's checks in the order they run (validate.py), the
# privacy rule, the join's check against the dataset's action space, any other exception
UNKNOWN_TOPIC = "unknown_topic"
INVALID_UTF8 = "invalid_utf8"
INVALID_JSON = "invalid_json"
TOO_DEEP = "too_deep"
FIELD_TOO_LONG = "field_too_long"
NON_FINITE_NUMBER = "non_finite_number"
SCHEMA_VIOLATION = "schema_violation"
FLOAT32_OUT_OF_RANGE = "float32_out_of_range"
MISSING_ACTION = "missing_action"
PROPENSITY_OUT_OF_RANGE = "propensity_out_of_range"
ACTION_PROBS_INVALID = "action_probs_invalid"
TIMESTAMP_OUT_OF_RANGE = "timestamp_out_of_range"
SECRET_IN_IDENTIFIER = "secret_in_identifier"
ACTION_SPACE_MISMATCH = "action_space_mismatch"
RECORD_ERROR = "record_error"
# a record refused for how it relates to others (join, assembly)
DUPLICATE_CONFLICT = "duplicate_conflict"
REPEATED_STEP = "repeated_step"
STEP_AFTER_TERMINAL = "step_after_terminal"
ORPHAN_OUTCOME = "orphan_outcome"
OUTCOME_OF_REJECTED_STEP = "outcome_of_rejected_step"
OUTCOME_BEFORE_STEP = "outcome_before_step"
# a damaged region of a source file (a ``file`` row of the quarantine, an entry of issues)
NOT_MCAP = "not_mcap"
TRUNCATED_FILE = "truncated_file"
CRC_MISMATCH = "crc_mismatch"
UNKNOWN_COMPRESSION = "unknown_compression"
UNREADABLE_FILE = "unreadable_file"
DECODE_ERROR = "decode_error"

RECORD_REASONS: dict[str, str] = {
    UNKNOWN_TOPIC: "the record's topic maps to no record kind (see `[ingest].topics`)",
    INVALID_UTF8: "the payload is not UTF-8",
    INVALID_JSON: "the payload is not JSON, or is a JSON value that is not an object",
    TOO_DEEP: (
        "objects and arrays nested past `[ingest].max_nesting_depth`, "
        "or past what the JSON parser takes"
    ),
    FIELD_TOO_LONG: "a string longer than `[ingest].max_field_chars`",
    NON_FINITE_NUMBER: "a number that is NaN or infinite",
    SCHEMA_VIOLATION: "the record does not match its kind's JSON Schema (`datasets/schemas`)",
    FLOAT32_OUT_OF_RANGE: (
        "a feature or action-vector number that float32, the datasets' type for them, "
        "rounds to infinity: magnitude ≥ 2^128 − 2^103"
    ),
    MISSING_ACTION: "a step's action has neither an id (discrete) nor a vector",
    PROPENSITY_OUT_OF_RANGE: (
        "a propensity outside (0, 1] (a discrete action's probability) "
        "or not > 0 (a continuous action's density)"
    ),
    ACTION_PROBS_INVALID: (
        "`action_probs` with an entry outside [0, 1], a sum not within 1e-6 of 1, fewer "
        "entries than the action id, or an entry for the action that differs from the propensity"
    ),
    TIMESTAMP_OUT_OF_RANGE: "a timestamp outside `[ingest].timestamp_min`..`timestamp_max`",
    SECRET_IN_IDENTIFIER: (
        "an identifier matches a scrub pattern and `anonymise = false` "
        "leaves no key to hash it with"
    ),
    ACTION_SPACE_MISMATCH: (
        "a step that disagrees with the dataset's action space (the majority of valid steps)"
    ),
    RECORD_ERROR: "any other exception one record provokes: that record alone is quarantined",
}
RELATION_REASONS: dict[str, str] = {
    DUPLICATE_CONFLICT: "an id logged more than once with different content: every copy goes",
    REPEATED_STEP: "another event of the same episode has the same step",
    STEP_AFTER_TERMINAL: "a step logged after its episode's terminal step",
    ORPHAN_OUTCOME: "an outcome for an event_id that no step has",
    OUTCOME_OF_REJECTED_STEP: "an outcome of a step that was quarantined",
    OUTCOME_BEFORE_STEP: "an outcome whose timestamp is earlier than its step's",
}
FILE_REASONS: dict[str, str] = {
    NOT_MCAP: "an `.mcap` file that does not start with the MCAP magic",
    TRUNCATED_FILE: "the file ends before its format's end (cut short, or empty)",
    CRC_MISMATCH: "an MCAP chunk whose CRC disagrees with its bytes",
    UNKNOWN_COMPRESSION: "an MCAP chunk compressed by a codec other than zstd or lz4",
    UNREADABLE_FILE: (
        "a region that cannot be read: a corrupt record, gzip stream or Parquet row group, "
        "a chunk never found where its index says"
    ),
    DECODE_ERROR: (
        "an MCAP chunk that does not decompress to its size or parse, or a message whose "
        "channel, schema or encoding cannot decode it"
    ),
}
MEANINGS: dict[str, str] = {**RECORD_REASONS, **RELATION_REASONS, **FILE_REASONS}
REJECTION_CODES: tuple[str, ...] = tuple(RECORD_REASONS)


def markdown_table() -> str:
    """The reason codes as the Markdown table of ``datasets/README.md``."""
    lines = ["| code | applies to | meaning |", "| --- | --- | --- |"]
    groups = (("record", RECORD_REASONS), ("record", RELATION_REASONS), ("file", FILE_REASONS))
    for applies, reasons in groups:
        lines += [f"| `{code}` | {applies} | {meaning} |" for code, meaning in reasons.items()]
    return "\n".join(lines) + "\n"
