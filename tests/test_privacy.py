"""Minimal collection: keyed pseudonyms, the key never optional by accident, scrubbed text,
dropped fields."""

from __future__ import annotations

import hashlib
import hmac

import pytest

from pipeline.config import DEFAULT_SCRUB_PATTERNS
from pipeline.io import privacy
from pipeline.io.privacy import (
    PrivacyError,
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
