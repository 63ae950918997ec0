"""Read a split of an ingest ``transitions`` dataset into :class:`models.offline.data.Transitions`.

Columns are taken straight from Arrow (list columns flattened and reshaped, nulls → NaN), so a
million-row split loads in seconds without a Python pass over its rows.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from datasets import load_from_disk

from models.offline.data import ActionSpace, Transitions


def action_space_from_manifest(info: dict[str, Any], actions: np.ndarray) -> ActionSpace:
    """The action space ingest resolved; continuous bounds are the logged actions' range."""
    if info["action_type"] == "discrete":
        return ActionSpace("discrete", n=int(info["n_actions"]))
    dim = int(info["vector_dim"])
    if len(actions) == 0:
        raise ValueError("cannot infer continuous action bounds from an empty split")
    low, high = actions.min(0).astype(float), actions.max(0).astype(float)
    high = np.where(high > low, high, low + 1.0)
    return ActionSpace("continuous", dim=dim, low=tuple(low), high=tuple(high))


SLICE_PREFIX = "slice."
COMPONENT_PREFIX = "component."


def load_transitions(
    dataset_dir: Path, split: str | Sequence[str], action_space: dict[str, Any] | ActionSpace
) -> Transitions:
    """Rows of ``split`` (one name or several, read together) in episode/step order; the split
    of each row is ``info["split"]``, its slice values ``info["slice.<key>"]`` and reward
    components ``info["component.<name>"]``. ``action_space`` is the ingest manifest's
    ``action_space`` entry, or a resolved :class:`ActionSpace` (to reuse the train split's)."""
    splits = load_from_disk(str(dataset_dir))
    names = [split] if isinstance(split, str) else list(split)
    for name in names:
        if name not in splits:
            raise ValueError(f"{dataset_dir}: no split {name!r}; it has {sorted(splits)}")
    tables = [splits[name].data.table for name in names]
    table = pa.concat_tables(tables) if len(tables) > 1 else tables[0]
    split_of_row = np.repeat(np.array(names, dtype=object), [len(t) for t in tables])
    if isinstance(action_space, ActionSpace):
        discrete = action_space.discrete
    else:
        discrete = action_space["action_type"] == "discrete"
    action = _column(table, "action").astype(np.int64) if discrete else _matrix(table, "action")
    space = (
        action_space
        if isinstance(action_space, ActionSpace)
        else action_space_from_manifest(action_space, action)
    )
    episode_ids = _column(table, "episode_id")
    _, episode = np.unique(episode_ids, return_inverse=True)
    order = np.lexsort((_column(table, "step"), episode))
    probs = _matrix(table, "action_probs") if discrete else None
    if probs is not None and probs.shape[1:] != (space.n,):
        probs = None
    data = Transitions(
        obs=_matrix(table, "obs"),
        action=action,
        reward=_column(table, "reward").astype(np.float32),
        next_obs=_matrix(table, "next_obs"),
        terminated=_column(table, "terminated").astype(bool),
        truncated=_column(table, "truncated").astype(bool),
        has_next_obs=_column(table, "has_next_obs").astype(bool),
        episode=episode.astype(np.int64),
        action_space=space,
        propensity=_column(table, "propensity").astype(np.float64),
        action_probs=probs,
        info={
            "checkpoint": _column(table, "checkpoint").astype(object),
            "episode_id": episode_ids.astype(object),
            "timestamp_ns": _column(table, "timestamp_ns").astype(np.int64),
            "split": split_of_row,
            **_struct_columns(table, "slices", SLICE_PREFIX),
            **_struct_columns(table, "reward_components", COMPONENT_PREFIX),
        },
    )
    return data.subset(order)


def _struct_columns(table: pa.Table, name: str, prefix: str) -> dict[str, np.ndarray]:
    """The fields of a struct column as ``{prefix + field: values}`` (none when absent)."""
    if name not in table.column_names:
        return {}
    column = table.column(name).combine_chunks()
    if not pa.types.is_struct(column.type):
        return {}
    out = {}
    for i in range(column.type.num_fields):
        field = column.type.field(i)
        values = column.field(i)
        if pa.types.is_floating(field.type):
            values = pc.fill_null(values, np.nan)
        out[prefix + field.name] = values.to_numpy(zero_copy_only=False)
    return out


def _column(table: pa.Table, name: str) -> np.ndarray:
    column = table.column(name).combine_chunks()
    if pa.types.is_floating(column.type):
        column = pc.fill_null(column, np.nan)
    return column.to_numpy(zero_copy_only=False)


def _matrix(table: pa.Table, name: str) -> np.ndarray | None:
    """A list<float> column as a dense [N, K] float array (None when rows differ in length)."""
    column = table.column(name).combine_chunks()
    n = len(column)
    if n == 0:
        return np.zeros((0, 0), np.float32)
    if column.null_count:
        return None
    lengths = pc.list_value_length(column).to_numpy(zero_copy_only=False)
    if (lengths != lengths[0]).any():
        return None
    values = pc.list_flatten(column).to_numpy(zero_copy_only=False)
    dtype = np.float64 if name == "action_probs" else np.float32
    return values.astype(dtype).reshape(n, int(lengths[0]))
