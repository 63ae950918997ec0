"""Write a simulated log directory: log files, injected faults and ``simulation.json``.

``simulation.json`` records what was written (files, counts per topic, checkpoint and
slice, injected faults) and the ground truth (exact value of every logged checkpoint, of
the behaviour mixture and of the optimal policy), so tests and the demo can compare any
estimate against the truth.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from pipeline.artifacts import canonical_json
from pipeline.config import RewardSpec, SimulateConfig
from pipeline.schemas import RECORD_KINDS, schema_version
from pipeline.simulate.faults import (
    ADDING_FAULTS,
    REPLACING_FAULTS,
    apply_file_faults,
    inject_record_faults,
)
from pipeline.simulate.sessions import roll_out_sessions, step_records
from pipeline.simulate.text import TextWorld, generate_text_world
from pipeline.simulate.world import CodingAssistantWorld
from pipeline.simulate.writers import FileInfo, LogMessage, write_part
from pipeline.version import code_version

SIMULATION_MANIFEST = "simulation.json"


def ground_truth(world: CodingAssistantWorld, sessions_per_checkpoint: dict[str, int]) -> dict:
    """Exact values (discount ``config.gamma``) of each checkpoint, their mixture, the optimum."""
    blind = world.hidden_blind_optimal_policy()
    *ckpt_values, optimal, optimal_blind = world.true_values([*world.checkpoints, None, blind])
    values = dict(zip(world.checkpoint_names, ckpt_values, strict=True))
    total = sum(sessions_per_checkpoint.values()) or 1
    mixture = sum(values[k] * n / total for k, n in sessions_per_checkpoint.items())
    return {
        "gamma": world.config.gamma,
        "method": "exact backward induction over (session type, step, fatigue, context)",
        "checkpoints": values,
        "behaviour_mixture": mixture,
        "optimal": optimal,
        "optimal_ignoring_hidden_effects": optimal_blind,
        "always_silent": 0.0,
    }


def session_rng(config: SimulateConfig, stream: int) -> np.random.Generator:
    """The generator of one random stream of the logs (sessions, ids, faults): round 0 keeps
    the seeds it always had; each later loop round draws afresh from the same world."""
    key = [config.seed, stream] + ([config.round] if config.round else [])
    return np.random.default_rng(key)


def _text_messages(config: SimulateConfig, n_parts: int, bounds: list[tuple[int, int]], rng):
    """task.prompt and preference.pair messages per part, timestamped inside the part's span;
    none after round 0 of a loop (they are one dataset, not traffic, and a second copy of a
    record with another timestamp would conflict with the first where rounds are ingested
    together)."""
    per_part: list[list[LogMessage]] = [[] for _ in range(n_parts)]
    if config.round > 0:
        return per_part
    text = generate_text_world(config.seed, config.prompts, config.pairs, config.annotators)
    for topic, records in (("task.prompt", text.prompts), ("preference.pair", text.pairs)):
        for i, rec in enumerate(records):
            part = i % n_parts
            lo, hi = bounds[part]
            ts = int(lo + rng.random() * max(hi - lo, 1))
            per_part[part].append(LogMessage(topic, ts, {**rec, "timestamp_ns": ts}))
    return per_part


def _session_parts(world: CodingAssistantWorld, rng: np.random.Generator):
    """Split sessions (sorted by start time) into ``config.files`` contiguous parts."""
    log = roll_out_sessions(world, rng)
    n_parts = world.config.files
    part_of_session = (np.arange(world.config.sessions) * n_parts) // world.config.sessions
    starts = np.full(world.config.sessions, -1, dtype=np.int64)
    first = np.r_[True, log.session[1:] != log.session[:-1]]
    starts[log.session[first]] = log.timestamp_ns[first]
    bounds = []
    for p in range(n_parts):
        ts = log.timestamp_ns[part_of_session[log.session] == p]
        bounds.append((int(ts.min()), int(ts.max())) if len(ts) else (0, 1))
    return log, part_of_session, bounds


class _Stats:
    """Counts of what was generated, per topic, checkpoint and slice."""

    def __init__(self) -> None:
        self.by_checkpoint: dict[str, Counter] = defaultdict(Counter)
        self.by_slice: dict[str, Counter] = defaultdict(Counter)
        self.episodes = Counter()

    def add(self, record: dict, n_outcomes: int) -> None:
        ck = self.by_checkpoint[record["checkpoint"]]
        ck["steps"] += 1
        ck["outcomes"] += n_outcomes
        ck["shown"] += int(record["action"]["id"] > 0)
        if record["step"] == 0:
            ck["sessions"] += 1
            for key, value in record["slices"].items():
                self.by_slice[key][value] += 1
        self.episodes["steps"] += 1

    def to_dict(self) -> dict:
        return {
            "by_checkpoint": {k: dict(v) for k, v in sorted(self.by_checkpoint.items())},
            "sessions_by_slice": {
                k: dict(sorted(v.items())) for k, v in sorted(self.by_slice.items())
            },
        }


def simulate_logs(
    out_dir: str | Path,
    config: SimulateConfig,
    reward: RewardSpec,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Generate the logs of ``config`` into ``out_dir`` (created) and return the manifest.

    Record-level faults need every part in memory (duplicates cross files); without them the
    parts are written one at a time so memory stays bounded by one part.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda _msg: None)
    world = CodingAssistantWorld(config, reward)
    rng = session_rng(config, 2)
    say(f"rolling out {config.sessions} sessions under {len(world.checkpoints)} checkpoint(s)")
    log, part_of_session, bounds = _session_parts(world, rng)
    text_parts = _text_messages(config, config.files, bounds, session_rng(config, 3))
    stats = _Stats()
    terminated = int(log.terminal.sum())
    sessions_logged = int(len(np.unique(log.session)))

    def parts() -> Iterator[tuple[int, list[LogMessage]]]:
        current: list[LogMessage] = []
        part = 0
        records = step_records(world, log, session_rng(config, 4))
        bar = tqdm(
            records, total=len(log), unit="step", desc="writing logs", disable=progress is None
        )
        for s, record, outcomes in bar:
            while part_of_session[s] != part:
                yield part, _finish(current, text_parts[part])
                current, part = [], part + 1
            stats.add(record, len(outcomes))
            current.append(LogMessage("interaction.step", record["timestamp_ns"], record))
            current.extend(
                LogMessage("interaction.outcome", o["timestamp_ns"], o) for o in outcomes
            )
        while part < config.files:
            yield part, _finish(current, text_parts[part])
            current, part = [], part + 1

    faults = config.faults
    record_faults = any(
        getattr(faults, k) > 0 for k in (*REPLACING_FAULTS, *ADDING_FAULTS, "orphan_outcome")
    )
    files: list[FileInfo] = []
    fault_entries: list[dict] = []
    write = lambda i, msgs: write_part(  # noqa: E731
        out, i, msgs, config.format, compression=config.compression, chunk_size=config.chunk_size
    )
    if record_faults:
        all_parts = [msgs for _, msgs in parts()]
        all_parts, fault_entries = inject_record_faults(
            all_parts, faults, session_rng(config, 5), config.format
        )
        for i, msgs in enumerate(all_parts):
            files.extend(write(i, msgs))
    else:
        for i, msgs in parts():
            files.extend(write(i, msgs))
    if faults.truncated_files or faults.bad_crc_files:
        file_entries, files = apply_file_faults(
            out, files, faults, session_rng(config, 6), config.format
        )
        fault_entries.extend(file_entries)
    say("computing ground-truth values")
    counts = stats.to_dict()
    sessions_per_ckpt = {k: v["sessions"] for k, v in counts["by_checkpoint"].items()}
    by_topic: Counter = Counter()
    for f in files:
        by_topic.update(f.counts)
    manifest = {
        "generator": "rlpipe.simulate",
        "code_version": code_version(),
        "seed": config.seed,
        "config": {
            "simulate": config.model_dump(mode="json"),
            "reward": reward.model_dump(mode="json"),
        },
        "reward_spec": {"version": reward.version, "hash": reward.spec_hash()},
        "schema_versions": {k: schema_version(k) for k in RECORD_KINDS},
        "files": [f.to_dict() for f in files],
        "counts": {
            "by_topic_written": {k: by_topic.get(k, 0) for k in RECORD_KINDS},
            **counts,
            "episodes": {
                "sessions": sessions_logged,
                "steps": len(log),
                "terminated": terminated,
                "truncated": sessions_logged - terminated,
                "mean_length": len(log) / max(sessions_logged, 1),
            },
        },
        "faults": fault_entries,
        "fault_counts": dict(sorted(Counter(e["fault"] for e in fault_entries).items())),
        "truth": ground_truth(world, sessions_per_ckpt),
    }
    (out / SIMULATION_MANIFEST).write_bytes(canonical_json(manifest) + b"\n")
    return manifest


def _finish(steps: list[LogMessage], text: list[LogMessage]) -> list[LogMessage]:
    """Merge a part's messages in log-time order (stable)."""
    merged = steps + text
    merged.sort(key=lambda m: m.log_time_ns)
    return merged


def load_simulation_manifest(log_dir: str | Path) -> dict[str, Any]:
    """Read ``simulation.json`` of a simulated log directory."""
    with open(Path(log_dir) / SIMULATION_MANIFEST, encoding="utf-8") as fh:
        return json.load(fh)


def text_world_from_manifest(manifest: dict[str, Any]) -> TextWorld:
    """Rebuild the text world (prompts, completions, annotators) of a log directory."""
    sim = SimulateConfig.model_validate(manifest["config"]["simulate"])
    return generate_text_world(sim.seed, sim.prompts, sim.pairs, sim.annotators)


def world_from_manifest(manifest: dict[str, Any]) -> CodingAssistantWorld:
    """Rebuild the world (with its hidden truth) that wrote a log directory."""
    cfg = manifest["config"]
    return CodingAssistantWorld(
        SimulateConfig.model_validate(cfg["simulate"]), RewardSpec.model_validate(cfg["reward"])
    )
