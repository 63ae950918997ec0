"""Stage ``gate``: may each candidate replace the baseline? A decision per candidate, on the
metric records of the stages before it (``evals.gates.decide``).

Inputs are any artifacts with a ``metrics.json`` of metric records (DESIGN.md "Estimates are
records") whose ``samples`` point at per-unit parquet files (a unit key column ``episode_id``
or ``prompt_id``, ``value``, and slice columns). Nothing here knows which stage wrote them.
Written per candidate: ``decisions/<slug>.json`` (the decision record, versioned),
``scorecards/<slug>.html`` (self-contained) and ``junit/<slug>.xml``, the slug being the
candidate's ``evals.names.file_slug`` (names come from the logs); and ``decision.json`` with
every candidate's verdict, exit code (0 ship, 1 block, 2 inconclusive) and those paths. A
blocked candidate is a finished stage, not a failed one.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any
from xml.sax.saxutils import escape, quoteattr

import pyarrow.parquet as pq
from pydantic import ValidationError

from evals.gates.decide import (
    EXIT_CODES,
    Decision,
    Measurement,
    UnitValues,
    consistency_warning,
    decide,
)
from evals.gates.policy import GateCheck, GatePolicy
from evals.names import file_slug
from evals.records import MetricRecord, RecordError, read_records
from evals.report.scorecard import write_scorecard
from pipeline.config import (
    ConfigError,
    GateConfig,
    PipelineConfig,
    format_validation_error,
    read_toml,
)
from pipeline.runner import Stage, StageContext

DEFAULT_POLICY = Path(__file__).resolve().parents[1] / "gates" / "assistant.toml"
DEFAULT_LM_POLICY = DEFAULT_POLICY.with_name("lm.toml")
UNIT_KEYS = ("episode_id", "prompt_id", "unit_id")
RECORDS_FILE = "metrics.json"
CURRENT_PREFIX = "current:"
UNDECIDED_OUTCOMES = ("inconclusive", "skipped", "not_applicable")  # a JUnit <skipped/>
XML_FORBIDDEN = re.compile("[^\t\n\r\x20-\ud7ff\ue000-\ufffd\U00010000-\U0010ffff]")


def policy_path(path: str | Path | None) -> Path:
    """The gate policy file: ``path``, or the shipped default for the simulated assistant."""
    return DEFAULT_POLICY if path is None else Path(path)


def load_gate_policy(path: str | Path | None) -> GatePolicy:
    """Read and validate a gate policy TOML; a ConfigError naming the file and key otherwise."""
    source = policy_path(path)
    data = read_toml(source, "gate policy file")
    try:
        return GatePolicy.model_validate(data)
    except ValidationError as exc:
        message = format_validation_error(exc, str(source), GatePolicy, "gate policy")
        raise ConfigError(message) from None


def policy_file_digest(path: str | Path | None) -> str:
    """SHA-256 of the policy file's bytes (enters the stage's fingerprint)."""
    source = policy_path(path)
    if not source.is_file():
        raise ConfigError(f"{source}: gate policy file not found")
    return hashlib.sha256(source.read_bytes()).hexdigest()


class RecordIndex:
    """Metric records of one or more artifact directories, found by target and check."""

    def __init__(self, directories: Iterable[Path]) -> None:
        self.entries: list[tuple[Path, MetricRecord]] = []
        self.directories = [Path(d) for d in directories]
        for directory in self.directories:
            path = directory / RECORDS_FILE
            if not path.is_file():
                raise ConfigError(f"{directory}: no {RECORDS_FILE} of metric records")
            try:
                records = read_records(path)
            except RecordError as exc:
                raise ConfigError(str(exc)) from None
            for i, record in enumerate(records):
                if record.target is None:
                    raise ConfigError(f"{path}: record {i} ({record.name}) has no 'target'")
                self.entries.append((directory, record))

    @property
    def targets(self) -> list[str]:
        return sorted({str(r.target) for _, r in self.entries})

    def matching(self, target: str, check: GateCheck) -> list[tuple[Path, MetricRecord]]:
        """Overall (unsliced) records of ``check.metric`` for ``target`` by the check's
        estimator (the record method before '+'); on-policy records only when asked for."""
        found = []
        for directory, record in self.entries:
            if record.target != target or record.name != check.metric or record.slice:
                continue
            method = record.method.split("+", 1)[0]
            if check.estimator is not None and method != check.estimator:
                continue
            if check.estimator is None and method.startswith("on_policy"):
                continue
            found.append((directory, record))
        return found

    def lookup(self, target: str, check: GateCheck) -> Measurement | None:
        """The one record ``check`` names for ``target`` with its per-unit values, or None."""
        found = self.matching(target, check)
        if len(found) > 1:
            methods = sorted(r.method for _, r in found)
            raise ConfigError(
                f"gate check {check.name!r}: {len(found)} records of {check.metric!r} for "
                f"{target!r} ({', '.join(methods)}); set 'estimator' to choose one"
            )
        if not found:
            return None
        directory, record = found[0]
        units = read_units(samples_path(directory, record.samples)) if record.samples else None
        return Measurement(record, units, self.sliced(directory, record))

    def sliced(self, directory: Path, overall: MetricRecord) -> dict[str, dict[str, MetricRecord]]:
        """The records of the same metric, method and target on one slice value each."""
        out: dict[str, dict[str, MetricRecord]] = {}
        same = (overall.name, overall.target, overall.method)
        for d, record in self.entries:
            if d != directory or len(record.slice) != 1:
                continue
            if (record.name, record.target, record.method) == same:
                ((key, value),) = record.slice.items()
                out.setdefault(key, {})[value] = record
        return out

    def on_policy(self, target: str, metric: str) -> MetricRecord | None:
        for _, record in self.entries:
            if record.target == target and record.name == metric and not record.slice:
                if record.method.startswith("on_policy"):
                    return record
        return None


def samples_path(directory: Path, samples: str) -> Path:
    """The per-unit file a record's ``samples`` names: a relative path inside its artifact
    directory; a ConfigError naming the record file for any other path."""
    relative = PurePosixPath(samples)
    if relative.is_absolute() or "\\" in samples or ".." in relative.parts or not relative.parts:
        raise ConfigError(
            f"{directory / RECORDS_FILE}: a record's samples path {samples!r} leaves its "
            "artifact directory"
        )
    return directory / relative


def read_units(path: Path) -> UnitValues:
    """Per-unit values: the unit key column, ``value``, every other column a slice key."""
    if not path.is_file():
        raise ConfigError(f"{path}: the per-unit samples a metric record points at are missing")
    table = pq.read_table(path)
    key = next((k for k in UNIT_KEYS if k in table.column_names), None)
    if key is None or "value" not in table.column_names:
        raise ConfigError(f"{path}: needs a unit key column ({', '.join(UNIT_KEYS)}) and 'value'")
    columns = {
        name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names
    }
    slices = {k: v.astype(str) for k, v in columns.items() if k not in (key, "value")}
    return UnitValues(columns[key].astype(str), columns["value"].astype(float), slices)


def gate_one(policy: GatePolicy, index: RecordIndex, candidate: str, baseline: str) -> Decision:
    """The decision for ``candidate`` against ``baseline``; a warning when the baseline's
    off-policy value disagrees with its own on-policy return beyond both intervals."""
    for name in (candidate, baseline):
        if name not in index.targets:
            raise ConfigError(
                f"no metric records for {name!r}; targets with records: " + ", ".join(index.targets)
            )
    warnings = []
    for check in policy.checks:
        if check.role in ("success", "guardrail"):
            measured = index.lookup(baseline, check)
            on_policy = index.on_policy(baseline, check.metric)
            if measured is not None and on_policy is not None:
                warning = consistency_warning(measured.record, on_policy)
                if warning and warning not in warnings:
                    warnings.append(warning)
    return decide(policy, index.lookup, candidate, baseline, warnings=warnings)


def shown_path(path: Path, name: str, fp: str) -> str:
    """``<stage>/<fingerprint>`` for an artifact of the store (so a decision does not depend on
    where the store lives); any other directory as given."""
    return f"{name}/{fp}" if path.parts[-2:] == (name, fp) else str(path)


def decision_record(
    decision: Decision, index: RecordIndex, inputs: dict[str, str], policy_file: Path
) -> dict[str, Any]:
    """``Decision.to_dict()`` with the input artifacts, the policy file, and the diagnostics
    (the warnings of the records the checks used)."""
    record = decision.to_dict()
    record["inputs"] = [
        {"name": name, "fingerprint": fp, "path": shown_path(Path(path), name, fp)}
        for (name, fp), path in zip(inputs.items(), index.directories, strict=False)
    ]
    record["policy_file"] = str(policy_file)
    record["policy_file_sha256"] = hashlib.sha256(policy_file.read_bytes()).hexdigest()
    reasons = {
        str(r.get("reason"))
        for c in decision.checks
        for r in c.records.values()
        if r.get("reliable") is False and r.get("reason")
    }
    record["diagnostics"] = sorted(reasons)
    return record


def xml_chars(text: str) -> str:
    """``text`` without the characters XML 1.0 cannot hold (C0 controls other than tab,
    newline and carriage return, lone surrogates, U+FFFE and U+FFFF): a strict parser rejects
    a document with any of them, even escaped."""
    return XML_FORBIDDEN.sub("", text)


def _xml_attr(text: str) -> str:
    return quoteattr(xml_chars(text))


def _xml_text(text: str) -> str:
    return escape(xml_chars(text), {"\r": "&#13;"})


def junit_xml(record: dict[str, Any]) -> str:
    """The checks as one JUnit test suite: a failure per failing check, a skip per
    inconclusive, skipped or not applicable one, for CI systems that read JUnit. Every string
    passes :func:`xml_chars`, then XML escaping."""
    checks = record["checks"]
    suite = f"gate {record['candidate']} vs {record['baseline']}"
    failures = sum(c["outcome"] == "fail" and c["severity"] == "fail" for c in checks)
    skipped = sum(c["outcome"] in UNDECIDED_OUTCOMES for c in checks)
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<testsuite name={_xml_attr(suite)} tests="{len(checks)}" '
        f'failures="{failures}" skipped="{skipped}">',
    ]
    for c in checks:
        lines.append(f"  <testcase classname={_xml_attr(c['area'])} name={_xml_attr(c['name'])}>")
        if c["outcome"] == "fail" and c["severity"] == "fail":
            lines.append(f"    <failure message={_xml_attr(c['sentence'])}/>")
        elif c["outcome"] in UNDECIDED_OUTCOMES:
            lines.append(f"    <skipped message={_xml_attr(c['sentence'])}/>")
        lines.append(f"    <system-out>{_xml_text(c['sentence'])}</system-out>")
        lines.append("  </testcase>")
    lines.append("</testsuite>")
    return "\n".join(lines) + "\n"


def write_decision(
    out: Path, candidate: str, record: dict[str, Any], junit: bool
) -> dict[str, str]:
    """decision, scorecard (and JUnit) files for one candidate, named by its
    :func:`file_slug`; their paths relative to out."""
    name = file_slug(candidate)
    paths = {"decision": f"decisions/{name}.json", "scorecard": f"scorecards/{name}.html"}
    (out / "decisions").mkdir(parents=True, exist_ok=True)
    (out / paths["decision"]).write_text(json.dumps(record, indent=2, allow_nan=False) + "\n")
    write_scorecard(record, out / paths["scorecard"])
    if junit:
        paths["junit"] = f"junit/{name}.xml"
        (out / "junit").mkdir(parents=True, exist_ok=True)
        (out / paths["junit"]).write_text(junit_xml(record))
    return paths


@dataclass(frozen=True)
class GateGroup:
    """Candidates decided against one baseline under one gate policy."""

    policy_file: str | Path | None
    baseline: str
    candidates: tuple[str, ...]


def run_gates(
    record_dirs: Sequence[Path],
    inputs: dict[str, str],
    groups: Sequence[GateGroup],
    out: Path,
    junit: bool = True,
) -> dict[str, Any]:
    """Decide every group's candidates and write the outputs into ``out``; ``decision.json``
    lists every candidate with its baseline and policy (the first group's at the top level)."""
    index = RecordIndex(record_dirs)
    policies = [load_gate_policy(g.policy_file) for g in groups]
    summary: dict[str, Any] = {
        "baseline": groups[0].baseline,
        "policy": policies[0].name,
        "policy_digest": policies[0].digest(),
        "candidates": {},
    }
    for group, policy in zip(groups, policies, strict=True):
        for candidate in group.candidates:
            decision = gate_one(policy, index, candidate, group.baseline)
            record = decision_record(decision, index, inputs, policy_path(group.policy_file))
            paths = write_decision(out, candidate, record, junit)
            summary["candidates"][candidate] = {
                "verdict": decision.verdict,
                "exit_code": decision.exit_code,
                "reasons": decision.reasons,
                "baseline": group.baseline,
                "policy": policy.name,
                **paths,
            }
    (out / "decision.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def run_gate(
    record_dirs: Sequence[Path],
    inputs: dict[str, str],
    candidates: Sequence[str],
    baseline: str,
    policy_file: str | Path | None,
    out: Path,
    junit: bool = True,
) -> dict[str, Any]:
    """Decide every candidate against the baseline and write the outputs into ``out``."""
    group = GateGroup(policy_file, baseline, tuple(candidates))
    return run_gates(record_dirs, inputs, [group], out, junit)


def resolve_baseline(baseline: str, targets: Sequence[str]) -> str:
    """``current`` names the current logging checkpoint's target (``current:<name>``)."""
    if baseline != "current":
        return baseline
    current = [t for t in targets if t.startswith(CURRENT_PREFIX)]
    if len(current) != 1:
        raise ConfigError(f"[gate].baseline = 'current': {len(current)} current checkpoint targets")
    return current[0]


def default_candidates(targets: Sequence[str], baseline: str) -> list[str]:
    """Every trained policy but BC (the behaviour estimate) and the baseline."""
    return [t for t in targets if t not in (baseline, "bc") and not t.startswith(CURRENT_PREFIX)]


def combined_exit_code(verdicts: Iterable[str]) -> int:
    """0 when every candidate ships, 1 when any is blocked, else 2 (some inconclusive)."""
    verdicts = list(verdicts)
    if "block" in verdicts:
        return EXIT_CODES["block"]
    if "inconclusive" in verdicts:
        return EXIT_CODES["inconclusive"]
    return EXIT_CODES["ship"]


def lm_group(config: GateConfig, targets: Sequence[str]) -> GateGroup:
    """The language-model policies against their reference (``eval_lm`` targets)."""
    candidates = config.lm_candidates or [t for t in targets if t != config.lm_baseline]
    return GateGroup(config.lm_policy or DEFAULT_LM_POLICY, config.lm_baseline, tuple(candidates))


def _run(ctx: StageContext) -> None:
    config: GateConfig = ctx.config
    groups, dirs, inputs = [], [], {}
    if "ope" in ctx.inputs:
        index = RecordIndex([ctx.inputs["ope"]])
        baseline = resolve_baseline(config.baseline, index.targets)
        candidates = config.candidates or default_candidates(index.targets, baseline)
        groups.append(GateGroup(config.policy, baseline, tuple(candidates)))
    if "eval_lm" in ctx.inputs:
        groups.append(lm_group(config, RecordIndex([ctx.inputs["eval_lm"]]).targets))
    for name in ("ope", "eval_lm"):
        if name in ctx.inputs:
            dirs.append(ctx.inputs[name])
            inputs[name] = ctx.input_manifests[name]["fingerprint"]
    ctx.manifest.update(run_gates(dirs, inputs, groups, ctx.out, config.junit))


def stage(config: PipelineConfig) -> Stage:
    lm = ("eval_lm",) if config.align.enabled else ()
    return Stage(
        name="gate",
        section="gate",
        inputs=("ope", *lm),
        fn=_run,
        description="Ship/block/inconclusive per candidate against its baseline.",
        external_inputs=lambda section: {
            "gate_policy": policy_file_digest(section.policy),
            "lm_gate_policy": policy_file_digest(section.lm_policy or DEFAULT_LM_POLICY),
        },
    )
