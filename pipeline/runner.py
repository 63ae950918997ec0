"""Stage DAG runner: fingerprints, skip of published artifacts, resume after a kill, run records.

A stage's fingerprint hashes its name, its config section, the run seed, its inputs'
fingerprints and the code version, so a change anywhere upstream re-runs everything downstream
and a re-run with nothing changed does no work. Stages run inside ``ArtifactStore.publish``,
so a killed run leaves no partial artifact and the next run resumes at the first missing stage.
Each stage builds while holding ``ArtifactStore.lock`` on its (stage, fingerprint): a second run
of the same stage on the same root waits, then reuses what the first published.
"""

from __future__ import annotations

import hashlib
import json
import secrets
import sys
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from pipeline.artifacts import (
    MANIFEST,
    ArtifactLock,
    ArtifactStore,
    LockHolder,
    canonical_json,
    fingerprint,
)
from pipeline.errors import ExpectedError, UsageError
from pipeline.version import code_version as current_code_version

Status = Literal["completed", "skipped", "failed", "not_run"]
# A stage's manifest key for facts about this execution (wall-clock figures, the step a resume
# started from): the runner moves it into the run record, so an artifact's bytes depend only
# on its inputs, config, seed and code, and a resumed run publishes what an unbroken one does.
RUNTIME_KEY = "runtime"


@dataclass
class StageContext:
    """Everything a stage function sees: its config, its inputs' artifacts, and where to write."""

    stage: str
    config: Any
    inputs: dict[str, Path]
    input_manifests: dict[str, dict[str, Any]]
    out: Path
    manifest: dict[str, Any]
    fingerprint: str
    seed: int
    engine: str = "local"  # where a stage's parallel work runs; never part of a fingerprint
    ray_address: str | None = None


@dataclass(frozen=True)
class Stage:
    """A node of the DAG: ``fn`` reads ``ctx.inputs`` and writes one artifact into ``ctx.out``."""

    name: str
    section: str | tuple[str, ...]  # several sections: ctx.config is {name: section}
    inputs: tuple[str, ...]
    fn: Callable[[StageContext], None]
    description: str = ""
    # Checksums of files the stage reads from outside the store (name -> digest), given its
    # config section; they enter the fingerprint so changed external input re-runs the stage.
    external_inputs: Callable[[Any], dict[str, str]] | None = None


@dataclass
class StageResult:
    """Outcome of one stage in a run; ``path`` is where its artifact is or would be."""

    name: str
    fingerprint: str
    status: Status
    duration_s: float
    path: str
    error: str | None = None
    runtime: dict[str, Any] = field(default_factory=dict)


@dataclass
class RunRecord:
    """What a run did, as written to ``runs/<run_id>.json``."""

    run_id: str
    started_at: str
    finished_at: str
    code_version: str
    stages: list[StageResult]

    @property
    def ok(self) -> bool:
        """True when no stage failed (``not_run`` stages are outside ``--only``/``--from`` or
        after a failure, which is itself recorded as ``failed``)."""
        return all(result.status != "failed" for result in self.stages)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form of the record."""
        return asdict(self)


class StageFailed(RuntimeError):
    """A stage raised; ``record`` is the run record with the failure and the stages not run."""

    def __init__(self, record: RunRecord) -> None:
        failed = next(result for result in record.stages if result.status == "failed")
        super().__init__(f"stage {failed.name!r} failed in run {record.run_id}: {failed.error}")
        self.record = record


class UnknownStage(UsageError):
    """A stage named on the command line is not in the DAG (or not among the run's stages)."""


class MissingArtifact(ExpectedError, FileNotFoundError):
    """A stage run alone needs an upstream artifact that is not published."""


@dataclass(frozen=True)
class PlanEntry:
    """One line of a dry run: the stage, its fingerprint, whether its artifact exists, the
    fingerprint it is compared with (its artifact of the last run), and why it would run."""

    stage: Stage
    fingerprint: str
    exists: bool
    previous: str | None
    reasons: tuple[str, ...]


def changed_keys(old: Any, new: Any, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """``(dotted key, old, new)`` for every leaf that differs between two JSON-like trees;
    a key present on one side only shows as missing (None) on the other."""
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        out = []
        for key in sorted(set(old) | set(new), key=str):
            path = f"{prefix}.{key}" if prefix else str(key)
            out += changed_keys(old.get(key), new.get(key), path)
        return out
    return [] if old == new else [(prefix, old, new)]


def _shown(value: Any) -> str:
    text = json.dumps(value, sort_keys=True, default=str)
    return text if len(text) <= 60 else text[:57] + "..."


def _print_to_stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _lookup(config: Any, key: str) -> Any:
    """``config[key]`` or ``config.key``; a dotted key ("offline.cql") walks nested sections."""
    for part in key.split("."):
        if isinstance(config, Mapping):
            if part not in config:
                raise KeyError(key)
            config = config[part]
            continue
        try:
            config = getattr(config, part)
        except AttributeError:
            raise KeyError(key) from None
    return config


def _utc_now() -> datetime:
    return datetime.now(UTC)


class Runner:
    """Runs the stages needed for some targets, skipping those whose artifact already exists.

    ``config`` holds one section per stage, looked up by ``Stage.section`` as an attribute or a
    mapping key, and an optional ``seed`` (default 0) passed to every stage. A stage failing
    with an :class:`~pipeline.errors.ExpectedError` is logged as one line, its message; other
    exceptions (bugs) also log their traceback, as every failure does with ``debug``. A stage
    whose lock another run holds is waited for (one log line names the holder), or with
    ``wait=False`` fails at once with a message naming the holder.
    """

    def __init__(
        self,
        store: ArtifactStore,
        stages: Sequence[Stage],
        config: Any,
        *,
        log: Callable[[str], None] = _print_to_stderr,
        code_version: str | None = None,
        seed: int | None = None,
        debug: bool = False,
        trackers: Sequence[Any] = (),
        engine: str = "local",
        ray_address: str | None = None,
        wait: bool = True,
    ) -> None:
        self.store = store
        self.debug = debug
        self.wait = wait
        self.trackers = list(trackers)
        self.engine, self.ray_address = engine, ray_address
        self.stages: dict[str, Stage] = {}
        for stage in stages:
            if stage.name in self.stages:
                raise ValueError(f"duplicate stage name: {stage.name!r}")
            self.stages[stage.name] = stage
        for stage in stages:
            unknown = [name for name in stage.inputs if name not in self.stages]
            if unknown:
                raise ValueError(f"stage {stage.name!r} has unknown input(s): {', '.join(unknown)}")
        self.config = config
        self.log = log
        self.code_version = code_version or current_code_version()
        if seed is not None:
            self.seed = seed
        else:
            try:
                self.seed = int(_lookup(config, "seed"))
            except KeyError:
                self.seed = 0
        self._order(list(self.stages))

    def _order(self, targets: Sequence[str]) -> list[Stage]:
        """Targets plus dependencies, inputs first; ValueError naming unknown stages or a cycle."""
        unknown = [name for name in targets if name not in self.stages]
        if unknown:
            raise UnknownStage(
                f"unknown stage(s): {', '.join(unknown)}; known: {', '.join(self.stages)}"
            )
        ordered: list[Stage] = []
        done: set[str] = set()
        path: list[str] = []

        def visit(name: str) -> None:
            if name in done:
                return
            if name in path:
                cycle = path[path.index(name) :] + [name]
                raise ValueError(f"stage dependency cycle: {' -> '.join(cycle)}")
            path.append(name)
            for upstream in self.stages[name].inputs:
                visit(upstream)
            path.pop()
            done.add(name)
            ordered.append(self.stages[name])

        for name in targets:
            visit(name)
        return ordered

    def _section(self, stage: Stage) -> Any:
        names = (stage.section,) if isinstance(stage.section, str) else stage.section
        try:
            sections = {name: _lookup(self.config, name) for name in names}
        except KeyError as exc:
            raise ValueError(
                f"config has no section {exc.args[0]!r} for stage {stage.name!r}"
            ) from None
        return sections[stage.section] if isinstance(stage.section, str) else sections

    def _fingerprints(self, order: Sequence[Stage]) -> dict[str, str]:
        fingerprints: dict[str, str] = {}
        for stage in order:
            section = self._section(stage)
            inputs = {name: fingerprints[name] for name in stage.inputs}
            if stage.external_inputs is not None:
                inputs.update(
                    {f"external:{k}": v for k, v in stage.external_inputs(section).items()}
                )
            fingerprints[stage.name] = fingerprint(
                stage.name, {"section": section, "seed": self.seed}, inputs, self.code_version
            )
        return fingerprints

    def plan(self, targets: Sequence[str] | None = None) -> list[tuple[Stage, str, bool]]:
        """Dry run: ``(stage, fingerprint, artifact exists)`` in execution order."""
        order = self._order(list(targets) if targets is not None else list(self.stages))
        fingerprints = self._fingerprints(order)
        return [
            (
                stage,
                fingerprints[stage.name],
                self.store.exists(stage.name, fingerprints[stage.name]),
            )
            for stage in order
        ]

    def explain(self, targets: Sequence[str] | None = None) -> list[PlanEntry]:
        """Dry run with reasons: for each stage in execution order, whether its artifact exists
        and, if not, why its fingerprint differs from the artifact it had in the last run that
        had it (which config keys, inputs, seed or code version changed)."""
        order = self._order(list(targets) if targets is not None else list(self.stages))
        fingerprints = self._fingerprints(order)
        entries = []
        for stage in order:
            fp = fingerprints[stage.name]
            if self.store.exists(stage.name, fp):
                entries.append(PlanEntry(stage, fp, True, None, ()))
                continue
            previous = self._previous_fingerprint(stage.name)
            if previous is None:
                entries.append(PlanEntry(stage, fp, False, None, ("no earlier artifact",)))
                continue
            manifest = self.store.read_manifest(stage.name, previous)
            entries.append(
                PlanEntry(stage, fp, False, previous, self._reasons(stage, manifest, fingerprints))
            )
        return entries

    def _run_records(self) -> list[dict[str, Any]]:
        """The store's run records, oldest first: by start time, then by when the record was
        written (run ids order only to the second)."""
        if not self.store.runs_dir.is_dir():
            return []
        found = []
        for path in self.store.runs_dir.glob("*.json"):
            try:
                record = json.loads(path.read_text(encoding="utf-8"))
                written = path.stat().st_mtime_ns
            except (OSError, ValueError):
                continue
            found.append((str(record.get("started_at", "")), written, record))
        return [record for *_, record in sorted(found, key=lambda item: item[:2])]

    def _previous_fingerprint(self, stage: str) -> str | None:
        """The stage's artifact in the newest run record that has a published one for it; else
        its most recently published artifact; None when it has none."""
        for record in reversed(self._run_records()):
            for result in record.get("stages", []):
                fp = result.get("fingerprint", "")
                if (
                    result.get("name") == stage
                    and result.get("status") in ("completed", "skipped")
                    and self.store.exists(stage, fp)
                ):
                    return fp
        published = [fp for _, fp in self.store.list(stage)]
        if not published:
            return None

        def published_at(fp: str) -> float:
            try:
                return (self.store.path(stage, fp) / "manifest.json").stat().st_mtime
            except OSError:  # only on the remote of a mirrored store
                return 0.0

        return max(published, key=published_at)

    def _reasons(
        self, stage: Stage, manifest: Mapping[str, Any], fingerprints: Mapping[str, str]
    ) -> tuple[str, ...]:
        section = json.loads(canonical_json(self._section(stage)))
        names = (stage.section,) if isinstance(stage.section, str) else stage.section
        old_section = manifest.get("config", {})
        if isinstance(stage.section, str):
            section, old_section = {stage.section: section}, {stage.section: old_section}
        reasons = [
            f"config {key}: {_shown(old)} -> {_shown(new)}"
            for key, old, new in changed_keys(old_section, section)
            if key.split(".", 1)[0] in names
        ]
        old_inputs = manifest.get("inputs", {})
        reasons += [
            f"input {name} changed"
            for name in stage.inputs
            if old_inputs.get(name) != fingerprints[name]
        ]
        if stage.external_inputs is not None:
            old_external = manifest.get("external_inputs")
            new_external = stage.external_inputs(self._section(stage))
            if old_external is None:
                reasons.append("external input files unknown to the earlier artifact")
            else:
                reasons += [
                    f"external input {key} changed"
                    for key in sorted(set(old_external) | set(new_external))
                    if old_external.get(key) != new_external.get(key)
                ]
        if manifest.get("seed") != self.seed:
            reasons.append(f"seed: {manifest.get('seed')} -> {self.seed}")
        if manifest.get("code_version") != self.code_version:
            reasons.append(f"code version: {manifest.get('code_version')} -> {self.code_version}")
        return tuple(reasons) or ("fingerprint changed (no recorded difference)",)

    def run(
        self,
        targets: Sequence[str] | None = None,
        force: bool = False,
        *,
        raise_on_failure: bool = False,
        only: str | None = None,
        start: str | None = None,
    ) -> RunRecord:
        """Run ``targets`` (default: all stages) and their dependencies; write and return a record.

        Stops at the first failure; later stages are marked ``not_run``. ``force`` re-runs stages
        whose artifact exists and replaces it. ``only`` runs that one stage on the published
        artifacts of its inputs (nothing upstream runs); ``start`` re-runs that stage and every
        stage downstream of it (replacing their artifacts) on the published artifacts upstream.
        A missing upstream artifact is a :class:`~pipeline.errors.ExpectedError` naming it.
        With ``raise_on_failure`` a failure raises ``StageFailed`` (after the record is
        written) instead of only being recorded.
        """
        order = self._order(list(targets) if targets is not None else list(self.stages))
        fingerprints = self._fingerprints(order)
        selected = self._selected(order, only, start)
        self._require_inputs(order, fingerprints, selected, only or start)
        if start is not None:
            force = True
        started = _utc_now()
        run_id = f"{started.strftime('%Y%m%dT%H%M%S')}-{secrets.token_hex(3)}"
        results: list[StageResult] = []
        failed = False
        for stage in order:
            fp = fingerprints[stage.name]
            path = str(self.store.path(stage.name, fp))
            if stage.name not in selected:
                published = self.store.exists(stage.name, fp)
                status: Status = "skipped" if published else "not_run"
                results.append(StageResult(stage.name, fp, status, 0.0, path))
                continue
            if failed:
                results.append(StageResult(stage.name, fp, "not_run", 0.0, path))
                continue
            if not force and self.store.exists(stage.name, fp):
                results.append(StageResult(stage.name, fp, "skipped", 0.0, path))
                self.log(f"[run] {stage.name} {fp[:8]}…  skipped (artifact exists)")
                continue
            result = self._run_stage(stage, fingerprints, replace=force)
            results.append(result)
            failed = result.status == "failed"
            if result.status == "completed":
                self._track(stage, fp, run_id)
        record = RunRecord(
            run_id=run_id,
            started_at=started.isoformat(timespec="milliseconds"),
            finished_at=_utc_now().isoformat(timespec="milliseconds"),
            code_version=self.code_version,
            stages=results,
        )
        self.store.write_run_record(run_id, record.to_dict())
        if raise_on_failure and failed:
            raise StageFailed(record)
        return record

    def _track(self, stage: Stage, fp: str, run_id: str) -> None:
        """Hand the published artifact to every tracker; a tracker's failure is one warning."""
        for tracker in self.trackers:
            try:
                tracker.log_stage(
                    stage.name, fp, self._section(stage), self.store.path(stage.name, fp), run_id
                )
            except Exception as error:  # tracking must never fail a run
                self.log(
                    f"[run] {stage.name} {fp[:8]}…  warning: {type(tracker).__name__} failed: "
                    f"{type(error).__name__}: {error}"
                )

    def _selected(self, order: Sequence[Stage], only: str | None, start: str | None) -> set[str]:
        """The stages of ``order`` this run may execute (see :meth:`run`)."""
        if only is not None and start is not None:
            raise ValueError("give only one of 'only' and 'start'")
        names = [stage.name for stage in order]
        chosen = only if only is not None else start
        if chosen is None:
            return set(names)
        if chosen not in self.stages:
            raise UnknownStage(f"unknown stage {chosen!r}; known: {', '.join(self.stages)}")
        if chosen not in names:
            raise UnknownStage(
                f"stage {chosen!r} is not among the stages to run ({', '.join(names)})"
            )
        if only is not None:
            return {only}
        downstream = {start}
        for stage in order:
            if any(name in downstream for name in stage.inputs):
                downstream.add(stage.name)
        return downstream

    def _require_inputs(
        self,
        order: Sequence[Stage],
        fingerprints: Mapping[str, str],
        selected: set[str],
        chosen: str | None,
    ) -> None:
        """Every stage upstream of ``selected`` that will not run must be published."""
        needed = {name for stage in order if stage.name in selected for name in stage.inputs}
        for stage in reversed(order):
            if stage.name in needed:
                needed.update(stage.inputs)
        for stage in order:
            fp = fingerprints[stage.name]
            if stage.name in needed - selected and not self.store.exists(stage.name, fp):
                raise MissingArtifact(
                    f"stage {chosen} needs the {stage.name} artifact "
                    f"{self.store.path(stage.name, fp)}, which is not published: run "
                    f"{stage.name} first (without --only/--from)"
                )

    def _publication(self, stage: str, fp: str) -> tuple[int, int] | None:
        """Identity of the local copy of an artifact's manifest (inode, mtime), None if absent:
        a change means someone published it (or replaced it) in between."""
        try:
            stat = (self.store.path(stage, fp) / MANIFEST).stat()
        except FileNotFoundError:
            return None
        return stat.st_ino, stat.st_mtime_ns

    def _skip_reason(
        self, stage: str, fp: str, replace: bool, held: ArtifactLock, before: tuple[int, int] | None
    ) -> str | None:
        """Why a stage that now holds its lock need not run: it is published and not to be
        replaced, or the run this one waited for published it (even under ``replace``)."""
        if not self.store.exists(stage, fp):
            return None
        if held.waited_for is not None and self._publication(stage, fp) != before:
            return f"published by the run it waited for: {held.waited_for}"
        return None if replace else "artifact exists"

    def _run_stage(
        self, stage: Stage, fingerprints: Mapping[str, str], replace: bool
    ) -> StageResult:
        fp = fingerprints[stage.name]
        path = str(self.store.path(stage.name, fp))

        def waiting(holder: LockHolder) -> None:
            self.log(f"[run] {stage.name} {fp[:8]}…  waiting for the run building it ({holder})")

        before = self._publication(stage.name, fp)
        start = time.perf_counter()
        try:
            with self.store.lock(stage.name, fp, wait=self.wait, on_wait=waiting) as held:
                reason = self._skip_reason(stage.name, fp, replace, held, before)
                if reason is not None:
                    self.log(f"[run] {stage.name} {fp[:8]}…  skipped ({reason})")
                    return StageResult(stage.name, fp, "skipped", 0.0, path)
                start = time.perf_counter()
                runtime = self._build(stage, fingerprints, replace)
        except Exception as error:
            duration_s = time.perf_counter() - start
            expected = isinstance(error, ExpectedError)
            message = str(error) if expected else f"{type(error).__name__}: {error}"
            self.log(f"[run] {stage.name} {fp[:8]}…  failed in {duration_s:.1f}s: {message}")
            if self.debug or not expected:
                self.log("".join(traceback.format_exception(error)).rstrip())
            return StageResult(stage.name, fp, "failed", duration_s, path, message)
        duration_s = time.perf_counter() - start
        self.log(f"[run] {stage.name} {fp[:8]}…  completed in {duration_s:.1f}s")
        return StageResult(stage.name, fp, "completed", duration_s, path, runtime=runtime)

    def _build(
        self, stage: Stage, fingerprints: Mapping[str, str], replace: bool
    ) -> dict[str, Any]:
        """Run the stage function into a staging directory and publish it; its runtime facts."""
        fp = fingerprints[stage.name]
        section = self._section(stage)
        manifest = {
            "code_version": self.code_version,
            "config": section,
            "config_sha256": hashlib.sha256(canonical_json(section)).hexdigest(),
            "inputs": {name: fingerprints[name] for name in stage.inputs},
            "seed": self.seed,
        }
        if stage.external_inputs is not None:
            manifest["external_inputs"] = stage.external_inputs(section)
        inputs = {name: self.store.materialise(name, fingerprints[name]) for name in stage.inputs}
        input_manifests = {
            name: self.store.read_manifest(name, fingerprints[name]) for name in stage.inputs
        }
        with self.store.publish(stage.name, fp, manifest=manifest, replace=replace) as staging:
            ctx = StageContext(
                stage=stage.name,
                config=section,
                inputs=inputs,
                input_manifests=input_manifests,
                out=staging.path,
                manifest=staging.manifest,
                fingerprint=fp,
                seed=self.seed,
                engine=self.engine,
                ray_address=self.ray_address,
            )
            stage.fn(ctx)
            return staging.manifest.pop(RUNTIME_KEY, {})
