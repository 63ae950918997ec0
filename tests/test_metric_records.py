"""The metric record: one shape for every writer, validated on reading."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from evals.lm import mean_record
from evals.records import SHARED_KEYS, MetricRecord, RecordError, read_records, write_records


def test_every_record_has_every_shared_key_in_one_order_then_its_extras():
    """A bare record and one with extras both carry all shared keys (null where not applicable),
    in the same order, with the extras after them."""
    bare = MetricRecord(name="bt_loss", value=0.5, method="bradley_terry", n=10).to_json()
    extra = MetricRecord(
        name="action_distribution",
        value=0.3,
        method="mean_action_probs",
        n=4,
        distribution=[0.7, 0.3],
        categories=["silent", "action 1"],
    ).to_json()
    assert list(bare) == list(SHARED_KEYS)
    assert list(extra) == [*SHARED_KEYS, "distribution", "categories"]
    assert bare["ci_low"] is None and bare["reliable"] is None and bare["slice"] == {}
    assert extra["distribution"] == [0.7, 0.3]


def test_non_finite_numbers_are_written_as_null():
    record = MetricRecord(
        name="m", value=float("nan"), ci_low=-math.inf, ci_high=math.inf, method="x", n=0
    )
    assert (record.value, record.ci_low, record.ci_high) == (None, None, None)


def test_mean_record_is_the_mean_with_a_t_interval():
    """Values 1, 2, 3: mean 2, s = 1, t(0.975, 2) = 4.3027, half width 4.3027/√3 = 2.4841."""
    record = mean_record("pass_rate", np.array([1.0, 2.0, 3.0]), True, "verifier", target="dpo")
    assert record.value == pytest.approx(2.0)
    assert record.ci_low == pytest.approx(2.0 - 2.48414, abs=1e-4)
    assert record.ci_high == pytest.approx(2.0 + 2.48414, abs=1e-4)
    assert (record.method, record.n, record.level, record.target) == (
        "verifier+t_interval",
        3,
        0.95,
        "dpo",
    )
    one = mean_record("pass_rate", np.array([1.0]), True, "verifier")
    assert one.value == 1.0 and one.ci_low is None and one.ci_high is None


def test_records_round_trip_through_a_file(tmp_path):
    records = [
        MetricRecord(name="a", value=1.0, method="m", n=2, slice={"language": "py"}),
        MetricRecord(name="b", value=None, method="m", n=0, step=500, selected=True),
    ]
    path = tmp_path / "metrics.json"
    write_records(path, records)
    back = read_records(path)
    assert back == records
    assert back[1].extras == {"step": 500, "selected": True}


@pytest.mark.parametrize(
    ("content", "says"),
    [
        ("{", "not a readable JSON file"),
        ('{"name": "a"}', "expected a JSON list"),
        ('[{"name": "a", "value": 1, "method": "m"}]', "record 0 is not a metric record: n:"),
        (
            '[{"name": "a", "value": "high", "method": "m", "n": 1}]',
            "record 0 is not a metric record: value:",
        ),
        ("[3]", "record 0 is not a metric record: expected an object"),
    ],
)
def test_a_malformed_metrics_file_is_one_error_naming_the_file(tmp_path, content, says):
    path = tmp_path / "metrics.json"
    path.write_text(content)
    with pytest.raises(RecordError) as caught:
        read_records(path)
    message = str(caught.value)
    assert message.startswith(f"{path}: ") and says in message and "\n" not in message


def test_written_json_has_no_nan_token(tmp_path):
    path = tmp_path / "metrics.json"
    write_records(path, [MetricRecord(name="a", value=float("nan"), method="m", n=1)])
    assert json.loads(path.read_text())[0]["value"] is None
    assert "NaN" not in path.read_text()
