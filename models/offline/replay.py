"""Training tensors: observation normaliser, action scaling, and a one-gather batch sampler."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from models.offline.data import ActionSpace, Transitions, steps_within_episode

STD_FLOOR = 1e-3


@dataclass(frozen=True)
class ObsNormaliser:
    """x ↦ (x − mean) / std, with std floored so constant features stay finite."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, obs: np.ndarray, enabled: bool = True) -> ObsNormaliser:
        dim = obs.shape[1]
        if not enabled or len(obs) == 0:
            return cls(np.zeros(dim, np.float32), np.ones(dim, np.float32))
        mean = obs.mean(0, dtype=np.float64)
        std = np.maximum(obs.std(0, dtype=np.float64), STD_FLOOR)
        return cls(mean.astype(np.float32), std.astype(np.float32))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return ((np.asarray(obs, np.float32) - self.mean) / self.std).astype(np.float32)


def to_unit_box(action: np.ndarray, space: ActionSpace) -> np.ndarray:
    """Continuous actions from [low, high] to [-1, 1]."""
    low, high = np.asarray(space.low, np.float32), np.asarray(space.high, np.float32)
    return (2.0 * (action - low) / (high - low) - 1.0).astype(np.float32)


def from_unit_box(action: np.ndarray, space: ActionSpace) -> np.ndarray:
    """Continuous actions from [-1, 1] to [low, high]."""
    low, high = np.asarray(space.low, np.float32), np.asarray(space.high, np.float32)
    return (low + (np.asarray(action, np.float32) + 1.0) * 0.5 * (high - low)).astype(np.float32)


def log_unit_box_jacobian(space: ActionSpace) -> float:
    """log |d a_unit / d a| = −Σ log((high − low)/2): converts densities between the two boxes."""
    half = (np.asarray(space.high, np.float64) - np.asarray(space.low, np.float64)) / 2.0
    return float(-np.log(half).sum())


@dataclass
class Batch:
    """One minibatch. obs/next_obs [B, D]; action [B] long or [B, A] in [-1, 1]; reward [B];
    bootstrap = 1 − terminated [B]; mask = 1 where the row has a TD target [B]."""

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    bootstrap: torch.Tensor
    mask: torch.Tensor
    cost: torch.Tensor | None = None  # [B, K] constrained components, when training with them
    first: torch.Tensor | None = None  # [B] 1 on an episode's first step (with costs)


def shard(batch: Batch, rank: int, size: int) -> Batch:
    """Rows [rank·B/W, (rank+1)·B/W) of a global batch of B rows (B divisible by W): the part of
    data-parallel worker ``rank`` of ``size`` (``models.offline.distributed``)."""
    if size == 1:
        return batch
    n = batch.reward.shape[0]
    if n % size:
        raise ValueError(f"batch_size {n} is not divisible by the {size} data-parallel workers")
    part = slice(rank * n // size, (rank + 1) * n // size)
    fields = (getattr(batch, f) for f in Batch.__dataclass_fields__)
    return Batch(*(None if v is None else v[part] for v in fields))


class ReplayTensors:
    """All training rows packed into one float32 matrix, so a batch is a single index_select.

    Columns: obs (D) | action (1 or A) | reward | next_obs (D) | bootstrap | mask, and with
    ``costs`` [N, K] also the K costs | first (1 on an episode's first step). Rows without
    a next observation keep it (= obs) but get mask 0; terminated rows get mask 1, bootstrap 0.
    """

    def __init__(
        self,
        data: Transitions,
        normaliser: ObsNormaliser,
        reward_scale: float = 1.0,
        costs: np.ndarray | None = None,
    ) -> None:
        space = data.action_space
        action = (
            data.action.astype(np.float32)[:, None]
            if space.discrete
            else to_unit_box(data.action, space)
        )
        bootstrap = (~data.terminated).astype(np.float32)
        mask = (data.has_next_obs | data.terminated).astype(np.float32)
        columns = [
            normaliser(data.obs),
            action,
            (data.reward * reward_scale).astype(np.float32)[:, None],
            normaliser(data.next_obs),
            bootstrap[:, None],
            mask[:, None],
        ]
        d, a = data.obs_dim, action.shape[1]
        self._split: tuple[int, ...] = (d, a, 1, d, 1, 1)
        if costs is not None:
            first = (steps_within_episode(data.episode) == 0).astype(np.float32)
            columns += [np.asarray(costs, np.float32).reshape(len(data), -1), first[:, None]]
            self._split += (columns[-2].shape[1], 1)
        packed = np.concatenate(columns, axis=1)
        self.table = torch.from_numpy(np.ascontiguousarray(packed))
        self.discrete = space.discrete

    def __len__(self) -> int:
        return self.table.shape[0]

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        rows = torch.randint(len(self), (batch_size,), generator=generator)
        return self.rows(rows)

    def rows(self, rows: torch.Tensor) -> Batch:
        obs, action, reward, next_obs, bootstrap, mask, *extra = self.table[rows].split(
            self._split, 1
        )
        return Batch(
            obs=obs,
            action=action.squeeze(1).long() if self.discrete else action,
            reward=reward.squeeze(1),
            next_obs=next_obs,
            bootstrap=bootstrap.squeeze(1),
            mask=mask.squeeze(1),
            cost=extra[0] if extra else None,
            first=extra[1].squeeze(1) if extra else None,
        )
