"""Typed pipeline configuration, one section per stage, loaded from TOML.

Every field has a default and a description; unknown keys, wrong types and values out
of range are rejected before any work starts, with the file, the key path and the
allowed values in the message.
"""

from __future__ import annotations

import hashlib
import tomllib
import typing
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, ValidationError, model_validator

from evals.ope.config import OPEConfig
from models.alignment.config import AlignConfig
from models.offline.config import (
    Algorithm,
    BCConfig,
    BCQConfig,
    CQLConfig,
    IQLConfig,
    LoopConfig,
    TD3BCConfig,
)
from models.strict import StrictConfig
from pipeline.errors import UsageError


class ConfigError(UsageError):
    """A configuration file or value that cannot be used; the message says where and why."""


class RewardWeights(StrictConfig):
    """Signed weights λ of the reward components (R = Σ λ_k·c_k − τ·shown)."""

    accepted: float = Field(1.0, description="Weight of an accepted suggestion (count 0/1).")
    persisted: float = Field(
        0.3, description="Weight of an accepted edit that persisted within the window."
    )
    reverted: float = Field(
        -0.5, description="Weight of an accepted edit that was reverted within the window."
    )
    dissatisfied_followup: float = Field(
        -0.3, description="Weight of a dissatisfied follow-up within the window."
    )
    tool_error: float = Field(-0.2, description="Weight of a tool error within the window.")
    latency_s: float = Field(
        -0.1, description="Weight per second of end-to-end latency of a shown suggestion."
    )


class RewardSpec(StrictConfig):
    """The versioned reward specification (monograph §18.2).

    R = Σ_k λ_k·c_k − τ·shown, so with the default weights an accepted suggestion earns
    1 − τ, a rejected one −τ and silence 0 (before persistence, follow-ups and latency).
    Outcomes later than ``persistence_window_s`` after their step do not count.
    """

    version: str = Field("v1", min_length=1, description="Name of this reward spec version.")
    silent_action: int = Field(
        0, ge=0, description="Discrete action id meaning 'show nothing' (shown = 0 for it)."
    )
    tau: float = Field(
        0.3, ge=0.0, le=1.0, description="Suggestion threshold τ: the cost of showing anything."
    )
    persistence_window_s: float = Field(
        600.0,
        ge=10.0,
        le=30 * 86400.0,
        description="Seconds after a step within which its outcomes count.",
    )
    weights: RewardWeights = Field(default_factory=RewardWeights)

    def spec_hash(self) -> str:
        """sha256 (first 16 hex) of the canonical spec; recorded in dataset manifests."""
        payload = self.model_dump_json().encode()
        return hashlib.sha256(payload).hexdigest()[:16]


class FaultsConfig(StrictConfig):
    """Malformed input injected into simulated logs, for testing ingest.

    Fractions are relative to the number of ``interaction.step`` records written.
    """

    schema_violation: float = Field(
        0.0, ge=0.0, le=0.5, description="Fraction of step records made to violate the schema."
    )
    nan: float = Field(
        0.0, ge=0.0, le=0.5, description="Fraction of step records with a NaN number."
    )
    duplicate: float = Field(
        0.0, ge=0.0, le=0.5, description="Fraction of step records written twice (exact copy)."
    )
    conflict: float = Field(
        0.0,
        ge=0.0,
        le=0.5,
        description="Fraction of step records re-emitted with the same event_id, other content.",
    )
    orphan_outcome: float = Field(
        0.0,
        ge=0.0,
        le=0.5,
        description="Orphan outcomes (unknown event_id) to add, as a fraction of step records.",
    )
    invalid_json: float = Field(
        0.0,
        ge=0.0,
        le=0.5,
        description="Fraction of step records replaced by undecodable bytes (JSON formats).",
    )
    deep_nesting: float = Field(
        0.0,
        ge=0.0,
        le=0.5,
        description="Fraction of step records replaced by 2,000 nested arrays (JSON formats).",
    )
    long_token: float = Field(
        0.0,
        ge=0.0,
        le=0.5,
        description="Fraction of step records whose observation.text gains one unbroken token of "
        "long_token_chars letters and digits (adversarial for scrub patterns; still valid).",
    )
    long_token_chars: int = Field(
        30_000, ge=16, le=10_000_000, description="Length of each long_token fault's token."
    )
    secret_violation: float = Field(
        0.0,
        ge=0.0,
        le=0.5,
        description="Fraction of step records made schema-invalid with an e-mail address, an API "
        "key and a GitHub token in their text (quarantined; must not leak there).",
    )
    truncated_files: int = Field(0, ge=0, le=10_000, description="Number of log files cut short.")
    bad_crc_files: int = Field(
        0, ge=0, le=10_000, description="Number of MCAP files with a corrupted chunk CRC."
    )


class SimulateConfig(StrictConfig):
    """The simulated coding assistant that writes demo and test logs with hidden truth."""

    seed: int = Field(
        0, ge=0, description="Seed of the world and of the logs; same seed, same bytes."
    )
    sessions: int = Field(2000, ge=1, le=10_000_000, description="Number of user sessions.")
    users: int = Field(300, ge=1, le=1_000_000, description="Size of the user population.")
    checkpoints: int = Field(
        3, ge=1, le=8, description="Logging checkpoints deployed one after another."
    )
    files: int = Field(
        4, ge=1, le=10_000, description="Number of log files to split sessions into."
    )
    format: Literal["mcap", "jsonl", "parquet"] = Field("mcap", description="Log file format.")
    compression: Literal["zstd", "lz4", "none"] = Field(
        "zstd", description="MCAP chunk compression."
    )
    chunk_size: int = Field(1 << 20, ge=1024, le=1 << 30, description="MCAP chunk size in bytes.")
    max_steps: int = Field(
        20, ge=1, le=200, description="Decision points after which a session always ends."
    )
    truncation_prob: float = Field(
        0.1,
        ge=0.0,
        le=1.0,
        description="Probability that a session is cut off by the end of the log window.",
    )
    temperature: float = Field(
        1.0,
        gt=0.0,
        le=100.0,
        description="Exploration temperature multiplier of the logging policies.",
    )
    hidden_effect_scale: float = Field(
        0.25,
        ge=0.0,
        le=3.0,
        description="Std of per-user acceptance effects the policy cannot observe (logit scale).",
    )
    gamma: float = Field(
        0.95,
        gt=0.0,
        le=1.0,
        description="Discount of the ground-truth values the simulator reports.",
    )
    start: str = Field("2026-01-05T00:00:00Z", description="Start of the log window, ISO-8601 UTC.")
    days: float = Field(14.0, gt=0.0, le=3650.0, description="Length of the log window in days.")
    log_propensity: bool = Field(True, description="Write the propensity of the taken action.")
    log_action_probs: bool = Field(True, description="Write the full behaviour distribution.")
    prompts: int = Field(1000, ge=0, le=1_000_000, description="task.prompt records to write.")
    pairs: int = Field(4000, ge=0, le=10_000_000, description="preference.pair records to write.")
    annotators: int = Field(20, ge=1, le=100_000, description="Size of the annotator pool.")
    corpus_documents: int = Field(
        240_000,
        ge=0,
        le=10_000_000,
        description="Documents of the pretraining corpus written beside the logs (worked "
        "instances of the task families, none of them a logged prompt, and filler); 0: none.",
    )
    faults: FaultsConfig = Field(default_factory=FaultsConfig)
    round: int = Field(
        0,
        ge=0,
        le=100_000,
        description="Round of the production loop (rlpipe loop): seeds the sessions, not the "
        "world, so every round meets the same users under fresh draws, and moves the log "
        "window on by [simulate].days per round; round 0 is the history of every logging "
        "checkpoint, later rounds are served by the deployed one alone (deployed, else the "
        "latest built-in checkpoint) and write no task.prompt or preference.pair records "
        "(round 0 wrote them).",
    )
    deployed: str | None = Field(
        None,
        description="Offline-RL policy checkpoint directory that serves every session (rlpipe "
        "loop sets it to the checkpoint its gate last shipped); unset: the built-in logging "
        "checkpoints of [simulate].checkpoints.",
    )
    deployed_name: str = Field(
        "deployed",
        min_length=1,
        max_length=200,
        description="Checkpoint name the deployed policy's steps are logged under.",
    )
    exploration: float = Field(
        0.1,
        ge=0.0,
        le=1.0,
        description="Share of uniformly random actions mixed into the deployed policy, "
        "π_logged = (1 − ε)·π + ε/|A|, so every action keeps a logged propensity ≥ ε/|A| "
        "(only with deployed).",
    )

    @model_validator(mode="after")
    def _check(self) -> SimulateConfig:
        from datetime import datetime

        try:
            datetime.fromisoformat(self.start.replace("Z", "+00:00"))
        except ValueError as exc:
            raise ValueError(f"start: not an ISO-8601 time: {self.start!r}") from exc
        if self.faults.bad_crc_files and self.format != "mcap":
            raise ValueError("faults.bad_crc_files needs format = 'mcap'")
        if self.faults.truncated_files + self.faults.bad_crc_files > self.files:
            raise ValueError(
                f"faults: truncated_files + bad_crc_files = "
                f"{self.faults.truncated_files + self.faults.bad_crc_files} exceeds files = "
                f"{self.files}"
            )
        return self


DEFAULT_SCRUB_PATTERNS: dict[str, str] = {
    "email": r"[A-Za-z0-9._%+-]+@[A-Za-z0-9.-]+\.[A-Za-z]{2,}",
    "api_key": r"\b(?:sk|pk|rk)-(?:live|test)?-?[A-Za-z0-9]{16,}\b",
    "github_token": r"\bgh[pousr]_[A-Za-z0-9]{20,}\b",
    "aws_access_key": r"\bAKIA[0-9A-Z]{16}\b",
    "bearer_token": r"(?i)\bbearer\s+[A-Za-z0-9._~+/-]{16,}=*",
}


class SplitFractions(StrictConfig):
    """Fractions of episodes (pairs, prompts) per split; assigned by a hash of the id."""

    train: float = Field(0.8, ge=0.0, le=1.0, description="Fraction in the train split.")
    validation: float = Field(0.1, ge=0.0, le=1.0, description="Fraction in validation.")
    test: float = Field(0.1, ge=0.0, le=1.0, description="Fraction in the test split.")

    @model_validator(mode="after")
    def _sum_to_one(self) -> SplitFractions:
        total = self.train + self.validation + self.test
        if abs(total - 1.0) > 1e-9:
            raise ValueError(f"split fractions must sum to 1 (got {total:g})")
        return self


class IngestConfig(StrictConfig):
    """Logs in, validated and anonymised datasets out (transitions, preferences, prompts)."""

    sources: list[str] = Field(
        default_factory=list,
        description="Log files, directories or globs; empty in a run: the simulate stage's logs.",
    )
    topics: dict[str, str] = Field(
        default_factory=lambda: {
            "interaction.step": "interaction.step",
            "interaction.outcome": "interaction.outcome",
            "preference.pair": "preference.pair",
            "task.prompt": "task.prompt",
        },
        description="MCAP topic (or JSONL/Parquet file stem) -> record kind.",
    )
    anonymise: bool = Field(
        True, description="Replace user and annotator ids by a keyed hash (HMAC-SHA256)."
    )
    anonymise_key_env: str = Field(
        "RLPIPE_ANON_KEY", min_length=1, description="Environment variable holding the key."
    )
    scrub: bool = Field(
        True,
        description="Screen every string field with scrub_patterns: a match in free text "
        "becomes [NAME]; an identifier (event, episode, checkpoint, slice, pair, prompt id) "
        "that matches becomes its keyed hash, or is quarantined (secret_in_identifier) "
        "without a key.",
    )
    scrub_patterns: dict[str, str] = Field(
        default_factory=lambda: dict(DEFAULT_SCRUB_PATTERNS),
        description="Name -> regular expression of text to replace by [NAME].",
    )
    drop_fields: list[str] = Field(
        default_factory=list,
        description="Dotted step fields never to retain, e.g. observation.text, action.text.",
    )
    splits: SplitFractions = Field(default_factory=SplitFractions)
    max_quarantine_fraction: float = Field(
        0.05,
        ge=0.0,
        le=1.0,
        description="Fail the run when more records than this are quarantined.",
    )
    max_lost_fraction: float = Field(
        0.01,
        ge=0.0,
        le=1.0,
        description="Fail the run when more than this fraction of the input bytes is unreadable "
        "(bad chunks, undecodable messages, unreadable files, the record cut through at a cut, "
        "with the part its header says is missing).",
    )
    max_truncated_files: int = Field(
        0,
        ge=0,
        le=1_000_000,
        description="Fail the run when more source files than this are cut short or empty: "
        "what followed a cut is unknown, so max_lost_fraction cannot measure it; 0: any cut "
        "file fails the run.",
    )
    exclude: list[str] = Field(
        default_factory=list,
        description="Glob patterns (fnmatch, '*' also matches '/') of files to leave out of "
        "the sources, matched against each file's name and absolute path (or URL), e.g. "
        "'pair_truth.jsonl' or '*/scratch/*'.",
    )
    max_nesting_depth: int = Field(
        32,
        ge=8,
        le=512,
        description="Quarantine records nested deeper than this (objects and arrays) as too_deep.",
    )
    max_field_chars: int = Field(
        1_000_000,
        ge=1024,
        le=1 << 30,
        description="Quarantine records with a string field longer than this as field_too_long.",
    )
    quarantine_raw: bool = Field(
        False,
        description="Keep rejected payloads exactly as logged (raw ids and secrets included) "
        "instead of anonymised and scrubbed; the manifest warns when set.",
    )
    timestamp_min: str = Field(
        "2000-01-01T00:00:00Z", description="Earliest sane timestamp (ISO-8601 UTC)."
    )
    timestamp_max: str = Field(
        "2100-01-01T00:00:00Z", description="Latest sane timestamp (ISO-8601 UTC)."
    )
    batch_size: int = Field(
        20_000, ge=100, le=10_000_000, description="Records per in-memory batch."
    )
    workers: int = Field(
        2, ge=1, le=256, description="Processes reading and validating files in parallel."
    )
    partition_bytes: int = Field(
        16 << 20,
        ge=1 << 20,
        le=1 << 36,
        description="Target bytes of input per partition; bounds memory of the join phase.",
    )
    export_parquet: bool = Field(False, description="Also write each dataset split as Parquet.")

    @model_validator(mode="after")
    def _check(self) -> IngestConfig:
        from datetime import datetime

        for key in ("timestamp_min", "timestamp_max"):
            value = getattr(self, key)
            try:
                datetime.fromisoformat(value.replace("Z", "+00:00"))
            except ValueError as exc:
                raise ValueError(f"{key}: not an ISO-8601 time: {value!r}") from exc
        from pipeline.io.privacy import compile_linear

        for name, pattern in self.scrub_patterns.items():
            try:
                compile_linear(pattern)
            except ValueError as exc:
                raise ValueError(f"scrub_patterns.{name}: {exc}") from exc
        return self


PIPELINE_GAMMA = 0.95  # the discount [simulate].gamma reports true values with


class OfflineConfig(StrictConfig):
    """Offline-RL training: which algorithms the pipeline trains, the loop, each algorithm."""

    algos: list[Algorithm] = Field(
        ["bc", "cql", "iql"],
        description="Algorithms the pipeline trains, one stage each (train_bc, train_cql, ...): "
        "bc, cql, iql, td3bc (continuous actions only), bcq.",
    )
    loop: LoopConfig = Field(default_factory=LoopConfig)
    bc: BCConfig = Field(default_factory=lambda: BCConfig(gamma=PIPELINE_GAMMA))
    cql: CQLConfig = Field(default_factory=lambda: CQLConfig(gamma=PIPELINE_GAMMA))
    iql: IQLConfig = Field(default_factory=lambda: IQLConfig(gamma=PIPELINE_GAMMA))
    td3bc: TD3BCConfig = Field(default_factory=lambda: TD3BCConfig(gamma=PIPELINE_GAMMA))
    bcq: BCQConfig = Field(default_factory=lambda: BCQConfig(gamma=PIPELINE_GAMMA))


class GateConfig(StrictConfig):
    """The gate stage: which candidates it decides on, against what, under which policy."""

    policy: str | None = Field(
        None,
        description="Gate policy TOML ([[checks]] tables); unset: the shipped default for the "
        "simulated assistant, pipeline/gates/assistant.toml.",
    )
    baseline: str = Field(
        "current", min_length=1, description="Baseline target; 'current': the current checkpoint."
    )
    candidates: list[str] = Field(
        [], description="Candidate targets; empty: every trained policy except BC."
    )
    junit: bool = Field(True, description="Also write a JUnit XML file per candidate.")
    lm_policy: str | None = Field(
        None,
        description="Gate policy for the language-model policies; unset: the shipped default "
        "pipeline/gates/lm.toml (pass rate; true utility where measured; KL, length).",
    )
    lm_baseline: str = Field(
        "sft", min_length=1, description="Baseline LM policy (eval_lm target): the SFT reference."
    )
    lm_candidates: list[str] = Field(
        [], description="LM candidates; empty: every eval_lm policy except the baseline."
    )


class TrackingConfig(StrictConfig):
    """Experiment tracking: TensorBoard and MLflow logs of every completed stage.

    Needs the extra ``rlpipe[tracking]``; it reads the published artifacts only, so it changes
    no fingerprint."""

    tensorboard: bool = Field(
        False, description="Write TensorBoard event files under <root>/tracking/tensorboard/."
    )
    mlflow_uri: str | None = Field(
        None,
        description="MLflow tracking URI (http://host:5000, sqlite:///mlflow.db, file:...); "
        "one MLflow run per completed stage.",
    )
    mlflow_experiment: str = Field("rlpipe", description="MLflow experiment name.")


class RunConfig(StrictConfig):
    """Where artifacts go and how stages run."""

    root: str = Field(
        "artifacts",
        description="Artifact store root: a directory, or an fsspec URL (s3://bucket/rlpipe, "
        "gs://…, memory://…, file:///…) whose artifacts are built and read through a local "
        "copy in cache_dir.",
    )
    cache_dir: str | None = Field(
        None,
        description="Local copies of a URL store's artifacts (default: "
        "$RLPIPE_CACHE or ~/.cache/rlpipe, one directory per URL).",
    )
    seed: int = Field(0, ge=0, description="Global seed passed to every stage.")
    engine: Literal["local", "ray"] = Field(
        "local",
        description="Where parallel work runs: 'local' processes, or 'ray' (extra rlpipe[ray]) on "
        "the cluster at ray_address: ingest on Ray Data, training with workers > 1 on Ray Train. "
        "Artifacts and fingerprints are the same.",
    )
    ray_address: str | None = Field(
        None,
        description="Ray cluster address (e.g. ray://head:10001 or auto); unset: a local Ray "
        "instance with as many CPUs as the stage's workers.",
    )
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)


class ProductionLoopConfig(StrictConfig):
    """``rlpipe loop``: rounds of serve → collect → train → gate → redeploy on the simulator
    (each round logs [simulate].sessions sessions from the checkpoint the last SHIP deployed,
    with [simulate].exploration)."""

    rounds: int = Field(5, ge=1, le=1000, description="Rounds to run.")
    window: int = Field(
        3,
        ge=1,
        le=100,
        description="Rounds of logs each round ingests, trains and estimates on: its own and "
        "the window − 1 before it (propensities make every logged step usable off-policy), so "
        "a check that a round's sessions cannot decide is decided by the rounds that follow "
        "while the deployment stays; 1: each round's own logs only.",
    )
    tolerance: float = Field(
        0.05,
        ge=0.0,
        description="Drop of the exact true value (served, per session) that the loop's truth "
        "table counts as a regression: a SHIP that lowers it by more is a false ship.",
    )


class PipelineConfig(StrictConfig):
    """The whole pipeline configuration: one section per stage."""

    run: RunConfig = Field(default_factory=RunConfig)
    reward: RewardSpec = Field(default_factory=RewardSpec)
    simulate: SimulateConfig = Field(default_factory=SimulateConfig)
    ingest: IngestConfig = Field(default_factory=IngestConfig)
    offline: OfflineConfig = Field(default_factory=OfflineConfig)
    ope: OPEConfig = Field(default_factory=OPEConfig)
    align: AlignConfig = Field(default_factory=AlignConfig)
    gate: GateConfig = Field(default_factory=GateConfig)
    loop: ProductionLoopConfig = Field(default_factory=ProductionLoopConfig)


def _model_at(model: type[BaseModel], loc: tuple[Any, ...]) -> type[BaseModel] | None:
    """The section model reached by following ``loc`` from ``model`` (None if not a model);
    an integer part steps into a list's item type (``checks.1`` of a gate policy)."""
    current: Any = model
    for part in loc:
        if isinstance(part, int):
            current = _list_item(current)
            continue
        if not (isinstance(current, type) and issubclass(current, BaseModel)):
            return None
        field = current.model_fields.get(str(part))
        if field is None:
            return None
        current = strip_optional(field.annotation)[0]
    return current if isinstance(current, type) and issubclass(current, BaseModel) else None


def _list_item(annotation: Any) -> Any:
    """X of ``list[X]``; None for anything else."""
    return typing.get_args(annotation)[0] if typing.get_origin(annotation) is list else None


def _unannotated(annotation: Any) -> tuple[Any, list[Any]]:
    """(X, constraints) of ``Annotated[X, Field(...)]``; (annotation, []) otherwise."""
    if typing.get_origin(annotation) is not typing.Annotated:
        return annotation, []
    base, *extras = typing.get_args(annotation)
    return base, [m for extra in extras for m in getattr(extra, "metadata", [extra])]


def _describe(annotation: Any, metadata: list[Any]) -> str:
    """A type and its bounds as a config error or the default TOML states them: ``int >= 1 and
    <= 65536``, ``list of int >= 1 and <= 65536, at most 64 entries``."""
    item = _list_item(annotation)
    if item is not None:
        text = "list of " + _describe(*_unannotated(item))
        most = next((m.max_length for m in metadata if hasattr(m, "max_length")), None)
        return text + (f", at most {most} entries" if most is not None else "")
    bounds = []
    for meta in metadata:
        for name, sym in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")):
            value = getattr(meta, name, None)
            if value is not None:
                bounds.append(f"{sym} {value}")
    ann = getattr(annotation, "__name__", str(annotation))
    return ann + (f" {' and '.join(bounds)}" if bounds else "")


def _allowed(model: type[BaseModel], loc: tuple[Any, ...]) -> str:
    """Describe the allowed values of the field (or list entry) at ``loc``: literals, bounds
    or type."""
    index = bool(loc) and isinstance(loc[-1], int)
    field_loc = loc[:-1] if index else loc
    if not field_loc:
        return ""
    parent = _model_at(model, field_loc[:-1])
    if parent is None:
        return ""
    field = parent.model_fields.get(str(field_loc[-1]))
    if field is None:
        return ""
    annotation, optional = strip_optional(field.annotation)
    metadata = list(field.metadata)
    if index:
        annotation, metadata = _unannotated(_list_item(annotation))
        if annotation is None:
            return ""
        optional = False
    suffix = " or unset" if optional else ""
    if typing.get_origin(annotation) is Literal:
        values = ", ".join(repr(v) for v in typing.get_args(annotation))
        return f"allowed values: {values}{suffix}"
    return f"expected {_describe(annotation, metadata)}{suffix}"


def strip_optional(annotation: Any) -> tuple[Any, bool]:
    """(X, True) for ``X | None``; (annotation, False) otherwise."""
    args = typing.get_args(annotation)
    if type(None) in args and len(args) == 2:
        return next(a for a in args if a is not type(None)), True
    return annotation, False


def _shortened(text: str, limit: int = 80) -> str:
    """``text`` cut to ``limit`` characters with an ellipsis, so a long value stays one line."""
    return text if len(text) <= limit else text[: limit - 1] + "…"


def format_validation_error(
    exc: ValidationError, source: str, model: type[BaseModel], title: str = "configuration"
) -> str:
    """``source: key.path: message; allowed values`` for each problem: one line after the title
    when there is one problem, an indented line each under it when there are several."""
    lines = []
    for err in exc.errors():
        loc = tuple(err["loc"])
        key = ".".join(str(p) for p in loc) or "<root>"
        if err["type"] == "extra_forbidden":
            parent = _model_at(model, loc[:-1])
            keys = ", ".join(parent.model_fields) if parent else ""
            lines.append(f"{source}: {key}: unknown key; allowed keys here: {keys}")
            continue
        msg = err["msg"]
        if err["type"] == "value_error":
            msg = msg.removeprefix("Value error, ")
        detail = _allowed(model, loc) if loc and _model_at(model, loc) is None else ""
        got = err.get("input")
        got_s = f" (got {_shortened(repr(got))})" if loc and not isinstance(got, dict) else ""
        lines.append(f"{source}: {key}: {msg}{got_s}" + (f"; {detail}" if detail else ""))
    if len(lines) == 1:
        return f"invalid {title}: {lines[0]}"
    return f"invalid {title}:\n  " + "\n  ".join(lines)


def with_section_defaults(default: BaseModel, data: dict[str, Any]) -> dict[str, Any]:
    """``data`` with every key it leaves out of a sub-section filled from ``default``'s value of
    that section, so a partial ``[align.ppo.loop]`` keeps PPO's own loop defaults (steps 60,
    learning rate 3e-5, …) rather than the generic loop's. Only sections (models) are merged
    key by key; any other value the user gives, a table of weights included, replaces the
    default whole."""
    out = dict(data)
    for name, value in data.items():
        current = getattr(default, name, None) if name in type(default).model_fields else None
        if isinstance(current, BaseModel) and isinstance(value, dict):
            filled = with_section_defaults(current, value)
            for key in type(current).model_fields:
                if key not in filled:
                    filled[key] = getattr(current, key)
            out[name] = filled
    return out


def parse_config(data: dict[str, Any], source: str = "<config>") -> PipelineConfig:
    """Validate a mapping (as read from TOML) into a :class:`PipelineConfig`; a section given
    in part keeps its own defaults for the rest (``with_section_defaults``)."""
    try:
        return PipelineConfig.model_validate(with_section_defaults(PipelineConfig(), data))
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source, PipelineConfig)) from None


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """The TOML file at ``path`` as a mapping; a ConfigError saying which ``what`` is missing or
    where it is not valid TOML."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: {what} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def load_config(
    path: str | Path | None = None, overrides: dict[str, Any] | None = None
) -> PipelineConfig:
    """Load a TOML file (or the defaults when ``path`` is None) and apply dotted overrides.

    ``overrides`` maps dotted keys to values, e.g. ``{"simulate.sessions": 100}``. The file is
    validated as written before they are applied, so an invalid value in it is reported (with
    the file and key) even when an override would replace it; the result is validated again.
    """
    data: dict[str, Any] = {}
    source = "<defaults>"
    if path is not None:
        source = str(path)
        data = read_toml(path, "config file")
    config = parse_config(data, source)
    if not overrides:
        return config
    for dotted, value in overrides.items():
        node = data
        *parents, leaf = dotted.split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{source}: {dotted}: {part} is not a section")
        node[leaf] = value
    return parse_config(data, f"{source} + overrides")


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        items = ", ".join(f"{_toml_value(str(k))} = {_toml_value(v)}" for k, v in value.items())
        return "{ " + items + " }" if items else "{}"
    return repr(value)


def default_config_toml(model: type[BaseModel] = PipelineConfig) -> str:
    """The default configuration as commented TOML: every key with its description."""
    lines: list[str] = []

    def emit(section: type[BaseModel], instance: BaseModel, prefix: str) -> None:
        nested = []
        if prefix:
            lines.append(f"\n[{prefix}]")
            if section.__doc__:
                lines.append(f"# {section.__doc__.strip().splitlines()[0]}")
        for name, field in section.model_fields.items():
            value = getattr(instance, name)
            if isinstance(value, BaseModel):
                nested.append((type(value), value, f"{prefix}.{name}" if prefix else name))
                continue
            extra = _allowed(section, (name,))
            desc = field.description or ""
            lines.append(f"# {desc}" + (f" ({extra})" if extra else ""))
            if value is None:
                lines.append(f"# {name} =   (unset by default; TOML has no null)")
            else:
                lines.append(f"{name} = {_toml_value(value)}")
        for sub in nested:
            emit(*sub)

    emit(model, model(), "")
    return "\n".join(lines).lstrip("\n") + "\n"
