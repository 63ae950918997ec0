"""``rlpipe gate --records``: any artifact with metric records and per-unit samples is a valid
input; the exit code is the decision (0 ship, 1 block, 2 inconclusive or a bad policy)."""

from __future__ import annotations

import json
import xml.dom.minidom
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from evals.names import file_slug, one_line
from pipeline.cli import EXIT_CONFIG, main
from pipeline.stages.gate import junit_xml, xml_chars

N = 300


def write_records(
    directory: Path, metrics: dict[str, dict[str, np.ndarray]], tasks=("math", "code")
) -> Path:
    """metrics.json + per_unit parquet for {target: {metric: per-prompt values}}, keyed by
    prompt_id like an LM evaluation would be, with a task_type slice (every third prompt
    ``tasks[0]``)."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "per_unit").mkdir(exist_ok=True)
    records = []
    task = np.where(np.arange(N) % 3 == 0, *tasks)
    for target, by_metric in metrics.items():
        for metric, values in by_metric.items():
            path = f"per_unit/{file_slug(target)}__{metric}.parquet"
            table = {"prompt_id": [f"p{i}" for i in range(N)], "value": values, "task_type": task}
            pq.write_table(pa.table(table), directory / path)
            records.append(
                {
                    "name": metric,
                    "value": float(np.mean(values)),
                    "method": "mean",
                    "n": N,
                    "slice": {},
                    "higher_is_better": metric != "latency_ms",
                    "target": target,
                    "samples": path,
                }
            )
    (directory / "metrics.json").write_text(json.dumps(records))
    (directory / "manifest.json").write_text(json.dumps({"fingerprint": "f" * 20}))
    return directory


POLICY = """
version = 1
name = "lm"
[[checks]]
name = "pass rate improves"
metric = "pass_rate"
role = "success"
area = "Quality"
[[checks]]
name = "latency holds"
metric = "latency_ms"
role = "guardrail"
area = "Systems"
margin = 0.10
margin_kind = "relative"
"""


@pytest.fixture
def records(tmp_path):
    rng = np.random.default_rng(0)
    solved = rng.random(N)
    latency = rng.lognormal(np.log(500), 0.3, N)

    def make(pass_share: float, latency_factor: float) -> dict[str, np.ndarray]:
        return {
            "pass_rate": (solved < pass_share).astype(float),
            "latency_ms": latency * latency_factor,
        }

    metrics = {
        "base": make(0.5, 1.0),
        "better": make(0.7, 1.02),
        "slower": make(0.7, 1.5),
        "same": make(0.5, 1.0),
    }
    policy = tmp_path / "gates.toml"
    policy.write_text(POLICY)
    return write_records(tmp_path / "eval", metrics), policy


def gate(records, policy, out, *candidates, extra=()) -> int:
    argv = ["gate", "--records", str(records), "--policy", str(policy), "--baseline", "base"]
    for c in candidates:
        argv += ["--candidate", c]
    return main([*argv, "--out", str(out), *extra])


def test_ship_block_and_inconclusive_exit_codes(records, tmp_path, capsys):
    data, policy = records
    assert gate(data, policy, tmp_path / "ship", "better") == 0
    assert gate(data, policy, tmp_path / "block", "slower") == 1
    assert gate(data, policy, tmp_path / "same", "same") == 2
    out = capsys.readouterr().out
    assert "BETTER" not in out and "SHIP" in out and "BLOCK" in out and "INCONCLUSIVE" in out
    decision = json.loads((tmp_path / "block" / "decisions" / "slower.json").read_text())
    assert decision["verdict"] == "block" and decision["exit_code"] == 1
    latency = next(c for c in decision["checks"] if c["name"] == "latency holds")
    assert latency["outcome"] == "fail" and latency["comparison"]["paired"]
    assert "regression" in latency["sentence"]
    assert decision["inputs"][0]["fingerprint"] == "f" * 20
    assert len(decision["policy_file_sha256"]) == 64
    assert (tmp_path / "block" / "scorecards" / "slower.html").read_text().count("BLOCK") >= 1
    junit = ET.parse(tmp_path / "block" / "junit" / "slower.xml").getroot()
    assert junit.get("failures") == "1" and junit.get("tests") == "2"


def test_several_candidates_exit_with_the_worst_verdict(records, tmp_path):
    data, policy = records
    assert gate(data, policy, tmp_path / "two", "better", "slower") == 1
    summary = json.loads((tmp_path / "two" / "decision.json").read_text())
    assert {k: v["verdict"] for k, v in summary["candidates"].items()} == {
        "better": "ship",
        "slower": "block",
    }


def test_a_missing_required_metric_is_inconclusive(records, tmp_path):
    data, policy = records
    policy.write_text(
        POLICY + '[[checks]]\nname = "tool use"\nmetric = "tool_calls"\nrole = "guardrail"\n'
    )
    assert gate(data, policy, tmp_path / "missing", "better") == 2
    decision = json.loads((tmp_path / "missing" / "decisions" / "better.json").read_text())
    assert "tool_calls: no record for the candidate" in " ".join(decision["reasons"])


def test_a_malformed_policy_names_the_key_exits_64_and_writes_nothing(records, tmp_path, capsys):
    data, policy = records
    policy.write_text(POLICY.replace("margin = 0.10", "margin = -0.1"))
    out = tmp_path / "bad"
    assert gate(data, policy, out, "better") == EXIT_CONFIG == 64
    err = capsys.readouterr().err
    assert "checks.1.margin" in err and str(policy) in err and "Traceback" not in err
    assert not out.exists()
    policy.write_text(POLICY.replace('role = "guardrail"', 'role = "gaurdrail"'))
    assert gate(data, policy, out, "better") == EXIT_CONFIG
    assert "checks.1.role" in capsys.readouterr().err and not out.exists()


def test_unknown_targets_and_missing_records_are_one_line_errors(records, tmp_path, capsys):
    data, policy = records
    assert gate(data, policy, tmp_path / "x", "nobody") == EXIT_CONFIG
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "rlpipe: no metric records for 'nobody'; targets with records: base, better, same, slower"
    ]
    argv = ["gate", "--records", str(tmp_path / "nothing"), "--out", str(tmp_path / "y")]
    assert main(argv) == EXIT_CONFIG
    assert "no metrics.json" in capsys.readouterr().err


def test_usage_errors_exit_apart_from_inconclusive_and_before_the_statistics_load(tmp_path):
    """A scheduler tells a wrong call from an undecided candidate: a --records directory
    without records, a missing policy file and an unknown flag exit 64, never the gate's 2,
    and the first two are found before pipeline.stages.gate (scipy, pandas) is imported."""
    import subprocess
    import sys

    probe = (
        "import sys\nfrom pipeline.cli import main\n"
        "code = main(sys.argv[1:])\n"
        "print(code, 'pipeline.stages.gate' in sys.modules, 'scipy' in sys.modules)\n"
    )
    out = str(tmp_path / "y")
    for argv in (
        ["gate", "--records", str(tmp_path / "nothing"), "--out", out],
        ["gate", "--records", str(tmp_path), "--policy", str(tmp_path / "no.toml"), "--out", out],
    ):
        (tmp_path / "metrics.json").write_text("[]")
        done = subprocess.run(
            [sys.executable, "-c", probe, *argv], capture_output=True, text=True, check=False
        )
        assert done.stdout.split() == ["64", "False", "False"], done.stderr
        assert done.stderr.count("\n") == 1 and "rlpipe:" in done.stderr
    assert not (tmp_path / "y").exists()
    with pytest.raises(SystemExit) as exit_:
        main(["gate", "--no-such-flag"])
    assert exit_.value.code == EXIT_CONFIG


# ---- hostile strings in the JUnit XML ----------------------------------------------------------
HOSTILE = "a\x01b\x00c\x1bd\ud800e\udfff\ufffef\uffff \"q\" 'q' ]]> <x/> &amp; \t\r\n é 😀"
STRIPPED = "abcdef \"q\" 'q' ]]> <x/> &amp; \t\r\n é 😀"


def junit_record(text: str) -> dict:
    checks = [
        {"area": text, "name": text, "outcome": o, "severity": "fail", "sentence": text}
        for o in ("fail", "inconclusive", "pass")
    ]
    return {"candidate": text, "baseline": text, "checks": checks}


def test_xml_chars_strips_exactly_what_xml_1_0_forbids():
    assert xml_chars(HOSTILE) == STRIPPED
    allowed = "\t\n\r \ud7ff\ue000\ufffd\U00010000\U0010ffff\x7f\x85"
    assert xml_chars(allowed) == allowed


def test_junit_parses_strictly_and_every_string_round_trips_minus_forbidden_characters():
    """Names and sentences with C0 controls, NUL, ESC, lone surrogates, U+FFFE/U+FFFF, quotes,
    ``]]>``, markup and entities: the document is UTF-8 that expat and minidom accept, and
    each attribute and text reads back as written, less the characters XML cannot carry."""
    document = junit_xml(junit_record(HOSTILE)).encode("utf-8")
    xml.dom.minidom.parseString(document)
    suite = ET.fromstring(document)
    assert suite.get("name") == f"gate {STRIPPED} vs {STRIPPED}"
    assert (suite.get("tests"), suite.get("failures"), suite.get("skipped")) == ("3", "1", "1")
    cases = suite.findall("testcase")
    assert [(c.get("classname"), c.get("name")) for c in cases] == [(STRIPPED, STRIPPED)] * 3
    assert cases[0].find("failure").get("message") == STRIPPED
    assert cases[1].find("skipped").get("message") == STRIPPED
    assert [c.find("system-out").text for c in cases] == [STRIPPED] * 3


HOSTILE_POLICY = """
version = 1
name = "lm"
[[checks]]
name = "latency holds \\u0000\\u0001 \\u001b ]]> <&> \\"q\\" \\ufffe"
metric = "latency_ms"
role = "guardrail"
area = "Systems"
margin = 0.10
margin_kind = "relative"
slices = ["task_type"]
"""


def test_hostile_candidates_and_slice_values_give_files_and_xml_that_hold(tmp_path, capsys):
    """A candidate slower only on the slice ``ma\\x01th…`` fails on it: its names, the slice
    value and the sentence reach the decision exactly, the files are named by the slug, and
    the JUnit XML parses."""
    rng = np.random.default_rng(1)
    latency = rng.lognormal(np.log(500), 0.3, N)
    slow = np.where(np.arange(N) % 3 == 0, 1.2, 1.0)
    tasks = ('ma\x01th\x1b]]><&"\ufffe', "code")
    candidates = ["team/assist-v3", "team:assist-v3", "../../x", "<script>x</script>", "\udcff"]
    metrics = {c: {"latency_ms": latency * slow} for c in candidates}
    data = write_records(tmp_path / "eval", {"base": {"latency_ms": latency}, **metrics}, tasks)
    policy = tmp_path / "policy.toml"
    policy.write_text(HOSTILE_POLICY)
    assert gate(data, policy, tmp_path / "out", *candidates) == 1
    out = tmp_path / "out"
    summary = json.loads((out / "decision.json").read_text())
    assert list(summary["candidates"]) == candidates
    assert len({r["junit"] for r in summary["candidates"].values()}) == len(candidates)
    printed = capsys.readouterr().out
    for name, result in summary["candidates"].items():
        assert result["junit"] == f"junit/{file_slug(name)}.xml"
        decision = json.loads((out / result["decision"]).read_text())
        (check,) = decision["checks"]
        assert decision["candidate"] == name and check["outcome"] == "fail"
        failed = [s for s in check["slices"] if s["outcome"] == "fail"]
        assert [s["value"] for s in failed] == [tasks[0]] and tasks[0] in check["sentence"]
        suite = ET.fromstring((out / result["junit"]).read_bytes())
        case = suite.find("testcase")
        assert case.get("name") == xml_chars(check["name"]) == 'latency holds   ]]> <&> "q" '
        assert case.get("classname") == "Systems"
        assert case.find("failure").get("message") == xml_chars(check["sentence"])
        assert f"  {one_line(name)}" in printed
    assert sorted(p.name for p in out.rglob("*")) == sorted(
        ["decision.json", "decisions", "junit", "scorecards"]
        + [f"{file_slug(c)}.{ext}" for c in candidates for ext in ("json", "xml", "html")]
    )


@pytest.mark.parametrize("samples", ["../../outside.parquet", "/etc/passwd", "per_unit\\x.parquet"])
def test_a_record_whose_samples_leave_its_artifact_is_refused(records, tmp_path, capsys, samples):
    """The gate reads the per-unit file a record names only inside the record's artifact."""
    data, policy = records
    rows = json.loads((data / "metrics.json").read_text())
    for row in rows:
        if row["target"] == "better" and row["samples"]:
            row["samples"] = samples
    (data / "metrics.json").write_text(json.dumps(rows))
    assert gate(data, policy, tmp_path / "out", "better") == EXIT_CONFIG
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"rlpipe: {data / 'metrics.json'}: a record's samples path {samples!r} leaves its "
        "artifact directory"
    ]


def test_a_malformed_record_is_one_line_naming_the_file(records, tmp_path, capsys):
    data, policy = records
    rows = json.loads((data / "metrics.json").read_text())
    del rows[0]["n"]
    (data / "metrics.json").write_text(json.dumps(rows))
    assert gate(data, policy, tmp_path / "out", "better") == EXIT_CONFIG
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"rlpipe: {data / 'metrics.json'}: record 0 is not a metric record: n: Field required"
    ]
