"""Offline-RL transition data as plain arrays, and its conversion from the ``transitions`` dataset.

Every algorithm, benchmark dataset and the OPE stage share this one in-memory shape. A row is
one decision: ``obs``, ``action``, ``reward``, ``next_obs`` and the two episode-end flags kept
apart. ``terminated`` means the episode really ended (no bootstrap); ``truncated`` means it
was cut off (bootstrap from ``next_obs`` when it is known). ``has_next_obs`` is False where the
log holds no next observation (the last logged step of a truncated session, or the step before
a gap): such a row still teaches a policy what the behaviour did, but has no TD target.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

ActionKind = Literal["discrete", "continuous"]


@dataclass(frozen=True)
class ActionSpace:
    """Discrete ``n`` actions, or a continuous box of ``dim`` dimensions in [low, high]."""

    kind: ActionKind
    n: int = 0
    dim: int = 0
    low: tuple[float, ...] = ()
    high: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.kind == "discrete" and self.n < 2:
            raise ValueError(f"a discrete action space needs n >= 2 actions, got n={self.n}")
        if self.kind == "continuous":
            if self.dim < 1:
                raise ValueError(f"a continuous action space needs dim >= 1, got dim={self.dim}")
            if len(self.low) != self.dim or len(self.high) != self.dim:
                raise ValueError("continuous action bounds need one low and one high per dimension")
            if any(lo >= hi for lo, hi in zip(self.low, self.high, strict=True)):
                raise ValueError(f"every low must be below its high: {self.low} vs {self.high}")

    @property
    def discrete(self) -> bool:
        return self.kind == "discrete"

    def to_dict(self) -> dict[str, Any]:
        if self.discrete:
            return {"kind": "discrete", "n": self.n}
        return {
            "kind": "continuous",
            "dim": self.dim,
            "low": list(self.low),
            "high": list(self.high),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ActionSpace:
        if d["kind"] == "discrete":
            return cls("discrete", n=int(d["n"]))
        return cls(
            "continuous",
            dim=int(d["dim"]),
            low=tuple(float(x) for x in d["low"]),
            high=tuple(float(x) for x in d["high"]),
        )


@dataclass(frozen=True)
class Transitions:
    """N logged decisions. Shapes: obs/next_obs [N, D] float32; action [N] int64 (discrete) or
    [N, A] float32 (continuous); reward [N] float32; flags [N] bool; episode [N] int64 (dense
    episode index, rows of one episode contiguous and in step order); propensity [N] float64
    (behaviour probability or density of the logged action, NaN where unknown); action_probs
    [N, n] float64 or None (full discrete behaviour distribution)."""

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    has_next_obs: np.ndarray
    episode: np.ndarray
    action_space: ActionSpace
    propensity: np.ndarray | None = None
    action_probs: np.ndarray | None = None
    info: dict[str, Any] = field(
        default_factory=dict
    )  # per-row arrays (e.g. checkpoint) or metadata

    def __post_init__(self) -> None:
        n = len(self.obs)
        if self.obs.ndim != 2 or self.next_obs.shape != self.obs.shape:
            raise ValueError(
                f"obs and next_obs must both be [N, D]; got {self.obs.shape}, {self.next_obs.shape}"
            )
        for name in ("action", "reward", "terminated", "truncated", "has_next_obs", "episode"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} has {len(getattr(self, name))} rows, obs has {n}")
        space = self.action_space
        if space.discrete:
            if self.action.ndim != 1:
                raise ValueError(f"discrete actions must be [N], got {self.action.shape}")
            if n and (self.action.min() < 0 or self.action.max() >= space.n):
                raise ValueError(f"discrete actions must lie in [0, {space.n})")
        elif self.action.shape != (n, space.dim):
            raise ValueError(
                f"continuous actions must be [N, {space.dim}], got {self.action.shape}"
            )
        if not np.isfinite(self.obs).all() or not np.isfinite(self.reward).all():
            raise ValueError("obs and reward must be finite")

    def __len__(self) -> int:
        return len(self.obs)

    @property
    def obs_dim(self) -> int:
        return self.obs.shape[1]

    @property
    def n_episodes(self) -> int:
        return int(np.unique(self.episode).size)

    def subset(self, rows: np.ndarray) -> Transitions:
        """The rows selected by an index or boolean mask (episode ids are kept, not renumbered)."""
        take = {
            name: getattr(self, name)[rows]
            for name in (
                "obs",
                "action",
                "reward",
                "next_obs",
                "terminated",
                "truncated",
                "has_next_obs",
                "episode",
            )
        }
        extra = {
            name: None if getattr(self, name) is None else getattr(self, name)[rows]
            for name in ("propensity", "action_probs")
        }
        info = {
            k: v[rows] if isinstance(v, np.ndarray) and len(v) == len(self) else v
            for k, v in self.info.items()
        }
        return replace(self, **take, **extra, info=info)

    def episode_returns(self, gamma: float = 1.0, values: np.ndarray | None = None) -> np.ndarray:
        """Discounted return of each episode (in order of first appearance); of ``values`` per
        row (e.g. a reward component) instead of the reward when given."""
        _, first, inverse = np.unique(self.episode, return_index=True, return_inverse=True)
        order = np.argsort(first)
        rank = np.empty_like(order)
        rank[order] = np.arange(order.size)
        ep = rank[inverse]
        t = steps_within_episode(ep)
        rewards = self.reward if values is None else np.asarray(values, np.float64)
        return np.bincount(ep, weights=rewards * gamma**t, minlength=order.size)


def steps_within_episode(episode: np.ndarray) -> np.ndarray:
    """0, 1, 2, ... restarting at each new value of a contiguous episode index."""
    n = episode.size
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    lengths = np.diff(np.r_[starts, n])
    return np.arange(n) - np.repeat(starts, lengths)


def transitions_from_columns(columns: dict[str, Any], action_space: ActionSpace) -> Transitions:
    """Build :class:`Transitions` from the columns of an ingest ``transitions`` dataset
    (``datasets.Dataset.to_dict`` or ``with_format("numpy")[:]`` output)."""
    episode_ids = np.asarray(columns["episode_id"])
    _, episode = np.unique(episode_ids, return_inverse=True)
    action = np.asarray(columns["action"])
    action = action.astype(np.int64) if action_space.discrete else _matrix(action, np.float32)
    propensity = np.asarray(columns["propensity"], dtype=np.float64)
    probs = columns.get("action_probs")
    action_probs = None
    if action_space.discrete and probs is not None:
        rows = [np.asarray(p, dtype=np.float64) for p in probs]
        if rows and all(r.size == action_space.n for r in rows):
            action_probs = np.stack(rows)
    order = np.lexsort((np.asarray(columns["step"]), episode))
    data = Transitions(
        obs=_matrix(columns["obs"], np.float32),
        action=action,
        reward=np.asarray(columns["reward"], dtype=np.float32),
        next_obs=_matrix(columns["next_obs"], np.float32),
        terminated=np.asarray(columns["terminated"], dtype=bool),
        truncated=np.asarray(columns["truncated"], dtype=bool),
        has_next_obs=np.asarray(columns["has_next_obs"], dtype=bool),
        episode=episode.astype(np.int64),
        action_space=action_space,
        propensity=propensity,
        action_probs=action_probs,
        info={"checkpoint": np.asarray(columns["checkpoint"], dtype=object)}
        if "checkpoint" in columns
        else {},
    )
    return data.subset(order)


def _matrix(values: Any, dtype: type) -> np.ndarray:
    arr = np.asarray(values, dtype=dtype) if not isinstance(values, np.ndarray) else values
    if arr.dtype == object:
        arr = np.stack([np.asarray(v, dtype=dtype) for v in arr])
    return np.ascontiguousarray(arr, dtype=dtype)


COMPONENT_PREFIX = "component."


def component_names(data: Transitions) -> list[str]:
    """The reward components the rows carry (``info["component.<name>"]``)."""
    return sorted(k[len(COMPONENT_PREFIX) :] for k in data.info if k.startswith(COMPONENT_PREFIX))


def component_values(data: Transitions, name: str) -> np.ndarray:
    """Per-row values of reward component ``name`` [N]; a KeyError names those there are."""
    key = COMPONENT_PREFIX + name
    if key not in data.info:
        raise KeyError(
            f"no reward component {name!r} in the transitions; they have "
            f"{component_names(data) or 'none'}"
        )
    return np.asarray(data.info[key], np.float64)
