"""One training loop for every language-model trainer (SFT, reward model, DPO).

``train_loop`` takes a model, the number of examples, a function turning example indices into a
micro-batch, and a loss function ``batch -> (loss, metrics)``. It runs AdamW with linear warm-up
and a cosine/linear/constant decay, gradient accumulation and clipping, and logs the mean of
every metric over each ``log_every`` window to ``metrics.jsonl`` (``loss``, ``learning_rate``,
``grad_norm``, ``epoch`` and the trainer's own names). The data order is a pure function of
the seed and the step, and every ``checkpoint_every`` steps the weights, the AdamW moments and
the RNG state are written atomically to ``resume_dir``: a run killed at any point and started
again ends with the same weights, bit for bit, as one never interrupted.

Inside a torch.distributed process group of W workers (Ray Train, ``run_data_parallel``) every
worker draws the same indices, takes its W-th of each micro-batch, and the gradients and logged
metrics are averaged over the workers before clipping, so every worker takes the update one
process takes on the whole micro-batch; rank 0 alone writes the log and the checkpoints. Exact
(to float rounding) for losses that are means over examples (Bradley–Terry, DPO); a token mean
(SFT, RPO's NLL term) becomes the mean of per-shard token means, as in DDP elsewhere.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from models.alignment.config import LMLoopConfig
from models.distributed import average, world
from models.offline.runtime import keep_large_allocations, torch_threads
from models.state import MetricLog, load_state, optimizer_tensors, restore_optimizer, save_state

RNG_FILE = "rng.safetensors"
METRICS_FILE = "metrics.jsonl"

LossFn = Callable[[Any], tuple[torch.Tensor, dict[str, torch.Tensor]]]


class DivergenceError(RuntimeError):
    """A loss went NaN/inf or past the configured limit; training stopped."""


@dataclass
class LoopResult:
    steps: int
    resumed_from: int
    last_metrics: dict[str, float]


def learning_rate_at(step: int, config: LMLoopConfig) -> float:
    """η(s) for step s = 1..S: η·s/W during warm-up, then cosine (½(1 + cos πp)), linear
    (1 − p) or constant decay with p = (s − W − 1)/(S − W): the first step after warm-up runs
    at η and every step, the last included, moves the weights."""
    if config.warmup_steps and step <= config.warmup_steps:
        return config.learning_rate * step / config.warmup_steps
    span = max(1, config.steps - config.warmup_steps)
    progress = min(1.0, (step - config.warmup_steps - 1) / span)
    if config.schedule == "cosine":
        return config.learning_rate * 0.5 * (1.0 + math.cos(math.pi * progress))
    if config.schedule == "linear":
        return config.learning_rate * (1.0 - progress)
    return config.learning_rate


def batch_indices(step: int, n: int, batch_size: int, seed: int) -> list[int]:
    """Example indices of step s: positions [(s−1)·B, s·B) of the concatenation of one seeded
    permutation of range(n) per epoch. Pure in (step, n, B, seed), so a resume needs no state."""
    out: list[int] = []
    position = (step - 1) * batch_size
    while len(out) < batch_size:
        epoch, offset = divmod(position, n)
        order = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 100_003 + epoch))
        take = min(batch_size - len(out), n - offset)
        out += order[offset : offset + take].tolist()
        position += take
    return out


def train_loop(
    model: torch.nn.Module,
    n_examples: int,
    make_batch: Callable[[list[int]], Any],
    loss_fn: LossFn,
    config: LMLoopConfig,
    name: str,
    metrics_path: Path | None = None,
    resume_dir: Path | None = None,
    progress: bool = False,
) -> LoopResult:
    """Train ``model`` in place; see the module docstring."""
    if n_examples == 0:
        raise ValueError(f"{name}: no training examples")
    keep_large_allocations()
    with torch_threads(config.threads):
        return _train(
            model, n_examples, make_batch, loss_fn, config, name, metrics_path, resume_dir, progress
        )


def _train(
    model, n_examples, make_batch, loss_fn, config, name, metrics_path, resume_dir, progress
):
    torch.manual_seed(config.seed)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(
        params, lr=config.learning_rate, weight_decay=config.weight_decay, foreach=False
    )
    identity = config.model_dump(mode="json")
    start, window, _ = (
        load_checkpoint(resume_dir, {"model": model}, {"optimizer": optimizer}, identity)
        if resume_dir
        else (0, {}, {})
    )
    rank, size = world()
    log = MetricLog(metrics_path if rank == 0 else None, start, resume_dir)
    micro = config.batch_size // config.grad_accum
    if micro % size:
        raise ValueError(
            f"{name}: a micro-batch of {micro} examples (batch_size / grad_accum) is not "
            f"divisible by the {size} data-parallel workers"
        )
    last: dict[str, float] = {}
    model.train()
    bar = tqdm(total=config.steps, initial=start, desc=name, disable=not progress)
    for step in range(start + 1, config.steps + 1):
        lr = learning_rate_at(step, config)
        for group in optimizer.param_groups:
            group["lr"] = lr
        indices = batch_indices(step, n_examples, config.batch_size, config.seed)
        totals: dict[str, float] = {}
        for k in range(config.grad_accum):
            shard = indices[k * micro : (k + 1) * micro][rank * micro // size :][: micro // size]
            loss, metrics = loss_fn(make_batch(shard))
            (loss / config.grad_accum).backward()
            for key, value in {"loss": loss, **metrics}.items():
                totals[key] = totals.get(key, 0.0) + float(value.detach()) / config.grad_accum
        if size > 1:
            average([p.grad for p in params if p.grad is not None])
            means = torch.tensor(list(totals.values()), dtype=torch.float64)
            average([means])
            totals = dict(zip(totals, means.tolist(), strict=True))
        check_divergence(name, step, totals["loss"], config.loss_limit)
        grad_norm = torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        totals.update(
            learning_rate=lr,
            grad_norm=float(grad_norm),
            epoch=step * config.batch_size / n_examples,
        )
        for key, value in totals.items():
            window.setdefault(key, []).append(value)
        if step % config.log_every == 0 or step == config.steps:
            last = {k: sum(v) / len(v) for k, v in window.items()}
            last["epoch"] = totals["epoch"]
            window.clear()
            log.write(step, last)
            bar.set_postfix(loss=f"{last['loss']:.4g}")
        if rank == 0 and resume_dir and step % config.checkpoint_every == 0 and step < config.steps:
            save_checkpoint(
                resume_dir, {"model": model}, {"optimizer": optimizer}, step, window, identity
            )
        bar.update(1)
    bar.close()
    log.finish()
    model.eval()
    return LoopResult(config.steps, start, last)


def check_divergence(name: str, step: int, loss: float, limit: float) -> None:
    if not math.isfinite(loss) or abs(loss) > limit:
        raise DivergenceError(
            f"{name} diverged at step {step}: loss={loss:.4g} (limit {limit:g}); training "
            "stopped. Try a lower learning_rate or a longer warm-up."
        )


def save_checkpoint(
    directory: Path,
    modules: dict[str, torch.nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    step: int,
    window: dict,
    identity: dict,
    extra: dict | None = None,
) -> None:
    """Weights (``<name>.safetensors``), AdamW moments and the torch RNG state, and in the
    metadata the step, the open logging window (the metrics of the steps since the last
    metrics.jsonl line, so a resumed run logs the same window means as an unbroken one; JSON
    round-trips floats exactly), the loop identity and any trainer ``extra`` state."""
    files: dict[str, dict[str, torch.Tensor]] = {}
    metas = {}
    for name, module in modules.items():
        weights = {k: v.detach().clone() for k, v in module.state_dict().items()}
        files[f"{name}.safetensors"] = _untied(weights)
    for name, optimizer in optimizers.items():
        moments, metas[name] = optimizer_tensors(optimizer)
        files[f"{name}.safetensors"] = moments
    files[RNG_FILE] = {"rng": torch.get_rng_state()}
    meta = {"step": step, "optimizers": metas, "window": window, "config": identity}
    save_state(directory, files, {**meta, "extra": extra or {}})


def load_checkpoint(
    directory: Path,
    modules: dict[str, torch.nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    identity: dict,
) -> tuple[int, dict, dict]:
    """(step, logging window, extra state) to continue from, the modules and optimizers
    restored; (0, {}, {}) — a fresh start — when there is no checkpoint or it was written under
    another configuration."""
    names = (*(f"{n}.safetensors" for n in (*modules, *optimizers)), RNG_FILE)
    state = load_state(directory, names)
    if state is None or state[1].get("config") != identity:
        return 0, {}, {}
    files, meta = state
    for name, module in modules.items():
        module.load_state_dict(files[f"{name}.safetensors"])
    torch.set_rng_state(files[RNG_FILE]["rng"])
    for name, optimizer in optimizers.items():
        restore_optimizer(optimizer, files[f"{name}.safetensors"], meta["optimizers"][name])
    return int(meta["step"]), meta.get("window", {}), meta.get("extra", {})


def _untied(weights: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Tied tensors (shared storage) cloned apart: safetensors refuses shared storage."""
    seen: set[int] = set()
    out = {}
    for key, value in weights.items():
        ptr = value.data_ptr()
        out[key] = value.clone() if ptr in seen else value
        seen.add(ptr)
    return out
