"""Minimal collection: keyed pseudonyms, the key never optional by accident, scrubbed text,
dropped fields."""

from __future__ import annotations

import hashlib
import hmac
import json
from collections import Counter

import pytest

from pipeline.config import DEFAULT_SCRUB_PATTERNS
from pipeline.io import privacy
from pipeline.io.privacy import (
    PrivacyError,
    QuarantineSanitiser,
    Scrubber,
    anonymisation_key,
    anonymise,
    drop_fields,
    key_fingerprint,
    scrub_record,
    validate_drop_fields,
)

KEY = b"test-key-0123456789"


def test_anonymise_is_hmac_sha256_truncated_to_24_hex():
    expected = "anon-" + hmac.new(KEY, b"user-000007", hashlib.sha256).hexdigest()[:24]
    assert anonymise("user-000007", KEY) == expected
    assert anonymise("user-000007", KEY) == expected
    assert len(expected) == len("anon-") + 24


def test_other_key_or_other_id_gives_other_pseudonym():
    assert anonymise("user-000007", KEY) != anonymise("user-000007", b"another-key")
    assert anonymise("user-000007", KEY) != anonymise("user-000008", KEY)


def test_missing_or_empty_key_refuses_and_names_the_variable(monkeypatch):
    monkeypatch.delenv("RLPIPE_TEST_ANON_KEY", raising=False)
    with pytest.raises(PrivacyError) as caught:
        anonymisation_key("RLPIPE_TEST_ANON_KEY", enabled=True)
    message = str(caught.value)
    assert "refuses to run without an anonymisation key" in message
    assert "RLPIPE_TEST_ANON_KEY" in message
    assert "`anonymise = false` in [ingest]" in message
    assert isinstance(caught.value, ValueError)
    monkeypatch.setenv("RLPIPE_TEST_ANON_KEY", "")
    with pytest.raises(PrivacyError, match="RLPIPE_TEST_ANON_KEY"):
        anonymisation_key("RLPIPE_TEST_ANON_KEY", enabled=True)


def test_key_is_read_from_the_environment_and_never_needed_when_disabled(monkeypatch):
    monkeypatch.setenv("RLPIPE_TEST_ANON_KEY", "s3cret")
    assert anonymisation_key("RLPIPE_TEST_ANON_KEY", enabled=True) == b"s3cret"
    monkeypatch.delenv("RLPIPE_TEST_ANON_KEY")
    assert anonymisation_key("RLPIPE_TEST_ANON_KEY", enabled=False) is None


def test_key_fingerprint_changes_with_the_key_without_revealing_it():
    expected = hashlib.sha256(b"rlpipe-key-id" + KEY).hexdigest()[:12]
    assert key_fingerprint(KEY) == expected
    assert key_fingerprint(b"another-key") != expected
    assert key_fingerprint(None) == "none"
    assert KEY.hex() not in key_fingerprint(KEY)


SECRETS = (
    "Contact bob.smith+ci@example.co.uk or ALICE@corp.io about the build.\n"
    'client = Client(api_key="sk-live-4f9a8b7c6d5e4f3a2b1c")\n'
    "export GITHUB_TOKEN=ghp_abcdefghijklmnopqrstuvwxyz0123\n"
    "AWS_ACCESS_KEY_ID=AKIAIOSFODNN7EXAMPLE\n"
    "curl -H 'Authorization: Bearer eyJhbGciOiJIUzI1NiJ9.payload.sig'"
)
SCRUBBED = (
    "Contact [EMAIL] or [EMAIL] about the build.\n"
    'client = Client(api_key="[API_KEY]")\n'
    "export GITHUB_TOKEN=[GITHUB_TOKEN]\n"
    "AWS_ACCESS_KEY_ID=[AWS_ACCESS_KEY]\n"
    "curl -H 'Authorization: [BEARER_TOKEN]'"
)


def test_default_patterns_replace_each_secret_and_count_it():
    scrubber = Scrubber(DEFAULT_SCRUB_PATTERNS)
    assert scrubber.scrub(SECRETS) == SCRUBBED
    assert scrubber.counts == {
        "email": 2,
        "api_key": 1,
        "github_token": 1,
        "aws_access_key": 1,
        "bearer_token": 1,
    }
    scrubber.scrub("mail me: a@b.io")
    assert scrubber.counts["email"] == 3


@pytest.mark.parametrize(
    "text",
    [
        "def total(xs):\n    return sum(x for x in xs if x > 0)\n",
        "ping user@ when done; email@localhost is not an address either",
        "key = 'sk-1'  # too short to be an API key",
        "ghp_short and AKIA123 and bearer of bad news",
        "",
    ],
)
def test_ordinary_text_is_left_alone(text):
    scrubber = Scrubber(DEFAULT_SCRUB_PATTERNS)
    assert scrubber.scrub(text) == text
    assert sum(scrubber.counts.values()) == 0


def test_patterns_apply_in_the_given_order():
    text = "token abc123 here"
    first = Scrubber({"word": r"abc\d+", "digits": r"\d+"})
    assert first.scrub(text) == "token [WORD] here"
    assert first.counts == {"word": 1}
    second = Scrubber({"digits": r"\d+", "word": r"abc\d+"})
    assert second.scrub(text) == "token abc[DIGITS] here"
    assert second.counts == {"digits": 1}


def test_a_recurring_text_is_scrubbed_and_counted_every_time(monkeypatch):
    """Results are memoised per text; a memo hit still counts its matches, and a full memo
    or a long text changes nothing but the cost."""
    monkeypatch.setattr(privacy, "MEMO_ENTRIES", 2)
    long_text = "a@b.io " * (privacy.MEMO_TEXT_CHARS // 7 + 1)
    texts = ["mail a@b.io", "clean", "x@y.io, z@w.io", long_text] * 3
    scrubber = Scrubber(DEFAULT_SCRUB_PATTERNS)
    fresh = [Scrubber(DEFAULT_SCRUB_PATTERNS).scrub(text) for text in texts]
    assert [scrubber.scrub(text) for text in texts] == fresh
    assert fresh[:3] == ["mail [EMAIL]", "clean", "[EMAIL], [EMAIL]"]
    assert scrubber.counts == {"email": 3 * (1 + 2 + long_text.count("@"))}


COLUMN_TEXTS = [
    SECRETS,
    None,
    "",
    "clean code",
    "mail a@b.io",
    "é@ü.de and ä@b.io",  # the classes are ASCII: neither is an address
    "x" * 5000 + " AKIAIOSFODNN7EXAMPLE " + "y" * 5000,
    "xAKIAIOSFODNN7EXAMPLE",  # no word boundary before AKIA
    "BEARER    abcdefghijklmnopqrstuvwxyz",
    "bearer\tabcdefghijklmnop==",
    "sk-live-ABCDEFGHIJKLMNOPQRSTUVWXé",
    "line one\nghp_abcdefghijklmnopqrstuvwxyz0123\x00 after a NUL",
    "😀 a@b.io 😀",
]


@pytest.mark.parametrize("arrow_screen", [True, False])
def test_a_text_column_is_scrubbed_as_each_of_its_texts_is(arrow_screen):
    """The scan scrubs a batch's text column at once: Arrow's RE2 screens the column, the
    matched texts are scrubbed one by one (or, where Arrow cannot compile a pattern, every
    text is screened here). Same texts, same counts as scrubbing each text; counts are left
    for the caller to add."""
    import pyarrow as pa

    scrubber = Scrubber(DEFAULT_SCRUB_PATTERNS)
    assert scrubber._arrow_screen
    scrubber._arrow_screen = arrow_screen
    one_by_one = Scrubber(DEFAULT_SCRUB_PATTERNS)
    expected = [None if t is None else one_by_one.scrub(t) for t in COLUMN_TEXTS]
    column, found = scrubber.scrub_array(pa.array(COLUMN_TEXTS, pa.string()))
    assert column.to_pylist() == expected
    assert found == one_by_one.counts
    assert found["email"] == 2 + 1 + 1 and found["aws_access_key"] == 2
    assert sum(scrubber.counts.values()) == 0
    clean = pa.array(["a", None, "b"], pa.string())
    assert scrubber.scrub_array(clean) == (clean, {})


STEP = {
    "event_id": "ev-1",
    "observation": {"features": [0.5], "text": "mail bob@example.com"},
    "action": {"id": 1, "text": "ask alice@example.org"},
    "latency_ms": {"queue": 1.0},
    "terminal": False,
}


def test_drop_fields_returns_a_copy_without_the_paths():
    out = drop_fields(STEP, ["observation.text", "action.text", "latency_ms", "no.such.path"])
    assert out == {
        "event_id": "ev-1",
        "observation": {"features": [0.5]},
        "action": {"id": 1},
        "terminal": False,
    }
    assert STEP["observation"]["text"] == "mail bob@example.com"
    assert "latency_ms" in STEP
    assert drop_fields(STEP, ["event_id.nested", "terminal.x"]) == STEP


def test_required_fields_may_not_be_dropped():
    validate_drop_fields("interaction.step", ["observation.text", "action.text"])
    validate_drop_fields("preference.pair", ["margin", "timestamp_ns"])
    with pytest.raises(ValueError, match="event_id") as caught:
        validate_drop_fields("interaction.step", ["observation.text", "event_id"])
    assert "observation.text" not in str(caught.value)
    with pytest.raises(ValueError, match="latency_ms.queue"):
        validate_drop_fields("interaction.step", ["latency_ms.queue"])
    with pytest.raises(ValueError, match="annotator_id"):
        validate_drop_fields("preference.pair", ["annotator_id"])


def test_scrub_record_scrubs_the_free_text_of_each_kind_into_a_new_record():
    scrubber = Scrubber(DEFAULT_SCRUB_PATTERNS)
    out = scrub_record("interaction.step", STEP, scrubber)
    assert out["observation"] == {"features": [0.5], "text": "mail [EMAIL]"}
    assert out["action"] == {"id": 1, "text": "ask [EMAIL]"}
    assert STEP["observation"]["text"] == "mail bob@example.com"
    pair = {"pair_id": "a@b.io", "prompt": "x@y.io?", "chosen": "z@w.io", "rejected": "no"}
    assert scrub_record("preference.pair", pair, scrubber) == {
        "pair_id": "a@b.io",
        "prompt": "[EMAIL]?",
        "chosen": "[EMAIL]",
        "rejected": "no",
    }
    prompt = {"prompt_id": "p-1", "prompt": "echo a@b.io", "answer": "a@b.io", "task_type": "t"}
    scrubbed = scrub_record("task.prompt", prompt, scrubber)
    assert (scrubbed["prompt"], scrubbed["answer"]) == ("echo [EMAIL]", "[EMAIL]")
    assert scrubber.counts["email"] == 6
    outcome = {"event_id": "a@b.io", "kind": "accepted", "value": 1.0, "timestamp_ns": 1}
    assert scrub_record("interaction.outcome", outcome, scrubber) == outcome


@pytest.mark.parametrize("arrow_screen", [True, False])
def test_matching_finds_the_texts_scrubbing_would_change(arrow_screen):
    """The identifier screen and the text screen share one decision: a text matches where
    scrubbing it would replace something (with Arrow's RE2, or here where Arrow cannot)."""
    import pyarrow as pa

    scrubber = Scrubber(DEFAULT_SCRUB_PATTERNS)
    scrubber._arrow_screen = arrow_screen
    one_by_one = Scrubber(DEFAULT_SCRUB_PATTERNS)
    expected = [t is not None and one_by_one.scrub(t) != t for t in COLUMN_TEXTS]
    assert scrubber.matching(pa.array(COLUMN_TEXTS, pa.string())).tolist() == expected
    assert [scrubber.found(t) for t in ("ev-1", "ev-1 a@b.io")] == [False, True]


def test_scrub_record_counts_the_fields_it_scrubbed():
    changed = Counter()
    pair = {"pair_id": "p", "prompt": "x@y.io?", "chosen": "z@w.io and a@b.io", "rejected": "no"}
    scrub_record("preference.pair", pair, Scrubber(DEFAULT_SCRUB_PATTERNS), changed)
    assert changed == {"prompt": 1, "chosen": 1}


SANITISER = QuarantineSanitiser(KEY, Scrubber(DEFAULT_SCRUB_PATTERNS))


def test_every_value_under_a_key_naming_an_id_is_hashed_whatever_its_case_depth_or_type():
    """Keys are compared decoded (``user\\u005fid`` is ``user_id``), in any case, separator and
    compatibility form; a value of any type is hashed (non-strings as their JSON); a key that
    names an id among other text is hashed too; every other string is scrubbed."""
    payload = (
        b'{"user\\u005fid": 7, "User-ID": ["a1"], "x": {"annotatorId": {"raw": "b2"}},'
        b' "raw_user_id": "c3", "\xef\xbd\x95ser_id": "d4", "note": "mail me@corp.io",'
        b' "list": [{"ANNOTATOR_ID": null}]}'
    )
    safe = SANITISER.payload(payload)
    assert safe.kept == "sanitised" and safe.prefix is None
    assert json.loads(safe.raw) == {
        "user_id": anonymise("7", KEY),
        "User-ID": anonymise('["a1"]', KEY),
        "x": {"annotatorId": anonymise('{"raw": "b2"}', KEY)},
        anonymise("raw_user_id", KEY): anonymise("c3", KEY),
        "\uff55ser_id": anonymise("d4", KEY),
        "note": "mail [EMAIL]",
        "list": [{"ANNOTATOR_ID": None}],
    }
    assert (safe.size, safe.sha256) == (
        len(payload),
        hmac.new(KEY, payload, hashlib.sha256).hexdigest(),
    )
    assert SANITISER.text("raw_user_id: additional property, c3 and 7", safe.ids) == (
        f"{anonymise('raw_user_id', KEY)}: additional property, {anonymise('c3', KEY)} and "
        f"{anonymise('7', KEY)}"
    )


@pytest.mark.parametrize(
    "payload",
    [
        b'{"event_id": "e1", "user\\u005fid": "zed-42", "step": 0',  # cut, escaped key
        b'{"event_id": "e1", "user_id": ["zed-42", "',  # cut, array value
        b"user_id=zed-42 checkpoint=a",  # plain text
        b'"user_id=zed-42"',  # JSON, but no object
        b'[{"user_id": "zed-42"}]',
        b'{"user_id": "zed-42", "x": "\xff"}',  # not UTF-8
    ],
)
def test_a_payload_that_is_no_json_object_keeps_only_its_length_and_keyed_digest(payload):
    safe = SANITISER.payload(payload)
    assert (safe.raw, safe.kept, safe.prefix, safe.ids) == (None, "summary", None, ())
    assert safe.sha256 == hmac.new(KEY, payload, hashlib.sha256).hexdigest()
    assert safe.size == len(payload)


def test_a_sanitised_payload_too_large_to_keep_keeps_its_start_only():
    payload = json.dumps({"user_id": "zed-42", "text": "a@b.io " + "x" * (1 << 20)}).encode()
    safe = SANITISER.payload(payload)
    assert (safe.raw, safe.kept) == (None, "summary")
    start = f'{{"user_id":"{anonymise("zed-42", KEY)}","text":"[EMAIL] ' + "x" * 256
    assert safe.prefix == start[:256]
    assert len(safe.prefix) == 256


def test_a_rejected_records_id_is_hashed_as_the_datasets_hash_it():
    assert SANITISER.record_id("ev-1 a@b.io") == anonymise("ev-1 a@b.io", KEY)
    assert SANITISER.record_id("ev-" + "9" * 300) == "ev-" + "9" * 253
    assert SANITISER.record_id(None) is None
    keyless = QuarantineSanitiser(None, Scrubber(DEFAULT_SCRUB_PATTERNS))
    assert keyless.record_id("ev-1 a@b.io") == "ev-1 [EMAIL]"
    assert keyless.payload(b"user_id=zed").sha256 == hashlib.sha256(b"user_id=zed").hexdigest()
