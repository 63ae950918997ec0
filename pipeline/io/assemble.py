"""Ingest phases 2 and 3: de-duplicate and join by event, then assemble episodes.

Phase 2 works on one event-id partition: it resolves duplicates and conflicts, checks the
dataset's action space, joins outcomes to their step within the persistence window and
computes reward components. Phase 3 works on one episode partition: it orders each episode
by step, reports gaps and repeats, and builds transitions with ``next_obs``.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.ipc as ipc
import pyarrow.json as pa_json

from models.hashing import unit_hash
from pipeline.artifacts import file_sha256
from pipeline.config import RewardSpec
from pipeline.io.partitions import (
    ID_FIELD,
    LATENCY_FIELDS,
    STEP_SCHEMA,
    PartitionWriter,
    QuarantineRow,
    WorkLayout,
    partition_of,
    read_partition,
    remove_partition,
)
from pipeline.io.reasons import (
    ACTION_SPACE_MISMATCH,
    DUPLICATE_CONFLICT,
    ORPHAN_OUTCOME,
    OUTCOME_BEFORE_STEP,
    OUTCOME_OF_REJECTED_STEP,
    REPEATED_STEP,
    STEP_AFTER_TERMINAL,
)
from pipeline.reward import COMPONENTS, reward_from_components

OUTCOME_COMPONENTS = ("accepted", "persisted", "reverted", "dissatisfied_followup", "tool_error")
# the steps as joined, without their payloads: the few that assemble quarantines have theirs
# read back from the scan partitions (``_scanned_payloads``)
JOINED_SCHEMA = pa.schema(
    [f for f in STEP_SCHEMA if f.name != "raw"]
    + [(f"c_{name}", pa.float64()) for name in COMPONENTS]
    + [("reward", pa.float64())]
)
SPLITS = ("train", "validation", "test")


@dataclass(frozen=True)
class ResolvedActionSpace:
    """The action space the dataset agrees on (majority of valid steps)."""

    action_type: str  # "discrete" | "continuous"
    feature_dim: int | None
    n_actions: int | None
    vector_dim: int | None

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def resolve_action_space(dims: Counter) -> ResolvedActionSpace:
    """Majority value per dimension; ties go to the smallest value (deterministic).

    Without any ``action_probs`` the number of discrete actions is the largest id seen + 1;
    a feature dimension of -1 stands for steps without features.
    """

    def majority(name: str) -> int | None:
        values = [(n, v) for (d, v), n in dims.items() if d == name]
        if not values:
            return None
        return min(values, key=lambda nv: (-nv[0], nv[1]))[1]

    kind = majority("action_type")
    feature_dim = majority("feature_dim")
    n_actions = majority("n_actions")
    if n_actions is None and kind == 0:
        ids = [v for (d, v) in dims if d == "max_action_id"]
        n_actions = max(ids) + 1 if ids else None
    return ResolvedActionSpace(
        action_type="continuous" if kind == 1 else "discrete",
        feature_dim=None if feature_dim == -1 else feature_dim,
        n_actions=n_actions if kind == 0 else None,
        vector_dim=majority("vector_dim") if kind == 1 else None,
    )


@dataclass
class PhaseCounts:
    """Counters a phase reports, keyed by (source index, record kind)."""

    written: Counter = field(default_factory=Counter)
    duplicates: Counter = field(default_factory=Counter)
    late: Counter = field(default_factory=Counter)
    quarantined: Counter = field(default_factory=Counter)  # (src, kind, reason)
    episodes: Counter = field(default_factory=Counter)
    reward_by: dict = field(default_factory=dict)  # (group, value) -> [n, reward sum, shown, acc]
    splits: Counter = field(default_factory=Counter)  # (dataset, split) -> rows
    # final Arrow file written -> (rows, hex sha256), hashed by the worker that wrote it
    files: dict[str, tuple[int, str]] = field(default_factory=dict)

    def merge(self, other: PhaseCounts) -> None:
        for name in ("written", "duplicates", "late", "quarantined", "episodes", "splits"):
            getattr(self, name).update(getattr(other, name))
        self.files.update(other.files)
        for key, vals in other.reward_by.items():
            acc = self.reward_by.setdefault(key, [0, 0.0, 0, 0])
            for i, v in enumerate(vals):
                acc[i] += v


@dataclass(frozen=True)
class QuarantineSink:
    """Where a join or assembly partition sends the rows of one record kind it rejects,
    counted in ``counts.quarantined`` per (source, kind, reason).

    ``payloads`` gives the raw payloads of a table that has no ``raw`` column."""

    writer: PartitionWriter
    counts: PhaseCounts
    sources: list[str]
    kind: str
    payloads: Callable[[pa.Table], pa.Array] | None = None

    def of(self, kind: str) -> QuarantineSink:
        """The same sink for the rows of another record kind."""
        return replace(self, kind=kind)

    def reject(
        self,
        table: pa.Table,
        rows: Sequence[int] | np.ndarray,
        code: str,
        message: str | Callable[[int], str],
    ) -> None:
        """Quarantine ``rows`` (indices into ``table``) under ``code``; a callable ``message``
        gives the message of the i-th of them."""
        if len(rows) == 0:
            return
        sub = table.take(pa.array(rows, type=pa.int64()))
        if "raw" not in sub.column_names:
            sub = sub.append_column("raw", self.payloads(sub))
        columns = ("src", "seq", "position", ID_FIELD[self.kind], "raw")
        values = zip(*(sub[name].to_pylist() for name in columns), strict=True)
        for i, (src, seq, position, record_id, raw) in enumerate(values):
            self.counts.quarantined[(src, self.kind, code)] += 1
            text = message(i) if callable(message) else message
            row = QuarantineRow(
                self.sources[src], position, self.kind, code, text, record_id, raw, src, seq
            )
            row.write(self.writer)


def dedupe(table: pa.Table, id_column: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Classify the rows of ``table`` (masks in its own row order): kept, exact duplicates,
    conflicts.

    An id seen more than once with identical content (payload bytes as logged, or a typed
    row's canonical JSON) keeps its first copy (by source order and position); an id whose
    copies differ in content is a conflict: every copy goes.
    """
    n = table.num_rows
    if n == 0:
        empty = np.zeros(0, dtype=bool)
        return empty, empty, empty
    keys = [(k, "ascending") for k in (id_column, "src", "seq")]
    order = pc.sort_indices(table.select([id_column, "src", "seq"]), sort_keys=keys)
    ids = np.asarray(table[id_column].take(order).to_pylist(), dtype=object)
    starts = np.r_[True, ids[1:] != ids[:-1]]
    group = np.cumsum(starts) - 1
    payloads = table["raw"].take(order).combine_chunks()
    first = payloads.take(pa.array(np.flatnonzero(starts)[group], type=pa.int64()))
    differs = ~pc.equal(payloads, first).to_numpy(zero_copy_only=False)
    conflict = np.isin(group, np.unique(group[differs]))
    return tuple(
        _unsorted(mask, order) for mask in (starts & ~conflict, ~starts & ~conflict, conflict)
    )


def _unsorted(mask: np.ndarray, order: pa.Array) -> np.ndarray:
    """A mask over rows in sorted ``order`` as a mask over the rows themselves."""
    out = np.empty(len(mask), dtype=bool)
    out[order.to_numpy()] = mask
    return out


def _only(table: pa.Table, mask: np.ndarray) -> pa.Table:
    """The rows of ``table`` where ``mask`` holds (``table`` itself when it holds for all)."""
    return table if mask.all() else table.filter(pa.array(mask))


def _count_sources(counter: Counter, src: np.ndarray, kind: str) -> None:
    """Add one to ``counter[(src, kind)]`` per entry of ``src``."""
    values, n = np.unique(src, return_counts=True)
    for value, count in zip(values.tolist(), n.tolist(), strict=True):
        counter[(value, kind)] += count


def _action_space_problems(table: pa.Table, space: ResolvedActionSpace) -> dict[int, str]:
    """Row index → what disagrees with the resolved action space (rows that fit are absent)."""

    def lengths(column: str) -> np.ndarray:
        values = pc.list_value_length(table[column]).to_numpy(zero_copy_only=False)
        return np.asarray(values, dtype=np.float64)  # NaN where the list is absent

    obs_len, probs_len, vec_len = lengths("obs"), lengths("action_probs"), lengths("action_vector")
    action = np.asarray(table["action"].to_numpy(zero_copy_only=False), dtype=np.float64)
    checks: list[tuple[np.ndarray, Callable[[int], str]]] = []
    if space.feature_dim is not None:
        checks.append(
            (
                np.isnan(obs_len) | (obs_len != space.feature_dim),
                lambda i: (
                    f"observation.features has {int(np.nan_to_num(obs_len[i]))} values, "
                    f"the dataset {space.feature_dim}"
                ),
            )
        )
    if space.action_type == "discrete":
        checks.append(
            (
                np.isnan(action),
                lambda i: "action has a vector but the dataset's actions are discrete",
            )
        )
        if space.n_actions is not None:
            checks.append(
                (
                    ~np.isnan(probs_len) & (probs_len != space.n_actions),
                    lambda i: (
                        f"action_probs has {int(probs_len[i])} entries, "
                        f"the dataset {space.n_actions}"
                    ),
                )
            )
            checks.append(
                (
                    ~np.isnan(action) & (action >= space.n_actions),
                    lambda i: f"action id {int(action[i])} is outside 0..{space.n_actions - 1}",
                )
            )
    else:
        checks.append(
            (
                np.isnan(vec_len),
                lambda i: "action has an id but the dataset's actions are continuous",
            )
        )
        if space.vector_dim is not None:
            checks.append(
                (
                    ~np.isnan(vec_len) & (vec_len != space.vector_dim),
                    lambda i: (
                        f"action.vector has {int(vec_len[i])} values, "
                        f"the dataset {space.vector_dim}"
                    ),
                )
            )
    problems: dict[int, str] = {}
    for mask, describe in checks:
        for i in np.flatnonzero(mask):
            problems.setdefault(int(i), describe(int(i)))
    return problems


def join_partition(
    part: int,
    work: WorkLayout,
    n_partitions: int,
    sources: list[str],
    space: ResolvedActionSpace,
    reward: RewardSpec,
    batch_size: int,
) -> PhaseCounts:
    """Phase 2 for one event-id partition; writes joined steps by episode partition."""
    counts = PhaseCounts()
    scan = work.scan
    out = PartitionWriter(work.joined, n_partitions, f"{part:05d}", batch_size)
    writer = PartitionWriter(work.join_quarantine, 1, f"{part:05d}", batch_size)
    quarantine = QuarantineSink(writer, counts, sources, "interaction.step")
    rejected = set(read_partition(scan, "rejected", part)["event_id"].to_pylist())

    steps = read_partition(scan, "steps", part)
    kept, dup, conflict = dedupe(steps, "event_id")
    _count_sources(counts.duplicates, steps["src"].to_numpy()[dup], "interaction.step")
    conflict_rows = np.flatnonzero(conflict)
    quarantine.reject(
        steps,
        conflict_rows,
        DUPLICATE_CONFLICT,
        "event_id appears more than once with different content; every copy quarantined",
    )
    rejected.update(steps["event_id"].take(pa.array(conflict_rows, type=pa.int64())).to_pylist())
    steps = _only(steps, kept)
    problems = _action_space_problems(steps, space)
    bad = sorted(problems)
    quarantine.reject(steps, bad, ACTION_SPACE_MISMATCH, lambda i: problems[bad[i]])
    rejected.update(steps["event_id"].take(pa.array(bad, type=pa.int64())).to_pylist())
    fits = np.ones(steps.num_rows, dtype=bool)
    fits[bad] = False
    steps = _only(steps, fits)

    comps = _join_outcomes(
        steps,
        read_partition(scan, "outcomes", part),
        rejected,
        reward,
        counts,
        quarantine.of("interaction.outcome"),
    )
    steps_out = steps
    for name in COMPONENTS:
        steps_out = steps_out.append_column(f"c_{name}", pa.array(comps[name], type=pa.float64()))
    steps_out = steps_out.append_column(
        "reward", pa.array(np.asarray(reward_from_components(reward, comps), dtype=np.float64))
    )
    steps_out = steps_out.select(JOINED_SCHEMA.names)
    episodes = steps_out["episode_id"]
    distinct = pc.unique(episodes)
    part_of = np.array([partition_of(e, n_partitions) for e in distinct.to_pylist()], np.int64)
    episode_part = part_of[pc.index_in(episodes, value_set=distinct).to_numpy()]
    order = np.argsort(episode_part, kind="stable")
    by_part = steps_out.take(pa.array(order, type=pa.int64()))
    bounds = np.searchsorted(episode_part[order], np.arange(n_partitions + 1))
    for q in range(n_partitions):
        if bounds[q + 1] > bounds[q]:
            sub = by_part.slice(bounds[q], bounds[q + 1] - bounds[q])
            for batch in sub.to_batches(max_chunksize=batch_size):
                out.append_batch("joined", q, batch)

    for table_name, kind, id_column in (
        ("pairs", "preference.pair", "pair_id"),
        ("prompts", "task.prompt", "prompt_id"),
    ):
        rows = read_partition(scan, table_name, part)
        kept, dup, conflict = dedupe(rows, id_column)
        _count_sources(counts.duplicates, rows["src"].to_numpy()[dup], kind)
        quarantine.of(kind).reject(
            rows,
            np.flatnonzero(conflict),
            DUPLICATE_CONFLICT,
            f"{id_column} appears more than once with different content; every copy quarantined",
        )
        rows = _only(rows, kept).drop_columns(["raw"])
        _count_sources(counts.written, rows["src"].to_numpy(), kind)
        for batch in rows.to_batches(max_chunksize=batch_size):
            out.append_batch(table_name, part, batch)
    out.close()
    writer.close()
    # the scanned steps stay: assembly reads the payloads of the steps it quarantines
    remove_partition(scan, ("outcomes", "pairs", "prompts", "rejected"), part)
    return counts


def _join_outcomes(
    steps: pa.Table,
    outcomes: pa.Table,
    rejected: set[str],
    reward: RewardSpec,
    counts: PhaseCounts,
    quarantine: QuarantineSink,
) -> dict:
    """Reward components per step from its outcomes within the persistence window; the
    outcomes that join no step go to ``quarantine``."""
    kind = "interaction.outcome"
    comps = {name: np.zeros(steps.num_rows) for name in COMPONENTS}
    kept, dup = _dedupe_outcomes(outcomes)
    src = outcomes["src"].to_numpy()
    _count_sources(counts.duplicates, src[dup], kind)
    step_of = pc.index_in(outcomes["event_id"], value_set=steps["event_id"])
    step_of = step_of.fill_null(-1).to_numpy().astype(np.int64)
    found = step_of >= 0
    of_rejected = pc.is_in(
        outcomes["event_id"], value_set=pa.array(sorted(rejected), type=pa.string())
    ).to_numpy(zero_copy_only=False)
    step_time = np.r_[steps["timestamp_ns"].to_numpy(), 0]  # [-1]: no step (masked below)
    delay = outcomes["timestamp_ns"].to_numpy() - step_time[step_of]
    window_ns = int(reward.persistence_window_s * 1e9)
    joined = kept & found
    in_window = joined & (delay >= 0) & (delay <= window_ns)
    _count_sources(counts.late, src[joined & (delay > window_ns)], kind)
    _count_sources(counts.written, src[in_window], kind)
    outcome_kind = np.asarray(outcomes["kind"].to_pylist(), dtype=object)
    for name in np.unique(outcome_kind[in_window]).tolist():
        if name in comps:
            np.add.at(comps[name], step_of[in_window & (outcome_kind == name)], 1.0)
    for rows, reason, message in (
        (
            kept & ~found & ~of_rejected,
            ORPHAN_OUTCOME,
            "outcome for an event_id that no step has",
        ),
        (
            kept & ~found & of_rejected,
            OUTCOME_OF_REJECTED_STEP,
            "outcome of a step that was quarantined",
        ),
        (joined & (delay < 0), OUTCOME_BEFORE_STEP, "outcome timestamp is earlier than its step"),
    ):
        quarantine.reject(outcomes, np.flatnonzero(rows), reason, message)
    action = steps["action"].to_numpy(zero_copy_only=False)
    shown = np.where(
        np.isnan(action.astype(np.float64)), 1.0, (action != reward.silent_action).astype(float)
    )
    total_ms = np.zeros(steps.num_rows)  # 0.0 + queue + ... + render, as Python's sum adds
    for name in LATENCY_FIELDS:
        total_ms = total_ms + steps[f"latency_{name}_ms"].to_numpy()
    comps["shown"] = shown
    comps["latency_s"] = shown * total_ms / 1e3
    return comps


def _dedupe_outcomes(outcomes: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """Outcomes have no id of their own: an exact repeat (same content) is a duplicate; the
    first copy by (event id, source, position) is kept. Masks in the table's row order."""
    keys = [(k, "ascending") for k in ("event_id", "src", "seq")]
    order = pc.sort_indices(outcomes.select(["event_id", "src", "seq"]), sort_keys=keys)
    payloads = outcomes["raw"].take(order)
    copy_of = pc.index_in(payloads, value_set=pc.unique(payloads)).to_numpy()
    dup = np.ones(len(copy_of), dtype=bool)
    dup[np.unique(copy_of, return_index=True)[1]] = False
    dup = _unsorted(dup, order)
    return ~dup, dup


def split_of(key: str, fractions: tuple[float, float, float]) -> str:
    """Split by a hash of the id: uniform u in [0, 1); stable when more data arrives."""
    u = unit_hash(key)
    if u < fractions[0]:
        return SPLITS[0]
    return SPLITS[1] if u < fractions[0] + fractions[1] else SPLITS[2]


def prompt_split_key(prompt: str) -> str:
    """The split key of a pair or a task prompt: its prompt text, so that a prompt never
    straddles two splits — not across pairs, not across prompt records, not between the two
    datasets (a test prompt's pairs are test pairs) — whatever the ids say."""
    return "prompt\x00" + prompt


@dataclass(frozen=True)
class OutputSchemas:
    """Arrow schemas of the final datasets (from their HF Features)."""

    transitions: pa.Schema
    preferences: pa.Schema
    prompts: pa.Schema


def _scanned_payloads(work: WorkLayout, n_partitions: int, rows: pa.Table) -> pa.Array:
    """The raw payloads of joined steps, found by (source, record number) in the scan
    partitions of their event ids."""
    wanted = (rows["src"].to_numpy().astype(np.int64) << 40) | rows["seq"].to_numpy()
    found: dict[int, bytes] = {}
    for part in {partition_of(e, n_partitions) for e in rows["event_id"].to_pylist()}:
        scanned = read_partition(work.scan, "steps", part).select(["src", "seq", "raw"])
        keys = (scanned["src"].to_numpy().astype(np.int64) << 40) | scanned["seq"].to_numpy()
        hit = np.isin(keys, wanted)
        found.update(zip(keys[hit].tolist(), scanned["raw"].filter(hit).to_pylist(), strict=True))
    return pa.array([found[key] for key in wanted.tolist()], type=pa.binary())


def assemble_partition(
    part: int,
    work: WorkLayout,
    n_partitions: int,
    sources: list[str],
    schemas: OutputSchemas,
    slice_keys: list[str],
    fractions: tuple[float, float, float],
    batch_size: int,
) -> tuple[PhaseCounts, dict]:
    """Phase 3 for one episode partition: ordered episodes → transitions per split."""
    counts = PhaseCounts()
    writer = PartitionWriter(work.assemble_quarantine, 1, f"{part:05d}", batch_size)
    payloads = partial(_scanned_payloads, work, n_partitions)
    quarantine = QuarantineSink(writer, counts, sources, "interaction.step", payloads)
    report: dict = defaultdict(int)
    joined = read_partition(work.joined, "joined", part, JOINED_SCHEMA)
    order = ["episode_id", "step", "timestamp_ns", "src", "seq"]
    table = joined.sort_by([(key, "ascending") for key in order])
    ep = np.asarray(table["episode_id"].to_pylist(), dtype=object)
    step = table["step"].to_numpy()
    terminal = table["terminal"].to_numpy(zero_copy_only=False)
    n = table.num_rows
    same_prev = np.r_[False, ep[1:] == ep[:-1]] if n else np.zeros(0, dtype=bool)
    repeated = same_prev & np.r_[False, step[1:] == step[:-1]] if n else same_prev
    # a row after a terminal row of the same episode cannot belong to it
    ends = terminal & ~repeated
    ends_before = np.cumsum(ends) - ends  # terminal rows before each row
    episode_start = np.maximum.accumulate(np.where(same_prev, 0, np.arange(n)))
    ended = ends_before - ends_before[episode_start] > 0  # ... of its own episode
    after_terminal = same_prev & ~repeated & ended
    quarantine.reject(
        table,
        np.flatnonzero(repeated),
        REPEATED_STEP,
        "another event of this episode has the same step",
    )
    quarantine.reject(
        table,
        np.flatnonzero(after_terminal),
        STEP_AFTER_TERMINAL,
        "step logged after the episode's terminal step",
    )
    table = table.filter(pa.array(~repeated & ~after_terminal))
    report["repeated_steps"] += int(repeated.sum())
    report["steps_after_terminal"] += int(after_terminal.sum())

    n = table.num_rows
    ep = np.asarray(table["episode_id"].to_pylist(), dtype=object)
    step = table["step"].to_numpy()
    terminal = table["terminal"].to_numpy(zero_copy_only=False)
    same_next = np.r_[ep[:-1] == ep[1:], False] if n else np.zeros(0, dtype=bool)
    step_next = np.r_[step[1:], -1] if n else step
    has_next = same_next & (step_next == step + 1)
    gap = same_next & (step_next > step + 1)
    starts = np.r_[True, ep[1:] != ep[:-1]] if n else np.zeros(0, dtype=bool)
    report["episodes"] += int(starts.sum())
    report["gaps"] += int(gap.sum())
    report["episodes_with_gaps"] += len({ep[i] for i in np.flatnonzero(gap)})
    report["episodes_not_starting_at_0"] += int((starts & (step > 0)).sum())
    truncated = ~terminal & ~has_next
    report["terminated_episodes"] += int((terminal & ~same_next).sum())
    report["truncated_episodes"] += int((~terminal & ~same_next).sum())

    slices = decode_slices(table["slices"], schemas.transitions.field("slices").type)
    obs = table["obs"]
    next_index = np.where(has_next, np.arange(n) + 1, np.arange(n))
    next_obs = obs.take(pa.array(next_index, type=pa.int64()))
    components = {name: table[f"c_{name}"] for name in COMPONENTS}
    columns = {
        "episode_id": table["episode_id"],
        "step": table["step"],
        "event_id": table["event_id"],
        "obs": obs,
        "action": table["action"]
        if schemas.transitions.field("action").type == pa.int64()
        else table["action_vector"],
        "reward": table["reward"],
        "next_obs": next_obs,
        "terminated": pa.array(terminal),
        "truncated": pa.array(truncated),
        "has_next_obs": pa.array(has_next),
        "propensity": table["propensity"],
        "action_probs": table["action_probs"],
        "checkpoint": table["checkpoint"],
        "user_id": table["user_id"],
        "timestamp_ns": table["timestamp_ns"],
        "slices": slices,
        "reward_components": pa.StructArray.from_arrays(
            [pa.array(components[k].to_numpy(), type=pa.float64()) for k in COMPONENTS],
            names=list(COMPONENTS),
        ),
        "latency_ms": pa.StructArray.from_arrays(
            [table[f"latency_{name}_ms"].combine_chunks() for name in LATENCY_FIELDS],
            names=list(LATENCY_FIELDS),
        ),
        "obs_text": table["obs_text"],
        "action_text": table["action_text"],
    }
    out = pa.table(
        {f.name: _cast(columns[f.name], f.type) for f in schemas.transitions},
        schema=schemas.transitions,
    )
    episode_split = np.array([split_of(e, fractions) for e in ep[starts]], dtype=object)
    split = episode_split[np.cumsum(starts) - 1]  # one hash per episode, not per step
    for name in SPLITS:
        sub = out.filter(pa.array(split == name))
        counts.splits[("transitions", name)] += sub.num_rows
        _write_final(counts, work.final("transitions", name) / f"q{part:05d}.arrow", sub)
    for src in table["src"].to_pylist():
        counts.written[(src, "interaction.step")] += 1
    _reward_stats(counts, table, slices)

    for table_name, dataset, id_column, schema in (
        ("pairs", "preferences", "pair_id", schemas.preferences),
        ("prompts", "prompts", "prompt_id", schemas.prompts),
    ):
        rows = read_partition(work.joined, table_name, part).sort_by(id_column)
        rows = pa.table({f.name: _cast(rows[f.name], f.type) for f in schema}, schema=schema)
        split = np.array(
            [split_of(prompt_split_key(k), fractions) for k in rows["prompt"].to_pylist()],
            dtype=object,
        )
        for name in SPLITS:
            sub = rows.filter(pa.array(split == name))
            counts.splits[(dataset, name)] += sub.num_rows
            _write_final(counts, work.final(dataset, name) / f"q{part:05d}.arrow", sub)
    writer.close()
    remove_partition(work.joined, ("joined", "pairs", "prompts"), part)
    return counts, dict(report)


def _cast(column, type_: pa.DataType):
    return column if column.type == type_ else column.cast(type_)


def _write_final(counts: PhaseCounts, path: Path, table: pa.Table) -> None:
    """Write a final dataset file and record its rows and sha256, so that publishing (one
    process) need not read every file again."""
    write_stream(path, table)
    counts.files[str(path)] = (table.num_rows, file_sha256(path))


def write_stream(path: Path, table: pa.Table) -> None:
    """One Arrow IPC stream file (the format HF datasets memory-maps)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with pa.OSFile(str(path), "wb") as sink, ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)


def _lines(values: pa.ChunkedArray) -> pa.Buffer:
    """A binary column's values as one newline-delimited buffer, assembled by Arrow."""
    lines = pc.binary_join_element_wise(values, b"\n", b"").combine_chunks()
    offsets = np.frombuffer(lines.buffers()[1], dtype=np.int32)
    start, end = offsets[lines.offset], offsets[lines.offset + len(lines)]
    return lines.buffers()[2][start:end]


def decode_slices(column: pa.ChunkedArray, slices_type: pa.StructType) -> pa.ChunkedArray:
    """The steps' slices (JSON objects) as the dataset's struct of slice keys, a key a step
    lacks null, decoded in bulk by Arrow's JSON reader."""
    if len(column) == 0 or slices_type.num_fields == 0:
        return pa.chunked_array([pa.array([{}] * len(column), slices_type)])
    data = _lines(column)
    schema = pa.schema(list(slices_type))
    options = pa_json.ParseOptions(explicit_schema=schema, unexpected_field_behavior="ignore")
    read = pa_json.ReadOptions(block_size=max(1 << 20, data.size + 1))
    table = pa_json.read_json(pa.BufferReader(data), read_options=read, parse_options=options)
    return pa.chunked_array([table.select(schema.names).to_struct_array().combine_chunks()])


def _reward_stats(counts: PhaseCounts, table: pa.Table, slices: pa.ChunkedArray) -> None:
    """Accumulate [steps, Σ reward, shown, accepted] per checkpoint and per slice value."""
    columns = {
        "reward": table["reward"],
        "shown": table["c_shown"],
        "accepted": table["c_accepted"],
        "checkpoint": table["checkpoint"],
    }
    keys = ["checkpoint"]
    flat = slices.combine_chunks() if len(slices) else None
    for i, slice_field in enumerate(slices.type):
        name = f"slice.{slice_field.name}"
        columns[name] = flat.field(i) if flat is not None else pa.array([], slice_field.type)
        keys.append(name)
    frame = pa.table(columns)
    every_row = pc.CountOptions(mode="all")
    for key in keys:
        grouped = frame.group_by(key, use_threads=False).aggregate(
            [
                ("reward", "count", every_row),
                ("reward", "sum"),
                ("shown", "sum"),
                ("accepted", "sum"),
            ]
        )
        for row in grouped.to_pylist():
            acc = counts.reward_by.setdefault((key, row[key]), [0, 0.0, 0, 0])
            acc[0] += int(row["reward_count"])
            acc[1] += float(row["reward_sum"])
            acc[2] += int(row["shown_sum"])
            acc[3] += int(row["accepted_sum"])
