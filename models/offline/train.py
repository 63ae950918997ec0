"""The offline-RL loop: seeded batches, metric records, kill-safe checkpoints, divergence guard.

``fit`` builds the algorithm from its config, trains for ``loop.steps`` gradient steps and
returns the exported policy. Every ``checkpoint_every`` steps the complete training state
(module weights, optimiser moments, the sampling generator) is written atomically to
``resume_dir``; a later call with the same arguments continues from it and ends with the same
weights as a run that was never interrupted. Metrics go to ``metrics.jsonl`` under stable names
(``losses/td``, ``losses/cql_penalty``, ``losses/value``, ``losses/actor``, ``q/mean``,
``adv/mean``, …) averaged over each ``log_every`` window.

Every ``eval_every`` steps, and at the last step, the policy network's weights are kept as a
candidate snapshot (``TrainResult.snapshots``; ``TrainResult.policy_at(step)``), so a later
judge can choose the training step; the snapshots are part of the checkpoint, so a resumed run
has the same candidates as an unbroken one.

This loop stays apart from the language models' ``run_steps`` (``models.alignment.loop``):
an offline step is one ``update`` of several modules and optimisers (critics, targets, actor)
on a replay batch drawn from a generator, with no learning-rate schedule; its metrics are
tensors averaged over the window and the workers only when logged, every one checked against
``q_limit``; and it keeps policy snapshots. Sharing one loop would mean a switch for each.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from models.distributed import average, world
from models.errors import DivergenceError
from models.offline.base import OfflineAlgorithm
from models.offline.bc import BC
from models.offline.bcq import ContinuousBCQ, DiscreteBCQ
from models.offline.config import (
    ALGORITHM_CONFIGS,
    CommonConfig,
    LoopConfig,
    default_policy_mode,
)
from models.offline.cql import ConstrainedDiscreteCQL, ContinuousCQL, DiscreteCQL
from models.offline.data import ActionSpace, Transitions, component_values
from models.offline.iql import IQL
from models.offline.policy import OfflinePolicy, policy_network
from models.offline.replay import ObsNormaliser, ReplayTensors, shard
from models.offline.runtime import keep_large_allocations, torch_threads
from models.offline.td3bc import TD3BC
from models.state import (
    SNAPSHOTS_FILE,
    MetricLog,
    flatten_snapshots,
    load_state,
    optimizer_tensors,
    restore_optimizer,
    save_state,
    unflatten_snapshots,
)

STATE_FILE = "training_state.safetensors"
METRICS_FILE = "metrics.jsonl"

Weights = dict[str, torch.Tensor]


@dataclass(frozen=True)
class Constraints:
    """Constrained training's inputs: costs [N, K] and limits [K] divided by ``scale`` [K], the
    logs' mean discounted sum of each component per session (1 where that is 0)."""

    names: list[str]
    costs: np.ndarray
    limits: np.ndarray
    scale: np.ndarray


def constraint_inputs(data: Transitions, config: CommonConfig) -> Constraints | None:
    """The constrained components of ``config.constraints`` read from ``data`` (None without
    constraints); a limit 'logged' is the logs' own mean per session."""
    wanted = getattr(config, "constraints", None) or {}
    if not wanted:
        return None
    names = list(wanted)
    raw = np.stack([component_values(data, name) for name in names], axis=1)
    logged = np.array(
        [data.episode_returns(config.gamma, raw[:, k]).mean() for k in range(len(names))]
    )
    scale = np.where(logged > 0, logged, 1.0)
    limits = np.array(
        [logged[k] if wanted[n] == "logged" else float(wanted[n]) for k, n in enumerate(names)]
    )
    return Constraints(names, raw / scale, limits / scale, scale)


def make_algorithm(
    algo: str,
    obs_dim: int,
    space: ActionSpace,
    config: CommonConfig,
    generator: torch.Generator,
    constraints: Constraints | None = None,
) -> OfflineAlgorithm:
    """The algorithm object for ``algo`` ('bc', 'cql', 'iql', 'td3bc', 'bcq') and this action
    space."""
    if algo == "bc":
        return BC(obs_dim, space, config, generator)
    if constraints is not None:
        if algo != "cql" or not space.discrete:
            raise ValueError("constraints are supported by discrete CQL only")
        return ConstrainedDiscreteCQL(
            obs_dim,
            space,
            config,
            generator,
            torch.as_tensor(constraints.limits, dtype=torch.float32),
            torch.as_tensor(constraints.scale, dtype=torch.float32),
        )
    if algo == "cql":
        cls = DiscreteCQL if space.discrete else ContinuousCQL
        return cls(obs_dim, space, config, generator)
    if algo == "iql":
        return IQL(obs_dim, space, config, generator)
    if algo == "td3bc":
        return TD3BC(obs_dim, space, config, generator)
    if algo == "bcq":
        if space.discrete:
            return DiscreteBCQ(obs_dim, space, config, generator)
        return ContinuousBCQ(obs_dim, space, config, generator)
    raise ValueError(
        f"unknown offline algorithm {algo!r}; choose one of {sorted(ALGORITHM_CONFIGS)}"
    )


@dataclass
class TrainResult:
    """The policy after the last step, the trained algorithm, and the candidate snapshots of
    the policy network by step (every ``eval_every`` steps and the last)."""

    policy: OfflinePolicy
    algorithm: OfflineAlgorithm | None  # None when trained in other processes (DDP)
    steps: int
    resumed_from: int
    last_metrics: dict[str, float]
    snapshots: dict[int, Weights] = field(default_factory=dict)

    def policy_at(self, step: int) -> OfflinePolicy:
        """The exported policy with the network weights of the snapshot taken at ``step``."""
        if step not in self.snapshots:
            raise KeyError(f"no snapshot at step {step}; snapshots at {sorted(self.snapshots)}")
        return with_weights(self.policy, self.snapshots[step])


def with_weights(policy: OfflinePolicy, weights: Weights) -> OfflinePolicy:
    """A copy of ``policy`` (normaliser, mode, config, temperature) with other network weights."""
    network = copy.deepcopy(policy.network)
    network.load_state_dict(weights)
    return OfflinePolicy(
        network,
        policy.network_kind,
        policy.action_space,
        policy.normaliser,
        policy.mode,
        policy.config,
        policy.temperature,
    )


def policy_weights(algorithm: OfflineAlgorithm) -> Weights:
    """A detached copy of the weights of the module the exported policy is made of."""
    module = algorithm.exported_module()
    return {k: v.detach().clone().contiguous() for k, v in module.state_dict().items()}


def fit(
    algo: str,
    data: Transitions,
    config: CommonConfig,
    loop: LoopConfig,
    metrics_path: Path | None = None,
    resume_dir: Path | None = None,
    progress: bool = False,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
) -> TrainResult:
    """Train ``algo`` on ``data``; see the module docstring for checkpoints and metrics."""
    if len(data) == 0:
        raise ValueError("no transitions to train on")
    keep_large_allocations()
    with torch_threads(loop.threads):
        return _fit(algo, data, config, loop, metrics_path, resume_dir, progress, on_log)


def _fit(
    algo: str,
    data: Transitions,
    config: CommonConfig,
    loop: LoopConfig,
    metrics_path: Path | None,
    resume_dir: Path | None,
    progress: bool,
    on_log: Callable[[int, dict[str, float]], None] | None,
) -> TrainResult:
    torch.manual_seed(loop.seed)
    generator = torch.Generator().manual_seed(loop.seed)
    normaliser = ObsNormaliser.fit(data.obs, config.normalise_obs)
    constraints = constraint_inputs(data, config)
    costs = None if constraints is None else constraints.costs
    replay = ReplayTensors(data, normaliser, config.reward_scale, costs)
    algorithm = make_algorithm(
        algo, data.obs_dim, data.action_space, config, generator, constraints
    )

    ranks = world()
    start, snapshots = _load_state(resume_dir, algorithm) if resume_dir else (0, {})
    log = MetricLog(metrics_path, start, resume_dir)
    window: list[torch.Tensor] = []
    names: list[str] = []
    last: dict[str, float] = {}
    bar = tqdm(total=loop.steps, initial=start, desc=f"train {algo}", disable=not progress)
    for step in range(start + 1, loop.steps + 1):
        metrics = algorithm.update(shard(replay.sample(config.batch_size, generator), *ranks))
        names = list(metrics)
        window.append(torch.stack(list(metrics.values())))
        if step % loop.log_every == 0 or step == loop.steps:
            means = torch.stack(window).mean(0)
            average([means])
            last = dict(zip(names, means.tolist(), strict=True))
            window.clear()
            _check_divergence(step, last, loop.q_limit, algo)
            log.write(step, last)
            if on_log:
                on_log(step, last)
            bar.set_postfix({k: f"{v:.3g}" for k, v in last.items() if k.startswith("losses/")})
        if step % loop.eval_every == 0 or step == loop.steps:
            snapshots[step] = policy_weights(algorithm)
        if resume_dir and ranks[0] == 0 and step % loop.checkpoint_every == 0 and step < loop.steps:
            _check_finite_state(step, algorithm, algo)
            _save_state(resume_dir, algorithm, step, snapshots)
        bar.update(1)
    bar.close()
    log.finish()
    policy = export_policy(algo, algorithm, config, normaliser, loop)
    return TrainResult(policy, algorithm, loop.steps, start, last, snapshots)


def export_policy(
    algo: str,
    algorithm: OfflineAlgorithm,
    config: CommonConfig,
    normaliser: ObsNormaliser,
    loop: LoopConfig,
) -> OfflinePolicy:
    """The deployable policy: a copy of the policy module with its normaliser and config."""
    kind = algorithm.policy_module
    network = policy_network(kind, algorithm.obs_dim, algorithm.space, config)
    network.load_state_dict(algorithm.exported_module().state_dict())
    record = {
        "algorithm": algo,
        "hyperparameters": config.model_dump(mode="json"),
        "training": loop.model_dump(mode="json"),
    }
    mode = default_policy_mode(algo, config)
    return OfflinePolicy(network, kind, algorithm.space, normaliser, mode, record)


# ---- divergence ------------------------------------------------------------------------------
def _check_divergence(step: int, metrics: dict[str, float], limit: float, algo: str) -> None:
    bad = {k: v for k, v in metrics.items() if not math.isfinite(v) or abs(v) > limit}
    if bad:
        shown = ", ".join(f"{k}={v:.4g}" for k, v in bad.items())
        raise DivergenceError(
            f"{algo} diverged at step {step}: {shown} (limit {limit:g}). Training stopped; the "
            "last good checkpoint is kept. Try a lower learning rate, a smaller reward_scale, "
            "or a larger CQL alpha."
        )


def _check_finite_state(step: int, algorithm: OfflineAlgorithm, algo: str) -> None:
    for name, module in algorithm.modules.items():
        for key, tensor in module.state_dict().items():
            if tensor.is_floating_point() and not torch.isfinite(tensor).all():
                raise DivergenceError(
                    f"{algo} diverged at step {step}: non-finite weights in {name}.{key}; "
                    "the last good checkpoint is kept"
                )


# ---- checkpoints -----------------------------------------------------------------------------
def _state_tensors(algorithm: OfflineAlgorithm) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors: dict[str, torch.Tensor] = {}
    meta: dict[str, Any] = {"optimizers": {}}
    for name, module in algorithm.modules.items():
        for key, value in module.state_dict().items():
            tensors[f"module/{name}/{key}"] = value.detach().clone().contiguous()
    for name, optimizer in algorithm.optimizers.items():
        slots, meta["optimizers"][name] = optimizer_tensors(optimizer, f"optim/{name}/")
        tensors.update(slots)
    tensors["generator"] = algorithm.generator.get_state()
    return tensors, meta


def _save_state(
    directory: Path, algorithm: OfflineAlgorithm, step: int, snapshots: dict[int, Weights]
) -> None:
    """Write the state and the snapshots so far atomically (``models.state.save_state``)."""
    tensors, meta = _state_tensors(algorithm)
    meta["step"] = step
    save_state(directory, {STATE_FILE: tensors, SNAPSHOTS_FILE: flatten_snapshots(snapshots)}, meta)


def _load_state(directory: Path, algorithm: OfflineAlgorithm) -> tuple[int, dict[int, Weights]]:
    """Restore the state in ``directory`` (or its ``.old`` twin after a kill mid-swap); the step
    and the snapshots taken up to it."""
    state = load_state(directory, (STATE_FILE, SNAPSHOTS_FILE))
    if state is None:
        return 0, {}
    files, meta = state
    tensors = files[STATE_FILE]
    for name, module in algorithm.modules.items():
        prefix = f"module/{name}/"
        module.load_state_dict(
            {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
        )
    for name, optimizer in algorithm.optimizers.items():
        restore_optimizer(optimizer, tensors, meta["optimizers"][name], f"optim/{name}/")
    algorithm.generator.set_state(tensors["generator"])
    return int(meta["step"]), unflatten_snapshots(files[SNAPSHOTS_FILE])
